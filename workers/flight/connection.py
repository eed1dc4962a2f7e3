"""MAVLink connection strings as MAVLink users write them (pymavlink, MAVProxy, QGroundControl).

    udpin:0.0.0.0:14540     listen on a UDP port (PX4 SITL's offboard port); replies go to the sender
    udpout:10.0.0.2:14550   send to a UDP address
    udp:0.0.0.0:14540       pymavlink's alias of udpin
    tcp:10.0.0.2:5760       connect to a TCP server (ArduPilot SITL); tcpin:0.0.0.0:5760 listens
    /dev/ttyACM0:921600     a serial device at a baud rate (default 57600); COM3:57600 on Windows

:func:`parse_connection` checks one and returns what pymavlink's ``mavlink_connection`` takes;
bad input raises ``ValueError`` with the reason (the spec reports it with its field and line).
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass

SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
BAUD_RATES = (9600, 19200, 38400, 57600, 111100, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 2000000,
              3000000)
DEFAULT_BAUD = 57600
_HOST = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,253})$")


@dataclass(frozen=True)
class Connection:
    """A parsed connection: ``device`` and ``baud`` as pymavlink's ``mavlink_connection`` takes them."""

    scheme: str  # udpin, udpout, tcp, tcpin, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    @property
    def url(self) -> str:
        return self.device if self.scheme == "serial" else f"{self.scheme}:{self.host}:{self.port}"

    @property
    def listens(self) -> bool:
        return self.scheme in ("udpin", "tcpin")


def parse_connection(text: str) -> Connection:
    """``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT`` or
    ``DEVICE[:BAUD]`` (a path under /dev, or COMn)."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError("a connection string is required (e.g. udpin:0.0.0.0:14540, /dev/ttyACM0:921600)")
    text = text.strip()
    if text.startswith("/") or re.match(r"^COM\d+", text, re.IGNORECASE):
        device, _, baud_text = text.partition(":")
        if text.startswith("/") and not re.fullmatch(r"/dev/[A-Za-z0-9_./-]+", device):
            raise ValueError(f"connection {text!r}: a serial device is a path under /dev (e.g. /dev/ttyACM0:921600)")
        baud = DEFAULT_BAUD
        if baud_text:
            if not baud_text.isdigit() or int(baud_text) not in BAUD_RATES:
                raise ValueError(f"connection {text!r}: baud rate {baud_text!r} is not one of {', '.join(map(str, BAUD_RATES))}")
            baud = int(baud_text)
        return Connection("serial", device=device, baud=baud)
    scheme, sep, rest = text.partition(":")
    if not sep or scheme not in SCHEMES:
        raise ValueError(f"connection {text!r}: expected one of {', '.join(s + ':HOST:PORT' for s in SCHEMES)} "
                         "or a serial device /dev/...:BAUD")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"connection {text!r}: expected {scheme}:HOST:PORT (e.g. {scheme}:127.0.0.1:14540)")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"connection {text!r}: port {port_text!r} is not a number in 0..65535")
    port = int(port_text)
    if port == 0 and scheme in ("udpout", "tcp"):
        raise ValueError(f"connection {text!r}: {scheme} needs the peer's port (0 only listens)")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOST.match(host):
            raise ValueError(f"connection {text!r}: {host!r} is not an IP address or host name") from None
    return Connection("udpin" if scheme == "udp" else scheme, host=host, port=port)
