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
    # one limb at 64 bits: the general Montgomery product (the MULX ones are for 2 to 4 limbs), or
    # the IFMA lanes (two 52-bit limbs) where the CPU has them
    if not kernel.compiled_available() or kernel.FORCED_PURE:
        assert r["arith"] == "gmpy2"
    else:
        assert r["arith"] == ("ifma" if kernel._kernel.IFMA and kernel.ARITH == "auto" else "mpn")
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
