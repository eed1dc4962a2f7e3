"""Shared fixtures. Tests run with ``python -m pytest`` from the repository root (see docs/ARCHITECTURE.md:
plain ``pytest`` would import the stdlib ``platform`` first)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]

if os.environ.get("PYTEST_XDIST_WORKER"):
    # make test runs two workers on the two cores: one intra-op thread each (torch's and OpenMP's
    # two threads spin-wait on each other's core, a PPO update ran 8x slower so), and the same for
    # the commands and processes the tests start (they inherit the environment)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's ``--dist loadgroup`` (make test) a test file runs on one worker, so its
    module fixtures (a Ray cluster, an indexed store) are built once; files marked ``independent``
    are spread test by test over the workers (their tests are long and share nothing)."""
    for item in items:
        if item.get_closest_marker("independent") is None and item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    # longest first: xdist hands out work in collection order, so a long Ray test collected last ran
    # alone on one worker while the other idled (3 minutes of a 12.5-minute run). Files keep their
    # tests together and in order (module fixtures are built once); files with Ray tests go first,
    # then files with slow tests, then the rest, each tier in collection order. Files marked
    # ``realtime`` (deadlines of a real-time loop) go with the rest: beside a Ray experiment on the
    # other worker their loop starved (a stale state tripped before the delay spike that was to trip it).
    def file_of(item) -> str:
        return item.nodeid.split("::", 1)[0]

    tier: dict[str, int] = {}
    for item in items:
        rank = 0 if item.get_closest_marker("ray") else 1 if item.get_closest_marker("slow") else 2
        tier[file_of(item)] = min(tier.get(file_of(item), 2), rank)
    tier.update({file_of(item): 2 for item in items if item.get_closest_marker("realtime")})
    order = {path: k for k, path in enumerate(dict.fromkeys(map(file_of, items)))}
    items.sort(key=lambda item: (tier[file_of(item)], order[file_of(item)]))


_HOST = pytest.StashKey["HostFigures"]()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    """A test marked ``realtime`` runs under a host watch (tests/host.py)."""
    if item.get_closest_marker("realtime") is None:
        return (yield)
    from tests.host import HostWatch

    watch = HostWatch()
    try:
        return (yield)
    finally:
        item.stash[_HOST] = watch.stop()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """A real-time test that failed while the host was unfit (tests/host.py) is reported as skipped,
    with the host's figures and the failure; every real-time test's report carries the figures."""
    report = yield
    figures = item.stash.get(_HOST, None)
    if report.when != "call" or figures is None:
        return report
    report.sections.append(("host", str(figures)))
    why = figures.unfit()
    if report.failed and why is not None and call.excinfo is not None:
        failure = call.excinfo.exconly().splitlines()[0][:240]
        report.outcome = "skipped"
        report.longrepr = (str(item.path), item.location[1] + 1,
                           f"Skipped: the host was not fit for a real-time test ({why}; {figures}); it failed with {failure}")
    return report


@pytest.fixture
def host_watch():
    """A host watch (tests/host.py) from the test's start, for a test with a real-time part."""
    from tests.host import HostWatch

    watch = HostWatch()
    yield watch
    watch.stop()


@pytest.fixture(autouse=True)
def _deterministic_torch():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def logged_storage(tmp_path_factory):
    """A storage root with one experiment: 3 baseline rollouts of 3 laps and 2 crashing rollouts."""
    from tests.logged import fly_logged

    root = tmp_path_factory.mktemp("storage")
    summaries = {
        "laps": fly_logged(root, "exp-a", "baseline", n=3, laps=3),
        "crash": fly_logged(root, "exp-a", "drop", n=2, pilot="drop", max_time_s=5.0),
    }
    return root, summaries


@pytest.fixture(scope="session")
def indexed_storage(logged_storage, tmp_path_factory):
    """A copy of ``logged_storage`` with its index and catalog built (read by replay and report tests)."""
    import shutil

    from datasets.indexer import index

    root = tmp_path_factory.mktemp("indexed")
    shutil.copytree(logged_storage[0] / "logs", root / "logs")
    index(root)
    return root


@pytest.fixture(scope="session")
def small_loop_reference_file(tmp_path_factory) -> Path:
    """The time-optimal plan of the unit tests' three-gate loop (tests.unit.test_optimal_control's
    SMALL_TRACK with its FAST planner config), planned once per session (30-80 s of CPU on the shared
    2-core machine); its metadata names code version 0123abc. Tests copy the file where they need it."""
    from controllers.oc.planner import plan_cached
    from datasets.provenance import CodeVersion
    from sim.drone import load_drone
    from sim.track import TrackSpec
    from tests.unit.test_optimal_control import FAST, SMALL_TRACK

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # one plan for all of pytest-xdist's workers (plan_cached locks)
        base = base.parent
    cache = base / "small-loop-references"
    cache.mkdir(exist_ok=True)
    ref = plan_cached(TrackSpec.model_validate(SMALL_TRACK), load_drone("race_4s"), FAST, cache,
                      meta={"code_version": CodeVersion(git_sha="0123abc").as_dict()})
    return Path(ref.meta["cache_path"])
