"""PX4 ULog flight logs, read with pyulog.

One row per ``vehicle_attitude`` sample (the pose's own clock, so orientations are as logged);
the other topics are brought onto it: continuous quantities by linear interpolation (NaN outside a
topic's span, never extrapolated), actuator outputs and the battery by their latest sample.

    vehicle_local_position x, y, z (NED, m)       -> position_m (ENU); NaN where xy_valid / z_valid is false
    vehicle_local_position vx, vy, vz (NED, m/s)   -> velocity_mps (ENU); NaN where v_xy_valid / v_z_valid is false
    vehicle_attitude q (w, x, y, z; FRD -> NED)     -> orientation_xyzw (FLU -> ENU)
    vehicle_angular_velocity xyz (FRD, rad/s)      -> body_rates_radps (FLU); older logs: vehicle_attitude
                                                      rollspeed, pitchspeed, yawspeed
    vehicle_rates_setpoint roll, pitch, yaw (FRD)   -> body_rates_cmd_radps (FLU)
    actuator_motors control[0-3] ([0, 1])          -> motor_throttle; logs without it: actuator_outputs
                                                      output[0-3] (PWM µs) as (pwm - PWM_MIN) / (PWM_MAX - PWM_MIN)
                                                      with the log's parameters (PWM_MAIN_MINn/MAXn where set),
                                                      clipped to [0, 1]
    battery_status voltage_v, current_a            -> battery_voltage_v, battery_current_a (PX4 writes -1 or 0
                                                      for "not measured": NULL)

Time: ``timestamp`` is µs since boot; rows carry the time since the first attitude sample, the
boot time of that sample is the metadata ``log_start_us``. A file pyulog cannot parse, a missing
topic or field, a topic whose timestamps repeat or go back, or a pose missing (NaN) for more than
:data:`~datasets.importers.base.MAX_NAN_RUN_S` is refused, naming the topic and message.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datasets.importers.base import (
    ImportedLog,
    ImportOptions,
    check_nan_runs,
    check_time,
    frd_to_flu,
    hold,
    interpolate,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
)
from sim.errors import BadInputError

FORMAT = "ulog"
TOPICS = ["vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity", "vehicle_rates_setpoint",
          "actuator_motors", "actuator_outputs", "battery_status"]
REQUIRED_TOPICS = ("vehicle_attitude", "vehicle_local_position")
DEFAULT_PWM_US = (1000.0, 2000.0)


class _Topic:
    def __init__(self, path: Path, data) -> None:
        self.path, self.name, self.multi_id, self.fields = path, data.name, data.multi_id, data.data
        self.t_us = self.fields["timestamp"].astype(np.int64)
        where = lambda k: f"{path}: topic {self.name}[{self.multi_id}] message {k}"  # noqa: E731
        check_time(self.t_us, where, "timestamp")

    def where_rows(self, first: int, last: int) -> str:
        return f"{self.path}: topic {self.name}[{self.multi_id}] messages {first}-{last}"

    def get(self, *names: str) -> np.ndarray:
        missing = [n for n in names if n not in self.fields]
        if missing:
            raise BadInputError(f"topic {self.name} has no field(s) {', '.join(missing)}", where=str(self.path))
        return np.stack([self.fields[n].astype(np.float64) for n in names], axis=1)

    def has(self, *names: str) -> bool:
        return all(n in self.fields for n in names)


def read(path: Path, options: ImportOptions) -> ImportedLog:
    from pyulog import ULog

    path = Path(path)
    if not path.is_file():
        raise BadInputError("no such file", where=str(path))
    try:
        ulog = ULog(str(path), message_name_filter_list=TOPICS)
    except Exception as exc:  # noqa: BLE001 - pyulog raises whatever its parser met (struct.error, ValueError, ...)
        raise BadInputError(f"not a readable ULog file ({type(exc).__name__}: {exc})", where=str(path)) from None
    topics: dict[str, _Topic] = {}
    for data in sorted(ulog.data_list, key=lambda d: d.multi_id):
        if data.name not in topics and len(data.data["timestamp"]):
            topics[data.name] = _Topic(path, data)  # instance 0 (the lowest present) of each topic
    missing = [t for t in REQUIRED_TOPICS if t not in topics]
    if missing:
        raise BadInputError(f"no {', '.join(missing)} topic (position and attitude are needed)", where=str(path))

    attitude = topics["vehicle_attitude"]
    clock_us = attitude.t_us
    t_ns = (clock_us - clock_us[0]) * 1000
    q_wxyz = attitude.get("q[0]", "q[1]", "q[2]", "q[3]")
    check_nan_runs("vehicle_attitude q", q_wxyz, attitude.t_us * 1000, attitude.where_rows)
    values: dict[str, np.ndarray] = {"orientation_xyzw": quat_ned_frd_to_enu_flu(q_wxyz[:, [1, 2, 3, 0]])}

    local = topics["vehicle_local_position"]
    p_ned = local.get("x", "y", "z")
    v_ned = local.get("vx", "vy", "vz")
    check_nan_runs("vehicle_local_position x,y,z", p_ned, local.t_us * 1000, local.where_rows)
    for flag, columns in (("xy_valid", [0, 1]), ("z_valid", [2])):
        if local.has(flag):
            p_ned[np.ix_(local.fields[flag] == 0, columns)] = np.nan
    for flag, columns in (("v_xy_valid", [0, 1]), ("v_z_valid", [2])):
        if local.has(flag):
            v_ned[np.ix_(local.fields[flag] == 0, columns)] = np.nan
    values["position_m"] = ned_to_enu(interpolate(local.t_us, p_ned, clock_us))
    values["velocity_mps"] = ned_to_enu(interpolate(local.t_us, v_ned, clock_us))

    rates = topics.get("vehicle_angular_velocity")
    if rates is not None:
        values["body_rates_radps"] = frd_to_flu(interpolate(rates.t_us, rates.get("xyz[0]", "xyz[1]", "xyz[2]"), clock_us))
    elif attitude.has("rollspeed", "pitchspeed", "yawspeed"):
        values["body_rates_radps"] = frd_to_flu(attitude.get("rollspeed", "pitchspeed", "yawspeed"))
    setpoint = topics.get("vehicle_rates_setpoint")
    if setpoint is not None and setpoint.has("roll", "pitch", "yaw"):
        values["body_rates_cmd_radps"] = frd_to_flu(interpolate(setpoint.t_us, setpoint.get("roll", "pitch", "yaw"), clock_us))

    metadata = {"log_start_us": str(int(clock_us[0])), "ulog_start_us": str(int(ulog.start_timestamp)),
                "mav_type": str(ulog.initial_parameters.get("MAV_TYPE", ""))}
    motors = topics.get("actuator_motors")
    outputs = topics.get("actuator_outputs")
    if motors is not None and motors.has(*(f"control[{k}]" for k in range(4))):
        throttle = motors.get(*(f"control[{k}]" for k in range(4)))
        values["motor_throttle"] = hold(motors.t_us, np.clip(throttle, 0.0, 1.0), clock_us)
        metadata["throttle_source"] = "actuator_motors control[0-3]"
    elif outputs is not None and outputs.has(*(f"output[{k}]" for k in range(4))):
        low, high = pwm_range(ulog.initial_parameters)
        pwm = outputs.get(*(f"output[{k}]" for k in range(4)))
        values["motor_throttle"] = hold(outputs.t_us, np.clip((pwm - low) / (high - low), 0.0, 1.0), clock_us)
        metadata["throttle_source"] = f"actuator_outputs output[0-3], PWM {low:g}-{high:g} us"
    battery = topics.get("battery_status")
    if battery is not None and battery.has("voltage_v"):
        volts = battery.get("voltage_v")[:, 0]
        values["battery_voltage_v"] = hold(battery.t_us, np.where(volts > 0, volts, np.nan), clock_us)
        if battery.has("current_a"):
            amps = battery.get("current_a")[:, 0]
            values["battery_current_a"] = hold(battery.t_us, np.where(amps >= 0, amps, np.nan), clock_us)
    return ImportedLog(FORMAT, path, t_ns, values, pilot_kind="human", metadata=metadata)


def pwm_range(parameters: dict) -> tuple[float, float]:
    """PWM of zero and full throttle of outputs 1-4: PWM_MAIN_MIN1/MAX1 where set (>= 0), else
    PWM_MIN/PWM_MAX, else 1000-2000 µs."""
    low = parameters.get("PWM_MAIN_MIN1", -1)
    high = parameters.get("PWM_MAIN_MAX1", -1)
    low = low if low is not None and low >= 0 else parameters.get("PWM_MIN", DEFAULT_PWM_US[0])
    high = high if high is not None and high >= 0 else parameters.get("PWM_MAX", DEFAULT_PWM_US[1])
    if not high > low:
        return DEFAULT_PWM_US
    return float(low), float(high)
