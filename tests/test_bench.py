"""The benchmark command prints the numbers it promises (values are not asserted: timing varies)."""
import json
import subprocess
import sys

import pytest


def run(*args):
    return subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "bench", *args], capture_output=True, text=True, check=True)


def test_bench_json_has_every_phase_for_every_implementation():
    r = json.loads(run("--bits", "40", "--trials", "12", "--reference-trials", "2", "--json").stdout)
    assert r["bits"] == 40 and r["trials"] == 12
    # the reference implementations ran on 2 spread trials (0 and 6), and on every trial whose ξ
    # (7 distinct, k mod 7) had no oracle answer yet: trials 0…6, not 7…11
    assert r["reference_trials"] == 7
    for impl in ("textbook", "textbook_gmpy2", "optimized", "optimized_gmpy2", "optimized_no_alpha"):
        for phase in ("enc_ms", "eval_ms", "dec_ms", "total_ms"):
            s = r[impl][phase]
            assert 0 < s["min"] <= s["median"] <= s["max"]
    assert r["optimized"]["offline_ms"]["median"] > 0
    assert "offline_ms" not in r["textbook"]


def test_bench_reports_the_floor_and_the_kernel():
    from khe_stage.daemon.khe import kernel

    r = json.loads(run("--bits", "64", "--trials", "3", "--reference-trials", "1", "--json").stdout)
    assert r["kernel"] == kernel.name() and r["exp_us"] > 0
    # one limb at 64 bits: the general Montgomery product (the MULX ones are for 2 to 6 limbs), or
    # the IFMA lanes (two 52-bit limbs) where the CPU has them
    if not kernel.compiled_available():
        assert r["arith"] == "gmpy2"
    else:
        assert r["arith"] == ("ifma" if kernel.ifma_available() else "mpn")
    assert r["floor_exps"] == {"plant": 4 * 84 + 7 * 14, "controller": 5 * 14 + 7 * 84}
    for side in ("plant", "controller"):
        o = r["optimized"][side]
        assert o["floor_ms"] == pytest.approx(r["floor_exps"][side] * r["exp_us"] / 1e3)
        assert o["online_ms"]["median"] > 0 and o["offline_ms"]["median"] > 0
        assert o["per_period_over_floor"] == pytest.approx(o["per_period_ms"] / o["floor_ms"])
    assert set(r["speedup_kernel_vs_gmpy2"]) == {"plant", "controller"}


def test_bench_text_output_names_the_kernel_and_the_floor():
    out = run("--bits", "48", "--trials", "2", "--reference-trials", "1")
    assert "kernel:" in out.stderr and "floor = exps × exp_us" in out.stdout and "× floor" in out.stdout


def test_bench_sweep_with_plot(tmp_path):
    png = tmp_path / "time.png"
    out = run("--bits", "40:60:20", "--trials", "2", "--json", "--plot", str(png))
    rows = json.loads(out.stdout)
    assert [r["bits"] for r in rows] == [40, 60]
    assert "40 bits" in out.stderr and "60 bits" in out.stderr  # progress while it runs
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_wakeup_reports_both_waits_both_ways():
    out = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "bench-wakeup", "--samples", "30", "--period", "0.002"],
                         capture_output=True, text=True, check=True).stdout
    r = json.loads(out)
    assert r["samples"] == 30
    for measure in ("socket_rtt_us", "wake_late_us"):
        for mode in ("block", "spin"):
            s = r[measure][mode]
            assert s["samples"] == 30 and 0 <= s["p50"] <= s["p99"] <= s["p99_9"] <= s["max"]
            assert 0 <= s["over_1ms"] <= 30
    # a round trip to another process cannot take zero time
    assert r["socket_rtt_us"]["spin"]["p50"] > 0


def test_bench_link_reports_unix_and_tcp_side_by_side(tmp_path):
    import json
    import subprocess
    import sys

    from helpers import write_config

    cfg = write_config(tmp_path)
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "bench-link", "--config", str(cfg), "--samples", "20"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for name in ("unix", "tcp"):
        for key in ("u_row_ms", "all_parts_ms"):
            assert 0 < out[name][key]["p50"] <= out[name][key]["p99"]
    assert out["ratio_tcp_over_unix"]["all_parts_ms"] > 0


def test_bench_kernel_compares_the_two_products_where_both_apply():
    from khe_stage.daemon.khe import kernel

    if not kernel.compiled_available():
        pytest.skip(kernel.name())
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "bench-kernel", "--bits", "64,200", "--batches", "3", "--json"],
                       capture_output=True, text=True, check=True)
    rows = {row["bits"]: row for row in json.loads(r.stdout)}
    lanes = ["ifma"] if kernel._kernel.IFMA else []
    assert rows[64]["products"] == lanes + ["mpn"]  # one limb: no MULX product
    assert rows[200]["products"] == lanes + (["mpn", "mulx"] if kernel._kernel.MULX else ["mpn"])
    for row in rows.values():
        assert set(row["us_per_item"]) == {"dec_12", "verify_12", "eval_online_1", "eval_12", "randomizers_12"}
        assert all(v > 0 for t in row["us_per_item"].values() for v in t.values())


def test_bench_says_which_key_lengths_fit_with_the_loops_measured_overhead(tmp_path):
    # The overhead comes from a run's summary (its cycle p50 minus the plant's crypto at its key
    # length, which the bench measures too when it is not among --bits); each side's crypto plus it
    # is set against the summary's period, and the answer is the largest length where both fit.
    summary = tmp_path / "summary.json"
    # (a p50 of 8 ms: above the plant's crypto at 48 bits even on a busy host, where a smaller one
    # made the overhead negative, which the bench refuses)
    summary.write_text(json.dumps({"key_bits": 48, "period_s": 0.01, "cycle_ms": {"p50": 8.0, "p99": 9.0, "max": 9.5}}))
    out = run("--bits", "40:56:16", "--trials", "2", "--reference-trials", "1", "--json", "--loop-summary", str(summary))
    rows = json.loads(out.stdout)
    assert [r["bits"] for r in rows] == [40, 56]  # 48, the run's length, measured for the overhead only
    overhead = rows[0]["fit"]["overhead_ms"]
    assert 0.0 <= overhead < 8.0 and all(r["fit"]["overhead_ms"] == overhead and r["fit"]["period_ms"] == 10.0 for r in rows)
    for r in rows:
        f = r["fit"]
        for side in ("plant", "controller"):
            assert f[f"{side}_ms"] == pytest.approx(r["optimized"][side]["per_period_ms"] + overhead)
            assert f["fits"][side] == (f[f"{side}_ms"] <= 10.0)
    fitting = [r["bits"] for r in rows if all(r["fit"]["fits"].values())]
    if fitting:
        best = next(r for r in rows if r["bits"] == max(fitting))
        assert (f"this machine can run keys up to {best['bits']} bits: plant {best['fit']['plant_ms']:.2f} ms, "
                f"controller {best['fit']['controller_ms']:.2f} ms of the 10 ms period") in out.stderr
    else:
        assert "this machine can run none of the measured key lengths" in out.stderr
    assert str(summary) in out.stderr


def test_bench_without_a_measured_overhead_says_its_answer_is_an_upper_bound(tmp_path):
    out = run("--bits", "40", "--trials", "2", "--reference-trials", "1", "--json")
    row = json.loads(out.stdout)  # one length: one record
    assert row["fit"]["overhead_ms"] == 0.0  # crypto alone: what it says is an upper bound
    if all(row["fit"]["fits"].values()):  # a busy host may not fit even 40 bits
        assert "this machine can run keys up to 40 bits" in out.stderr
    else:
        assert "this machine can run none of the measured key lengths" in out.stderr
    assert "an upper bound" in out.stderr
    out = run("--bits", "40", "--trials", "2", "--reference-trials", "1", "--overhead-ms", "20")
    assert "this machine can run none of the measured key lengths" in out.stdout
    bad = tmp_path / "summary.json"
    bad.write_text("{}")
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "bench", "--bits", "40", "--trials", "2", "--loop-summary", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "cycle_ms" in r.stderr


def test_bench_measures_the_products_asked_for():
    # --arith as crypto.arith takes it: "mulx" at 130 bits (three limbs) even where the lanes would
    # apply, "mpn" anywhere; the JSON says which products ran
    from khe_stage.daemon.khe import kernel

    for asked in ("mulx", "mpn"):
        r = json.loads(run("--bits", "130", "--trials", "2", "--reference-trials", "1", "--json", "--arith", asked).stdout)
        if not kernel.compiled_available():
            assert r["arith"] == "gmpy2"
        else:
            assert r["arith"] == (asked if asked == "mpn" or kernel._kernel.MULX else "mpn")
            assert f"crypto.arith: {asked}" in r["kernel"]


def test_bench_refuses_a_loop_summary_whose_products_differ_from_its_own(tmp_path):
    # A run's overhead is its cycle minus the plant's crypto as the run did it: a run on other
    # products than the bench's (the summary's "arith") is refused, before the sweep, saying so.
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"key_bits": 48, "period_s": 0.01, "arith": "mulx",  # never at one limb
                                   "cycle_ms": {"p50": 8.0, "p99": 9.0, "max": 9.5}}))
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "bench", "--bits", "40:56:16", "--trials", "2",
                        "--reference-trials", "1", "--json", "--loop-summary", str(summary)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert "the run's products at 48 bits were mulx" in r.stderr and "give --arith" in r.stderr
    assert "40 bits" not in r.stderr  # refused after measuring the run's length, not after the sweep
