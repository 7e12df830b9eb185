"""Soak: one hour of simulated flight (36,000 steps) in lockstep over Zenoh without memory growth or slow-down
(benchmarks/soak.py does the measuring; `just bench` can call `soak` too)."""

from __future__ import annotations

import json
import math

import pytest

from benchmarks.soak import growth, latency_holds, soak


def test_growth_is_measured_after_step_zero_between_warm_and_final_windows():
    # startup (before step 0 at t = 10) is ignored; baseline = 10-20 % of the stepping, final = its last 10 %
    samples = [(t, 500.0) for t in range(10)] + [(10 + t, 100.0 + (t >= 90) * 4.0) for t in range(100)]
    figures = growth(samples, loop_start_s=10.0)
    assert figures["baseline_mib"] == 100.0 and figures["final_mib"] == 104.0
    assert figures["growth_percent"] == pytest.approx(4.0) and figures["peak_mib"] == 104.0


def test_a_short_soak_reports_consistent_figures():
    result = soak(60.0)  # two episodes of 300 steps
    assert result["steps"] == 600 and result["commands_missed"] == 0 and result["commands_stale"] == 0
    for process in ("simulator", "controller"):
        memory = result["memory"][process]
        assert memory["samples"] >= 2 and 10.0 < memory["baseline_mib"] < 2000.0
        assert math.isfinite(memory["growth_percent"])
    assert 0.0 < result["step_latency"]["first_10pct_median_ms"] < 1000.0
    assert result["round_trip"]["first_10pct_median_ms"] <= result["step_latency"]["first_10pct_median_ms"]


@pytest.mark.slow
def test_one_hour_of_flight_neither_leaks_nor_slows_down(capsys):
    result = soak(3600.0)
    with capsys.disabled():
        print("\n" + json.dumps(result, indent=2))
    assert result["steps"] == 36_000 and result["commands_missed"] == 0
    for process in ("simulator", "controller"):
        assert result["memory"][process]["growth_percent"] < 5.0, result["memory"]
    assert latency_holds(result["step_latency"]), result["step_latency"]


def test_latency_rule_allows_noise_not_growth():
    assert latency_holds({"first_10pct_median_ms": 2.0, "last_10pct_median_ms": 2.6})  # 1.2 x 2.0 + 0.2
    assert not latency_holds({"first_10pct_median_ms": 2.0, "last_10pct_median_ms": 2.7})
