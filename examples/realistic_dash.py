"""The study's regime on the realistic model: a full-throttle dash of race_6s on a fresh 6S pack.

    python examples/realistic_dash.py [--storage runs] [--seconds 4] [--soc 1.0]

A scripted pilot tilts the drone towards +x (holding its height), then holds full collective
thrust while tracking the attitude that keeps the thrust vector on the dash direction. The flight
is logged like any rollout (``datasets.sim_source.RolloutLogger(model="realistic")``), indexed,
and queried: top speed, peak acceleration, voltage drop and throttle saturation.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

if __name__ == "__main__":  # run as a script from the repository root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim import quadrotor, realistic
from sim.drone import load_drone
from sim.race import StepInfo


def dash_command(params: realistic.RealisticParams, state: realistic.RealisticState, go: torch.Tensor,
                 *, height_m: float = 5.0, attitude_gain_per_s: float = 12.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(command [N, 4], go [N] bool): tilt first, then full collective once aligned (latched in ``go``)."""
    rot = quadrotor.rotation_matrix(state.q_world_from_body_xyzw)
    z_body = rot[:, :, 2]
    up = 9.81 + 4.0 * (height_m - state.p_world_m[:, 2]) - 2.0 * state.v_world_mps[:, 2]
    thrust_dir = torch.stack((torch.full_like(up, 100.0), torch.zeros_like(up), up.clamp(2.0, 60.0)), -1)
    thrust_dir = thrust_dir / thrust_dir.norm(dim=-1, keepdim=True)
    error_world = torch.linalg.cross(z_body, thrust_dir)
    rates = attitude_gain_per_s * (rot.transpose(1, 2) @ error_world[:, :, None])[:, :, 0]
    rates = torch.cat((rates[:, :2], torch.zeros_like(rates[:, 2:])), -1)
    go = go | (error_world.norm(dim=-1) < 0.3)
    hover = (9.81 / z_body[:, 2].clamp_min(0.2)).clamp(max=30.0)
    collective = torch.where(go, params.collective_max_mps2, hover)
    return torch.cat((collective[:, None], rates), -1), go


def fly_dash(params: realistic.RealisticParams, *, seconds: float = 3.0, control_dt_s: float = 0.01, substeps: int = 4,
             on_step=None) -> dict[str, float]:
    """Fly the dash from hover at 5 m; returns top speed (km/h), peak acceleration and specific force (g)."""
    n = params.num_envs
    zeros = torch.zeros(n, 3, dtype=params.mass_kg.dtype)
    start = zeros + torch.tensor([0.0, 0.0, 5.0], dtype=zeros.dtype)
    history = quadrotor.history_length(float(params.delay_s.max()), control_dt_s)
    state = realistic.extend_state(quadrotor.hover_state(params, start, zeros[:, 0], history=history), params)
    if on_step is not None:
        on_step(state, None)
    go = torch.zeros(n, dtype=torch.bool)
    top, peak_accel, peak_force = 0.0, 0.0, 0.0
    gravity = torch.tensor([0.0, 0.0, 9.81], dtype=zeros.dtype)
    for _ in range(round(seconds / control_dt_s)):
        command, go = dash_command(params, state, go)
        v0 = state.v_world_mps
        state = realistic.step(params, state, command, control_dt_s=control_dt_s, substeps=substeps)
        accel = (state.v_world_mps - v0) / control_dt_s
        top = max(top, float(state.v_world_mps.norm(dim=-1).max()))
        peak_accel = max(peak_accel, float(accel.norm(dim=-1).max()) / 9.81)
        peak_force = max(peak_force, float((accel + gravity).norm(dim=-1).max()) / 9.81)
        if on_step is not None:
            on_step(state, command)
    return {"top_speed_kmh": top * 3.6, "peak_accel_g": peak_accel, "peak_specific_force_g": peak_force,
            "final_voltage_v": float(state.battery_voltage_v.min()), "state": state}


def quiet_info(n: int, t_s: float) -> StepInfo:
    """A StepInfo with no race events (the dash flies no track)."""
    false, minus = torch.zeros(n, dtype=torch.bool), torch.full((n,), -1, dtype=torch.long)
    nan, zero = torch.full((n,), float("nan")), torch.zeros(n, dtype=torch.long)
    return StepInfo(torch.full((n,), t_s), zero, zero, zero, false, minus, nan, nan, nan, false, nan, false, zero, false)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--storage", default="runs")
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--soc", type=float, default=1.0, help="initial state of charge of the pack")
    args = parser.parse_args()

    from datasets.catalog import connect
    from datasets.indexer import index
    from datasets.sim_source import RolloutLogger
    from datasets.writer import RolloutInfo, rollout_path
    from sim.track import load_track

    root = Path(args.storage)
    params = realistic.make_params(load_drone("race_6s"), 1)
    params = params._replace(battery_initial_soc=torch.full_like(params.mass_kg, args.soc))
    info = RolloutInfo("realistic-dash", "dash", "r000", kind="evaluate", controller="dash", pilot="dash",
                       pilot_kind="scripted", model="realistic", track="split_s", drone="race_6s", seed=0)
    logger = RolloutLogger([rollout_path(root, info.experiment_id, info.run_id, info.rollout_id)], [info],
                           load_track("split_s"), control_dt_s=0.01, model="realistic")
    steps = [0]

    def log(state, command) -> None:
        if command is None:
            logger.log_reset(state, params)
            return
        steps[0] += 1
        logger.log_step(state, params, command, torch.zeros(1), quiet_info(1, steps[0] * 0.01))

    result = fly_dash(params, seconds=args.seconds, on_step=log)
    logger.close()
    index(root)
    print({k: round(v, 2) for k, v in result.items() if k != "state"})
    con = connect(root)
    print(con.execute("SELECT max_speed_kmh, max_accel_g, throttle_saturation_frac FROM laps "
                      "WHERE experiment_id = 'realistic-dash'").fetchall())
    print(con.execute("SELECT min_voltage_v, voltage_drop_v FROM voltage_drops WHERE experiment_id = 'realistic-dash'").fetchall())


if __name__ == "__main__":
    main()
