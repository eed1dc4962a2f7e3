"""Where the realistic model's forces part from the nominal one's: ``python -m benchmarks.lift_probe --json``.

For each body-frame airspeed (edgewise ``vx``, along the thrust axis ``vz``: + climbs into the
rotors' wake, - descends), the drone level and its rates zero, both models are held at that
velocity for ``--hold-s`` (the velocity put back every control step, so motors, induced velocity
and battery settle) under the same collective command; the last step's acceleration gives each
model's body-z force (thrust less axial drag, mass-normalised) and edgewise drag. One JSON line per
airspeed: ``thrust_ratio`` (realistic / nominal body-z specific force, gravity added back),
``drag_ratio`` (edgewise drag, realistic / nominal) and ``lift_coef_s2pm2`` ((ratio - 1) / vx^2: the
nominal model's ``randomize.translational_lift_s2pm2`` that would match it). It tells what the
nominal model's randomisation must cover for a policy to fly the realistic model it never trained
on (BENCHMARKS.md, PPO).
"""

from __future__ import annotations

import argparse
import sys

import torch

from benchmarks.context import emit


def settled_acceleration_mps2(model_name: str, drone_name: str, v_body_mps: tuple[float, float, float],
                              collective_fraction: float, hold_s: float) -> list[float]:
    """World acceleration (level drone: world = body axes) after ``hold_s`` at the given velocity."""
    from sim import realistic
    from sim.drone import load_drone
    from sim.models import MODELS
    from sim.quadrotor import hover_state

    model = MODELS.get(model_name)
    params = model.make_params(load_drone(drone_name), 1, delay_s=0.0, dtype=torch.float64)
    quad = realistic.as_quad_params(params) if model_name != "nominal" else params
    state = model.initial_state(hover_state(quad, torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                                            history=1), params)
    command = torch.tensor([[collective_fraction * float(quad.collective_max_mps2[0]), 0.0, 0.0, 0.0]], dtype=torch.float64)
    v0 = torch.tensor([v_body_mps], dtype=torch.float64)
    dt = 0.01
    for _ in range(max(1, round(hold_s / dt))):
        state = state._replace(v_world_mps=v0.clone(), p_world_m=torch.full((1, 3), 5.0, dtype=torch.float64),
                               q_world_from_body_xyzw=torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64),
                               omega_body_radps=torch.zeros(1, 3, dtype=torch.float64))
        before = state.v_world_mps
        state = model.step(params, state, command, control_dt_s=dt, substeps=4, integrator="euler")
    return ((state.v_world_mps - before) / dt)[0].tolist()


def main(argv: list[str] | None = None) -> int:
    from sim.quadrotor import GRAVITY_MPS2

    parser = argparse.ArgumentParser(prog="python -m benchmarks.lift_probe", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output too)")
    parser.add_argument("--drone", default="race_4s")
    parser.add_argument("--collective", type=float, default=0.5, help="collective command, a fraction of its maximum")
    parser.add_argument("--edgewise-mps", type=float, nargs="+", default=[0.0, 5.0, 10.0, 15.0, 20.0])
    parser.add_argument("--axial-mps", type=float, nargs="+", default=[0.0, 3.0, -3.0])
    parser.add_argument("--hold-s", type=float, default=1.0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for vz in args.axial_mps:
        for vx in args.edgewise_mps:
            a = {m: settled_acceleration_mps2(m, args.drone, (vx, 0.0, vz), args.collective, args.hold_s)
                 for m in ("nominal", "realistic")}
            thrust = {m: a[m][2] + GRAVITY_MPS2 for m in a}
            ratio = thrust["realistic"] / thrust["nominal"]
            line = {"benchmark": "lift_probe", "drone": args.drone, "collective_fraction": args.collective,
                    "edgewise_mps": vx, "axial_mps": vz,
                    "body_z_nominal_mps2": round(thrust["nominal"], 3), "body_z_realistic_mps2": round(thrust["realistic"], 3),
                    "thrust_ratio": round(ratio, 4),
                    "drag_x_nominal_mps2": round(-a["nominal"][0], 3), "drag_x_realistic_mps2": round(-a["realistic"][0], 3),
                    "drag_ratio": round(a["realistic"][0] / a["nominal"][0], 3) if vx else None,
                    "lift_coef_s2pm2": round((ratio - 1) / vx**2, 6) if vx else None}
            emit(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
