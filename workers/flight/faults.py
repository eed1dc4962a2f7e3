"""Faults the virtual drone injects, on a schedule or on command (MAV_CMD_USER_1).

    link_drop      nothing sent or received (both directions) for ``duration_s``
    delay_spike    every outgoing message held back ``magnitude`` seconds (default 0.2)
    packet_loss    each message in either direction lost with probability ``magnitude`` (default 0.5)
    weak_battery   the pack reads ``magnitude`` volts lower (default 3.0 V: below a 4S pack's landing voltage)
    motor_failure  motor ``magnitude`` (default 0) produces no thrust

A schedule's ``at_s`` counts from the moment the vehicle enters offboard mode armed (the flight's
start), so a test's fault lands at the same point of every session. Pure Python (no torch).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

FAULT_KINDS = ("link_drop", "delay_spike", "packet_loss", "weak_battery", "motor_failure")
DEFAULT_MAGNITUDE = {"link_drop": 0.0, "delay_spike": 0.2, "packet_loss": 0.5, "weak_battery": 3.0, "motor_failure": 0.0}


@dataclass(frozen=True)
class Fault:
    kind: str
    at_s: float = 0.0
    """Seconds after the flight's start (offboard, armed); on command: after the command."""
    duration_s: float = math.inf
    magnitude: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {self.kind!r}; known: {', '.join(FAULT_KINDS)}")
        if not self.at_s >= 0 or not self.duration_s > 0:
            raise ValueError(f"fault {self.kind}: at_s must be >= 0 and duration_s > 0")
        if self.kind == "packet_loss" and not 0 <= self.value <= 1:
            raise ValueError("fault packet_loss: magnitude is a probability in [0, 1]")
        if self.kind == "motor_failure" and self.value not in (0, 1, 2, 3):
            raise ValueError("fault motor_failure: magnitude is the motor's index, 0..3")

    @property
    def value(self) -> float:
        return DEFAULT_MAGNITUDE[self.kind] if self.magnitude is None else float(self.magnitude)

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None and v != math.inf}


def parse_faults(text: str) -> list[Fault]:
    """A JSON list of faults: ``[{"kind": "link_drop", "at_s": 1.0, "duration_s": 2.0}]``."""
    data = json.loads(text) if text else []
    if not isinstance(data, list):
        raise ValueError("faults: a JSON list of {kind, at_s, duration_s, magnitude}")
    return [Fault(**item) for item in data]


class ActiveFaults:
    """Which faults act now (monotonic seconds), from a schedule and from commands."""

    def __init__(self, schedule: list[Fault]) -> None:
        self.schedule = list(schedule)
        self.started_s: float | None = None  # the flight's start
        self.windows: list[tuple[Fault, float, float]] = []  # (fault, start, end) in monotonic seconds

    def start_flight(self, now_s: float) -> list[tuple[Fault, float, float]]:
        if self.started_s is not None:
            return []
        self.started_s = now_s
        added = [(f, now_s + f.at_s, now_s + f.at_s + f.duration_s) for f in self.schedule]
        self.windows += added
        return added

    def command(self, fault: Fault, now_s: float) -> tuple[Fault, float, float]:
        window = (fault, now_s + fault.at_s, now_s + fault.at_s + fault.duration_s)
        self.windows.append(window)
        return window

    def _active(self, kind: str, now_s: float) -> list[Fault]:
        return [f for f, start, end in self.windows if f.kind == kind and start <= now_s < end]

    def link_down(self, now_s: float) -> bool:
        return bool(self._active("link_drop", now_s))

    def delay_s(self, now_s: float) -> float:
        return max((f.value for f in self._active("delay_spike", now_s)), default=0.0)

    def loss_probability(self, now_s: float) -> float:
        return max((f.value for f in self._active("packet_loss", now_s)), default=0.0)

    def battery_drop_v(self, now_s: float) -> float:
        return sum(f.value for f in self._active("weak_battery", now_s))

    def failed_motors(self, now_s: float) -> set[int]:
        return {int(f.value) for f in self._active("motor_failure", now_s)}
