"""Hardening (issue 15): nothing written outside the storage root, no silent corruption or success,
bounded planning, exit 2 with a message instead of tracebacks, escaped output, read-only SQL.

One test (or a few) per class of problem; all unit tier, no Ray.
"""

from __future__ import annotations

import json
import os
import shutil
import types
from pathlib import Path

import pytest

from platform import index as index_cli
from platform import query as query_cli
from platform import replay as replay_cli
from platform import report as report_cli
from platform import status as status_cli
from platform import submit
from platform.plan import Plan, make_plan, save_plan
from platform.runner import experiment_dir
from platform.spec import load_spec
from sim.errors import BadInputError

EVAL = """\
experiment: hard
jobs:
  - kind: evaluate
    name: mc
    controllers:
      - {name: base, type: baseline}
    initial_states: {count: 4, seed: 0}
    rollouts_per_task: 2
"""

TRAIN = """\
experiment: hardt
jobs:
  - kind: train
    name: ppo
    total_steps: 1000
    seeds: [0, 1]
    config:
      ppo: {num_envs: 8, rollout_steps: 4}
"""


def write(tmp_path: Path, text: str, name: str = "spec.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def planned(tmp_path: Path, root: Path, experiment_id: str = "hard-1", text: str = EVAL) -> Path:
    spec_path = write(tmp_path, text)
    spec, _ = load_spec(spec_path)
    save_plan(make_plan(spec, experiment_id), experiment_dir(root, experiment_id))
    return spec_path


def files_under(path: Path) -> set[str]:
    return {p.relative_to(path).as_posix() for p in path.rglob("*")} if path.exists() else set()


# -- nothing written outside the storage root ---------------------------------------------------------


@pytest.mark.parametrize("resume", ["../../x", "/etc", "", "a/b", ".hidden"])
def test_resume_ids_are_checked_and_never_leave_the_root(tmp_path, capsys, resume):
    root = tmp_path / "a" / "s"
    spec_path = write(tmp_path, EVAL)
    outside = tmp_path / "x"  # what ../../x names from <root>/experiments
    spec, _ = load_spec(spec_path)
    save_plan(make_plan(spec, "x"), outside)
    before = files_under(tmp_path)
    code = submit.main([str(spec_path), "--storage", str(root), "--resume", resume, "--dry-run"])
    out = capsys.readouterr().out
    assert code == 2 and "--resume" in out and "is not an id" in out, out
    assert files_under(tmp_path) == before


def test_index_compact_of_a_path_outside_the_root_is_refused(tmp_path, capsys):
    root = tmp_path / "a" / "s"
    (root / "logs").mkdir(parents=True)
    (tmp_path / "elsewhere" / "x").mkdir(parents=True)  # logs/../../../elsewhere/x exists
    before = files_under(tmp_path)
    assert index_cli.main(["--storage", str(root), "--compact", "../../../elsewhere/x"]) == 2
    assert "is not an id" in capsys.readouterr().err
    assert files_under(tmp_path) == before


@pytest.mark.parametrize("experiment", ["/etc", "../x"])
def test_status_and_report_refuse_paths_as_ids(tmp_path, capsys, experiment):
    root = tmp_path / "s"
    root.mkdir()
    assert status_cli.main([experiment, "--storage", str(root)]) == 2
    assert report_cli.main([experiment, "--storage", str(root), "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().out.count("is not an id") == 2


def test_ids_read_from_a_plan_file_are_checked(tmp_path):
    spec, _ = load_spec(write(tmp_path, EVAL))
    data = json.loads(make_plan(spec, "hard-1").to_json())
    data["evaluations"][0]["task_id"] = "../../../escape"
    with pytest.raises(BadInputError, match="task id '../../../escape' is not an id"):
        Plan.from_json(json.dumps(data))


def test_replay_never_follows_an_indexed_path_outside_the_root(tmp_path):
    from datasets.storage import Storage
    from platform.storage import log_file

    store = Storage.open(tmp_path / "s")
    (store.local / "logs").mkdir(parents=True)
    secret = tmp_path / "secret.mcap"
    secret.write_bytes(b"not yours")
    path = log_file(store, "exp-a", "run", str(secret))
    assert path == store.local / "logs/exp-a/run/secret.mcap"  # the same name under the root, not the file outside
    with pytest.raises(BadInputError, match="lies outside the storage root"):
        log_file(store, "exp-a", "run", f"{store.local}/logs/../../secret.mcap")
    with pytest.raises(BadInputError, match="is not an id"):
        log_file(store, "../..", "run", str(secret))


# -- no silent corruption, no silent success -----------------------------------------------------------


def test_a_second_driver_of_one_experiment_exits_2_naming_the_holder(tmp_path, capsys):
    from platform.runner import ExperimentLockedError, experiment_lock

    root = tmp_path / "s"
    spec_path = planned(tmp_path, root)
    with experiment_lock(root, "hard-1"):
        with pytest.raises(ExperimentLockedError, match=f"PID {os.getpid()}"), experiment_lock(root, "hard-1"):
            pass
        assert submit.main([str(spec_path), "--storage", str(root), "--resume", "hard-1"]) == 2  # before Ray starts
        assert f"another driver (PID {os.getpid()})" in capsys.readouterr().out
    with experiment_lock(root, "hard-1"):  # released when its holder is done
        pass


def test_rollout_files_appear_under_their_name_only_when_closed(tmp_path):
    from datasets.indexer import index
    from datasets.sim_source import RolloutLogger
    from datasets.writer import RolloutInfo, rollout_path
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from tests.logged import TINY_TRACK

    env = RacingEnv(RacingConfig(track=str(TINY_TRACK)), num_envs=2)
    env.reset()
    infos = [RolloutInfo("exp-t", "run", f"r{i}", track="tiny") for i in range(2)]
    paths = [rollout_path(tmp_path, "exp-t", "run", info.rollout_id) for info in infos]
    logger = RolloutLogger(paths, infos, env.track.spec, control_dt_s=env.control_dt_s)
    logger.log_reset(env.state, env.params)
    run_dir = tmp_path / "logs/exp-t/run"
    assert not list(run_dir.glob("*.mcap")) and len(list(run_dir.glob(".*.part"))) == 2
    assert index(tmp_path).rollouts == 0  # a file being written is never indexed
    logger.close()
    assert sorted(p.name for p in run_dir.iterdir()) == ["r0.mcap", "r1.mcap"]
    shutil.copy(run_dir / "r0.mcap", run_dir / ".r0.mcap")  # a dot name (a download in progress, ...) is no rollout
    assert index(tmp_path).rollouts == 2


def _fake_tune(results_of):
    """A ``ray.tune`` whose Tuner.fit returns ``results_of(payloads)`` (no Ray started)."""
    class Tuner:
        def __init__(self, trainable, param_space, **_):
            self.payloads = param_space["trial"]

        def fit(self):
            return results_of(self.payloads)

    return types.SimpleNamespace(Tuner=Tuner, with_resources=lambda f, r: f, grid_search=list, Callback=object,
                                 TuneConfig=lambda **k: k, RunConfig=lambda **k: k, FailureConfig=lambda **k: k)


def test_a_training_job_whose_trials_all_failed_is_a_failure(tmp_path, monkeypatch):
    from platform import runner

    spec, _ = load_spec(write(tmp_path, TRAIN))
    plan = make_plan(spec, "hardt-1")
    def errored(payloads):
        return [types.SimpleNamespace(error=RuntimeError("boom\nValueError: the env diverged"),
                                                          metrics={}, config={"trial": p}) for p in payloads]
    import ray

    monkeypatch.setattr(ray, "tune", _fake_tune(errored), raising=False)
    monkeypatch.setattr(runner, "_progress_callback", lambda: None)
    settings = runner.RunSettings(root=tmp_path / "s")
    with pytest.raises(runner.JobFailedError, match=r"2 of 2 trial\(s\) did not finish: ppo-000 \(ValueError: the env"):
        runner.run_plan(plan, spec, settings, runner.Progress())
    grid = [types.SimpleNamespace(error=None, metrics={"trial": "a", "x": 1.0}, config={}),
            types.SimpleNamespace(error=FileNotFoundError("Could not fetch metrics for d: both result.json and "
                                                          "progress.csv were not found"), metrics={}, config={"trial": {"trial_id": "d"}}),
            types.SimpleNamespace(error=RuntimeError("ValueError: the env diverged"), metrics={}, config={"trial": {"trial_id": "e"}})]
    results, failures, unrun = runner.trial_outcomes(
        ["a", "b", "c", "d", "e"], grid, lambda t: {"trial_id": t} if t == "c" else None, lambda t: f"ckpt/{t}")
    assert results["a"]["stopped"] and results["c"] == {"trial_id": "c"} and set(failures) == {"b", "d", "e"} and not unrun
    # the time budget ran out: trials that never reported are not failures, a trial that raised still is
    results, failures, unrun = runner.trial_outcomes(
        ["a", "b", "c", "d", "e"], grid, lambda t: {"trial_id": t} if t == "c" else None, lambda t: f"ckpt/{t}",
        budget_spent=True)
    assert set(results) == {"a", "c"} and set(failures) == {"e"} and unrun == ["b", "d"]


def test_submit_exits_1_and_never_says_done_when_a_job_failed(tmp_path, capsys, monkeypatch):
    from platform import runner

    monkeypatch.setattr(submit, "start_ray", lambda settings: {"CPU": 1})
    monkeypatch.setattr(submit, "check_storage", lambda store, address: None)

    def fail(*args):
        raise runner.JobFailedError("training job 'ppo': 2 of 2 trial(s) did not finish")

    monkeypatch.setattr(submit, "_run_with_progress", fail)
    code = submit.main([str(write(tmp_path, EVAL)), "--storage", str(tmp_path / "s")])
    out = capsys.readouterr().out
    assert code == 1 and "did not finish" in out and " done in " not in out


@pytest.fixture()
def reindexable(logged_storage, tmp_path):
    from datasets.indexer import index

    root = tmp_path / "s"
    shutil.copytree(logged_storage[0] / "logs", root / "logs")
    index(root)
    return root


def _counts(root):
    from datasets.catalog import connect, run_query

    return run_query(connect(root), "SELECT (SELECT count(*) FROM rollouts) AS rollouts, (SELECT count(*) FROM telemetry)"
                                    " AS telemetry, (SELECT sum(n_telemetry_rows) FROM rollouts) AS claimed, "
                                    "(SELECT count(*) FROM laps) AS laps").to_pylist()[0]


def test_lost_or_damaged_index_files_are_found_and_rebuilt_from_the_logs(reindexable, capsys):
    from datasets.compaction import compact, manifest_path
    from datasets.indexer import index

    root = reindexable
    good = _counts(root)
    assert good["telemetry"] == good["claimed"] > 0
    partition = root / "index/telemetry/experiment_id=exp-a"
    (partition / "run-drop.parquet").unlink()  # a lost fragment: its rollouts still claim rows
    (root / "index/laps/experiment_id=exp-a/run-baseline.parquet").write_bytes(b"PAR1 garbage")  # a damaged one
    assert index_cli.main(["--storage", str(root)]) == 0
    out = capsys.readouterr().out
    assert "run exp-a/drop: run-drop.parquet of telemetry is missing" in out and "run exp-a/baseline: unreadable" in out
    assert "2 damaged or missing index file(s) rebuilt" in out
    assert _counts(root) == good
    compact(root, "exp-a")
    manifest_path(root / "index", "exp-a").write_text("{not json")
    report = index(root)
    assert any("compaction manifest is damaged" in line for line in report.repaired)
    assert _counts(root) == good  # every row once
    manifest_path(root / "index", "exp-a").write_text("{not json")
    index(root, rebuild=True)
    assert _counts(root) == good
    assert index(root).repaired == []


def test_a_bad_checkpoint_is_refused_at_plan_time(tmp_path):
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"\x80\x04not a torch file")
    text = EVAL.replace("{name: base, type: baseline}", f"{{name: rl, policy: {{checkpoint: {bad}}}}}")
    spec, _ = load_spec(write(tmp_path, text))
    with pytest.raises(BadInputError, match="is not a usable policy: .*not a readable checkpoint"):
        make_plan(spec, "hard-1")


# -- bounded work ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("{count: 4, seed: 0}", "{count: 1000000000, seed: 0}", "initial_states.count 1,000,000,000"),
    ("rollouts_per_task: 2", "rollouts_per_task: 1000000000\n    initial_states: {count: 1000000000}",
     "rollouts_per_task: 1,000,000,000 rollouts in one task"),
])
def test_evaluations_are_bounded(tmp_path, capsys, old, new, expected):
    text = EVAL.replace(old, new)
    if "initial_states: {count: 1000000000}" in new:
        text = text.replace("    initial_states: {count: 4, seed: 0}\n", "")
    assert submit.main([str(write(tmp_path, text)), "--storage", str(tmp_path / "s"), "--dry-run"]) == 2
    out = capsys.readouterr().out
    assert expected in out and "jobs.0 (mc)" in out, out


@pytest.mark.parametrize(("sweep", "expected"), [
    (("{method: random, num_samples: 1000000000, parameters: {ppo.learning_rate: {distribution: uniform, low: 0.001, "
      "high: 0.01}}}"), "sweep.num_samples 1000000000 x 2 seeds"),
    ("{parameters: {ppo.learning_rate: {values: [%s]}, ppo.gamma: {values: [%s]}, seed: {values: [%s]}}}"
     % ((",".join(str(0.001 * (i + 1)) for i in range(100)),) * 2 + (",".join(map(str, range(100))),)),
     "sweep grid 100 x 100 x 100"),
])
def test_sweeps_are_bounded_before_they_are_expanded(tmp_path, capsys, sweep, expected):
    text = TRAIN + f"    sweep: {sweep}\n"
    assert submit.main([str(write(tmp_path, text)), "--storage", str(tmp_path / "s"), "--dry-run"]) == 2
    out = capsys.readouterr().out
    assert expected in out and "--max-tasks" in out, out


def test_max_tasks_moves_the_bound(tmp_path, capsys):
    spec_path = write(tmp_path, EVAL.replace("rollouts_per_task: 2", "rollouts_per_task: 1"))  # 4 tasks
    assert submit.main([str(spec_path), "--storage", str(tmp_path / "s"), "--dry-run", "--max-tasks", "3"]) == 2
    assert "4 in all, above the bound of 3" in capsys.readouterr().out
    assert submit.main([str(spec_path), "--storage", str(tmp_path / "s"), "--dry-run", "--max-tasks", "4"]) == 0


def test_a_yaml_alias_bomb_is_refused(tmp_path, capsys):
    levels = ['    a0: &a0 [x, x, x, x, x, x, x, x, x, x]']
    levels += [f"    a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 9)]
    text = TRAIN.replace("    config:\n", "    config:\n      bomb:\n" + "\n".join("  " + line for line in levels) + "\n")
    assert submit.main([str(write(tmp_path, text)), "--storage", str(tmp_path / "s"), "--dry-run"]) == 2
    assert "expands to more than 1,000,000 values" in capsys.readouterr().out


# -- clear errors: exit 2 with a message, never a traceback --------------------------------------------------


@pytest.mark.parametrize("content", [b"experiment: x\njobs: " + b"[" * 100_000 + b"]" * 100_000, b"experiment: \xff\xfe",
                                     "/dev/zero"], ids=["deep", "not-utf8", "dev-zero"])
def test_unreadable_specs_exit_2(tmp_path, capsys, content):
    path = Path(content) if isinstance(content, str) else tmp_path / "spec.yaml"
    if not isinstance(content, str):
        path.write_bytes(content)
    assert submit.main([str(path), "--storage", str(tmp_path / "s"), "--dry-run"]) == 2
    out = capsys.readouterr().out
    assert any(m in out for m in ("nested deeper than", "not UTF-8", "larger than")), out


def test_bad_numbers_and_unreachable_clusters_exit_2(tmp_path, capsys):
    spec_path = write(tmp_path, EVAL)
    with pytest.raises(SystemExit) as exit_:
        submit.main([str(spec_path), "--num-cpus", "-1"])
    assert exit_.value.code == 2 and "not a positive integer" in capsys.readouterr().err
    assert submit.main([str(spec_path), "--storage", str(tmp_path / "s"), "--address", "ray://127.0.0.1:1"]) == 2
    assert "cannot reach the Ray cluster at ray://127.0.0.1:1" in capsys.readouterr().out
    assert not (tmp_path / "s" / "experiments").exists()


def test_damaged_plans_and_done_markers_exit_2_naming_the_file(tmp_path, capsys):
    root = tmp_path / "s"
    spec_path = planned(tmp_path, root)
    plan = experiment_dir(root, "hard-1") / "plan.json"
    done = experiment_dir(root, "hard-1") / "done"
    done.mkdir()
    (done / "mc-base-nominal-000.json").write_bytes(b'{"kind": "evalu')
    assert status_cli.main(["hard-1", "--storage", str(root)]) == 2
    assert "done marker of task mc-base-nominal-000 is damaged" in capsys.readouterr().out
    assert submit.main([str(spec_path), "--storage", str(root), "--resume", "hard-1", "--dry-run"]) == 2
    assert "delete it and the task runs again" in capsys.readouterr().out  # before Ray would start
    (done / "mc-base-nominal-000.json").unlink()
    plan.write_bytes(plan.read_bytes()[:100])
    for run in (lambda: submit.main([str(spec_path), "--storage", str(root), "--resume", "hard-1", "--dry-run"]),
                lambda: status_cli.main(["hard-1", "--storage", str(root)]),
                lambda: status_cli.main(["--storage", str(root)])):
        code = run()
        out = capsys.readouterr().out
        assert code == 2 and str(plan) in out and "the plan is damaged" in out and "submit the spec again" in out, out


def test_damaged_logs_and_catalogs_exit_2_or_are_rebuilt(indexed_storage, tmp_path, capsys):
    from datasets.catalog import build_catalog, connect, run_query

    root = tmp_path / "s"
    shutil.copytree(indexed_storage, root)
    build_catalog(root)  # views over this copy (the index's paths still name the original: replay finds the copy)
    lap = run_query(connect(root), "SELECT lap_id, path FROM laps JOIN rollouts USING (run_id, rollout_id) "
                                   "WHERE complete ORDER BY lap_id LIMIT 1").to_pylist()[0]
    mcap = root / Path(lap["path"]).relative_to(indexed_storage)
    assert Path(lap["path"]).is_file()
    data = bytearray(mcap.read_bytes())
    for damage in (lambda d: d[: len(d) // 2], lambda d: d[:1000] + bytes(b ^ 0x5A for b in d[1000:len(d) * 3 // 4]) + d[len(d) * 3 // 4:]):
        mcap.write_bytes(bytes(damage(data)))
        assert replay_cli.main(["--storage", str(root), "--lap", lap["lap_id"], "--save", str(tmp_path / "l.rrd")]) == 2
        assert "cannot be read" in capsys.readouterr().out
    (root / "catalog.duckdb").write_bytes(b"\x00" * 5000)  # derived: rebuilt from the index
    assert query_cli.main(["--storage", str(root), "SELECT count(*) AS n FROM laps"]) == 0
    fragment = next((root / "index/telemetry").glob("*/run-*.parquet"))
    fragment.write_bytes(b"PAR1" + b"\x00" * 100 + b"PAR1")
    assert report_cli.main(["exp-a", "--storage", str(root), "--out", str(tmp_path / "rep")]) == 2
    assert "python -m platform.index" in capsys.readouterr().out


# -- output injection -----------------------------------------------------------------------------------------


def test_query_values_are_printed_as_they_are(indexed_storage, capsys):
    assert query_cli.main(["--storage", str(indexed_storage), "SELECT '[/x]' AS \"[b]v\", '[red]r[/red]' AS w"]) == 0
    out = capsys.readouterr().out
    assert "[/x]" in out and "[red]r[/red]" in out and "[b]v" in out
    assert query_cli.main(["--storage", str(indexed_storage), "SELECT * FROM '[/x]'"]) == 2
    assert "[/x]" in capsys.readouterr().err


def test_report_pages_escape_logged_names(tmp_path):
    from platform.report import Report, write_pages

    report = Report(tmp_path)
    report.tables.append(("laps", ["controller", "n"], [["<script>alert(1)</script>", "1|2"]]))
    report.notes.append("rollout <img src=x onerror=alert(1)>: no telemetry.")
    md, html = write_pages(report, "exp-<b>")
    page = html.read_text()
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<img src=x" not in page and "<b>" not in page
    assert "<script>" not in md.read_text() and "1\\|2" in md.read_text()


# -- read-only statements DuckDB parses as reads ------------------------------------------------------------------


@pytest.mark.parametrize(("sql", "allowed"), [
    ("EXPLAIN (FORMAT json) SELECT 1", True),
    ("EXPLAIN ANALYZE SELECT 1", True),
    ("PIVOT t ON b USING sum(c)", True),
    ("-- a comment\nPIVOT t ON b USING sum(c)", True),
    ("UNPIVOT t ON c INTO NAME k VALUE v", True),
    ("EXPLAIN (FORMAT json) COPY t TO 'x.csv'", False),
    ("PIVOT t ON b USING sum(c); COPY t TO 'x.csv'", False),
    ("CREATE TABLE x AS SELECT 1", False),
])
def test_reads_that_duckdb_parses_as_reads_are_allowed(sql, allowed):
    import duckdb

    from datasets.catalog import QueryRefusedError, check_read_only

    con = duckdb.connect()
    con.execute("CREATE TABLE t (a INT, b VARCHAR, c INT)")
    if allowed:
        check_read_only(con, sql)
    else:
        with pytest.raises(QueryRefusedError):
            check_read_only(con, sql)
