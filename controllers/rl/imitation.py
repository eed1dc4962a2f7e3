"""Imitation of the time-optimal plan beside PPO's loss (``TrainConfig.imitation``).

PPO improves the line its own policy flies; a manoeuvre that must begin well before the gate it
pays after (split_s's split-S: the plan dives before the upper gate g4, the policy climbs through
its centre and turns back 1.9 m beyond it) stays out of reach of its local steps. Here each PPO
minibatch also pulls the deterministic action towards the plan's at the plan's own states, with a
weight that falls linearly to 0 (demonstration-augmented policy gradient, Rajeswaran et al. 2018):
PPO starts near the plan's manoeuvres and ends on the gate-progress reward alone.

The samples: the plan (controllers/oc/reference.py's .npz) at the env's control rate, its states
interpolated as :meth:`Reference.sample` does, observed as the env observes (frame, extras), labelled
with the plan's command ``delay_s`` later (held over each interval, as the sim holds it), as an action.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from controllers.oc.reference import Reference
from controllers.rl.config import ImitationConfig
from controllers.rl.schedule import linear_decay
from sim import task
from sim.env import RacingEnv
from sim.errors import BadInputError
from sim.quadrotor import QuadState

LABEL_BOUND = 0.97
"""Labels are clipped to +-this: tanh(loc) reaches +-1 only as loc grows without bound."""


class PlanImitation:
    """The plan's observations [M, D] and actions [M, 4], and the imitation loss of an actor."""

    def __init__(self, observation: Tensor, action: Tensor, config: ImitationConfig) -> None:
        self.observation, self.action, self.config = observation, action, config

    @classmethod
    def from_env(cls, config: ImitationConfig, env: RacingEnv) -> PlanImitation:
        delay_s = env.config.physics.delay_s if config.delay_s is None else config.delay_s
        samples = plan_samples(config.reference, env, delay_s)
        return cls(*samples, config)

    def weight(self, env_steps: int) -> float:
        """The imitation term's coefficient after ``env_steps`` (linear decay to 0)."""
        c = self.config
        return linear_decay(c.coef, 0.0, env_steps, c.until_env_steps)

    def loss(self, actor_net: torch.nn.Module) -> Tensor:
        """Mean squared error of the actor's deterministic action against the plan's."""
        loc, _ = actor_net(self.observation)
        mean_action = loc if getattr(actor_net, "squash_mean", False) else torch.tanh(loc)
        return (mean_action.float() - self.action).square().sum(-1).mean()


def plan_samples(path: str | Path, env: RacingEnv, delay_s: float) -> tuple[Tensor, Tensor]:
    """(observations [M, D], actions [M, 4]) of the plan at ``path`` at ``env``'s control rate, from
    the race start to its last gate passage."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError(f"plan to imitate not found: {path}", where="imitation.reference")
    plan = Reference.load(path)
    g = env.track.num_gates
    if plan.gate_node.size < g:
        raise BadInputError(f"plan to imitate passes {plan.gate_node.size} gates, the track has {g}", where=str(path))
    t_pass = plan.t_s[plan.gate_node]
    dt = env.control_dt_s
    t = np.arange(0.0, t_pass[-1], dt)
    x, _ = plan.sample(t)
    _, command = plan.sample(t + delay_s)  # held over intervals as the sim holds it; periodic past the end
    _, previous = plan.sample(np.maximum(t - dt, 0.0) + delay_s)  # the action sent one step before
    next_gate = np.searchsorted(t_pass, t, side="right") % g

    dtype, device, m = env.dtype, env.device, t.size
    params = env.model.make_params(env.drone, m, delay_s=delay_s, device=device, dtype=dtype)  # one row a sample

    def as_action(c: np.ndarray) -> Tensor:
        command = torch.as_tensor(c, dtype=dtype, device=device)
        return task.command_to_action(params, command).clamp(-LABEL_BOUND, LABEL_BOUND)

    xs = torch.as_tensor(x, dtype=dtype, device=device)
    quad = QuadState(xs[:, 0:3], xs[:, 3:6], xs[:, 6:10], xs[:, 10:13], xs[:, 13:17],
                     torch.zeros(m, 1, 4, dtype=dtype, device=device))
    rules = env.rules
    obs = task.observe(rules.track, quad, torch.as_tensor(next_gate, device=device), extras=rules.observation_extras,
                       last_action=as_action(previous), frame=rules.observation_frame)
    return torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0), as_action(command)
