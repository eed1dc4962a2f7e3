"""Physics of the nominal model: hover, free fall, rate tracking, saturation, delay, determinism."""

from __future__ import annotations

import math

import pytest
import torch

from sim.quadrotor import GRAVITY_MPS2, motor_commands, step
from tests.unit.helpers import hover, hover_command


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_hover_holds_position_within_1cm_for_2s(integrator):
    params, state = hover(4, delay_s=0.04)
    start = state.p_world_m.clone()
    command = hover_command(params, state)
    for _ in range(200):
        state = step(params, state, command, integrator=integrator)
    assert (state.p_world_m - start).norm(dim=-1).max() < 0.01
    assert state.v_world_mps.norm(dim=-1).max() < 1e-3


@pytest.mark.parametrize(("integrator", "rel_tol"), [("euler", 5e-3), ("rk4", 1e-6)])
def test_free_fall_matches_half_g_t_squared(integrator, rel_tol):
    params, state = hover(1, drag_coef_nspm=torch.zeros(1, 3, dtype=torch.float64), z_m=50.0)
    state = state._replace(motor_thrust_n=torch.zeros_like(state.motor_thrust_n))
    command = torch.zeros(1, 4, dtype=torch.float64)  # zero collective: motors stay off
    for _ in range(100):  # 1 s
        state = step(params, state, command, integrator=integrator)
    fallen = 50.0 - float(state.p_world_m[0, 2])
    assert fallen == pytest.approx(0.5 * GRAVITY_MPS2 * 1.0**2, rel=rel_tol)
    assert float(state.v_world_mps[0, 2]) == pytest.approx(-GRAVITY_MPS2, rel=rel_tol)


def test_linear_drag_gives_the_analytic_terminal_fall():
    params, state = hover(1, z_m=500.0)
    state = state._replace(motor_thrust_n=torch.zeros_like(state.motor_thrust_n))
    command = torch.zeros(1, 4, dtype=torch.float64)
    for _ in range(300):
        state = step(params, state, command, integrator="rk4")
    m, c, t = 0.752, 0.42, 3.0
    expected_v = -(m * GRAVITY_MPS2 / c) * (1 - math.exp(-c * t / m))
    assert float(state.v_world_mps[0, 2]) == pytest.approx(expected_v, rel=1e-4)


def test_translational_lift_adds_thrust_with_the_square_of_the_edgewise_speed():
    """Level, the velocity put back every step: body-z force = T (1 + c |v_xy|^2) - d_z v_z, none of it
    from a velocity along the thrust axis; c = 0 is the nominal model exactly."""
    def settled_az(c: float, v: list[float]) -> float:
        params, state = hover(1, z_m=50.0)
        params = params._replace(lift_coef_s2pm2=torch.full((1,), c, dtype=torch.float64))
        command = hover_command(params, state)
        for _ in range(50):
            state = state._replace(v_world_mps=torch.tensor([v], dtype=torch.float64))
            before = state.v_world_mps
            state = step(params, state, command, integrator="rk4")
        return float((state.v_world_mps - before)[0, 2] / 0.01)

    assert settled_az(0.0, [15.0, 0.0, 0.0]) == pytest.approx(0.0, abs=1e-6)  # no lift in the nominal model
    # hover thrust is m g: the extra is g c v^2 (within an Euler-free RK4 step's change of velocity)
    assert settled_az(1e-3, [15.0, 0.0, 0.0]) == pytest.approx(GRAVITY_MPS2 * 1e-3 * 15.0**2, rel=0.02)
    assert settled_az(1e-3, [0.0, -9.0, 0.0]) == pytest.approx(GRAVITY_MPS2 * 1e-3 * 81.0, rel=0.02)
    assert settled_az(1e-3, [0.0, 0.0, 0.0]) == pytest.approx(0.0, abs=1e-6)


def _roll_rate_response(delay_s: float, motor_tau_s: float | None, steps: int = 40):
    overrides = {} if motor_tau_s is None else {"motor_time_constant_s": motor_tau_s}
    params, state = hover(1, delay_s=delay_s, **overrides)
    command = hover_command(params, state)
    command[:, 1] = 1.0  # 1 rad/s roll-rate step
    rates = []
    for _ in range(steps):
        state = step(params, state, command, substeps=20)  # fine integration to compare with theory
        rates.append(float(state.omega_body_radps[0, 0]))
    return torch.tensor(rates)


def test_body_rate_step_has_the_controller_time_constant():
    # with near-instant motors the loop is first order with time constant 1 / gain = 50 ms
    rates = _roll_rate_response(0.0, motor_tau_s=1e-4)
    t = torch.arange(1, len(rates) + 1) * 0.01
    expected = 1 - torch.exp(-t / (1 / 20.0))
    assert torch.allclose(rates, expected, atol=0.02)


def test_body_rate_step_with_motor_lag_matches_the_second_order_model():
    rates = _roll_rate_response(0.0, motor_tau_s=None)
    # linear model: tau_m w'' + w' + k w = k w_cmd (k = 20 /s, tau_m = 33 ms), integrated finely
    k, tau_m, dt = 20.0, 0.033, 1e-5
    w = wd = 0.0
    expected = []
    for i in range(1, 40 * 1000 + 1):
        wdd = (k * (1.0 - w) - wd) / tau_m
        wd += wdd * dt
        w += wd * dt
        if i % 1000 == 0:
            expected.append(w)
    assert torch.allclose(rates, torch.tensor(expected), atol=0.03)
    assert rates.max() > 1.02  # underdamped (zeta about 0.6): it overshoots


def test_delay_shifts_the_response_by_the_delay():
    undelayed = _roll_rate_response(0.0, None, steps=30)
    delayed = _roll_rate_response(0.04, None, steps=34)
    assert torch.allclose(delayed[:4], torch.zeros(4), atol=1e-9)
    assert torch.allclose(delayed[4:], undelayed, atol=1e-9)


def test_saturated_commands_stay_within_motor_limits():
    n = 512
    params, state = hover(n)
    gen = torch.Generator().manual_seed(1)
    for _ in range(50):
        command = (torch.rand(n, 4, generator=gen, dtype=torch.float64) * 2 - 1) * 100  # far beyond the limits
        state = step(params, state, command)
        thrust = state.motor_thrust_n
        assert thrust.min() >= 0.0
        assert thrust.max() <= 8.5 + 1e-9
        omega = torch.rand(n, 3, generator=gen, dtype=torch.float64) * 20 - 10
        f_cmd = motor_commands(params, omega, command.clamp(-10, 40))
        assert f_cmd.min() >= 0.0 and f_cmd.max() <= 8.5 + 1e-9


def test_saturation_keeps_roll_authority_over_collective():
    params, state = hover(1)
    full_thrust_and_roll = torch.tensor([[1e3, 10.0, 0.0, 0.0]], dtype=torch.float64)
    f = motor_commands(params, state.omega_body_radps, full_thrust_and_roll)
    roll_torque = float((params.allocation[0, 1] * f[0]).sum())
    assert roll_torque > 0.3  # a positive roll torque survives full collective
    assert float(f.max()) == pytest.approx(8.5)
    assert float(f.sum()) < 4 * 8.5  # the collective gave way


def test_same_inputs_give_the_same_trajectory():
    def run():
        params, state = hover(16, delay_s=0.02, dtype=torch.float32)
        gen = torch.Generator().manual_seed(7)
        for _ in range(100):
            command = hover_command(params, state) + torch.randn(16, 4, generator=gen) * 0.5
            state = step(params, state, command)
        return torch.cat(state[:5], -1)

    assert torch.equal(run(), run())
