"""PPO on the batched racing env, read top to bottom (CleanRL / torchrl sota-implementations style).

    report = train(TrainConfig(...), hooks=..., resume=checkpoint_path)

Built on torchrl's primitives (``ProbabilisticActor`` + ``TanhNormal``, ``ValueOperator``, ``GAE``,
``ClipPPOLoss``) while the batched env is stepped directly: torchrl's collector costs ~3 ms per
batched step on this CPU, more than the physics. Minibatches are slices of the batch permuted once
per epoch (``minibatches``), not a ``ReplayBuffer``'s samples: one gather an epoch instead of one a
minibatch, and only the keys the loss reads.

Plain Python, no Ray: a Tune trainable (workers.train) calls it with hooks that report metrics,
log training batches and write checkpoints. Resuming from a checkpoint restores the networks,
optimiser, normaliser, counters, every env's state and every random generator, so a resumed run
continues the same curve.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from controllers.rl import checkpoint as ckpt
from controllers.rl.config import ACTION_AXES, TrainConfig
from controllers.rl.evaluate import EvalSummary, evaluate, summarize
from controllers.rl.imitation import PlanImitation
from controllers.rl.plans import resolve_plans
from controllers.rl.policy import ActorCritic, autocast
from controllers.rl.rewards import make_reward
from controllers.rl.schedule import linear_decay
from sim import task
from sim.env import RacingEnv
from sim.quadrotor import hover_state
from sim.task import CrashReason


@dataclass
class IterationReport:
    """Metrics of one PPO iteration (what Tune and the logs receive)."""

    iteration: int
    env_steps: int
    elapsed_s: float  # wall clock of the whole run (evaluations included), across resumes
    env_steps_per_s: float  # of this iteration, collection + update
    collect_s: float  # wall clock of this iteration's collection
    update_s: float  # ... of its advantage estimation and PPO epochs
    learning_rate: float
    reward_per_step: float  # mean reward of this iteration's transitions
    episodes: int  # training episodes finished in this iteration
    episode_return: float  # mean over them (nan if none)
    success_rate: float  # share of them that finished the race
    gates_passed: float  # mean gates passed per episode
    mean_lap_time_s: float  # mean of the timed laps completed in this iteration (nan if none)
    crash_reasons: dict[str, int]
    losses: dict[str, float]
    action_std: float = float("nan")  # mean std of the (pre-tanh) action noise
    entropy_coef: float = 0.0  # the entropy bonus's coefficient in this iteration's update (its schedule)
    final_iteration: bool = False  # the run's last: total_env_steps reached or wall_budget_s spent
    eval: EvalSummary | None = None

    def metrics(self) -> dict[str, Any]:
        """Flat, JSON-friendly metrics; the evaluation's under ``eval_*``."""
        out = {k: v for k, v in self.__dict__.items() if k not in ("crash_reasons", "losses", "eval")}
        out.update({f"crash_{k}": v for k, v in self.crash_reasons.items()})
        out.update({f"loss_{k}": v for k, v in self.losses.items()})
        if self.eval is not None:
            out.update({f"eval_{k}": v for k, v in self.eval.metrics().items()})
        return out


class TrainHooks(Protocol):
    """What the caller of :func:`train` may observe; every method is optional in :class:`Hooks`."""

    def on_batch_step(self, iteration: int, step: int, arrays: dict[str, Tensor]) -> None: ...
    def on_episodes(self, iteration: int, episodes: dict[str, Tensor]) -> None: ...
    def on_iteration(self, report: IterationReport, state: Callable[[], dict[str, Any]]) -> bool: ...


@dataclass
class Hooks:
    """Plain callbacks; ``on_iteration`` returns True to stop training."""

    on_batch_step: Callable[[int, int, dict[str, Tensor]], None] | None = None
    on_episodes: Callable[[int, dict[str, Tensor]], None] | None = None
    on_iteration: Callable[[IterationReport, Callable[[], dict[str, Any]]], bool] | None = None


@dataclass
class TrainResult:
    model: ActorCritic
    config: TrainConfig
    reports: list[IterationReport] = field(default_factory=list)

    @property
    def final(self) -> IterationReport | None:
        return self.reports[-1] if self.reports else None


def train(config: TrainConfig, *, hooks: Hooks | None = None, resume: str | Path | dict | None = None) -> TrainResult:
    """Train a PPO policy; returns the model and every iteration's report."""
    hooks = hooks or Hooks()
    config = resolve_plans(config)  # reference starts, imitation: the plan's file (callers with a storage root resolve first)
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    ppo = config.ppo
    n, horizon = ppo.num_envs, ppo.rollout_steps

    # -- environment and objective ------------------------------------------------------------------
    env = RacingEnv(config.env, num_envs=n, seed=config.seed, compile=ppo.compile_env)
    objective = make_reward(config.objective, env)
    imitation = PlanImitation.from_env(config.imitation, env) if config.imitation.coef > 0 else None
    obs = env.reset()
    objective.reset(None, env)
    zeros = torch.zeros(n, 3)
    hover = hover_state(env.nominal_params, zeros, zeros[:, 0], history=1).command_history[:, 0]
    hover = task.command_to_action(env.nominal_params, hover)[0]  # the action that holds the drone

    # -- networks, loss, advantage, optimiser --------------------------------------------------------
    model = ActorCritic(env.observation_dim, config.policy, initial_action=hover)
    model.norm.update(obs)  # statistics from the first observations, not (0, 1)
    loss_module = ClipPPOLoss(
        model.actor,
        model.critic,
        clip_epsilon=ppo.clip_epsilon,
        entropy_bonus=ppo.entropy_coef > 0 and ppo.entropy_of == "action",
        entropy_coeff=ppo.entropy_coef,
        critic_coeff=ppo.value_coef,
        loss_critic_type="l2",
        normalize_advantage=ppo.normalize_advantage,
    )
    # GAE on values we give it (state_value, next.state_value: bootstrap_values), not on a value network
    advantage = GAE(gamma=ppo.gamma, lmbda=ppo.gae_lambda, value_network=None, average_gae=False)
    optimizer = torch.optim.Adam(model.parameters(), lr=ppo.learning_rate, eps=1e-5)
    actor_params, critic_params = list(model.actor_net.parameters()), list(model.critic_net.parameters())
    sample_generator = torch.Generator().manual_seed(config.seed + 1)  # the minibatches' permutations

    # -- per-env episode accumulators and counters ---------------------------------------------------
    episode_return = torch.zeros(n)
    episode_max_speed = torch.zeros(n)
    episode_laps = torch.full((n, config.env.laps), float("nan"))  # timed lap times of the running episodes
    last_gate_s = torch.zeros(n)  # env time of the last gate passage (for stall truncation)
    iteration, env_steps, elapsed_before_s = 0, 0, 0.0
    rho = ppo.noise_correlation
    noise = torch.randn(n, 4) if rho > 0 else None  # each env's AR(1) exploration noise (ppo.noise_correlation)
    innovation = math.sqrt(1.0 - rho * rho)  # the new draw's weight that keeps the noise's variance at 1
    if resume is not None:
        state = ckpt.load(resume) if not isinstance(resume, dict) else resume
        ckpt.check_compatible(state, config)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        iteration, env_steps, elapsed_before_s = state["iteration"], state["env_steps"], state["elapsed_s"]
        episode_return, episode_max_speed, episode_laps, last_gate_s = (
            state["episode"][k] for k in ("return", "max_speed", "laps", "last_gate_s"))
        obs = ckpt.restore_env(env, state["env"])
        objective.load_state(state["objective"])
        torch.set_rng_state(state["torch_rng"])
        sample_generator.set_state(state["sample_rng"])
        if noise is not None and state.get("exploration_noise") is not None:
            noise = state["exploration_noise"].clone()

    started = time.perf_counter()
    result = TrainResult(model, config)
    eval_env_config = config.evaluation_env()

    target_kl = ppo.target_kl if ppo.target_kl is not None else (0.01 if ppo.lr_schedule == "adaptive" else None)
    gaussian_guard = target_kl is not None and ppo.kl_estimate == "gaussian"
    # the axes the gaussian entropy bonus pays for (ppo.entropy_axes), as indices into log_std
    entropy_axes = torch.tensor([ACTION_AXES.index(axis) for axis in ppo.entropy_axes])

    def learning_rate(steps: int) -> float:
        if ppo.lr_schedule == "adaptive":  # carried by the optimiser (and its checkpoint) from step to step
            return optimizer.param_groups[0]["lr"] if steps else ppo.learning_rate
        if ppo.lr_schedule == "constant":
            return ppo.learning_rate
        return linear_decay(ppo.learning_rate, ppo.lr_final_fraction, steps, config.total_env_steps)

    def snapshot() -> dict[str, Any]:
        return {
            "format": ckpt.FORMAT,
            "config": config.model_dump_json(),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "iteration": iteration,
            "env_steps": env_steps,
            "elapsed_s": elapsed_before_s + time.perf_counter() - started,
            "episode": {"return": episode_return.clone(), "max_speed": episode_max_speed.clone(),
                        "laps": episode_laps.clone(), "last_gate_s": last_gate_s.clone()},
            "env": ckpt.env_state(env, obs),
            "objective": objective.state(),
            "torch_rng": torch.get_rng_state(),
            "sample_rng": sample_generator.get_state(),
            "exploration_noise": None if noise is None else noise.clone(),
        }

    shape = (horizon, n)
    run_over = config.finished(env_steps, elapsed_before_s)  # a resumed run may have nothing left to do
    while not run_over:
        iter_start = time.perf_counter()
        lr = learning_rate(env_steps)
        for group in optimizer.param_groups:
            group["lr"] = lr

        # 1. collect horizon x N transitions with the stochastic policy
        obs_buf = torch.empty(*shape, env.observation_dim)
        next_obs_buf = torch.empty_like(obs_buf)
        action_buf = torch.empty(*shape, 4)
        logp_buf = torch.empty(shape)
        # the action Gaussian as collected: the old policy of the closed-form KL guard (ppo.kl_estimate)
        loc_buf = torch.empty(*shape, 4) if gaussian_guard else None
        log_std_old = model.actor_net.log_std.detach().clone()
        reward_buf = torch.empty(shape)
        terminated_buf = torch.empty(shape, dtype=torch.bool)
        done_buf = torch.empty(shape, dtype=torch.bool)
        finished: list[dict[str, Tensor]] = []
        lap_times: list[Tensor] = []
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for t in range(horizon):
                if noise is None:
                    with autocast(ppo.precision):  # the networks only: the physics stays fp32
                        acted = model.actor(TensorDict(observation=obs, batch_size=[n]))
                    action, log_prob, loc = acted["action"], acted["action_log_prob"], acted["loc"]
                else:  # correlated noise around the Gaussian's mean; the log-prob is the actor's (the loss's) marginal
                    with autocast(ppo.precision):
                        dist = model.actor.get_dist(TensorDict(observation=obs, batch_size=[n]))
                    noise.mul_(rho).add_(torch.randn(n, 4), alpha=innovation)
                    action = dist.mean + dist.stddev * noise
                    log_prob, loc = dist.log_prob(action), dist.mean
                before = env.state
                step = env.step(action)
                reward = objective(step, before, env)
                done = step.terminated | step.truncated
                if ppo.stall_truncate_s is not None:  # a truncation: GAE bootstraps from the critic
                    last_gate_s = torch.where(step.info.gate_passed, step.info.t_s, last_gate_s)
                    done = done | (step.info.t_s - last_gate_s >= ppo.stall_truncate_s - 1e-6)
                obs_buf[t], next_obs_buf[t], action_buf[t] = obs, step.observation, action
                # acted["action_log_prob"] is the TanhNormal's log-prob of the pre-tanh sample it cached;
                # the loss recomputes it from the stored action through atanh, which for a sample clamped
                # at the bound is another point (up to ~11 nats apart): the ratio of those samples is off
                # and the KL guard may cut an update. Storing the recomputed one instead made training
                # diverge (non-finite actions at 34 M steps): BENCHMARKS.md "The 30-minute recipe of one
                # epoch on every seed"; policy.loc_bound (off by default) keeps them off the clamp
                logp_buf[t], reward_buf[t] = log_prob, reward
                if loc_buf is not None:
                    loc_buf[t] = loc
                terminated_buf[t], done_buf[t] = step.terminated, done
                episode_return += reward
                torch.maximum(episode_max_speed, env.state.v_world_mps.norm(dim=-1), out=episode_max_speed)
                timed = step.info.lap_completed & step.info.lap_timed
                if bool(timed.any()):
                    lap_times.append(step.info.lap_time_s[timed])
                    rows = torch.nonzero(timed).flatten()
                    episode_laps[rows, step.info.laps_completed[rows] - 1] = step.info.lap_time_s[rows]
                if hooks.on_batch_step is not None:
                    hooks.on_batch_step(iteration, t, {
                        "observation": obs, "action": action, "reward": reward,
                        "terminated": step.terminated, "truncated": step.truncated,
                        "p_world_m": env.state.p_world_m, "next_gate": step.info.next_gate,
                    })
                if bool(done.any()):
                    finished.append({
                        "env": torch.nonzero(done).flatten(),
                        "return": episode_return[done].clone(),
                        "length_steps": env.race.steps[done],
                        "max_speed_mps": episode_max_speed[done].clone(),
                        "lap_times_s": episode_laps[done].clone(),
                        "success": step.info.success[done],
                        "crash_reason": step.info.crash_reason[done],
                        "gates_passed": step.info.gates_passed[done],
                        "duration_s": step.info.t_s[done],
                        "laps_completed": step.info.laps_completed[done],
                    })
                    episode_return[done] = 0.0
                    episode_max_speed[done] = 0.0
                    episode_laps[done] = float("nan")
                    last_gate_s[done] = 0.0
                    if noise is not None:
                        noise[done] = torch.randn(int(done.sum()), 4)
                    obs = env.reset(done)
                    objective.reset(done, env)
                else:
                    obs = step.observation
        env_steps += n * horizon
        collected = time.perf_counter()
        entropy_coef = linear_decay(ppo.entropy_coef, ppo.entropy_final_fraction, env_steps,
                                    ppo.entropy_until_env_steps or config.total_env_steps,
                                    ppo.entropy_decay_from_env_steps)
        if loss_module.entropy_bonus:  # entropy_of: action, torchrl's term: its coefficient buffer
            loss_module.entropy_coeff.fill_(entropy_coef)

        # 2. advantages (GAE over the time dimension; truncated episodes bootstrap from their last state)
        with torch.no_grad(), autocast(ppo.precision):
            value, next_value = bootstrap_values(model.critic, obs_buf, next_obs_buf, done_buf)
        batch = TensorDict(
            observation=obs_buf,
            action=action_buf,
            action_log_prob=logp_buf,
            **({} if loc_buf is None else {"loc_old": loc_buf}),
            state_value=value,
            next=TensorDict(
                observation=next_obs_buf,
                state_value=next_value,
                reward=reward_buf[..., None],
                done=done_buf[..., None],
                terminated=terminated_buf[..., None],
                batch_size=shape,
            ),
            batch_size=shape,
        ).transpose(0, 1)  # [N, T]: time last, as GAE expects
        with torch.no_grad(), autocast(ppo.precision):
            advantage(batch)
        flat = batch.reshape(-1).select(*LOSS_KEYS, *(() if loc_buf is None else ("loc_old",)))

        # 3. clipped-PPO epochs over minibatches drawn without replacement
        sums: dict[str, float] = {}
        updates = ppo.epochs * minibatch_count(n * horizon, config.minibatch_size)
        done_updates = 0
        for minibatch in minibatches(flat, ppo.epochs, config.minibatch_size, sample_generator):
            with autocast(ppo.precision):
                losses = loss_module(minibatch)
            loss = losses["loss_critic"]
            training_actor = iteration >= ppo.critic_warmup_iterations
            if training_actor and target_kl is not None:
                if gaussian_guard:
                    with autocast(ppo.precision):
                        kl = gaussian_kl(model.actor_net, minibatch, log_std_old)
                else:
                    kl = float(losses["kl_approx"].detach().mean())
                if kl > 1.5 * target_kl:  # the policy moved far enough from the one that collected
                    break
                if gaussian_guard:  # reported beside torchrl's kl_approx, per update run
                    sums["kl_gaussian"] = sums.get("kl_gaussian", 0.0) + kl
                if ppo.lr_schedule == "adaptive":
                    lr = max(1e-5, lr / 1.5) if kl > 2 * target_kl else min(ppo.learning_rate, lr * 1.5) if kl < target_kl / 2 else lr
                    for group in optimizer.param_groups:
                        group["lr"] = lr
            done_updates += 1
            if training_actor:
                loss = loss + losses["loss_objective"]
                if "loss_entropy" in losses.keys():
                    loss = loss + losses["loss_entropy"]
                elif ppo.entropy_coef > 0:  # entropy_of: gaussian, the pre-tanh noise's (no constant)
                    loss = loss - entropy_coef * model.actor_net.log_std[entropy_axes].sum()
                weight = imitation.weight(env_steps) if imitation is not None else 0.0
                if weight > 0:  # the plan's actions at its states (TrainConfig.imitation)
                    with autocast(ppo.precision):
                        imitation_loss = imitation.loss(model.actor_net)
                    loss = loss + weight * imitation_loss
                    sums["loss_imitation"] = sums.get("loss_imitation", 0.0) + float(imitation_loss.detach())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            # clipped apart: the critic's large value errors must not shrink the actor's step
            torch.nn.utils.clip_grad_norm_(actor_params, ppo.max_grad_norm)
            torch.nn.utils.clip_grad_norm_(critic_params, ppo.max_grad_norm)
            optimizer.step()
            for key in ("loss_objective", "loss_critic", "entropy", "kl_approx", "clip_fraction"):
                if key in losses.keys():
                    sums[key] = sums.get(key, 0.0) + float(losses[key].detach().mean())
        model.norm.update(obs_buf)  # after the update, so collection and loss saw the same statistics
        iteration += 1
        updated = time.perf_counter()

        # 4. report (and evaluate every few iterations)
        eps = _concat(finished)
        if eps and hooks.on_episodes is not None:
            hooks.on_episodes(iteration, eps)
        iter_s = time.perf_counter() - iter_start
        summary = None
        run_over = config.finished(env_steps, elapsed_before_s + time.perf_counter() - started)
        if iteration % config.eval.every_iterations == 0 or run_over:
            summary = summarize(evaluate(model.deterministic(), eval_env_config, num_starts=config.eval.num_starts,
                                         seed=config.eval.seed, stall_timeout_s=config.eval.stall_timeout_s,
                                         compile=config.eval_compile))
        report = _report(iteration, env_steps, elapsed_before_s + time.perf_counter() - started,
                         n * horizon / iter_s, collected - iter_start, updated - collected, lr, float(reward_buf.mean()), eps, lap_times, {**{k: v / max(1, done_updates) for k, v in sums.items()}, "updates_done_fraction": done_updates / updates},
                         summary)
        report.action_std = float(model.actor_net.log_std.detach().exp().mean())
        report.entropy_coef = entropy_coef
        report.final_iteration = run_over
        result.reports.append(report)
        if hooks.on_iteration is not None and hooks.on_iteration(report, snapshot):
            break
    return result


LOSS_KEYS = ("observation", "action", "action_log_prob", "advantage", "value_target")
"""What ClipPPOLoss reads once the advantages are in the batch (it needs no next step then)."""


def minibatch_count(rows: int, size: int) -> int:
    """Minibatches of ``size`` rows in an epoch over ``rows`` (a remainder is left out, one at least)."""
    return max(1, rows // size)


KL_ROWS = 256
"""Rows of a minibatch on which the KL guard's closed-form KL is averaged (one actor forward of
that many rows: 0.38 ms against 15.4 ms for a 2,048-row minibatch's forward and backward, measured on this 2-vCPU AMD VM)."""


def gaussian_kl(actor_net: torch.nn.Module, minibatch: TensorDict, log_std_old: Tensor, rows: int = KL_ROWS) -> float:
    """KL(collecting || current) of the action Gaussians, ``sum_d log(s_new / s_old) + (s_old^2 +
    (m_old - m_new)^2) / (2 s_new^2) - 1/2``, averaged over the first ``rows`` rows of ``minibatch``
    (a random subset: minibatches are slices of a permutation). Exact for a state-independent std;
    unlike the sampled estimate it does not depend on where a clamped sample landed."""
    part = minibatch[:rows]
    with torch.no_grad():
        loc_new, _ = actor_net(part["observation"])  # fp32 (ActorNet casts its output)
        log_std_new = actor_net.log_std
        kl = (log_std_new - log_std_old) - 0.5 + 0.5 * torch.exp(2.0 * (log_std_old - log_std_new)) \
            + 0.5 * (part["loc_old"] - loc_new).square() * torch.exp(-2.0 * log_std_new)
        return float(kl.sum(-1).mean())


def minibatches(flat: TensorDict, epochs: int, size: int, generator: torch.Generator):  # noqa: ANN201 - a generator
    """``epochs`` passes over ``flat`` (rows) in minibatches of ``size`` rows drawn without
    replacement: each epoch gathers one permutation of the batch, its minibatches are slices of it
    (views, no copy). A remainder of fewer than ``size`` rows is left out of that epoch."""
    rows = flat.shape[0]
    count = minibatch_count(rows, size)
    for _ in range(epochs):
        shuffled = flat[torch.randperm(rows, generator=generator)]
        for i in range(count):
            yield shuffled[i * size:(i + 1) * size]


def bootstrap_values(critic: Callable[[TensorDict], TensorDict], obs: Tensor, next_obs: Tensor,
                     done: Tensor) -> tuple[Tensor, Tensor]:
    """The critic's values [T, N, 1] of a batch's observations and of their next observations, with
    the critic run on T x N + N + (the done steps) rows instead of 2 x T x N: a step's next
    observation is the next step's observation, except where the env was done (it was reset: its
    next observation is the terminal or truncated one) and after the last step. torchrl's GAE with a
    value network runs the critic on both tensors whole (a sixth of a PPO update on 131k rows)."""
    steps, n = done.shape

    def values(x: Tensor) -> Tensor:
        return critic(TensorDict(observation=x, batch_size=x.shape[:-1]))["state_value"]

    value = values(obs.reshape(steps * n, -1)).reshape(steps, n, 1)
    next_value = torch.empty_like(value)
    next_value[:-1] = value[1:]
    next_value[-1] = values(next_obs[-1])
    t, env = torch.nonzero(done[:-1], as_tuple=True)
    if len(t):
        next_value[t, env] = values(next_obs[t, env]).to(value.dtype)
    return value, next_value


def _concat(finished: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    if not finished:
        return {}
    return {key: torch.cat([f[key] for f in finished]) for key in finished[0]}


def _report(iteration: int, env_steps: int, elapsed_s: float, steps_per_s: float, collect_s: float,
            update_s: float, lr: float, reward_per_step: float,
            eps: dict[str, Tensor], lap_times: list[Tensor], losses: dict[str, float],
            summary: EvalSummary | None) -> IterationReport:
    nan = float("nan")
    count = int(eps["return"].numel()) if eps else 0
    laps = torch.cat(lap_times) if lap_times else torch.empty(0)
    crashes = {reason.label: int((eps["crash_reason"] == int(reason)).sum()) if eps else 0
               for reason in CrashReason if reason != CrashReason.NONE}
    return IterationReport(
        iteration=iteration,
        env_steps=env_steps,
        elapsed_s=elapsed_s,
        env_steps_per_s=steps_per_s,
        collect_s=collect_s,
        update_s=update_s,
        learning_rate=lr,
        reward_per_step=reward_per_step,
        episodes=count,
        episode_return=float(eps["return"].mean()) if count else nan,
        success_rate=float(eps["success"].float().mean()) if count else nan,
        gates_passed=float(eps["gates_passed"].float().mean()) if count else nan,
        mean_lap_time_s=float(laps.mean()) if laps.numel() else nan,
        crash_reasons=crashes,
        losses=losses,
        eval=summary,
    )
