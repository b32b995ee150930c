"""The run summary's counts and quantiles, from known rows."""
from khe_stage.daemon.ops.cyclelog import detection_episodes, summarize


def _row(k, jitter=0.1, zeroed=False, fault="", bottoms=""):
    return {"k": k, "t_s": 0.01 * k, "r_m": 0.0, "y_m": 0.0, "start_jitter_ms": jitter, "latency_ms": 0.5 + k,
            "cycle_ms": 3.0, "zeroed": zeroed, "fault": fault, "bottoms": bottoms}


def test_summary_counts_zeroed_cycles_by_reason_and_late_starts():
    rows = [_row(0), _row(1, jitter=1.5), _row(2, jitter=30.0, zeroed=True, fault="timeout:u row"),
            _row(3, zeroed=True, fault="bottom"), _row(4, zeroed=True, fault="timeout:pre-evaluation")]
    s = summarize(rows, 0.01, deadline_misses=3, overruns=1, skipped_periods=1)
    assert s["late_starts_over_1ms"] == 2
    assert s["zeroed_cycles"] == 3 and s["zeroed_by_reason"] == {"timeout": 2, "bottom": 1}
    # 5 cycles ran and 1 period was skipped: the fraction is of the 6 scheduled periods
    assert s["deadline_misses"] == 3 and s["skipped_periods"] == 1 and abs(s["deadline_miss_fraction"] - 3 / 6) < 1e-12
    assert s["latency_ms"] == {"p50": 2.5, "p99": 4.5, "max": 4.5}
    assert s["rho"] is None  # fewer than 1000 cycles: no ρ window


def test_one_detection_per_component_and_contiguous_episode():
    rows = [_row(0), _row(1, bottoms="6.1.2@eval"), _row(2, bottoms="6.1.2@eval 5.5.2@dec"), _row(3),
            _row(4, bottoms="6.1.2@eval")]
    eps = detection_episodes(rows)
    assert eps == [{"t": 0.01, "component": [6, 1, 2], "where": "eval"},
                   {"t": 0.02, "component": [5, 5, 2], "where": "dec"},
                   {"t": 0.04, "component": [6, 1, 2], "where": "eval"}]
