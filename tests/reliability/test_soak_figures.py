"""bench.soak's arithmetic: steal windows, overruns beyond steal, the Poisson test, the verdict.

(The soak itself is ``make soak``, a minutes-long run reported in docs/RELIABILITY.md §3.)
"""

from __future__ import annotations

import math
import os
from typing import Any

import pytest

from bench.soak import (
    OVERRUNS_ALPHA,
    RSS_SLOPE_LIMIT,
    cpu_times,
    cpu_window,
    held,
    overruns_beyond_steal,
    overruns_p_value,
)


def test_cpu_times_lists_this_machines_cpus() -> None:
    times = cpu_times()
    assert set(times) >= set(os.sched_getaffinity(0))
    for busy, steal, total in times.values():
        assert 0.0 <= busy <= total and 0.0 <= steal <= total


def test_a_cpu_window_is_the_loop_cpus_steal_and_the_others_busy_share() -> None:
    a = {0: (10.0, 0.0, 100.0), 1: (5.0, 1.0, 100.0), 2: (0.0, 0.0, 100.0)}
    b = {0: (15.0, 0.0, 110.0), 1: (6.0, 1.5, 110.0), 2: (10.0, 0.0, 110.0)}
    steal, busy = cpu_window(a, b, 1)
    assert steal == pytest.approx(0.5)
    assert busy == pytest.approx((5.0 + 10.0) / 20.0)  # CPUs 0 and 2, not the loop's
    steal, busy = cpu_window({}, {}, 1)
    assert math.isnan(steal) and math.isnan(busy)


def test_overruns_beyond_steal() -> None:
    assert overruns_beyond_steal(19, 0.03) == 0  # 30 ms taken: up to 30 deadlines the host's
    assert overruns_beyond_steal(88, 0.06) == 28
    assert overruns_beyond_steal(5, math.nan) == 5  # unknown steal: nothing discounted


def test_the_poisson_test_sees_a_rate_difference_and_not_noise() -> None:
    assert overruns_p_value(0, 20.0, 0, 60.0) == 1.0
    assert overruns_p_value(20, 20.0, 60, 60.0) > 0.4  # the same rate
    assert overruns_p_value(20, 20.0, 300, 60.0) < 1e-6  # five times the rate
    assert overruns_p_value(300, 60.0, 20, 20.0) > 0.4  # fewer is never "more"


def _figures(**over: Any) -> list[tuple[str, Any]]:
    f: dict[str, Any] = {
        "clients": 50,
        "samples_lost": 0,
        "clients_contiguous": "50/50",
        "loop_overruns_vs_concurrent_bare_p_value": 0.5,
        "safety_trips": 0,
        "rss_under_load_slope_mib_per_min": 0.3,
        "realtime_trial_status": "done",
        "fast_trials_completed": 100,
        "server_alive_at_end": True,
    }
    f.update(over)
    return list(f.items())


@pytest.mark.parametrize(
    "change",
    [
        {"samples_lost": 1},
        {"clients_contiguous": "49/50"},
        {"loop_overruns_vs_concurrent_bare_p_value": OVERRUNS_ALPHA / 2},
        {"safety_trips": 1},
        {"rss_under_load_slope_mib_per_min": RSS_SLOPE_LIMIT * 1.5},
        {"realtime_trial_status": "failed"},
        {"fast_trials_completed": 0},
        {"server_alive_at_end": False},
    ],
)
def test_every_criterion_can_fail_the_soak(change: dict[str, Any]) -> None:
    assert held(_figures())
    assert not held(_figures(**change))


def test_a_run_without_the_concurrent_baseline_does_not_hold() -> None:
    figures = [kv for kv in _figures() if kv[0] != "loop_overruns_vs_concurrent_bare_p_value"]
    assert not held(figures)
