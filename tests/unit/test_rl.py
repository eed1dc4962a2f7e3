"""PPO building blocks: config, normaliser, policy, checkpoints, export, evaluation, objectives."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from controllers.rl import checkpoint as ckpt
from controllers.rl.config import PolicyConfig, TrainConfig
from controllers.rl.evaluate import evaluate, summarize
from controllers.rl.export import load_torchscript, to_onnx, to_torchscript
from controllers.rl.policy import ActorCritic, RunningNorm
from controllers.rl.rewards import TrajectoryTracking, load_reference, save_reference
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.errors import BadInputError
from tests.logged import TINY_TRACK


def tiny_config(**update) -> TrainConfig:
    base = {
        "env": {"track": str(TINY_TRACK), "max_time_s": 3.0, "physics": {"delay_s": 0.0},
                "initial_state": {"race_start_weight": 0.0, "segment_weight": 1.0}},
        "ppo": {"num_envs": 64, "rollout_steps": 8, "minibatches": 2, "epochs": 1, "compile_env": False},
        "eval": {"every_iterations": 1000, "num_starts": 4, "max_time_s": 1.0},
        "total_env_steps": 64 * 8 * 3,
        "threads": 1,
    }
    for key, value in update.items():
        node = base
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return TrainConfig.model_validate(base)


def state_after_two(config: TrainConfig) -> dict:
    """The training state (a checkpoint's contents) after two iterations of ``config``."""
    from controllers.rl.ppo import Hooks, train

    saved = {}

    def stop_after_two(report, state):
        if report.iteration == 2:
            saved.update(state())
            return True
        return False

    train(config, hooks=Hooks(on_iteration=stop_after_two))
    return saved


def test_config_rejects_unknown_keys_and_missing_reference():
    with pytest.raises(ValidationError, match="lerning_rate"):
        TrainConfig.model_validate({"ppo": {"lerning_rate": 1e-3}})
    with pytest.raises(ValidationError, match="tracking.reference"):
        TrainConfig.model_validate({"objective": {"name": "trajectory_tracking"}})
    with pytest.raises(ValidationError, match="unknown track"):
        TrainConfig.model_validate({"env": {"track": "no_such_track"}})
    config = TrainConfig()
    assert config.env.observation.extras == ("body_rates", "last_action")
    assert config.batch_size == config.ppo.num_envs * config.ppo.rollout_steps


def test_running_norm_matches_the_statistics_of_all_batches():
    norm = RunningNorm(3)
    batches = [torch.randn(n, 3) * torch.tensor([1.0, 5.0, 0.1]) + 2.0 for n in (10, 100, 1)]
    for batch in batches:
        norm.update(batch)
    everything = torch.cat(batches)
    assert torch.allclose(norm.mean, everything.mean(0), atol=1e-5)
    assert torch.allclose(norm.var, everything.var(0, unbiased=False), rtol=1e-4)
    assert float(norm.count) == everything.shape[0]
    assert norm(torch.full((1, 3), 1e9)).max() == norm.clip


def test_policy_starts_at_the_initial_action_and_stays_in_bounds():
    hover = torch.tensor([-0.7, 0.0, 0.0, 0.0])
    model = ActorCritic(43, PolicyConfig(), initial_action=hover)
    obs = torch.randn(256, 43)
    action = model.deterministic()(obs)
    assert torch.allclose(action, hover.expand_as(action), atol=0.05)
    sampled = model.actor(__import__("tensordict").TensorDict(observation=obs * 100, batch_size=[256]))["action"]
    assert sampled.abs().max() <= 1.0
    assert [m.out_features for m in model.actor_net.body if isinstance(m, torch.nn.Linear)] == [256, 256, 4]


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    from controllers.rl.ppo import Hooks, train

    saved = {}

    def keep(report, state):
        saved.update(state())
        return False

    result = train(tiny_config(), hooks=Hooks(on_iteration=keep))
    assert saved["iteration"] == 3
    path = ckpt.save(tmp_path / "ckpt", saved)
    assert path.name == ckpt.FILE_NAME
    model, config = ckpt.load_policy(path)
    assert config == tiny_config()
    obs = torch.randn(32, result.model.obs_dim) * 3
    assert torch.equal(model.deterministic()(obs), result.model.deterministic()(obs))
    small = ckpt.save(tmp_path / "policy.pt", ckpt.policy_only(saved))
    assert torch.equal(ckpt.load_policy(small)[0].deterministic()(obs), result.model.deterministic()(obs))
    with pytest.raises(BadInputError, match="policy only"):
        train(tiny_config(), resume=small)


def test_checkpoint_refuses_foreign_files(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(BadInputError, match="bad.pt"):
        ckpt.load(bad)
    with pytest.raises(BadInputError, match="no checkpoint"):
        ckpt.load(tmp_path / "missing.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(BadInputError, match="not a racing-ppo"):
        ckpt.load(tmp_path / "other.pt")


def test_resume_continues_the_same_curve(tmp_path):
    """Three iterations straight equal two, a checkpoint, a new process state, and one more."""
    from controllers.rl.ppo import train

    straight = train(tiny_config())
    saved = state_after_two(tiny_config())
    path = ckpt.save(tmp_path / "c.pt", saved)
    torch.manual_seed(999)  # the resumed run must not depend on the caller's generator
    resumed = train(tiny_config(), resume=path)
    assert [r.iteration for r in resumed.reports] == [3]
    assert resumed.reports[0].env_steps == straight.reports[-1].env_steps
    for a, b in zip(straight.model.state_dict().values(), resumed.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert resumed.reports[0].reward_per_step == straight.reports[-1].reward_per_step
    with pytest.raises(BadInputError, match="num_envs"):
        train(tiny_config(**{"ppo.num_envs": 32}), resume=path)


def test_a_wall_clock_budget_ends_the_run_early_with_an_evaluated_last_iteration(tmp_path):
    """wall_budget_s: training stops at the first iteration past it, short of total_env_steps, that
    iteration evaluated and flagged final; the learning rate still decays over total_env_steps; a
    run resumed past its budget trains no further."""
    from controllers.rl.ppo import train

    steps = 64 * 8 * 50
    straight = train(tiny_config(total_env_steps=steps))
    assert [r.final_iteration for r in straight.reports] == [False] * 49 + [True]
    budget_s = straight.reports[2].elapsed_s  # three iterations' worth or so, never fifty
    cut = train(tiny_config(total_env_steps=steps, wall_budget_s=budget_s))
    assert len(cut.reports) < 50 and cut.reports[-1].env_steps < steps and cut.reports[-1].elapsed_s >= budget_s
    assert cut.reports[-1].final_iteration and not any(r.final_iteration for r in cut.reports[:-1])
    assert cut.reports[-1].eval is not None and all(r.eval is None for r in cut.reports[:-1])
    assert [r.learning_rate for r in cut.reports] == [r.learning_rate for r in straight.reports[:len(cut.reports)]]
    path = ckpt.save(tmp_path / "c.pt", state_after_two(tiny_config(total_env_steps=steps)))
    assert train(tiny_config(total_env_steps=steps, wall_budget_s=1e-9), resume=path).reports == []


def test_exported_policies_match_the_eager_one(tmp_path):
    model = ActorCritic(43, PolicyConfig(), initial_action=torch.tensor([-0.5, 0.1, 0.0, 0.0]))
    model.norm.update(torch.randn(500, 43) * 4 + 1)
    obs = torch.randn(16, 43) * 4
    eager = model.deterministic()(obs).detach()
    scripted = load_torchscript(to_torchscript(model, tmp_path / "policy.ts"))
    assert torch.allclose(scripted(obs), eager, atol=1e-6)
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(str(to_onnx(model, tmp_path / "policy.onnx")), providers=["CPUExecutionProvider"])
    out = session.run(None, {"observation": obs.numpy()})[0]
    np.testing.assert_allclose(out, eager.numpy(), atol=1e-5)


def test_evaluation_is_deterministic_and_reports_every_start():
    model = ActorCritic(43, PolicyConfig(), initial_action=torch.tensor([-1.0, 0.0, 0.0, 0.0]))
    env_config = RacingConfig(track=str(TINY_TRACK), max_time_s=3.0, observation={"extras": ["body_rates", "last_action"]},
                              initial_state={"race_start_noise_m": 0.3})
    first = evaluate(model.deterministic(), env_config, num_starts=5, seed=3)
    again = evaluate(model.deterministic(), env_config, num_starts=5, seed=3)
    assert first == again and len(first) == 5
    assert all(r.crash_reason == "ground" and not r.success for r in first)  # no thrust: it drops
    summary = summarize(first)
    assert summary.success_rate == 0.0 and summary.crash_rate == 1.0 and np.isnan(summary.mean_lap_time_s)
    sampled = evaluate(model, env_config, num_starts=5, seed=3, deterministic=False)
    assert len(sampled) == 5


def test_trajectory_tracking_reward_prefers_the_reference(tmp_path):
    t = np.linspace(0, 4, 401)
    p = np.column_stack([4 * np.cos(t), 4 * np.sin(t), np.full_like(t, 2.0)])
    v = np.column_stack([-4 * np.sin(t), 4 * np.cos(t), np.zeros_like(t)])
    save_reference(tmp_path / "ref.npz", t, p, v)
    assert load_reference(tmp_path / "ref.npz").shape == (401, 7)
    config = tiny_config(**{"objective.name": "trajectory_tracking", "objective.tracking": {"reference": str(tmp_path / "ref.npz")}})
    env = RacingEnv(config.env, num_envs=2, seed=0)
    env.reset()
    reward = TrajectoryTracking(config.objective.tracking, env)
    env.state = env.state._replace(p_world_m=torch.tensor([[4.0, 0.0, 2.0], [4.0, 0.0, 3.0]]),
                                   v_world_mps=torch.tensor([[0.0, 4.0, 0.0], [0.0, 4.0, 0.0]]))
    reward.reset(None, env)
    before = env.state
    step = env.step(torch.tensor([[-0.7, 0.0, 0.0, 0.0]] * 2))
    r = reward(step, before, env)
    assert r[0] > r[1]  # the one a metre off the reference pays for it
    assert int(reward.index[0]) > 0  # the match moved along the reference
    (tmp_path / "bad.csv").write_text("t_s,p_x\n0,1\n")
    with pytest.raises(BadInputError, match="lacks columns"):
        load_reference(tmp_path / "bad.csv")
    from controllers.rl.ppo import train

    result = train(config)  # the whole loop runs on the tracking objective
    assert result.final.env_steps == config.total_env_steps


def test_stalled_episodes_are_truncated():
    from controllers.rl.ppo import Hooks, train

    seen = []
    config = tiny_config(**{"ppo.stall_truncate_s": 0.05, "total_env_steps": 64 * 8})  # 5 steps without a gate
    train(config, hooks=Hooks(on_episodes=lambda iteration, eps: seen.append(eps)))
    assert seen and seen[0]["return"].numel() >= 64  # every env restarted at least once in 8 steps
    stalled = seen[0]["crash_reason"] == 0
    assert bool(stalled.any()) and not bool(seen[0]["success"].any())
    assert (seen[0]["length_steps"][stalled] <= 5).all()


def test_normal_policy_with_a_tanh_mean_acts_its_mean_and_samples_past_the_bounds():
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    hover = torch.tensor([-0.7, 0.0, 0.0, 0.0])
    config = PolicyConfig(distribution="normal_tanh_mean", init_log_std=0.0)
    model = ActorCritic(43, config, initial_action=hover)
    obs = torch.randn(4096, 43)
    mean = model.deterministic()(obs)
    assert torch.allclose(mean, hover.expand_as(mean), atol=0.05)
    with set_exploration_type(ExplorationType.RANDOM):
        out = model.actor(TensorDict(observation=obs, batch_size=[4096]))
    # the sample mean is the deterministic action (no squashing bias), samples are not clipped here
    assert torch.allclose(out["action"].mean(0), mean.mean(0), atol=0.05)
    assert out["action"].abs().max() > 1.0
    assert torch.isfinite(out["action_log_prob"]).all()
    with pytest.raises(ValidationError):
        PolicyConfig(distribution="beta")


def test_kl_early_stop_and_the_adaptive_learning_rate():
    """A tiny target KL stops iterations early; a huge one lets every minibatch run and the
    adaptive rate sit at its cap; a resumed run continues from the optimiser's rate."""
    from controllers.rl.ppo import train

    common = {"ppo.critic_warmup_iterations": 0, "ppo.epochs": 4, "ppo.minibatches": 4, "ppo.learning_rate": 3e-3,
              "ppo.max_grad_norm": 1.0,
              "policy.init_log_std": -1.0, "total_env_steps": 64 * 8 * 4}
    strict = train(tiny_config(**common, **{"ppo.lr_schedule": "adaptive", "ppo.target_kl": 1e-7}))
    assert all(r.losses["updates_done_fraction"] < 1.0 for r in strict.reports)
    loose = train(tiny_config(**common, **{"ppo.lr_schedule": "adaptive", "ppo.target_kl": 10.0}))
    assert all(r.losses["updates_done_fraction"] == 1.0 for r in loose.reports)
    assert all(r.learning_rate == 3e-3 for r in loose.reports)  # small KL: the rate stays at its cap
    config = tiny_config(**common, **{"ppo.lr_schedule": "adaptive", "ppo.target_kl": 2e-3})
    straight = train(config)
    resumed = train(config, resume=state_after_two(config))
    assert [r.learning_rate for r in resumed.reports] == [r.learning_rate for r in straight.reports[2:]]


def test_the_kl_guard_measures_the_gaussians_so_clamped_samples_do_not_stop_an_unmoved_policy():
    """ppo.kl_estimate: with a wide pre-tanh noise many samples are clamped at the action bound, where
    the stored log-prob (of the cached pre-tanh sample) and the loss's recomputed one (through atanh of
    the clamped action) are of different points: torchrl's sampled KL then exceeds the guard before the
    policy has moved and the update stops at once; the closed-form KL of the Gaussians is ~0 there and
    every minibatch runs. A policy that really moves is still stopped by it."""
    from controllers.rl.ppo import train

    common = {"ppo.critic_warmup_iterations": 0, "ppo.epochs": 1, "ppo.minibatches": 4, "ppo.target_kl": 0.05,
              "ppo.learning_rate": 1e-5, "policy.init_log_std": 2.0, "total_env_steps": 64 * 8 * 2}
    sampled = train(tiny_config(**common))  # the default
    exact = train(tiny_config(**common, **{"ppo.kl_estimate": "gaussian"}))
    assert all(r.losses["updates_done_fraction"] < 1.0 for r in sampled.reports), [r.losses for r in sampled.reports]
    assert all(r.losses["updates_done_fraction"] == 1.0 for r in exact.reports), [r.losses for r in exact.reports]
    assert all(0.0 <= r.losses["kl_gaussian"] < 1e-3 for r in exact.reports)
    assert all("kl_gaussian" not in r.losses for r in sampled.reports)
    moving = train(tiny_config(**{**common, "ppo.kl_estimate": "gaussian", "ppo.learning_rate": 0.3, "policy.init_log_std": -1.0, "ppo.max_grad_norm": 100.0}))
    assert any(r.losses["updates_done_fraction"] < 1.0 for r in moving.reports), [r.losses for r in moving.reports]


def test_a_bounded_pre_tanh_mean_keeps_saturated_samples_off_the_clamp_where_their_log_prob_is_wrong(tmp_path):
    """policy.loc_bound: a throttle mean driven far past saturation (as trained policies drive it, to
    8-20) with a wide noise puts samples beyond atanh(1 - 1e-6), where the action is clamped and the
    loss's recomputed log-prob is of another point than the stored one; bounded, the stored and the
    recomputed log-probs agree, the deterministic action is tanh of the bounded mean, and the exported
    policy acts the same."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    obs = torch.randn(8192, 43)

    def log_prob_error(config: PolicyConfig) -> tuple[ActorCritic, float]:
        model = ActorCritic(43, config)
        with torch.no_grad():
            model.actor_net.body[-1].bias.copy_(torch.tensor([20.0, 0.0, 0.0, 0.0]))
            model.actor_net.log_std.copy_(torch.log(torch.tensor([0.85, 0.3, 0.3, 0.1])))
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            out = model.actor(TensorDict(observation=obs, batch_size=[8192]))
            recomputed = model.actor.get_dist(out).log_prob(out["action"])
        return model, float((out["action_log_prob"] - recomputed).abs().max())

    _, unbounded = log_prob_error(PolicyConfig())
    model, bounded = log_prob_error(PolicyConfig(loc_bound=3.5))
    assert unbounded > 1.0, unbounded  # the defect the bound removes
    assert bounded < 0.05, (unbounded, bounded)
    with torch.no_grad():
        loc, _ = model.actor_net(obs)
        action = model.deterministic()(obs)
    assert loc.abs().max() <= 3.5
    assert torch.allclose(action, torch.tanh(loc))
    assert 0.99 < float(action[:, 0].min()) < 1.0
    scripted = load_torchscript(to_torchscript(model, tmp_path / "policy.ts"))
    assert torch.allclose(scripted(obs), action, atol=1e-6)
    with pytest.raises(ValidationError, match="loc_bound"):
        PolicyConfig(distribution="normal_tanh_mean", loc_bound=3.5)


def test_a_policy_flies_envs_at_the_rate_and_observation_it_was_trained_with(tmp_path):
    from controllers.rl.controller import RLController
    from controllers.rl.ppo import Hooks, train
    from workers.evaluate import make_controller

    config = tiny_config(**{"env.physics.control_hz": 50.0, "env.physics.substeps": 8, "env.observation.frame": "gate",
                            "total_env_steps": 64 * 8})
    saved = {}
    train(config, hooks=Hooks(on_iteration=lambda report, state: saved.update(state()) or False))
    path = ckpt.save(tmp_path / "policy.pt", ckpt.policy_only(saved))
    job_env = RacingConfig(track=str(TINY_TRACK), physics={"delay_s": 0.02})  # a job's env: 100 Hz, world frame
    flown = RLController.from_checkpoint(path).fly_config(job_env)
    assert (flown.physics.control_hz, flown.physics.substeps, flown.physics.delay_s) == (50.0, 8, 0.02)
    assert flown.observation.frame == "gate"
    _, evaluated = make_controller({"name": "p", "type": "rl"}, job_env, {"p": str(path)})
    assert evaluated == flown


def test_bootstrapped_values_give_torchrls_advantages_with_half_the_critic_rows():
    """controllers.rl.ppo.bootstrap_values runs the critic on T x N + N + (done steps) rows, reusing
    each next step's value where the env was not reset; the advantages and value targets are those
    of torchrl's GAE running the critic on the observations and next observations whole."""
    from tensordict import TensorDict
    from torchrl.objectives.value import GAE

    from controllers.rl.ppo import bootstrap_values

    env = RacingEnv(RacingConfig(track=str(TINY_TRACK), max_time_s=0.3), num_envs=8, seed=3)
    model = ActorCritic(env.observation_dim, PolicyConfig())
    with torch.no_grad():
        model.norm.update(torch.randn(64, env.observation_dim) * 3)  # a normaliser that is not the identity
        for p in model.critic_net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    steps, n = 40, 8
    obs_buf, next_buf = torch.empty(steps, n, env.observation_dim), torch.empty(steps, n, env.observation_dim)
    reward, done, terminated = torch.empty(steps, n), torch.zeros(steps, n, dtype=torch.bool), torch.zeros(steps, n, dtype=torch.bool)
    obs, generator = env.reset(), torch.Generator().manual_seed(0)
    for t in range(steps):
        step = env.step(torch.rand(n, 4, generator=generator) * 2 - 1)
        d = step.terminated | step.truncated
        obs_buf[t], next_buf[t], reward[t], done[t], terminated[t] = obs, step.observation, step.reward, d, step.terminated
        obs = env.reset(d) if bool(d.any()) else step.observation
        if t + 1 < steps:  # the env's contract the saving rests on: an env not reset observes what it stepped to
            assert torch.equal(obs[~d], step.observation[~d])
    assert 0 < int(done[:-1].sum()) < steps * n // 2  # resets in the middle (0.3 s episodes), not everywhere

    rows = []
    critic = model.critic

    def counting(td):
        rows.append(td.batch_size.numel())
        return critic(td)

    def batch(**values):
        return TensorDict(observation=obs_buf, action=torch.zeros(steps, n, 4), **values.get("now", {}),
                          next=TensorDict(observation=next_buf, reward=reward[..., None], done=done[..., None],
                                          terminated=terminated[..., None], **values.get("next", {}), batch_size=[steps, n]),
                          batch_size=[steps, n]).transpose(0, 1)

    with torch.no_grad():
        value, next_value = bootstrap_values(counting, obs_buf, next_buf, done)
        ours = GAE(gamma=0.99, lmbda=0.95, value_network=None, average_gae=False)(
            batch(now={"state_value": value}, next={"state_value": next_value}))
        theirs = GAE(gamma=0.99, lmbda=0.95, value_network=model.critic, average_gae=False)(batch())
    for key in ("advantage", "value_target", "state_value"):
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-5, atol=1e-5)
    assert sum(rows) == steps * n + n + int(done[:-1].sum()) < 2 * steps * n * 0.6


def test_minibatches_cover_the_batch_once_an_epoch_as_slices_of_one_permutation():
    from tensordict import TensorDict

    from controllers.rl.ppo import minibatches

    rows = torch.arange(10)
    flat = TensorDict(observation=rows[:, None].float(), row=rows, batch_size=[10])
    seen = [mb["row"] for mb in minibatches(flat, 3, 4, torch.Generator().manual_seed(0))]
    assert [len(mb) for mb in seen] == [4, 4] * 3  # 10 // 4 a pass; the 2 left over sit that epoch out
    epochs = [torch.cat(seen[i:i + 2]) for i in (0, 2, 4)]
    assert all(len(set(e.tolist())) == 8 for e in epochs)  # without replacement within an epoch
    assert len({tuple(e.tolist()) for e in epochs}) == 3  # a fresh permutation each epoch
    again = [mb["row"] for mb in minibatches(flat, 3, 4, torch.Generator().manual_seed(0))]
    assert all(torch.equal(a, b) for a, b in zip(seen, again, strict=True))  # the generator decides
    (whole,) = minibatches(flat, 1, 64, torch.Generator())  # a minibatch larger than the batch: all of it
    assert sorted(whole["row"].tolist()) == list(range(10))


def test_evaluations_fly_the_nominal_parameters_unless_asked_for_the_randomisation():
    from sim.config import Range

    randomised = TrainConfig().env.model_copy(update={"randomize": TrainConfig().env.randomize.model_copy(update={
        "thrust_scale": Range(low=0.8, high=1.1), "delay_s": Range(low=0.02, high=0.06)})})
    config = TrainConfig(env=randomised)
    nominal = config.evaluation_env()
    assert nominal.randomize.thrust_scale is None and nominal.randomize.delay_s is None
    assert nominal.physics.delay_s == 0.04  # the nominal delay, not 20-60 ms ...
    assert nominal.max_delay_s == config.env.max_delay_s == 0.06  # ... on the training's delay line (its compiled step)
    assert nominal.initial_state.race_start_weight == 1.0 and nominal.initial_state.segment_weight == 0.0
    kept = config.model_copy(update={"eval": config.eval.model_copy(update={"randomize": True})}).evaluation_env()
    assert kept.randomize == randomised.randomize
    at = config.evaluation_env_at(0.02)  # eval.kept_delays_s and the delay holdouts fly this
    assert at.physics.delay_s == 0.02 and at.randomize.delay_s is None and at.max_delay_s == 0.06
    assert at.model_copy(update={"physics": nominal.physics}) == nominal


def test_a_gaussian_entropy_bonus_widens_the_action_noise_and_nothing_else_pays_for_it():
    """entropy_of: gaussian pays for the pre-tanh noise alone: a large bonus raises the log std
    at every update; without a bonus the same run's std does not grow that far."""
    from controllers.rl.ppo import train

    common = {"ppo.critic_warmup_iterations": 0, "ppo.epochs": 4, "ppo.minibatches": 4, "ppo.target_kl": None,
              "policy.init_log_std": -1.0, "total_env_steps": 64 * 8 * 4}  # 64 Adam steps of ~1e-3 each
    widened = train(tiny_config(**common, **{"ppo.entropy_coef": 1.0, "ppo.entropy_of": "gaussian"}))
    plain = train(tiny_config(**common))
    stds = [r.action_std for r in widened.reports]
    assert all(b > a for a, b in zip([math.exp(-1.0), *stds], stds, strict=False)), stds
    assert stds[-1] > math.exp(-1.0 + 0.03) and stds[-1] > plain.reports[-1].action_std + 0.01, (stds, plain.reports[-1].action_std)
    assert all("entropy" not in r.losses for r in widened.reports)  # torchrl's bonus is off
    # ppo.entropy_axes: the bonus on the body rates alone leaves the collective's noise to PPO's gradient
    rates = train(tiny_config(**common, **{"ppo.entropy_coef": 1.0, "ppo.entropy_of": "gaussian",
                                           "ppo.entropy_axes": ["rate_x", "rate_y", "rate_z"]}))
    log_std, wide = rates.model.actor_net.log_std.detach(), widened.model.actor_net.log_std.detach()
    assert (log_std[1:] > -1.0 + 0.03).all(), log_std
    assert abs(float(log_std[0]) - float(plain.model.actor_net.log_std[0])) < 0.01 < float(wide[0] - log_std[0]), (log_std, wide)
    with pytest.raises(ValidationError, match="entropy_of: gaussian"):
        tiny_config(**{"ppo.entropy_coef": 0.01, "ppo.entropy_axes": ["rate_x"]})
    with pytest.raises(ValidationError, match="distinct"):
        tiny_config(**{"ppo.entropy_of": "gaussian", "ppo.entropy_axes": ["rate_x", "rate_x"]})


def test_the_entropy_bonus_decays_to_its_final_fraction_and_then_pays_nothing():
    """ppo.entropy_final_fraction / entropy_until_env_steps: the coefficient falls linearly (reported
    per iteration as entropy_coef); once it is 0 the run is the run without a bonus."""
    from controllers.rl.ppo import train

    common = {"ppo.critic_warmup_iterations": 0, "ppo.epochs": 4, "ppo.minibatches": 4, "ppo.target_kl": None,
              "policy.init_log_std": -1.0, "total_env_steps": 64 * 8 * 4}
    bonus = {"ppo.entropy_coef": 1.0, "ppo.entropy_of": "gaussian", "ppo.entropy_final_fraction": 0.0}
    decayed = train(tiny_config(**common, **bonus, **{"ppo.entropy_until_env_steps": 64 * 8 * 2}))
    assert [r.entropy_coef for r in decayed.reports] == pytest.approx([0.5, 0.0, 0.0, 0.0])
    constant = train(tiny_config(**common, **{**bonus, "ppo.entropy_final_fraction": 1.0}))
    assert [r.entropy_coef for r in constant.reports] == pytest.approx([1.0] * 4)
    late = train(tiny_config(**common, **bonus, **{"ppo.entropy_decay_from_env_steps": 64 * 8 * 2}))  # constant, then down
    assert [r.entropy_coef for r in late.reports] == pytest.approx([1.0, 1.0, 0.5, 0.0])
    assert late.reports[1].action_std == constant.reports[1].action_std  # the same run until the decay begins
    with pytest.raises(ValueError, match="entropy_decay_from_env_steps"):
        tiny_config(**common, **bonus, **{"ppo.entropy_decay_from_env_steps": 64 * 8 * 4})
    ended = train(tiny_config(**common, **bonus, **{"ppo.entropy_until_env_steps": 1}))
    plain = train(tiny_config(**common))
    assert [r.action_std for r in ended.reports] == [r.action_std for r in plain.reports]
    assert constant.reports[-1].action_std > decayed.reports[-1].action_std
    # entropy_of: action, torchrl's own term: the schedule sets its loss module's coefficient
    torchrl_bonus = {**bonus, "ppo.entropy_of": "action"}
    torchrl_ended = train(tiny_config(**common, **torchrl_bonus, **{"ppo.entropy_until_env_steps": 1}))
    torchrl_constant = train(tiny_config(**common, **{**torchrl_bonus, "ppo.entropy_final_fraction": 1.0}))
    assert [r.entropy_coef for r in torchrl_ended.reports] == [0.0] * 4
    assert torchrl_ended.reports[-1].losses["entropy"] != torchrl_constant.reports[-1].losses["entropy"]


def test_a_longer_delay_line_flies_the_same_flight():
    short = RacingConfig(track=str(TINY_TRACK), physics={"control_hz": 50.0, "delay_s": 0.04})
    long = short.model_copy(update={"physics": short.physics.model_copy(update={"delay_line_s": 0.1})})
    envs = [RacingEnv(config, num_envs=3, seed=0) for config in (short, long)]
    assert envs[1].history > envs[0].history
    obs = [env.reset(seed=0) for env in envs]
    actions = torch.Generator().manual_seed(0)
    for _ in range(20):
        action = torch.rand(3, 4, generator=actions) * 2 - 1
        steps = [env.step(action) for env in envs]
        assert torch.equal(steps[0].observation, steps[1].observation) and torch.equal(steps[0].reward, steps[1].reward)
        assert torch.equal(envs[0].state.p_world_m, envs[1].state.p_world_m)
    assert not torch.equal(obs[0], steps[0].observation)


def test_correlated_exploration_noise_moves_slowly_keeps_its_marginal_and_resumes_exactly(tmp_path):
    """ppo.noise_correlation: the action noise is AR(1) per env (so consecutive actions differ far
    less than with white noise of the same std), the stored log-prob is the Gaussian's (the loss's
    first ratio is 1: no KL), and a resumed run continues with the same noise."""
    from controllers.rl.ppo import Hooks, train

    def step_to_step(rho: float) -> tuple[float, float, list[float]]:
        actions: list[torch.Tensor] = []
        kls: list[float] = []

        def record(iteration, step, arrays):
            if iteration == 0:
                actions.append(arrays["action"].clone())

        def stop(report, state):
            kls.append(report.losses["kl_approx"])
            return True

        config = tiny_config(**{"policy.distribution": "normal_tanh_mean", "policy.init_log_std": -1.0,
                                "ppo.noise_correlation": rho, "ppo.critic_warmup_iterations": 0,
                                "ppo.minibatches": 1, "ppo.rollout_steps": 32})
        train(config, hooks=Hooks(on_batch_step=record, on_iteration=stop))
        a = torch.stack(actions)  # [T, N, 4]
        return float((a[1:] - a[:-1]).square().mean()), float(a.std(1).mean()), kls

    white, white_std, _ = step_to_step(0.0)
    slow, slow_std, kls = step_to_step(0.9)
    assert slow < 0.4 * white, (slow, white)  # 2 sigma^2 (1 - rho) against 2 sigma^2
    assert slow_std == pytest.approx(white_std, rel=0.25)  # the same marginal spread across envs
    assert abs(kls[0]) < 1e-3  # one minibatch on the batch just collected: log-probs agree

    config = tiny_config(**{"policy.distribution": "normal_tanh_mean", "ppo.noise_correlation": 0.8})
    straight = train(config)
    saved = state_after_two(config)
    assert saved["exploration_noise"].shape == (64, 4)
    resumed = train(config, resume=ckpt.save(tmp_path / "c.pt", saved))
    assert resumed.reports[0].reward_per_step == straight.reports[-1].reward_per_step
    for a, b in zip(straight.model.state_dict().values(), resumed.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValidationError, match="normal_tanh_mean"):
        tiny_config(**{"ppo.noise_correlation": 0.8})  # a TanhNormal's log-prob is not the marginal's
    with pytest.raises(ValidationError, match="noise_correlation"):
        tiny_config(**{"policy.distribution": "normal_tanh_mean", "ppo.noise_correlation": 1.0})
