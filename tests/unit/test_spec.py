"""The submission spec: bad specs rejected with file, line and field; plans deterministic (no Ray)."""

from __future__ import annotations

import json

import pytest

from platform import submit
from platform.plan import Plan, make_plan, sweep_points
from platform.spec import load_spec
from sim.errors import BadInputError
from tests.conftest import REPO_ROOT

GOOD = """\
experiment: demo
track: split_s
drone: race_4s
jobs:
  - kind: train
    name: ppo
    total_steps: 100000
    seeds: [0, 1]
    config:
      ppo: {num_envs: 64, rollout_steps: 8}
    sweep:
      method: grid
      parameters:
        reward.bodyrate_coef: {values: [0.005, 0.01]}
        ppo.learning_rate: {value: 0.001}
  - kind: evaluate
    name: mc
    controllers:
      - {name: rl, policy: {from_job: ppo, select: best}}
      - {name: base, type: baseline}
    models: [nominal]
    initial_states: {count: 7, seed: 3}
    rollouts_per_task: 4
  - kind: flight
    name: session
    controller: {name: base, type: baseline}
    laps: 1
"""

# (what is changed, the text replaced, its replacement, what the message must name)
BAD = [
    ("unknown top-level key", "drone: race_4s\n", "drone: race_4s\nexperimnt: x\n", ":4: experimnt: Extra inputs"),
    ("unknown job field", "    total_steps: 100000", "    total_step: 100000", ":7: jobs.0.total_step"),
    ("wrong type", "total_steps: 100000", "total_steps: lots", ":7: jobs.0.total_steps"),
    ("negative steps", "total_steps: 100000", "total_steps: -5", "jobs.0.total_steps"),
    ("unknown job kind", "  - kind: flight", "  - kind: fly", "jobs.2"),
    ("unknown track", "track: split_s", "track: splitz", "splitz"),
    ("unknown drone", "drone: race_4s", "drone: race_9s", "race_9s"),
    ("unknown model", "models: [nominal]", "models: [nominall]", "nominall"),
    ("missing from_job", "from_job: ppo,", "from_job: ppx,", "from_job 'ppx'"),
    ("from_job of a non-training job", "from_job: ppo,", "from_job: session,", "not an earlier training job"),
    ("duplicate job names", "    name: session", "    name: mc", "used twice"),
    ("duplicate controllers", "{name: base, type: baseline}\n    models", "{name: rl, type: baseline}\n    models", "unique"),
    ("rl without policy", "{name: rl, policy: {from_job: ppo, select: best}}", "{name: rl, type: rl}", "needs policy"),
    ("unknown controller type", "{name: base, type: baseline}\n    models", "{name: base, type: warp_drive}\n    models",
     "unknown controller type 'warp_drive'; known: baseline"),
    ("bad controller param", "{name: base, type: baseline}\n    models",
     "{name: base, type: baseline, params: {max_speed_mps: -1}}\n    models",
     "spec.yaml:20: jobs.1.controllers.1.params.max_speed_mps: Input should be greater than 0"),
    ("unknown controller param", "{name: base, type: baseline}\n    models",
     "{name: base, type: baseline, params: {max_sped_mps: 3}}\n    models",
     "jobs.1.controllers.1.params.max_sped_mps: Extra inputs are not permitted"),
    ("bad connection port", "    laps: 1\n", "    laps: 1\n    drone: {driver: mavlink, connection: 'udpin:0.0.0.0:99999'}\n",
     "spec.yaml:28: jobs.2.drone.connection: connection 'udpin:0.0.0.0:99999': port '99999'"),
    ("bad connection scheme", "    laps: 1\n", "    laps: 1\n    drone: {driver: mavlink, connection: 'udp-in:1.2.3.4:14540'}\n",
     "jobs.2.drone.connection: connection 'udp-in:1.2.3.4:14540': expected one of udpin:HOST:PORT"),
    ("bad baud rate", "    laps: 1\n", "    laps: 1\n    drone: {driver: mavlink, connection: '/dev/ttyACM0:12345'}\n",
     "baud rate '12345' is not one of"),
    ("mavlink without connection", "    laps: 1\n", "    laps: 1\n    drone: {driver: mavlink}\n",
     "spec.yaml:28: jobs.2.drone: the mavlink driver needs connection"),
    ("unknown fault", "    laps: 1\n", "    laps: 1\n    drone: {virtual: {faults: [{kind: gremlin}]}}\n",
     "jobs.2.drone.virtual.faults.0.kind"),
    ("unknown failsafe response", "    laps: 1\n", "    laps: 1\n    safety: {responses: {geofence: panic}}\n",
     "jobs.2.safety.responses.geofence"),
    ("landing voltage above the minimum", "    laps: 1\n", "    laps: 1\n    safety: {min_battery_v: 13, land_battery_v: 14}\n",
     "jobs.2.safety: land_battery_v 14.0 is above min_battery_v 13.0"),
    ("bad select", "select: best", "select: median", "jobs.1.controllers.0.policy.select"),
    ("distribution in a grid", "{values: [0.005, 0.01]}", "{distribution: uniform, low: 0.0, high: 0.1}",
     "grid sweep takes value or values"),
    ("two sources of a parameter", "{value: 0.001}", "{value: 0.001, values: [0.1]}", "exactly one of value"),
    ("bad distribution bounds", "{values: [0.005, 0.01]}", "{distribution: uniform, low: 1.0, high: 0.1}",
     "must be below high"),
    ("sweep key that is no training field", "ppo.learning_rate:", "ppo.lerning_rate:", "lerning_rate"),
    ("sweep value of the wrong type", "{values: [0.005, 0.01]}", "{values: [fast, slow]}", "bodyrate_coef"),
    ("unknown nested config key", "ppo: {num_envs: 64, rollout_steps: 8}", "ppo: {num_env: 64}", "num_env"),
    ("bad YAML", "seeds: [0, 1]", "seeds: [0, 1", "YAML syntax error"),
    ("bad job name", "    name: ppo\n", "    name: 'p p o'\n", "jobs.0.name"),
    ("no jobs", "jobs:\n  - kind: train", "jobz: []\njobs_old:\n  - kind: train", "jobs"),
    ("negative delay", "rollouts_per_task: 4", "rollouts_per_task: 4\n    delay_s: -0.1", "delay_s"),
    ("zero initial states", "{count: 7, seed: 3}", "{count: 0, seed: 3}", "initial_states.count"),
]


def write(tmp_path, text: str):
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    return path


def test_the_good_spec_plans_deterministically(tmp_path):
    spec, _ = load_spec(write(tmp_path, GOOD))
    a, b = make_plan(spec, "demo-1"), make_plan(spec, "demo-1")
    assert a.to_json() == b.to_json()
    assert [t.trial_id for t in a.trials] == ["ppo-000", "ppo-001", "ppo-002", "ppo-003"]  # 2 values x 2 seeds
    assert a.trials[2].parameters == {"reward.bodyrate_coef": 0.01, "ppo.learning_rate": 0.001}
    assert a.trials[2].config["env"]["reward"]["bodyrate_coef"] == 0.01  # env keys without "env."
    assert a.trials[1].seed == 1 and a.trials[0].config["env"]["track"] == "split_s"
    assert [(t.task_id, t.first_start, t.count) for t in a.tasks_of("mc")][:2] == [("mc-rl-nominal-000", 0, 4),
                                                                                   ("mc-rl-nominal-001", 4, 3)]
    assert len(a.evaluations) == 4 and len(a.flights) == 1
    assert Plan.from_json(a.to_json()).to_json() == a.to_json()


def test_random_sweeps_are_seeded():
    from platform.spec import Sweep

    sweep = Sweep.model_validate({"method": "random", "num_samples": 5, "seed": 3, "parameters": {
        "ppo.learning_rate": {"distribution": "log_uniform", "low": 1e-4, "high": 1e-2},
        "ppo.epochs": {"distribution": "int_uniform", "low": 1, "high": 3},
        "ppo.gamma": {"values": [0.99, 0.995]}}})
    first, again = sweep_points(sweep), sweep_points(sweep)
    assert first == again and len(first) == 5
    assert all(1e-4 <= p["ppo.learning_rate"] <= 1e-2 and p["ppo.epochs"] in (1, 2, 3) for p in first)
    other = sweep_points(sweep.model_copy(update={"seed": 4}))
    assert other != first


@pytest.mark.parametrize(("what", "old", "new", "expected"), BAD, ids=[b[0] for b in BAD])
def test_bad_specs_exit_2_naming_the_problem(tmp_path, capsys, what, old, new, expected):
    assert old in GOOD, what
    path = write(tmp_path, GOOD.replace(old, new, 1))
    storage = tmp_path / "storage"
    code = submit.main([str(path), "--storage", str(storage)])
    out = capsys.readouterr().out
    assert code == 2, out
    assert expected in out.replace("\n", " ") or expected in out, out
    assert str(path) in out.replace("\n", "") or "--set" in out or "jobs" in out
    assert not storage.exists()  # nothing written


def test_dry_run_prints_the_plan_and_writes_nothing(tmp_path, capsys):
    storage = tmp_path / "storage"
    assert submit.main([str(write(tmp_path, GOOD)), "--dry-run", "--storage", str(storage)]) == 0
    out = capsys.readouterr().out
    assert "4 trials" in out and "14 rollouts in 4 tasks" in out and "arena: 1" in out
    assert "ppo-003: seed 1, reward.bodyrate_coef=0.01" in out
    assert not storage.exists()


def test_set_overrides_fields_and_jobs(tmp_path, capsys):
    path = write(tmp_path, GOOD)
    assert submit.main([str(path), "--dry-run", "--set", "jobs.ppo.seeds=[5]", "--set", "track=marv_like"]) == 0
    out = capsys.readouterr().out
    assert "2 trials" in out
    assert submit.main([str(path), "--dry-run", "--set", "jobs.nope.seeds=[5]"]) == 2
    assert "no job named 'nope'" in capsys.readouterr().out
    # a wall-clock budget per trial (TrainConfig.wall_budget_s) is in the plan beside the env steps
    seeds = REPO_ROOT / "examples" / "ppo_seeds.yaml"
    assert submit.main([str(seeds), "--dry-run", "--set", "jobs.ppo.config.wall_budget_s=60"]) == 0
    assert "5 trials, 750,000,000 env steps (each trial at most 60 s)" in capsys.readouterr().out
    assert submit.main([str(seeds), "--dry-run", "--set", "jobs.ppo.config.wall_budget_s=-1"]) == 2
    assert "wall_budget_s" in capsys.readouterr().out


def test_examples_are_valid_specs(monkeypatch):
    monkeypatch.chdir(REPO_ROOT)
    for path in sorted((REPO_ROOT / "examples").glob("*.yaml")):
        spec, _ = load_spec(path)
        try:
            plan = make_plan(spec, "x")
        except BadInputError as exc:  # evaluate.yaml flies the benchmark's policy, absent until it has run
            assert "split_s_race_4s.pt does not exist" in str(exc) and path.name == "evaluate.yaml"
            continue
        json.loads(plan.to_json())


def test_resume_refuses_another_spec(tmp_path, capsys):
    from platform.plan import save_plan
    from platform.runner import experiment_dir

    spec, _ = load_spec(write(tmp_path, GOOD))
    save_plan(make_plan(spec, "demo-old"), experiment_dir(tmp_path / "s", "demo-old"))
    changed = write(tmp_path, GOOD.replace("seeds: [0, 1]", "seeds: [0]"))
    assert submit.main([str(changed), "--resume", "demo-old", "--storage", str(tmp_path / "s"), "--dry-run"]) == 2
    assert "differs" in capsys.readouterr().out
    with pytest.raises(BadInputError):
        from platform.plan import load_plan

        load_plan(experiment_dir(tmp_path / "s", "nope"))


def test_line_numbers_follow_the_job(tmp_path):
    text = GOOD.replace("    laps: 1\n", "    laps: 0\n")
    with pytest.raises(BadInputError) as err:
        load_spec(write(tmp_path, text))
    line = text.splitlines().index("    laps: 0") + 1
    assert f"spec.yaml:{line}: jobs.2.laps" in str(err.value)


@pytest.mark.parametrize("storage", ["ftp://host/runs", "s3://"])
def test_an_unusable_storage_root_exits_2_before_anything_runs(tmp_path, capsys, storage):
    code = submit.main([str(write(tmp_path, GOOD)), "--storage", storage])
    out = capsys.readouterr().out
    assert code == 2 and "--storage" in out and storage in out, out
