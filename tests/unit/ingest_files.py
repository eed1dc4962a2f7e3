"""Schema-faithful flight logs made for the ingest tests, with the truth they were made from.

``ratm_csv`` writes the 156 columns of the "Race Against the Machine" synchronised CSV (the
dataset README's column table; ``drone_rot`` column-major as the dataset's scripts store it) for a
flight around the tiny test track's circle (radius 4 m, z = 2 m, counter-clockwise, accelerating);
``mocap_csv`` the same circle in another frame and units. The lap times the tests expect come from
the closed-form time at which the circle's angle reaches the last gate, not from the gate code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pcsv

RADIUS_M, HEIGHT_M = 4.0, 2.0
THETA0 = -math.pi / 2 - 0.6  # just before gate a (at -pi/2); gates b, c, d at 0, pi/2, pi
ROLL_RAD = 0.5  # banked into the turn: body rates (0, sin(roll), cos(roll)) * theta_dot


def ratm_columns() -> list[str]:
    axes = ["x", "y", "z"]
    cols = ["elapsed_time", "timestamp", "img_filename", *(f"accel_{a}" for a in axes), *(f"gyro_{a}" for a in axes),
            *(f"thrust[{k}]" for k in range(4)), *(f"channels_{a}" for a in ("roll", "pitch", "thrust", "yaw")),
            *(f"aux{k}" for k in range(1, 5)), "vbat", *(f"drone_{a}" for a in axes),
            *(f"drone_{a}" for a in ("roll", "pitch", "yaw")), *(f"drone_velocity_linear_{a}" for a in axes),
            *(f"drone_velocity_angular_{a}" for a in axes), "drone_residual", *(f"drone_rot[{k}]" for k in range(9))]
    cols += [f"gate{g}_int_{a}" for g in range(1, 5) for a in axes]
    cols += [f"gate{g}_int_{a}" for g in range(1, 5) for a in ("roll", "pitch", "yaw")]
    cols += [f"gate{g}_int_residual" for g in range(1, 5)]
    cols += [f"gate{g}_int_rot[{k}]" for g in range(1, 5) for k in range(9)]
    cols += [f"gate{g}_marker{m}_{a}" for g in range(1, 5) for m in range(1, 5) for a in axes]
    return cols


@dataclass
class Circle:
    omega0_radps: float = 2.0
    alpha_radps2: float = 0.15
    duration_s: float = 14.0
    rate_hz: float = 500.0

    def t_s(self) -> np.ndarray:
        return np.arange(int(self.duration_s * self.rate_hz)) / self.rate_hz

    def theta(self, t: np.ndarray) -> np.ndarray:
        return THETA0 + self.omega0_radps * t + 0.5 * self.alpha_radps2 * t * t

    def theta_dot(self, t: np.ndarray) -> np.ndarray:
        return self.omega0_radps + self.alpha_radps2 * t

    def time_at(self, theta: float) -> float:
        """Closed form: when the angle reaches ``theta``."""
        a, w, d = self.alpha_radps2, self.omega0_radps, theta - THETA0
        return d / w if a == 0 else (-w + math.sqrt(w * w + 2 * a * d)) / a

    def lap_times_s(self) -> list[float]:
        """Timed laps, last gate (theta = pi + 2 pi k) to last gate; the first lap is flown untimed."""
        end = self.theta(np.array([self.t_s()[-1]]))[0]
        crossings = [self.time_at(math.pi + 2 * math.pi * k) for k in range(100) if math.pi + 2 * math.pi * k < end]
        return list(np.diff(crossings))

    def position(self, t: np.ndarray) -> np.ndarray:
        th = self.theta(t)
        return np.stack([RADIUS_M * np.cos(th), RADIUS_M * np.sin(th), np.full_like(th, HEIGHT_M)], axis=1)

    def velocity(self, t: np.ndarray) -> np.ndarray:
        th, w = self.theta(t), self.theta_dot(t)
        return np.stack([-RADIUS_M * w * np.sin(th), RADIUS_M * w * np.cos(th), np.zeros_like(th)], axis=1)

    def yaw(self, t: np.ndarray) -> np.ndarray:
        return self.theta(t) + math.pi / 2  # facing along the path

    def world_from_body(self, t: np.ndarray, roll: float = ROLL_RAD) -> np.ndarray:
        """R = Rz(yaw) Rx(roll), [rows, 3, 3]."""
        psi = self.yaw(t)
        c, s = np.cos(psi), np.sin(psi)
        rz = np.zeros((len(t), 3, 3))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
        cr, sr = math.cos(roll), math.sin(roll)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        return rz @ rx


def throttle(t: np.ndarray) -> np.ndarray:
    """[rows, 4] in [0, 1]; motor 2 saturated (1.0) whenever sin(3 t) > 0.8."""
    u = 0.5 + 0.3 * np.sin(t[:, None] + np.arange(4)[None, :])
    u[np.sin(3 * t) > 0.8, 2] = 1.0
    return u


def vbat(t: np.ndarray) -> np.ndarray:
    return 16.8 - 0.1 * t


def ratm_csv(path: Path, circle: Circle | None = None, *, t0_us: int = 1_700_000_000_000_000) -> Circle:
    """A RAtM synchronised CSV of the circle flight at ``path`` (500 Hz)."""
    circle = circle or Circle()
    t = circle.t_s()
    n = len(t)
    p, v, r = circle.position(t), circle.velocity(t), circle.world_from_body(t)
    data: dict[str, object] = {c: np.zeros(n) for c in ratm_columns()}
    data["elapsed_time"] = t
    data["timestamp"] = t0_us + np.round(t * 1e6).astype(np.int64)
    data["img_filename"] = [f"frame_{k:06d}.jpg" for k in range(n)]
    for k, a in enumerate("xyz"):
        data[f"drone_{a}"] = p[:, k]
        data[f"drone_velocity_linear_{a}"] = v[:, k]
    data["drone_velocity_angular_z"] = circle.theta_dot(t)  # world frame (dR/dt R^T): about world z
    data["drone_roll"], data["drone_yaw"] = np.full(n, ROLL_RAD), np.angle(np.exp(1j * circle.yaw(t)))
    rot = r.transpose(0, 2, 1).reshape(n, 9)  # column-major, as the dataset stores it
    for k in range(9):
        data[f"drone_rot[{k}]"] = rot[:, k]
    u = throttle(t)
    for k in range(4):
        data[f"thrust[{k}]"] = u[:, k]
    data["vbat"] = vbat(t)
    for axis, value in (("roll", 1500), ("pitch", 1500), ("thrust", 1700), ("yaw", 1600)):
        data[f"channels_{axis}"] = np.full(n, value, dtype=np.int64)
    for k in range(1, 5):
        data[f"aux{k}"] = np.full(n, 1000, dtype=np.int64)
    for g in range(1, 5):
        data[f"gate{g}_int_rot[0]"] = data[f"gate{g}_int_rot[4]"] = data[f"gate{g}_int_rot[8]"] = np.ones(n)
    table = pa.table(data)
    # unquoted, as pandas writes them (pyarrow quotes header names whatever its quoting_style)
    sink = pa.BufferOutputStream()
    pcsv.write_csv(table, sink, write_options=pcsv.WriteOptions(quoting_style="none", include_header=False))
    path.write_bytes(",".join(table.column_names).encode() + b"\n" + sink.getvalue().to_pybytes())
    return circle


MOCAP_MAPPING = """\
# a Vicon-like export: NED world, FRD body, millimetres, milliseconds, w-first quaternions
time: {column: time_ms, unit: ms}
position: {columns: [n_mm, e_mm, d_mm], unit: mm}
orientation: {columns: [qw, qx, qy, qz], order: wxyz}
frame: ned
throttle: {columns: [m1, m2, m3, m4], unit: percent}
voltage: {column: vbat_mv, unit: mV}
current: {column: ibat_ma, unit: mA}
"""


def mocap_csv(path: Path, transform: tuple[float, float, float, float], *, omega_radps: float = 2.0,
              rate_hz: float = 100.0, duration_s: float = 12.0) -> Circle:
    """The (constant-speed, level) circle flown in a frame placed at ``transform`` (x, y, z, yaw_deg)
    in the track's frame, exported NED/FRD in mm, ms, wxyz, percent, mV and mA."""
    circle = Circle(omega0_radps=omega_radps, alpha_radps2=0.0, duration_s=duration_s, rate_hz=rate_hz)
    t = circle.t_s()
    x, y, z, yaw_deg = transform
    yaw = math.radians(yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    p_track = circle.position(t)
    d = p_track - np.array([x, y, z])
    p_log = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)  # Rz(-yaw) d
    heading_ned = math.pi / 2 - (circle.yaw(t) - yaw)  # ENU yaw psi <-> NED heading pi/2 - psi
    u = throttle(t) * 100
    lines = ["time_ms,n_mm,e_mm,d_mm,qw,qx,qy,qz,m1,m2,m3,m4,vbat_mv,ibat_ma"]
    for k in range(len(t)):
        lines.append(",".join(f"{value:.6f}" for value in (
            t[k] * 1000 + 5000.0, p_log[k, 1] * 1000, p_log[k, 0] * 1000, -p_log[k, 2] * 1000,
            math.cos(heading_ned[k] / 2), 0.0, 0.0, math.sin(heading_ned[k] / 2), *u[k], vbat(t[k : k + 1])[0] * 1000, 25_000.0)))
    path.write_text("\n".join(lines) + "\n")
    return circle
