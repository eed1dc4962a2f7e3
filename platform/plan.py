"""Planning a spec: every trial, evaluation task and flight, generated deterministically up front.

    plan = make_plan(spec, experiment_id)

A plan is plain data (JSON in ``<root>/experiments/<id>/plan.json``): training trials with their
full resolved configs, evaluation tasks (controller x model x delay x a chunk of initial states)
and flights, in the spec's job order (a DAG whose edges are the ``from_job`` references; jobs
run in order, each after the jobs it depends on). A resume reloads the stored plan, so the trial
list cannot change between runs.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pydantic

from controllers.rl.config import TrainConfig
from datasets.storage import check_id
from platform.spec import EvaluateJob, FlightJob, Parameter, Spec, Sweep, TrainJob
from sim.config import RacingConfig
from sim.config_io import line_of
from sim.errors import BadInputError

PLAN_FORMAT = "racing-plan/1"
TRAIN_FIELDS = set(TrainConfig.model_fields)
MAX_TASKS = 10_000
"""The most trials + evaluation tasks + flights one spec may plan (``--max-tasks`` raises it)."""
MAX_ROLLOUTS_PER_TASK = 10_000
"""The most rollouts one evaluation task flies at once (one batched env of that many drones)."""


@dataclass
class TrialPlan:
    trial_id: str  # short and deterministic: <job>-<index>
    job: str
    seed: int
    parameters: dict[str, Any]  # the swept values of this trial
    config: dict[str, Any]  # the full TrainConfig (validated)


@dataclass
class EvalTaskPlan:
    task_id: str  # also the run id of its rollouts
    job: str
    controller: dict[str, Any]  # ControllerSpec as data
    model: str
    delay_s: float
    env: dict[str, Any]  # the full RacingConfig of the rollouts
    start_seed: int
    first_start: int  # index of the first initial state of this chunk
    count: int
    log_telemetry: bool = True


@dataclass
class FlightPlan:
    task_id: str
    job: str
    controller: dict[str, Any]
    env: dict[str, Any]
    rate_hz: float
    max_speed_mps: float
    max_time_s: float
    seed: int
    drone: dict[str, Any] = field(default_factory=lambda: {"driver": "virtual"})
    safety: dict[str, Any] = field(default_factory=dict)
    live: dict[str, Any] = field(default_factory=dict)
    compile: bool = False
    realtime_priority: int = 0  # plans written before it existed flew on the normal scheduler
    link_delay_s: float = FlightJob.model_fields["link_delay_s"].default
    cpu_latency_us: int | None = None  # plans written before it existed flew without a wake-up latency bound


@dataclass
class Plan:
    experiment_id: str
    spec: dict[str, Any]
    trials: list[TrialPlan] = field(default_factory=list)
    evaluations: list[EvalTaskPlan] = field(default_factory=list)
    flights: list[FlightPlan] = field(default_factory=list)
    format: str = PLAN_FORMAT
    code_version: dict[str, Any] = field(default_factory=dict)
    """The code that runs it (datasets.provenance.CodeVersion as data), captured by the driver: workers
    run without ``.git``, so every task is handed this."""

    def trials_of(self, job: str) -> list[TrialPlan]:
        return [t for t in self.trials if t.job == job]

    def tasks_of(self, job: str) -> list[EvalTaskPlan]:
        return [t for t in self.evaluations if t.job == job]

    def flights_of(self, job: str) -> list[FlightPlan]:
        return [f for f in self.flights if f.job == job]

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=False)

    @classmethod
    def from_json(cls, text: str | bytes) -> Plan:
        """A plan from its JSON; BadInputError if the text is not a whole plan (its ids checked too)."""
        try:
            data = json.loads(text)
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
            raise BadInputError(f"not JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != PLAN_FORMAT:
            raise BadInputError(f"not a {PLAN_FORMAT} file")
        try:
            plan = cls(
                experiment_id=data["experiment_id"], spec=data["spec"],
                trials=[TrialPlan(**t) for t in data["trials"]],
                evaluations=[EvalTaskPlan(**t) for t in data["evaluations"]],
                flights=[FlightPlan(**f) for f in data["flights"]],
                code_version=data.get("code_version") or {},  # plans written before it was recorded: unknown
            )
        except (KeyError, TypeError) as exc:
            raise BadInputError(f"an incomplete {PLAN_FORMAT} file ({type(exc).__name__}: {exc})") from None
        check_id(plan.experiment_id, "experiment_id")
        for item in (*plan.trials, *plan.evaluations, *plan.flights):
            check_id(getattr(item, "trial_id", None) or getattr(item, "task_id", None), "task id")
        return plan


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for part in parents:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[leaf] = value


def config_path(key: str) -> str:
    """A sweep key as a path into TrainConfig: env fields may be named without ``env.``."""
    return key if key.split(".")[0] in TRAIN_FIELDS else f"env.{key}"


def _draw(param: Parameter, rng: np.random.Generator) -> Any:
    if param.value is not None:
        return param.value
    if param.values is not None:
        return param.values[int(rng.integers(len(param.values)))]
    d = param.distribution
    assert d is not None
    if d.kind == "uniform":
        return float(rng.uniform(d.low, d.high))
    if d.kind == "log_uniform":
        return float(math.exp(rng.uniform(math.log(d.low), math.log(d.high))))
    if d.kind == "int_uniform":
        return int(rng.integers(int(d.low), int(d.high) + 1))
    return float(rng.normal(d.mean, d.std))


def sweep_points(sweep: Sweep | None, *, where: str = "sweep") -> list[dict[str, Any]]:
    """The parameter sets of a sweep, in a deterministic order (grid: cartesian product)."""
    if sweep is None or not sweep.parameters:
        return [{}] * (sweep.num_samples if sweep else 1)
    if sweep.method == "grid":
        for key, p in sweep.parameters.items():
            if p.distribution is not None:
                raise BadInputError("a grid sweep takes value or values, not a distribution (use method: random)",
                                    where=f"{where}.parameters.{key}")
        axes = [(key, _plain(p.values if p.values is not None else [p.value])) for key, p in sweep.parameters.items()]
        grid = [dict(zip([k for k, _ in axes], combo, strict=True)) for combo in itertools.product(*[v for _, v in axes])]
        return grid * sweep.num_samples
    rng = np.random.default_rng(sweep.seed)
    return [{key: _plain(_draw(p, rng)) for key, p in sweep.parameters.items()} for _ in range(sweep.num_samples)]


def _plain(value: Any) -> Any:
    """Plain JSON data (the YAML loader's line-numbered lists and dicts are subclasses)."""
    return json.loads(json.dumps(value))


def _train_config(spec: Spec, job: TrainJob, point: dict[str, Any], seed: int, where: str) -> TrainConfig:
    tree: dict[str, Any] = json.loads(json.dumps(job.config))  # a plain deep copy
    env = tree.setdefault("env", {})
    env.setdefault("track", spec.track)
    env.setdefault("drone", spec.drone)
    if job.total_steps is not None:
        tree["total_env_steps"] = job.total_steps
    tree["seed"] = seed
    for key, value in point.items():
        _set_path(tree, config_path(key), value)
    return _validated(TrainConfig, _merge(TrainConfig().model_dump(mode="json"), tree), "the training config", where)


def _validated(model: type[pydantic.BaseModel], tree: dict[str, Any], what: str, where: str) -> Any:
    try:
        return model.model_validate(tree)
    except pydantic.ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors(include_url=False))
        raise BadInputError(f"{what} is invalid: {problems}", where=where) from None


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def _env_config(spec: Spec, job: EvaluateJob | FlightJob, **fields: Any) -> RacingConfig:
    tree = json.loads(json.dumps(getattr(job, "env", {}) or {}))
    tree.update({"track": spec.track, "drone": spec.drone, **fields})
    return _validated(RacingConfig, tree, "the environment", f"job {job.name}: env")


def planned_size(spec: Spec, job: TrainJob | EvaluateJob | FlightJob) -> tuple[int, str]:
    """How many trials, tasks or flights a job expands to, and which fields make that many,
    counted without expanding anything."""
    if isinstance(job, TrainJob):
        sweep = job.sweep
        samples = sweep.num_samples if sweep else 1
        if sweep is not None and sweep.parameters and sweep.method == "grid":
            sizes = [len(p.values) if p.values is not None else 1 for p in sweep.parameters.values()]
            points = math.prod(sizes) * samples
            how = f"sweep grid {' x '.join(map(str, sizes))} x num_samples {samples} x {len(job.seeds)} seeds"
        else:
            points = samples
            how = f"sweep.num_samples {samples} x {len(job.seeds)} seeds"
        return points * len(job.seeds), f"{how} = {points * len(job.seeds):,} trials"
    if isinstance(job, EvaluateJob):
        chunks = -(-job.initial_states.count // job.rollouts_per_task)
        n = len(job.controllers) * len(job.models) * len(job.delays_s) * chunks
        return n, (f"{len(job.controllers)} controllers x {len(job.models)} models x {len(job.delays_s)} delays x "
                   f"{chunks:,} chunks (initial_states.count {job.initial_states.count:,} / rollouts_per_task "
                   f"{job.rollouts_per_task}) = {n:,} tasks")
    return 1, "1 flight"


def check_size(spec: Spec, max_tasks: int = MAX_TASKS, *, data: Any = None, source: str = "spec") -> int:
    """Refuse a spec that plans more than ``max_tasks`` trials + tasks + flights, or an evaluation
    task of more than MAX_ROLLOUTS_PER_TASK rollouts, before anything is expanded; returns the total."""
    total = 0
    for number, job in enumerate(spec.jobs):
        line = line_of(data, ("jobs", number)) if data is not None else None
        at = f"{source}:{line}: jobs.{number} ({job.name})" if line else f"{source}: jobs.{number} ({job.name})"
        if isinstance(job, EvaluateJob):
            per_task = min(job.rollouts_per_task, job.initial_states.count)
            if per_task > MAX_ROLLOUTS_PER_TASK:
                raise BadInputError(f"rollouts_per_task: {per_task:,} rollouts in one task is above the bound of "
                                    f"{MAX_ROLLOUTS_PER_TASK:,} (one batched env per task); lower rollouts_per_task",
                                    where=at)
        n, how = planned_size(spec, job)
        total += n
        if total > max_tasks:
            raise BadInputError(f"the spec plans too much work: {how}, {total:,} in all, above the bound of "
                                f"{max_tasks:,} trials + tasks + flights; shrink it, or pass --max-tasks N to raise "
                                "the bound", where=at)
    return total


def make_plan(spec: Spec, experiment_id: str, *, data: Any = None, source: str = "spec",
              max_tasks: int = MAX_TASKS) -> Plan:
    """Every trial, task and flight of ``spec``; errors name ``source`` and, given the parsed
    ``data``, the line of the job. A spec that expands to more than ``max_tasks`` trials + tasks
    + flights is refused before anything is expanded."""
    check_size(spec, max_tasks, data=data, source=source)
    plan = Plan(experiment_id=experiment_id, spec=spec.model_dump(mode="json"))
    for number, job in enumerate(spec.jobs):
        line = line_of(data, ("jobs", number, "sweep")) if data is not None else None
        at = f"{source}:{line}" if line else source
        if isinstance(job, TrainJob):
            points = sweep_points(job.sweep, where=f"{at}: jobs.{number}.sweep")
            index = 0
            for point in points:
                for seed in job.seeds:
                    where = f"{at}: jobs.{number} ({job.name})" + (f" with sweep parameters {point}" if point else "")
                    config = _train_config(spec, job, point, seed, where)
                    plan.trials.append(TrialPlan(f"{job.name}-{index:03d}", job.name, seed, point,
                                                 config.model_dump(mode="json")))
                    index += 1
        elif isinstance(job, EvaluateJob):
            _check_checkpoints(job.controllers, at, number)
            states = job.initial_states
            for controller, model, delay in itertools.product(job.controllers, job.models, job.delays_s):
                env = _env_config(spec, job, model=model, laps=job.laps, max_time_s=job.max_time_s,
                                  physics={**job.env.get("physics", {}), "delay_s": delay},
                                  initial_state={**job.env.get("initial_state", {}), "race_start_noise_m": states.noise_m})
                for chunk, first in enumerate(range(0, states.count, job.rollouts_per_task)):
                    count = min(job.rollouts_per_task, states.count - first)
                    delay_tag = f"-d{round(delay * 1000):03d}" if len(job.delays_s) > 1 else ""
                    plan.evaluations.append(EvalTaskPlan(
                        task_id=f"{job.name}-{controller.name}-{model}{delay_tag}-{chunk:03d}", job=job.name,
                        controller=controller.plan_entry(), model=model, delay_s=delay,
                        env=env.model_dump(mode="json"), start_seed=states.seed, first_start=first, count=count,
                        log_telemetry=job.log_telemetry))
        elif isinstance(job, FlightJob):
            _check_checkpoints([job.controller], at, number)
            rate_line = line_of(data, ("jobs", number, "rate_hz")) if data is not None else None
            _check_policy_rate(job, f"{source}:{rate_line}" if rate_line else source, number)
            env = _env_config(spec, job, laps=job.laps, max_time_s=job.safety.max_time_s,
                              physics={"control_hz": job.rate_hz})
            plan.flights.append(FlightPlan(f"{job.name}-000", job.name, job.controller.plan_entry(),
                                           env.model_dump(mode="json"), job.rate_hz, job.safety.max_speed_mps,
                                           job.safety.max_time_s, job.seed, job.drone.model_dump(mode="json"),
                                           job.safety.model_dump(mode="json"), job.live.model_dump(mode="json"),
                                           job.compile, realtime_priority=job.realtime_priority,
                                           link_delay_s=job.link_delay_s, cpu_latency_us=job.cpu_latency_us))
    return plan


def _check_checkpoints(controllers: list, at: str, number: int) -> None:
    """A checkpoint a controller names must exist and load as a policy (weights_only), at plan time:
    before Ray starts and before a plan is written."""
    for controller in controllers:
        ref = controller.policy
        if ref is None or ref.checkpoint is None:
            continue
        if not Path(ref.checkpoint).is_file():
            raise BadInputError(f"controller {controller.name!r}: checkpoint file {ref.checkpoint} does not exist",
                                where=f"{at}: jobs.{number}")
        from controllers.rl.checkpoint import load_policy

        try:
            load_policy(ref.checkpoint)
        except Exception as exc:  # noqa: BLE001 - whatever is wrong with the file, it is bad input
            reason = str(exc) if isinstance(exc, BadInputError) else f"{type(exc).__name__}: {exc}"
            raise BadInputError(f"controller {controller.name!r}: checkpoint {ref.checkpoint} is not a usable "
                                f"policy: {reason}", where=f"{at}: jobs.{number}") from None


def _check_policy_rate(job: FlightJob, at: str, number: int) -> None:
    """A flight's policy runs at the rate it was trained at, every k-th cycle of the job's loop
    (workers.flight.rates): a rate_hz that is not a whole multiple of it is refused at plan time."""
    ref = job.controller.policy
    if ref is None or ref.checkpoint is None:
        return
    from controllers.rl.checkpoint import load_policy
    from workers.flight.rates import controller_every

    trained_hz = load_policy(ref.checkpoint)[1].env.physics.control_hz
    try:
        controller_every(job.rate_hz, trained_hz)
    except BadInputError as exc:
        raise BadInputError(f"controller {job.controller.name!r}: {exc}", where=f"{at}: jobs.{number}.rate_hz") from None


def save_plan(plan: Plan, directory: Path) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "plan.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(plan.to_json())
    tmp.replace(path)
    return path


def load_plan(directory: Path) -> Plan:
    path = directory / "plan.json"
    if not path.is_file():
        raise BadInputError(f"no plan at {path}: is the experiment id right?", where=str(path))
    try:
        return Plan.from_json(path.read_bytes())
    except BadInputError as exc:
        raise BadInputError(f"the plan is damaged: {exc}. It cannot be resumed: restore the file, or submit the spec "
                            f"again as a new experiment (the finished work of this one stays in the index)",
                            where=str(path)) from None


def describe(plan: Plan, spec: Spec) -> list[tuple[str, str, str, str]]:
    """Rows (job, kind, work, resources) of the dry-run table."""
    rows = []
    for job in spec.jobs:
        if isinstance(job, TrainJob):
            trials = plan.trials_of(job.name)
            steps = sum(t.config["total_env_steps"] for t in trials)
            budgets = sorted({t.config["wall_budget_s"] for t in trials if t.config.get("wall_budget_s")})
            within = f" (each trial at most {', '.join(f'{b:g}' for b in budgets)} s)" if budgets else ""
            rows.append((job.name, "train", f"{len(trials)} trials, {steps:,} env steps{within}",
                         f"{job.resources.cpus:g} CPU per trial"))
        elif isinstance(job, EvaluateJob):
            tasks = plan.tasks_of(job.name)
            rows.append((job.name, "evaluate", f"{sum(t.count for t in tasks)} rollouts in {len(tasks)} tasks",
                         "1 CPU per task"))
        else:
            rows.append((job.name, "flight", f"{job.laps} laps at {job.rate_hz:g} Hz ({job.drone.driver})",
                         "arena: 1"))
    return rows
