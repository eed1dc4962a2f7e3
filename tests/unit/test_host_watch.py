"""The host watch of the real-time tests (tests/host.py): its figures and its verdict."""

from __future__ import annotations

import time

from tests.host import MAX_STEAL_FRACTION, MAX_WAKE_MS, MAX_WAKE_P99_MS, HostFigures, HostWatch


def test_the_watch_measures_wake_ups_and_steal_over_the_time_it_ran():
    watch = HostWatch()
    time.sleep(0.3)
    figures = watch.stop()
    assert 0.3 <= figures.seconds < 10
    assert figures.wakeups > 20  # 2 ms waits for 0.3 s, however late
    assert 0 <= figures.wake_p99_ms <= figures.wake_max_ms
    assert figures.steal_fraction is None or 0 <= figures.steal_fraction <= 1
    assert "wake-ups" in str(figures)


def test_an_unfit_host_is_named_by_each_limit_it_broke_and_a_fit_one_by_none():
    fit = HostFigures(seconds=5, steal_fraction=0.01, wakeups=2000, wake_p99_ms=0.4, wake_max_ms=3.0)
    assert fit.unfit() is None
    assert HostFigures(5, None, 2000, 0.4, 3.0).unfit() is None  # no /proc/stat: judged by the wake-ups
    stolen = HostFigures(5, MAX_STEAL_FRACTION + 0.05, 2000, 0.4, 3.0).unfit()
    assert stolen is not None and "steal" in stolen and "wake-up" not in stolen
    late = HostFigures(5, 0.01, 2000, MAX_WAKE_P99_MS + 1, MAX_WAKE_MS + 10).unfit()
    assert late is not None and "P99" in late and f"{MAX_WAKE_MS + 10:.0f} ms late" in late and "steal" not in late
