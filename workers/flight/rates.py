"""The flight loop's rate and its controller's: a policy slower than the loop runs every k-th cycle.

    every = controller_every(100.0, 50.0)                       # 2: the policy every second cycle
    env_config, every = loop_config(job_env, flown_env, 100.0)  # the env the session's bookkeeping runs

A flight's loop (workers.flight.session) runs at the job's ``rate_hz``: it polls the link, keeps the
race's bookkeeping, runs the supervisor and logs a row every cycle. A trained policy must see what
it saw in training, so it is evaluated at the rate it was trained at (its checkpoint's
``physics.control_hz``), every ``k = loop rate / policy rate`` cycles, its command held in between:
the zero-order hold of training, where one action drives the vehicle for one control period. ``k``
must be a whole number; any other pair of rates is refused before anything flies. Controllers
without a rate of their own (baseline, mpc, mpcc, human) fly at the loop rate (k = 1).

The bookkeeping (``sim.race.race_step`` on the measured state) runs at the loop rate: its env is
built at ``control_hz = rate_hz`` so that time (``t_s = steps x control_dt_s``), gate-passage
interpolation, lap times and the delay line (``command_history``, one entry a cycle) count loop
cycles; only the observation's form (frame, extras) is the policy's. Nothing else of the
observation depends on the period (``last_action`` is the held action, the policy's own last one).
"""

from __future__ import annotations

from sim.config import RacingConfig
from sim.errors import BadInputError


def controller_every(loop_hz: float, controller_hz: float) -> int:
    """How many loop cycles one controller command is held for (1: evaluated every cycle); refused
    (BadInputError naming both rates) unless the loop's rate is a whole multiple of the controller's."""
    if not (loop_hz > 0 and controller_hz > 0):
        raise BadInputError(f"rates must be positive: the flight loop's {loop_hz:g} Hz, the controller's {controller_hz:g} Hz")
    ratio = loop_hz / controller_hz
    every = round(ratio)
    if every < 1 or abs(ratio - every) > 1e-9 * ratio:
        raise BadInputError(
            f"the flight loop's rate_hz {loop_hz:g} Hz is not a whole multiple of the controller's {controller_hz:g} Hz "
            f"(the rate its policy was trained at, which it must fly at: its command is held for a whole number of "
            f"cycles); fly rate_hz {controller_hz:g}, {2 * controller_hz:g}, {3 * controller_hz:g}, ...")
    return every


def loop_config(job: RacingConfig, flown: RacingConfig, loop_hz: float) -> tuple[RacingConfig, int]:
    """The env config of a session's bookkeeping and the controller's hold in cycles.

    ``job``: the job's env config; ``flown``: the controller's ``fly_config(job)`` (a policy's
    observation and its trained ``control_hz``); the result keeps ``flown``'s observation and the
    job's physics at the loop's rate (``control_hz = loop_hz``)."""
    every = controller_every(loop_hz, flown.physics.control_hz)
    physics = job.physics.model_copy(update={"control_hz": float(loop_hz)})
    return flown.model_copy(update={"physics": physics}), every
