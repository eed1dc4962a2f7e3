"""The flight's motor observer (workers.flight.observer): rotor thrusts estimated from the measured
body rates and the delay line track the simulator's own through an aggressive command sequence."""

from __future__ import annotations

import math

import numpy as np
import torch

from sim.drone import load_drone
from sim.quadrotor import clip_command, hover_state, make_params, step
from workers.flight.driver import VehicleState
from workers.flight.observer import MotorObserver
from workers.flight.session import measured_quad

PERIOD_S = 0.01


def _fly(delay_s: float, steps: int = 300):
    """The simulator flown through a sweep of collective and rate commands; yields what a flight
    loop sees each cycle (the measured state, the command sent) beside the true rotor thrusts."""
    drone = load_drone("race_4s")
    params = make_params(drone, 1, delay_s=delay_s, dtype=torch.float64)
    history = int(round(delay_s / PERIOD_S)) + 2
    state = hover_state(params, torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                        history=history)
    hover = float(state.command_history[0, 0, 0])
    for k in range(steps):
        t = k * PERIOD_S
        command = torch.tensor([[hover * (1.0 + 0.8 * math.sin(7.0 * t)), 6.0 * math.sin(11.0 * t),
                                 5.0 * math.cos(9.0 * t), 2.0 * math.sin(5.0 * t)]], dtype=torch.float64)
        command = clip_command(params, command)
        state = step(params, state, command, control_dt_s=PERIOD_S, substeps=4)
        yield state, command


def test_the_observer_tracks_the_simulated_rotors_and_holding_hover_does_not():
    for delay_s in (0.0, 0.04):
        drone = load_drone("race_4s")
        observer = MotorObserver.for_drone(drone, delay_s=delay_s, period_s=PERIOD_S, dtype=torch.float64)
        estimate = held = None
        errors, held_errors = [], []
        for state, command in _fly(delay_s):
            vehicle = VehicleState(*(t[0].numpy() for t in state[:4]))
            if estimate is None:  # the loop starts at hover, as a flight does
                estimate = held = hover_state(observer.params, state.p_world_m.clone(), torch.zeros(1, dtype=torch.float64),
                                              history=state.command_history.shape[1])
                continue
            estimate = measured_quad(vehicle, estimate, command, observer)
            held = measured_quad(vehicle, held, command)
            errors.append(float((estimate.motor_thrust_n - state.motor_thrust_n).abs().max()))
            held_errors.append(float((held.motor_thrust_n - state.motor_thrust_n).abs().max()))
        thrust_max = float(observer.params.thrust_max_n[0])
        errors, held_errors = np.array(errors[20:]), np.array(held_errors[20:])  # after the start's transient
        assert errors.max() < 0.08 * thrust_max, (delay_s, errors.max(), thrust_max)
        assert errors.mean() < 0.2 * held_errors.mean(), (delay_s, errors.mean(), held_errors.mean())
        if delay_s:  # the command it reads matters: the one sent now instead of a delay earlier is off
            hasty = MotorObserver.for_drone(drone, delay_s=0.0, period_s=PERIOD_S, dtype=torch.float64)
            wrong = hover_state(hasty.params, torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                                history=5)
            worst = 0.0
            for k, (state, command) in enumerate(_fly(delay_s)):
                wrong = measured_quad(VehicleState(*(t[0].numpy() for t in state[:4])), wrong, command, hasty)
                if k >= 20:
                    worst = max(worst, float((wrong.motor_thrust_n - state.motor_thrust_n).abs().max()))
            assert worst > 2 * errors.max(), (worst, errors.max())
        assert held_errors.max() > 0.25 * thrust_max  # the sequence is aggressive: hover thrust is far off


def test_the_observer_reads_the_command_sent_one_delay_earlier():
    drone = load_drone("race_4s")
    observer = MotorObserver.for_drone(drone, delay_s=0.04, period_s=PERIOD_S)
    assert observer.delay_cycles == 4
    history = torch.arange(6 * 4, dtype=torch.float32).reshape(1, 6, 4)
    assert torch.equal(observer.applied(history), history[:, 4])
    assert torch.equal(observer.applied(history[:, :3]), history[:, 2])  # a shorter line: its oldest
