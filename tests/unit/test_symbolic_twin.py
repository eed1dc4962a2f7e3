"""The CasADi twin computes the same dynamics as the batched torch model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sim.drone import load_drone
from sim.quadrotor import make_params, motor_commands, state_derivative, step
from sim.symbolic import quad_xdot_function, rigid_body_xdot_function, rk4_step_function
from tests.unit.helpers import hover


def _random_states(n, gen):
    x = torch.empty(n, 17, dtype=torch.float64)
    x[:, 0:3] = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 3
    x[:, 3:6] = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 10
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    x[:, 6:10] = q / q.norm(dim=-1, keepdim=True)
    x[:, 10:13] = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 4
    x[:, 13:17] = torch.rand(n, 4, generator=gen, dtype=torch.float64) * 8.5
    return x


@pytest.mark.parametrize("drone", ["race_4s", "race_6s"])
def test_xdot_matches_on_random_states_and_inputs(drone):
    gen = torch.Generator().manual_seed(3)
    n = 64
    params = make_params(load_drone(drone), n, dtype=torch.float64)
    params = params._replace(thrust_scale=torch.rand(n, generator=gen, dtype=torch.float64) * 0.4 + 0.8,
                             lift_coef_s2pm2=torch.rand(n, generator=gen, dtype=torch.float64) * 2e-3)
    x = _random_states(n, gen)
    u = torch.rand(n, 4, generator=gen, dtype=torch.float64) * params.thrust_max_n[:, None]
    expected = state_derivative(params, x, u).numpy()
    for i in range(n):
        f = quad_xdot_function(params, i)
        got = np.asarray(f(x[i].numpy(), u[i].numpy())).ravel()
        np.testing.assert_allclose(got, expected[i], rtol=1e-10, atol=1e-10)
        g = rigid_body_xdot_function(params, i)
        got13 = np.asarray(g(x[i, :13].numpy(), x[i, 13:].numpy())).ravel()
        np.testing.assert_allclose(got13, expected[i, :13], rtol=1e-10, atol=1e-10)


def test_batched_rk4_step_matches_casadi_rk4_through_the_controller():
    """The sim's RK4 step, substep by substep, equals CasADi RK4 with the same motor commands."""
    params, state = hover(1, delay_s=0.0)
    gen = torch.Generator().manual_seed(5)
    state = state._replace(
        v_world_mps=torch.randn(1, 3, generator=gen, dtype=torch.float64) * 5,
        omega_body_radps=torch.randn(1, 3, generator=gen, dtype=torch.float64),
    )
    command = torch.tensor([[12.0, 1.0, -2.0, 0.5]], dtype=torch.float64)
    substeps, dt = 4, 0.01
    rk4 = rk4_step_function(quad_xdot_function(params), dt / substeps)
    x = torch.cat(state[:5], -1)
    for _ in range(substeps):
        u = motor_commands(params, x[:, 10:13], command)
        x = torch.as_tensor(np.asarray(rk4(x[0].numpy(), u[0].numpy())).T)
        x[:, 6:10] = x[:, 6:10] / x[:, 6:10].norm(dim=-1, keepdim=True)
    stepped = step(params, state, command, control_dt_s=dt, substeps=substeps, integrator="rk4")
    np.testing.assert_allclose(torch.cat(stepped[:5], -1).numpy(), x.numpy(), rtol=1e-9, atol=1e-9)


def test_default_euler_step_stays_close_to_rk4():
    params, state = hover(8, delay_s=0.0)
    gen = torch.Generator().manual_seed(9)
    command = torch.cat((torch.full((8, 1), 14.0, dtype=torch.float64), torch.randn(8, 3, generator=gen, dtype=torch.float64)), -1)
    a = b = state
    for _ in range(50):  # 0.5 s of aggressive flight
        a = step(params, a, command, integrator="euler")
        b = step(params, b, command, integrator="rk4")
    assert (a.p_world_m - b.p_world_m).norm(dim=-1).max() < 0.05
    assert (a.v_world_mps - b.v_world_mps).norm(dim=-1).max() < 0.1
