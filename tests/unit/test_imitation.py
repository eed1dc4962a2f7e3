"""Imitation of the plan beside PPO's loss (controllers.rl.imitation, TrainConfig.imitation)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from controllers.oc.reference import Reference
from controllers.rl.config import ImitationConfig, TrainConfig, training_env
from controllers.rl.imitation import LABEL_BOUND, PlanImitation, plan_samples
from controllers.rl.policy import ActorCritic
from sim import task
from sim.env import RacingEnv
from sim.errors import BadInputError
from sim.quadrotor import QuadState
from tests.unit.test_reference_starts import straight_reference

NODE_DT_S = 0.1  # straight_reference's node spacing


@pytest.fixture
def plan_file(tmp_path):
    """straight_reference with a collective that tells its node (10 + 0.1 x index m/s^2)."""
    ref = straight_reference()
    command = ref.command.copy()
    command[:, 0] = 10.0 + 0.1 * np.arange(len(command))
    return Reference(**{**ref.__dict__, "command": command}).save(tmp_path / "plan.npz")


def training_env_on_split_s(delay_s: float = 0.04) -> RacingEnv:
    env = training_env()  # the benchmark's observation: gate frame, body rates, last action; 50 Hz
    env = env.model_copy(update={"physics": env.physics.model_copy(update={"delay_s": delay_s})})
    return RacingEnv(env, num_envs=2, seed=0, compile=False)


def test_the_samples_are_the_plans_states_observed_as_the_env_observes_them_labelled_delay_s_later(plan_file):
    env = training_env_on_split_s()
    ref = Reference.load(plan_file)
    obs, action = plan_samples(plan_file, env, delay_s=0.05)
    t = np.arange(0.0, ref.t_s[ref.gate_node[-1]], env.control_dt_s)  # 50 Hz up to the last passage
    assert obs.shape == (len(t), env.observation_dim) and action.shape == (len(t), 4)
    # the label: the command held over the interval that holds t + 50 ms (never a node time), as an action
    # (past the plan's last node the periodic plan goes on with its lap, as Reference.sample does)
    late = t + 0.05 > ref.t_s[-1]
    assert 1 <= late.sum() <= 3
    node = np.floor(np.where(late, ref.wrap_time(t + 0.05), t + 0.05) / NODE_DT_S + 1e-9).astype(int)
    collective = torch.as_tensor(10.0 + 0.1 * node, dtype=env.dtype)
    expected = (collective / env.nominal_params.collective_max_mps2[0] * 2 - 1).clamp(-LABEL_BOUND, LABEL_BOUND)
    assert torch.allclose(action[:, 0], expected, atol=1e-6)
    rates = torch.as_tensor([0.5, -0.25, 0.1], dtype=env.dtype) / env.nominal_params.rate_limit_radps[0]
    assert torch.allclose(action[:, 1:], rates.expand(len(t), 3))
    # a sample at a node's time is that node's state, flying to the gate after it, with the
    # previous step's label as its last action
    k = 7  # node 7 is on the second segment (start -> g1 is nodes 0-4): flying to g2
    i = int(round(ref.t_s[k] / env.control_dt_s))
    x, _ = ref.sample(np.array([ref.t_s[k]]))
    xs = torch.as_tensor(x, dtype=env.dtype)
    quad = QuadState(xs[:, 0:3], xs[:, 3:6], xs[:, 6:10], xs[:, 10:13], xs[:, 13:17], torch.zeros(1, 1, 4, dtype=env.dtype))
    own = task.observe(env.track, quad, torch.tensor([1]), extras=env.rules.observation_extras,
                       last_action=action[i - 1:i], frame=env.rules.observation_frame)
    assert torch.allclose(obs[i], own[0], atol=1e-6)


def test_the_imitation_loss_falls_as_an_actor_fits_the_plan_and_its_weight_decays_to_zero(plan_file):
    env = training_env_on_split_s()
    config = ImitationConfig(coef=2.0, reference=str(plan_file), until_env_steps=1000)
    imitation = PlanImitation.from_env(config, env)
    assert imitation.weight(0) == 2.0 and imitation.weight(500) == 1.0 and imitation.weight(1000) == imitation.weight(5000) == 0.0
    model = ActorCritic(env.observation_dim, TrainConfig().policy)
    model.norm.update(imitation.observation)
    optimizer = torch.optim.Adam(model.actor_net.parameters(), lr=1e-3)
    losses = []
    for _ in range(50):
        loss = imitation.loss(model.actor_net)
        losses.append(float(loss.detach()))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert losses[-1] < 0.2 * losses[0], losses[::10]


def test_a_missing_or_foreign_plan_is_named(tmp_path):
    env = training_env_on_split_s()
    with pytest.raises(BadInputError, match="not found"):
        plan_samples(tmp_path / "none.npz", env, 0.04)
    short = straight_reference()
    cut = short.gate_node[:3]
    Reference(**{**short.__dict__, "gate_node": cut}).save(tmp_path / "short.npz")
    with pytest.raises(BadInputError, match="passes 3 gates"):
        plan_samples(tmp_path / "short.npz", env, 0.04)


def test_training_with_imitation_reports_its_loss_and_pulls_the_policy_towards_the_plan(plan_file):
    """A short run with a large imitation weight: the deterministic policy's error on the plan's
    samples falls below the untrained policy's, the same run without imitation does not get there."""
    from controllers.rl.ppo import train

    def config(coef: float) -> TrainConfig:
        env = training_env().model_copy(update={"max_time_s": 2.0})
        return TrainConfig.model_validate({
            "env": env.model_dump(), "imitation": {"coef": coef, "reference": str(plan_file), "until_env_steps": 10**6},
            "ppo": {"num_envs": 32, "rollout_steps": 8, "minibatches": 2, "epochs": 4, "compile_env": False,
                    "critic_warmup_iterations": 0, "target_kl": None},
            "eval": {"every_iterations": 1000, "num_starts": 2, "max_time_s": 0.5},
            "total_env_steps": 32 * 8 * 6, "threads": 1})

    imitated, plain = train(config(5.0)), train(config(0.0))
    reports = imitated.reports
    assert all("loss_imitation" in r.losses for r in reports) and not any("loss_imitation" in r.losses for r in plain.reports)
    assert reports[-1].losses["loss_imitation"] < 0.5 * reports[0].losses["loss_imitation"], [r.losses["loss_imitation"] for r in reports]
    env = RacingEnv(imitated.config.env, num_envs=1, seed=0, compile=False)
    probe = PlanImitation.from_env(ImitationConfig(coef=1.0, reference=str(plan_file)), env)
    with torch.no_grad():
        assert probe.loss(imitated.model.actor_net) < 0.5 * probe.loss(plain.model.actor_net)


def test_the_trainer_resolves_planned_imitation_to_the_cached_plan(tmp_path):
    from controllers.oc.planner import PlannerConfig, reference_path
    from controllers.rl.plans import resolve_plans
    from sim.drone import load_drone
    from sim.track import load_track

    path = reference_path(load_track("split_s"), load_drone("race_4s"), PlannerConfig(), tmp_path)
    straight_reference().save(path)  # as if planned before: the cache is read, nothing is planned
    config = TrainConfig(imitation={"coef": 1.0})
    resolved = resolve_plans(config, tmp_path)
    assert resolved.imitation.reference == str(path.resolve())
    assert resolved.env.initial_state == config.env.initial_state  # no reference starts asked for
    off = TrainConfig()  # coef 0: no plan
    assert resolve_plans(off, tmp_path / "empty") == off and not (tmp_path / "empty").exists()
