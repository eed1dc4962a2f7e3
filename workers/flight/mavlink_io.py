"""pymavlink, set up once: MAVLink 2 and the common dialect, connections, the modes of PX4 and ArduPilot.

``MAVLINK20=1`` must be in the environment before pymavlink is first imported (ODOMETRY and
BATTERY_STATUS's extensions are MAVLink 2), so every module of the flight stack imports pymavlink
through this one.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from workers.flight.connection import Connection, parse_connection  # noqa: E402

mavutil.set_dialect("common")  # global in pymavlink: mavlink_connection(dialect=...) would reset it per connection
mavlink = mavutil.mavlink
"""The generated common dialect (message classes, enums)."""

GCS_SYSTEM_ID = 255
OFFBOARD_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
VEHICLE_SYSTEM_ID = 1
VEHICLE_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1

ATTITUDE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE  # 128: SET_ATTITUDE_TARGET carries rates + thrust
FORCE_DISARM_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM: disarm even in the air (PX4 and ArduPilot)
CMD_INJECT_FAULT = mavlink.MAV_CMD_USER_1  # the virtual drone's fault command (param1 fault code, 2 duration_s, 3 magnitude)

# PX4's custom modes: custom_mode = main << 16 | sub << 24; DO_SET_MODE takes (1, main, sub)
PX4_MAIN = {"posctl": 3, "auto": 4, "offboard": 6}
PX4_AUTO_SUB = {"loiter": 3, "land": 6}
# ArduCopter's mode numbers: DO_SET_MODE takes (1, number)
ARDUCOPTER = {"guided": 4, "loiter": 5, "land": 9, "guided_nogps": 20}


def mode_params(autopilot: str, mode: str) -> tuple[float, float, float]:
    """DO_SET_MODE's (param1, param2, param3) for ``mode`` (offboard, hold, land) on ``autopilot``."""
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if autopilot == "px4":
        return {"offboard": (custom, PX4_MAIN["offboard"], 0), "hold": (custom, PX4_MAIN["auto"], PX4_AUTO_SUB["loiter"]),
                "land": (custom, PX4_MAIN["auto"], PX4_AUTO_SUB["land"])}[mode]
    if autopilot == "ardupilot":
        return {"offboard": (custom, ARDUCOPTER["guided_nogps"], 0), "hold": (custom, ARDUCOPTER["loiter"], 0),
                "land": (custom, ARDUCOPTER["land"], 0)}[mode]
    raise ValueError(f"unknown autopilot {autopilot!r}; known: px4, ardupilot")


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) << 16) | (int(sub) << 24)


def mode_name(autopilot: str, custom_mode: int) -> str:
    """offboard, hold, land, or ``other(<n>)``: what a HEARTBEAT's custom_mode means."""
    if autopilot == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == PX4_MAIN["offboard"]:
            return "offboard"
        if main == PX4_MAIN["auto"] and sub == PX4_AUTO_SUB["loiter"]:
            return "hold"
        if main == PX4_MAIN["auto"] and sub == PX4_AUTO_SUB["land"]:
            return "land"
        if main == PX4_MAIN["posctl"]:
            return "posctl"
    else:
        names = {ARDUCOPTER["guided"]: "offboard", ARDUCOPTER["guided_nogps"]: "offboard", ARDUCOPTER["loiter"]: "hold",
                 ARDUCOPTER["land"]: "land"}
        if custom_mode in names:
            return names[custom_mode]
    return f"other({custom_mode})"


def open_connection(connection: str | Connection, *, source_system: int, source_component: int) -> mavutil.mavfile:
    """A pymavlink connection (MAVLink 2) from a connection string (checked by parse_connection)."""
    parsed = parse_connection(connection) if isinstance(connection, str) else connection
    kwargs = {"source_system": source_system, "source_component": source_component, "autoreconnect": True}
    if parsed.scheme == "serial":
        return mavutil.mavlink_connection(parsed.device, baud=parsed.baud, **kwargs)
    return mavutil.mavlink_connection(parsed.url, **kwargs)


def bound_port(conn: mavutil.mavfile) -> int:
    """The local UDP/TCP port a connection is bound to (an ``udpin:...:0`` gets a free one)."""
    return int(conn.port.getsockname()[1])
