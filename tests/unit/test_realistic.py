"""The realistic model (sim.realistic): BEM rotors, voltage-limited motors, Thevenin battery."""

from __future__ import annotations

import itertools

import pytest
import torch

from examples.realistic_dash import fly_dash
from sim import quadrotor, realistic
from sim.config import SCALED_PARAMS, RacingConfig
from sim.drone import load_drone
from sim.errors import BadInputError
from sim.models import MODELS

torch.set_num_threads(1)


def _params(drone: str = "race_4s", n: int = 1, **fields: float) -> realistic.RealisticParams:
    params = realistic.make_params(load_drone(drone), n, dtype=torch.float64)
    return params._replace(**{k: torch.full((n,), float(v), dtype=torch.float64) for k, v in fields.items()})


def _hover(params, *, velocity=None, history: int = 5) -> realistic.RealisticState:
    n = params.num_envs
    zeros = torch.zeros(n, 3, dtype=params.mass_kg.dtype)
    quad = quadrotor.hover_state(params, zeros + torch.tensor([0.0, 0.0, 5.0], dtype=zeros.dtype), zeros[:, 0],
                                 history=history, velocity_mps=velocity)
    return realistic.extend_state(quad, params)


def _run(params, state, command, steps: int, **kw):
    step = realistic.step if isinstance(params, realistic.RealisticParams) else quadrotor.step
    for _ in range(steps):
        state = step(params, state, command, **kw)
    return state


def _cat(*params):
    return type(params[0])(*(torch.cat(fields) for fields in zip(*params, strict=True)))


def _rotors(params, speed: float, vx: float = 0.0, vz: float = 0.0, *, iterations: int = 50, substeps: int = 1):
    c = realistic._real_consts(params)

    def t(x):
        return torch.full((1,), float(x), dtype=torch.float64)

    w = torch.full((1, 4), speed, dtype=torch.float64)
    induced = torch.full((1, 4), 8.0, dtype=torch.float64)
    for _ in range(substeps):  # warm-started from one substep to the next, as in the step
        out = realistic._rotors(c, w, induced, t(vx), t(0.0), t(vz), iterations)
        induced = out.induced
    return out


def test_hover_matches_the_nominal_model_and_needs_more_throttle_as_the_pack_drains():
    nominal = quadrotor.make_params(load_drone("race_4s"), 2, dtype=torch.float64)
    zeros = torch.zeros(2, 3, dtype=torch.float64)
    nom0 = quadrotor.hover_state(nominal, zeros + torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64), zeros[:, 0], history=5)
    hover = nom0.command_history[:, 0].clone()
    nom = _run(nominal, nom0, hover, 50)
    params = _cat(_params(battery_initial_soc=1.0), _params(battery_initial_soc=0.5), _params(battery_initial_soc=0.1))
    state = _run(params, _hover(params), hover[:1].expand(3, 4), 50)
    assert ((state.p_world_m[:, 2] - 5.0).abs() < 0.01).all()
    assert torch.allclose(state.motor_thrust_n, nom.motor_thrust_n[:1].expand(3, 4), rtol=0.02)
    throttle = state.motor_throttle.mean(-1)
    assert throttle[0] < throttle[1] < throttle[2]
    assert throttle[2] > 1.05 * throttle[0]
    # a collective step up and one down: the same thrust response within a few percent once the motors settle
    step_cmd = hover.clone()
    step_cmd[:, 0] *= torch.tensor([1.3, 0.7], dtype=torch.float64)
    fresh = _cat(_params(), _params())
    real = _run(fresh, _hover(fresh), step_cmd, 25)
    nom = _run(nominal, nom0, step_cmd, 25)
    assert torch.allclose(real.motor_thrust_n.sum(-1), nom.motor_thrust_n.sum(-1), rtol=0.03)


def test_full_throttle_sags_the_voltage_and_the_thrust():
    fresh, drained = _params("race_6s"), _params("race_6s", battery_initial_soc=0.2)
    params = _cat(fresh, drained)
    state = _hover(params)
    v_hover = state.battery_voltage_v.clone()
    full = torch.tensor([[1e3, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(2, 4)
    kw = {"control_dt_s": 0.02, "substeps": 2}
    early = _run(params, state, full, 8, **kw)  # 0.16 s: the series resistance
    late = _run(params, early, full, 90, **kw)  # 2 s: the RC branch, and the climb speed
    assert (v_hover - early.battery_voltage_v > 2.0).all()  # volts of sag, in a fraction of a second
    assert float(early.battery_current_a[0]) > 100.0
    assert (late.battery_rc_voltage_v > early.battery_rc_voltage_v + 0.3).all()  # and more over seconds
    assert (late.motor_thrust_n.sum(-1) < 0.7 * early.motor_thrust_n.sum(-1)).all()  # thrust falls at speed
    # at the same airspeed, the drained pack (lower voltage) gives less full-throttle thrust, saturated
    assert float(early.battery_voltage_v[1]) < float(early.battery_voltage_v[0]) - 1.0
    assert float(early.motor_thrust_n[1].sum()) < 0.95 * float(early.motor_thrust_n[0].sum())
    assert float(early.motor_throttle[1].max()) == pytest.approx(1.0)


def test_axial_climb_reduces_thrust_and_forward_flight_adds_translational_lift():
    params = _params()
    climb = [float(_rotors(params, 1200.0, vz=vz).thrust.sum()) for vz in (0.0, 3.0, 6.0, 12.0)]
    assert all(b < a for a, b in itertools.pairwise(climb))
    forward = [float(_rotors(params, 1200.0, vx=vx).thrust.sum()) for vx in (0.0, 5.0, 10.0, 15.0)]
    assert all(b > a for a, b in itertools.pairwise(forward))
    # the step's few warm-started Newton iterations agree with the converged solve
    for vx, vz in ((0.0, 0.0), (10.0, 0.0), (0.0, 8.0), (5.0, -3.0)):
        few = _rotors(params, 1200.0, vx=vx, vz=vz, iterations=realistic.NEWTON_ITERATIONS, substeps=4)
        many = _rotors(params, 1200.0, vx=vx, vz=vz)
        assert float(few.thrust.sum()) == pytest.approx(float(many.thrust.sum()), rel=1e-3)
    # the H-force grows with rotor speed (and with airspeed: H = h_coef * v)
    assert float(_rotors(params, 1600.0, vx=5.0).h_coef.sum()) > float(_rotors(params, 800.0, vx=5.0).h_coef.sum())


def test_drag_decelerates():
    params = _params()
    no_rotor_drag = params._replace(rotor_drag_coef_min=params.rotor_drag_coef_min * 0,
                                    rotor_drag_coef_per_rad2=params.rotor_drag_coef_per_rad2 * 0)
    both = _cat(params, no_rotor_drag)
    state = _hover(both, velocity=torch.tensor([[15.0, 0.0, 0.0]], dtype=torch.float64).expand(2, 3))
    after = _run(both, state, state.command_history[:, 0].clone(), 25, control_dt_s=0.02, substeps=2)
    assert float(after.v_world_mps[0, 0]) < 13.0
    assert float(after.v_world_mps[1, 0]) > float(after.v_world_mps[0, 0])  # the rotors' H-force is part of it


def test_race_6s_on_a_fresh_pack_reaches_100_kmh_and_10_g():
    result = fly_dash(_params("race_6s"), seconds=1.0)
    assert result["top_speed_kmh"] > 100.0
    assert result["peak_accel_g"] > 10.0


STRESS_ENVS = 1_024
"""Envs of the stress test. Each env takes one end of each of 20 ranges at random; 1,024 rows hold
every combination of ends of any 4 ranges (checked: 4,845 quadruples x 16 combinations; the chance
that a random draw misses one is about 2e-24), as the 10,000 envs of its first version did, in a
tenth of the time (10,000 envs: 77-107 s)."""


@pytest.mark.slow
def test_no_nan_negative_voltage_or_speed_at_every_combination_of_randomisation_ends_over_30_s():
    n = STRESS_ENVS
    gen = torch.Generator().manual_seed(0)
    nominal = realistic.make_params(load_drone("race_6s"), n)
    params = nominal
    # the ranges a study would randomise over (aero coefficients +-10 %, a pack worn to 2.5x its resistance
    # and 60 % of its capacity, empty to full), every env at one end or the other of every range
    ends = {**{k: (0.9, 1.1) for k in SCALED_PARAMS}, "rotor_radius_scale": (0.97, 1.03), "thrust_scale": (0.9, 1.1),
            "drag_scale": (0.5, 2.0), "motor_time_constant_scale": (0.7, 1.5), "air_density_scale": (0.8, 1.05),
            "mass_scale": (0.9, 1.2), "battery_resistance_scale": (1.0, 2.5), "battery_capacity_scale": (0.6, 1.0),
            "motor_efficiency_scale": (0.9, 1.1)}
    fields = {"thrust_scale": ("thrust_scale",), "drag_scale": ("drag_coef_nspm",), "mass_scale": ("mass_kg",), **SCALED_PARAMS}
    high_end = []  # [n] bool per range: which end each env took
    for key, (low, high) in ends.items():
        high_end.append(torch.rand(n, generator=gen) >= 0.5)
        pick = torch.where(high_end[-1], high, low)
        params = params._replace(**{f: getattr(nominal, f) * pick.view(-1, *([1] * (getattr(nominal, f).dim() - 1)))
                                    for f in fields[key]})
    high_end += [torch.rand(n, generator=gen) >= 0.5, torch.rand(n, generator=gen) >= 0.5]
    params = params._replace(battery_initial_soc=torch.where(high_end[-2], 1.0, 0.0),
                             delay_s=torch.where(high_end[-1], 0.05, 0.0))
    # every combination of ends of any 4 of the 20 ranges is drawn
    bits = torch.stack(high_end, -1).long()
    quads = torch.combinations(torch.arange(bits.shape[1]), 4)
    codes = sum(bits[:, quads[:, k]] << (3 - k) for k in range(4))  # [n, 4845] in 0..15
    drawn = torch.zeros(quads.shape[0], 16).scatter_add_(1, codes.T, torch.ones(quads.shape[0], n))
    assert bits.shape[1] == 20 and bool((drawn > 0).all())
    dt, substeps = 0.05, 2  # coarse, eager: 600 control steps
    state = _hover(params, history=quadrotor.history_length(0.05, dt))
    low = torch.tensor([0.0, -12.0, -12.0, -6.0])
    span = torch.cat((params.collective_max_mps2[:1], torch.tensor([24.0, 24.0, 12.0])))
    bad = torch.zeros(n, dtype=torch.bool)
    for _ in range(int(30 / dt)):
        command = low + span * torch.rand(n, 4, generator=gen)
        state = realistic.step(params, state, command, control_dt_s=dt, substeps=substeps)
        flat = torch.cat([t.reshape(n, -1) for t in state], -1)
        bad |= ~torch.isfinite(flat).all(-1) | (state.battery_voltage_v <= 0) | (state.motor_speed_radps < 0).any(-1)
    assert not bool(bad.any()), int(bad.sum())
    assert float(state.battery_charge_used_ah.max()) > 0


def test_realistic_env_resets_steps_and_logs_battery_signals(tmp_path):
    from datasets.reader import read_rollout
    from datasets.sim_source import RolloutLogger
    from datasets.writer import RolloutInfo, rollout_path
    from sim.env import RacingEnv
    from sim.task import command_to_action
    from sim.track import load_track

    config = RacingConfig(model="realistic", drone="race_6s", max_time_s=1.0,
                          randomize={"battery_initial_soc": [0.4, 0.9], "battery_resistance_scale": [1.0, 2.0]},
                          initial_state={"race_start_weight": 1.0, "segment_weight": 1.0})
    env = RacingEnv(config, num_envs=2, seed=1)
    env.reset()
    assert isinstance(env.state, realistic.RealisticState) and isinstance(env.params, realistic.RealisticParams)
    infos = [RolloutInfo("exp", "run", f"r{i}", model="realistic", drone="race_6s") for i in range(2)]
    logger = RolloutLogger([rollout_path(tmp_path, "exp", "run", i.rollout_id) for i in infos], infos,
                           load_track(config.track),
                           control_dt_s=env.control_dt_s, model="realistic")
    logger.log_reset(env.state, env.params)
    action = command_to_action(env.params, env.state.command_history[:, 0])
    action[:, 0] = 1.0
    for _ in range(20):
        result = env.step(action)
        logger.log_step(env.state, env.params, result.command, result.reward, result.info)
    env.reset(torch.tensor([True, False]))
    logger.close()
    data = read_rollout(rollout_path(tmp_path, "exp", "run", "r0"))
    voltage, throttle = data.telemetry["voltage_v"], data.telemetry["throttle0"]
    assert voltage.shape[0] == 21 and (voltage > 18).all() and voltage[-1] < voltage[0] - 1.0
    assert data.telemetry["current_a"][-1] > 50 and throttle.max() > 0.8
    assert MODELS.get("nominal").signals.count("battery_voltage_v") == 0  # nominal rollouts keep NULL battery columns


def test_config_rejects_keys_and_integrators_the_model_lacks():
    with pytest.raises((BadInputError, ValueError), match="battery_initial_soc"):
        RacingConfig(model="nominal", randomize={"battery_initial_soc": [0.5, 1.0]})
    with pytest.raises((BadInputError, ValueError), match="integrator"):
        RacingConfig(model="realistic", physics={"integrator": "rk4"})
    with pytest.raises((BadInputError, ValueError), match="charge"):
        RacingConfig(model="realistic", randomize={"battery_initial_soc": [0.5, 1.2]})
    RacingConfig(model="nominal", randomize={"motor_time_constant_scale": [0.8, 1.2]})
    # translational lift is the nominal model's stand-in for what the BEM rotors compute
    with pytest.raises((BadInputError, ValueError), match="translational_lift_s2pm2"):
        RacingConfig(model="realistic", randomize={"translational_lift_s2pm2": [0.0, 1e-3]})
    with pytest.raises((BadInputError, ValueError), match="lift coefficients"):
        RacingConfig(model="nominal", randomize={"translational_lift_s2pm2": [-1e-3, 1e-3]})


def test_a_randomised_config_moves_to_another_model_without_the_keys_it_lacks():
    nominal = RacingConfig(model="nominal", randomize={"translational_lift_s2pm2": [0.0, 1e-3], "drag_scale": [0.5, 2.0],
                                                       "delay_s": [0.02, 0.06]})
    realistic = nominal.on_model("realistic")
    assert realistic.model == "realistic" and realistic.randomize.translational_lift_s2pm2 is None
    assert realistic.randomize.drag_scale == nominal.randomize.drag_scale and realistic.randomize.delay_s == nominal.randomize.delay_s
    worn = RacingConfig(model="realistic", randomize={"battery_initial_soc": [0.3, 0.9], "thrust_scale": [0.9, 1.1]})
    assert worn.on_model("nominal").randomize.battery_initial_soc is None
    assert worn.on_model("nominal").randomize.thrust_scale == worn.randomize.thrust_scale
    assert worn.on_model("realistic") == worn  # nothing to drop
    with pytest.raises((BadInputError, ValueError, KeyError), match="nope"):
        nominal.on_model("nope")


@pytest.mark.slow
def test_the_step_traces_whole_for_torch_compile():
    """No graph breaks (fullgraph), no host syncs: what RacingEnv(compile=True) needs (Dynamo only here)."""
    import functools

    params = _params("race_6s", 4)._replace(battery_initial_soc=torch.tensor([1.0, 0.7, 0.4, 0.1], dtype=torch.float64))
    state = _hover(params)
    command = state.command_history[:, 0] * torch.tensor([1.5, 1.0, 1.0, 1.0], dtype=torch.float64)
    step = functools.partial(realistic.step, control_dt_s=0.01, substeps=2)
    compiled = torch.compile(step, fullgraph=True, dynamic=False, backend="eager")
    out, ref = compiled(params, state, command), step(params, state, command)
    for a, b in zip(out, ref, strict=True):
        assert torch.allclose(a, b)


def test_realistic_params_begin_with_the_nominal_fields_but_the_lift():
    from sim.quadrotor import QuadParams

    assert QuadParams._fields[-1] == "lift_coef_s2pm2" and "lift_coef_s2pm2" not in realistic.RealisticParams._fields
    assert realistic.RealisticParams._fields[: len(QuadParams._fields) - 1] == QuadParams._fields[:-1]


def test_a_training_checkpoint_from_before_the_lift_term_resumes_without_it():
    from controllers.rl import checkpoint as ckpt
    from sim.env import RacingEnv

    env = RacingEnv(RacingConfig(), num_envs=2, seed=0)
    obs = env.reset()
    saved = ckpt.env_state(env, obs)
    saved["params"] = saved["params"][:-1]  # as written before 2026-12-24
    again = RacingEnv(RacingConfig(), num_envs=2, seed=1)
    again.reset()
    ckpt.restore_env(again, saved)
    assert (again.params.lift_coef_s2pm2 == 0).all() and torch.equal(again.params.mass_kg, env.params.mass_kg)
