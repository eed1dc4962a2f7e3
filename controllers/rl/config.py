"""The typed configuration of PPO training (owned by controllers/rl, composed into specs by platform/).

One object holds everything a training run depends on: the environment (a :class:`RacingConfig`
with training defaults), the reward objective, the networks, the PPO hyperparameters, the
evaluation protocol, what is logged, the budget and the seed. Unknown keys are rejected.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim.config import (
    InitialStateConfig,
    ObservationConfig,
    PhysicsConfig,
    RacingConfig,
    RandomizationConfig,
    Range,
)

ActionAxis = Literal["collective", "rate_x", "rate_y", "rate_z"]
"""The policy's action axes in order (sim.task.action_to_command: collective thrust, body rates)."""
ACTION_AXES: tuple[ActionAxis, ...] = get_args(ActionAxis)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def training_env() -> RacingConfig:
    """The training set-up that learns split_s in minutes on two cores (BENCHMARKS.md, PPO).

    The study's ingredients — starts spread over the path segments, then the gate-pass buffer —
    with three changes measured to matter: commands at 50 Hz (Flightmare's step; the 400 Hz inner
    loop is kept with 8 substeps), so a sample covers twice the flight and the body-rate penalty
    weighs per second as in the study; segment starts 80-95 % of the way to their gate, moving
    towards it at 1-3 m/s, the buffer used after 200 passes; the observation in the next gate's
    frame (what is learnt at one gate transfers to the others). It also observes body rates and
    the previous action: with 40 ms of actuation delay the command in flight is otherwise invisible.
    Race starts carry the evaluation's position noise (0.3 m per axis): trained from the exact start
    only, a policy that passed 7 gates per training episode could lose every noisy race start.
    """
    return RacingConfig(
        max_time_s=20.0,
        physics=PhysicsConfig(control_hz=50.0, substeps=8),
        initial_state=InitialStateConfig(
            race_start_weight=0.5, race_start_noise_m=0.3, segment_weight=1.0, buffer_weight=1.0, segment_noise_m=1.0,
            buffer_min_size=200,
            segment_fraction=Range(low=0.8, high=0.95), segment_speed_mps=Range(low=1.0, high=3.0),
        ),
        observation=ObservationConfig(frame="gate", extras=("body_rates", "last_action")),
    )


class TrackingRewardConfig(_Strict):
    """The MPC's objective as a reward: minus the quadratic state/input cost against a reference.

    ``r = -(q_position * |p - p_ref|^2 + q_velocity * |v - v_ref|^2 + r_rates * |omega_cmd|^2) * dt``
    where the reference sample is the nearest one (in position) within ``search_window`` samples
    ahead of the previous match, plus the environment's crash and finish rewards.
    """

    reference: Path
    """A reference trajectory file (.npz or .csv with columns t_s, p_x..p_z, v_x..v_z)."""
    q_position: Annotated[float, Field(ge=0)] = 1.0
    q_velocity: Annotated[float, Field(ge=0)] = 0.05
    r_rates: Annotated[float, Field(ge=0)] = 0.001
    search_window: Annotated[int, Field(ge=1)] = 50


class ObjectiveConfig(_Strict):
    """What the policy is trained to maximise."""

    name: Literal["gate_progress", "trajectory_tracking"] = "gate_progress"
    """gate_progress: the study's reward (coefficients in env.reward); trajectory_tracking: see below."""
    tracking: TrackingRewardConfig | None = None

    @model_validator(mode="after")
    def _tracking_needs_reference(self) -> ObjectiveConfig:
        if self.name == "trajectory_tracking" and self.tracking is None:
            raise ValueError("objective trajectory_tracking needs tracking.reference")
        return self


class PolicyConfig(_Strict):
    actor_hidden: tuple[int, ...] = (256, 256)
    """The study's policy: two hidden layers of 256 (tanh), tanh-squashed Gaussian output."""
    critic_hidden: tuple[int, ...] = (128, 128)
    """Smaller than the actor: the update is the bottleneck on a CPU."""
    activation: Literal["tanh", "elu", "leaky_relu", "relu"] = "leaky_relu"
    """Hidden-layer activation (the study names only the tanh output); bf16 tanh is slow on CPUs."""
    distribution: Literal["tanh_normal", "normal_tanh_mean"] = "tanh_normal"
    """tanh_normal: a Gaussian squashed by tanh (the mean action is not tanh(loc)); normal_tanh_mean:
    a Gaussian around tanh(loc), the env clips the samples (Flightmare/SB3 style): the deterministic
    action tanh(loc) is then the distribution's mean away from the bounds."""
    init_log_std: float = -1.0
    """Initial log standard deviation of the action noise (pre-tanh for tanh_normal)."""
    loc_bound: Annotated[float, Field(gt=0)] | None = None
    """tanh_normal only: the pre-tanh mean is ``loc_bound * tanh(raw / loc_bound)`` (None: unbounded,
    as the kept policies were trained). Unbounded, the throttle's mean drifts to 8-20 with a noise of
    0.7-0.85 (full thrust whatever the sample, and the noise costs nothing there); its samples beyond
    atanh(1 - 1e-6) = 7.25 are clamped at the action bound, where the stored and the recomputed
    log-prob are of different points (up to 157 nats apart in marv_like seed 2's kept policy): the
    loss's ratio and the sampled KL guard of those samples are then wrong. Bounded at 3.5 a sample
    needs 4.4 noise widths to reach the clamp; the deterministic action still reaches tanh(3.5) = 0.998.
    Measured (BENCHMARKS.md "A bounded pre-tanh mean"): marv_like seed 2, which the defect had stopped,
    trained on (1.215 -> 1.111 x); split_s seed 3, also stopped by it, did not (1.089 x kept against
    1.086), and seeds it had not stopped were step for step the same or slower (split_s seed 0 1.084
    against 1.069 x at 100 M steps), so it is not the default."""
    obs_clip: Annotated[float, Field(gt=0)] = 10.0
    """Normalised observations are clipped to +-obs_clip."""

    @model_validator(mode="after")
    def _loc_bound_is_pre_tanh(self) -> PolicyConfig:
        if self.loc_bound is not None and self.distribution != "tanh_normal":
            raise ValueError(f"policy.loc_bound bounds the pre-tanh mean of tanh_normal; distribution is {self.distribution}")
        return self


class PPOConfig(_Strict):
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Matrix products in bf16 (autocast; distributions, losses and optimiser stay fp32).
    auto: bf16 where the CPU has AMX tiles (5x faster products), else fp32."""
    num_envs: Annotated[int, Field(ge=1)] = 4096
    rollout_steps: Annotated[int, Field(ge=1)] = 16
    """Env steps per env between updates (the batch is num_envs x rollout_steps)."""
    epochs: Annotated[int, Field(ge=1)] = 2
    minibatches: Annotated[int, Field(ge=1)] = 16
    learning_rate: Annotated[float, Field(gt=0)] = 1e-3
    lr_schedule: Literal["constant", "linear", "adaptive"] = "linear"
    """linear: decays to lr_final_fraction x learning_rate over total_env_steps; adaptive: divided
    by 1.5 after a minibatch whose KL exceeds 2 x target_kl, multiplied by 1.5 (up to
    learning_rate) after one below target_kl / 2 (rsl_rl's rule)."""
    lr_final_fraction: Annotated[float, Field(ge=0, le=1)] = 0.2
    target_kl: Annotated[float, Field(gt=0)] | None = 0.05
    """Stop an iteration's remaining minibatches once the approximate KL to the collecting policy
    exceeds 1.5 x target_kl (Stable-Baselines3's rule); also the adaptive schedule's target (0.01
    when that schedule is chosen with target_kl null). The default 0.05 only guards against
    collapses: typical iterations stay at KL 0.01-0.02, while a run without it was wrecked by one
    iteration at KL 3-84. None: never stop early."""
    kl_estimate: Literal["sample", "gaussian"] = "sample"
    """What the KL guard (target_kl) measures. sample: torchrl's estimate, the mean of the stored
    minus the recomputed log-prob, which for samples clamped at the action bound compares two
    different points (up to ~11 nats apart) and so can stop whole updates of a policy that has not
    moved (BENCHMARKS.md, "The 30-minute recipe of one epoch on every seed"); gaussian: the
    closed-form KL between the collecting and the current action Gaussians (pre-tanh for
    tanh_normal: tanh is a bijection, so it is the squashed distributions' KL too) on 256 rows of
    each minibatch, which clamped samples do not touch. Not the default: the one run with it
    (marv_like seed 2) trained on where the sampled guard had stopped it, then collapsed at 69 M
    steps (the clamped samples' ratios in the loss are still torchrl's; BENCHMARKS.md "The KL guard
    on the Gaussians")."""
    gamma: Annotated[float, Field(gt=0, le=1)] = 0.99
    gae_lambda: Annotated[float, Field(ge=0, le=1)] = 0.95
    clip_epsilon: Annotated[float, Field(gt=0)] = 0.2
    entropy_coef: Annotated[float, Field(ge=0)] = 0.0
    entropy_of: Literal["action", "gaussian"] = "action"
    """What ``entropy_coef`` pays for. action: torchrl's entropy bonus of the action distribution
    (for tanh_normal a one-sample estimate that includes the squashing, so it also pays for actions
    away from their bounds: full throttle costs entropy); gaussian: the pre-tanh Gaussian's entropy in
    closed form (the sum of its log standard deviations plus a constant), which acts on the action
    noise alone, never on the mean action."""
    entropy_axes: tuple[ActionAxis, ...] = ACTION_AXES
    """The action axes (collective thrust, body rates about the body x / y / z axes) whose noise the
    gaussian bonus pays for; all four by default. Measured: with the bonus on all four the
    collective's noise grows to 0.7-1.1 at a saturated mean, where it buys entropy without exploring
    (BENCHMARKS.md "A bounded pre-tanh mean"); ``[rate_x, rate_y, rate_z]`` leaves the collective's
    noise to PPO's own gradient. Only with entropy_of: gaussian (torchrl's bonus is of the whole action)."""
    entropy_final_fraction: Annotated[float, Field(ge=0, le=1)] = 1.0
    """The entropy coefficient falls linearly from entropy_coef to entropy_final_fraction x
    entropy_coef at ``entropy_until_env_steps`` and stays there (1: constant): a bonus that keeps
    the noise wide while PPO explores, then lets it narrow so the line can tighten."""
    entropy_until_env_steps: Annotated[int, Field(ge=1)] | None = None
    """Where the entropy coefficient's decay ends; None: at total_env_steps (as the learning rate's)."""
    entropy_decay_from_env_steps: Annotated[int, Field(ge=0)] = 0
    """Where the entropy coefficient's decay begins (constant before): a bonus that keeps the noise
    wide for the exploration, then narrows it late so the line can tighten. 0: from the start."""
    noise_correlation: Annotated[float, Field(ge=0, lt=1)] = 0.0
    """Temporally correlated exploration (with ``policy.distribution: normal_tanh_mean`` only): each
    env's action noise is an AR(1) process per control step, eps_t = rho eps_t-1 + sqrt(1 - rho^2)
    xi_t, drawn afresh when its episode restarts, so its marginal is the policy's N(0, std^2) (the
    log-probabilities PPO stores and recomputes are that marginal's) while one perturbation lasts
    about 1 / (1 - rho) steps: a manoeuvre explored (a dive before a gate) rather than a jitter the
    dynamics filter out (Hollenstein et al. 2024, colored noise in PPO). 0: white noise."""
    value_coef: Annotated[float, Field(ge=0)] = 0.5
    max_grad_norm: Annotated[float, Field(gt=0)] = 5.0
    normalize_advantage: bool = True
    compile_env: bool = True
    """torch.compile the training env's step: compiling costs ~60-75 s at the default 8 substeps
    once per machine (Inductor caches the kernels under /tmp; a warm start takes ~10 s), then
    collection costs about a third of the eager env's."""
    stall_truncate_s: Annotated[float, Field(gt=0)] | None = 3.0
    """Truncate (bootstrap, no penalty) a training episode that passes no gate for this long, so
    hovering envs restart from fresh starts instead of filling batches; None: never."""
    critic_warmup_iterations: Annotated[int, Field(ge=0)] = 2
    """First iterations train the critic only: advantages from an untrained critic are noise that
    knocks the hover-initialised policy out of balance."""

    @model_validator(mode="after")
    def _entropy_axes_of_the_gaussian(self) -> PPOConfig:
        if not self.entropy_axes or len(set(self.entropy_axes)) != len(self.entropy_axes):
            raise ValueError(f"ppo.entropy_axes must name distinct action axes, got {list(self.entropy_axes)}")
        if len(self.entropy_axes) < len(ACTION_AXES) and self.entropy_of != "gaussian":
            raise ValueError(f"ppo.entropy_axes {list(self.entropy_axes)} needs ppo.entropy_of: gaussian "
                             f"(torchrl's {self.entropy_of} bonus is of the whole action)")
        return self


class EvalConfig(_Strict):
    """How the policy is evaluated during training (deterministic: the mean action)."""

    every_iterations: Annotated[int, Field(ge=1)] = 10
    num_starts: Annotated[int, Field(ge=1)] = 50
    """Race starts with position noise, flown once each."""
    start_noise_m: Annotated[float, Field(ge=0)] = 0.3
    laps: Annotated[int, Field(ge=1)] = 2
    max_time_s: Annotated[float, Field(gt=0)] = 20.0
    stall_timeout_s: Annotated[float, Field(gt=0)] | None = 5.0
    """A rollout that passes no gate for this long stops (counted as failed)."""
    compile: bool | None = None
    """torch.compile the evaluation env: ~10x cheaper evaluations (6 s -> 0.6 s for 50 two-lap
    rollouts). None: as the training env (``ppo.compile_env``), whose compilation it then shares
    (compiled for any number of envs) when laps and time limit are the training env's; otherwise
    it costs a compile of its own (~60 s once per machine)."""
    seed: int = 12345
    randomize: bool = False
    """Fly the evaluations with the training env's domain randomisation. Default: the nominal
    parameters and delay (``env.physics``), so an evaluation measures the task itself (the lap, the
    success rate) and robustness is measured apart, on the models and delays one names (a policy
    trained with a randomised delay is then evaluated at the nominal one, on the training env's
    delay line, so the training's compiled step serves the evaluations)."""
    kept_delays_s: list[Annotated[float, Field(ge=0, le=0.5)]] = []
    """Actuation delays (s) at which a policy must also pass 95 % from the evaluation's starts
    before it is kept as the run's best (``workers.train``'s best.pt, ``benchmarks.train_to_lap``'s
    kept policy), e.g. [0.02, 0.06], a randomised delay range's ends: the fastest policy at the
    nominal delay may be one that crashes at the range's ends (BENCHMARKS.md, "Translational lift").
    Checked only for an evaluation that passes 95 % and would replace the best (~0.7 s a delay at
    50 starts); a delay beyond the training env's delay line costs a compile of its own. Empty: the
    evaluation alone decides."""


class ImitationConfig(_Strict):
    """Imitation of the time-optimal plan beside PPO's loss (off by default: ``coef`` 0).

    Each PPO minibatch adds ``coef(steps) * mean |tanh(loc(o)) - a_plan|^2`` over the plan's states
    sampled at the control rate, the label being the plan's command ``delay_s`` later (the command
    the plan needs applied at that instant arrives that late), mapped to an action. ``coef`` falls
    linearly to 0 at ``until_env_steps``: the policy is pulled towards the plan's manoeuvres early
    (the split-S's dive before the upper gate, which PPO does not find from its own line) and
    optimises the gate-progress reward alone afterwards (demonstration-augmented policy gradient).
    """

    coef: Annotated[float, Field(ge=0)] = 0.0
    reference: str = "planned"
    """A planned reference (.npz, controllers/oc/reference.py's layout) or ``planned``: the env's
    time-optimal plan, planned once and cached (controllers.rl.plans)."""
    until_env_steps: Annotated[int, Field(ge=1)] = 20_000_000
    delay_s: Annotated[float, Field(ge=0, le=0.5)] | None = None
    """The delay the labels anticipate; None: the env's nominal actuation delay (physics.delay_s)."""


class BlockLogging(_Strict):
    """What the training loop hands to its batch logger (datasets writes it; see workers.train)."""

    blocks: Literal["every_step", "every_k", "none"] = "every_step"
    every_k: Annotated[int, Field(ge=1)] = 10


class TrainConfig(_Strict):
    """One PPO training run."""

    env: RacingConfig = Field(default_factory=training_env)
    objective: ObjectiveConfig = ObjectiveConfig()
    policy: PolicyConfig = PolicyConfig()
    ppo: PPOConfig = PPOConfig()
    eval: EvalConfig = EvalConfig()
    logging: BlockLogging = BlockLogging()
    imitation: ImitationConfig = ImitationConfig()
    total_env_steps: Annotated[int, Field(ge=1)] = 20_000_000
    wall_budget_s: Annotated[float, Field(gt=0)] | None = None
    """Stop once this much wall clock has passed (``elapsed_s``: evaluations included, across resumes),
    even short of total_env_steps; the schedules (learning rate, entropy bonus) still span
    total_env_steps. The last iteration is evaluated. None: total_env_steps alone ends the run."""
    seed: int = 0
    threads: Annotated[int, Field(ge=0)] = 0
    """torch intra-op threads (0: leave torch's default)."""

    @model_validator(mode="after")
    def _entropy_decay_begins_before_it_ends(self) -> TrainConfig:
        end = self.ppo.entropy_until_env_steps or self.total_env_steps
        if self.ppo.entropy_decay_from_env_steps >= end:
            raise ValueError(f"ppo.entropy_decay_from_env_steps ({self.ppo.entropy_decay_from_env_steps}) must be below "
                             f"where the decay ends ({end}: ppo.entropy_until_env_steps, else total_env_steps)")
        return self

    @model_validator(mode="after")
    def _correlated_noise_needs_a_gaussian(self) -> TrainConfig:
        if self.ppo.noise_correlation > 0 and self.policy.distribution != "normal_tanh_mean":
            raise ValueError("ppo.noise_correlation > 0 needs policy.distribution: normal_tanh_mean (a Gaussian whose "
                             "log-probability of a correlated sample is its marginal's)")
        return self

    def finished(self, env_steps: int, elapsed_s: float) -> bool:
        """Whether a run that has collected ``env_steps`` in ``elapsed_s`` of wall clock is done."""
        return env_steps >= self.total_env_steps or (self.wall_budget_s is not None and elapsed_s >= self.wall_budget_s)

    def evaluation_env(self) -> RacingConfig:
        """The training env flown as the evaluations fly it: noisy race starts only, eval laps and
        limit, the nominal parameters unless ``eval.randomize``."""
        nominal = {"randomize": RandomizationConfig(),  # the training's delay line: its compiled step serves
                   "physics": self.env.physics.model_copy(update={"delay_line_s": self.env.max_delay_s})}
        return self.env.model_copy(
            update={
                **({} if self.eval.randomize else nominal),
                "laps": self.eval.laps,
                "max_time_s": self.eval.max_time_s,
                "initial_state": self.env.initial_state.model_copy(
                    update={"race_start_weight": 1.0, "segment_weight": 0.0, "buffer_weight": 0.0, "reference_weight": 0.0,
                            "race_start_noise_m": self.eval.start_noise_m}
                ),
            }
        )

    def evaluation_env_at(self, delay_s: float) -> RacingConfig:
        """:meth:`evaluation_env` at a fixed actuation delay, on the training env's delay line (so its
        compiled step serves delays up to the training's largest), no delay drawn."""
        env = self.evaluation_env()
        return env.model_copy(update={"physics": env.physics.model_copy(update={"delay_s": delay_s}),
                                      "randomize": env.randomize.model_copy(update={"delay_s": None})})

    @property
    def eval_compile(self) -> bool:
        """Whether evaluations torch.compile their env (``eval.compile``, else as the training env)."""
        return self.ppo.compile_env if self.eval.compile is None else self.eval.compile

    @property
    def batch_size(self) -> int:
        return self.ppo.num_envs * self.ppo.rollout_steps

    @property
    def minibatch_size(self) -> int:
        return max(1, self.batch_size // self.ppo.minibatches)
