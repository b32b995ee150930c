"""`khe-stage bench-watchdog`: how long a current stands when the loop's process is stopped.

A real `khe-stage run` (the loop, its controller process and the output stage) is SIGSTOPped
``--trials`` times for ``--stop-s`` seconds each while a current of at least 0.5 A stands (with
``--kill``: a fresh run per trial, SIGKILLed); the
output stage's DA log (``t_s,amperes,source``, CLOCK_MONOTONIC) then says, for each stop, the
last current the loop wrote and when the watchdog wrote 0 A.  Printed: p50 and max of that time,
against ``daemon.watchdog_ms``.  A benchmark, not a test: the figures depend on the machine.

    sim  the simulated stage with a 0.6 A load disturbance: at rest the loop holds ≈ 0.6 A
    pex  the PEX back end on the recording stub library (tests/pex_stub.c, built here with cc); the
         stub's position never moves, so a 0.05 m reference keeps ≈ 0.6 A (K_p · 0.05 m) standing

(the CAN back end's watchdog is the drive's heartbeat consumer: `khe-stage bench-can --watchdog`).
"""
from __future__ import annotations

import csv
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from khe_stage.daemon.errors import UserError

REPO = Path(__file__).resolve().parents[1]
STANDING_A = 0.5


def add_arguments(p) -> None:
    p.add_argument("--config", default=str(REPO / "config/sim-dob-pid.yaml"), help="the run's config (default: the main config)")
    p.add_argument("--backend", choices=("sim", "pex"), default="sim")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--stop-s", type=float, default=0.5, help="how long each SIGSTOP lasts (s)")
    p.add_argument("--kill", action="store_true", help="SIGKILL instead: a fresh run per trial, killed once a current stands")
    p.add_argument("--json", action="store_true", help="print the figures as JSON too")


def _stub(folder: Path) -> str:
    cc = shutil.which("cc") or shutil.which("gcc")
    src = REPO / "tests/pex_stub.c"
    if cc is None or not src.exists():
        raise UserError("bench-watchdog --backend pex builds tests/pex_stub.c: it needs a C compiler and the repository's tests/")
    out = folder / "libpexstub.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O2", "-o", str(out), str(src)], check=True)
    return str(out)


def _config(base: str, backend: str, folder: Path, duration_s: float) -> Path:
    doc = yaml.safe_load(Path(base).read_text())
    doc["keys"] = {"public": str(folder / "keys/pk.json"), "decryption": str(folder / "keys/skd.json"),
                   "homomorphic": str(folder / "keys/skh.json"), "enc_phi": str(folder / "keys/phi.enc.json"),
                   "bits": (doc.get("keys") or {}).get("bits", 120)}
    doc["transport"] = {"address": f"unix:{folder / 'ctl.sock'}"}
    doc["reference"] = {"profile": "steps", "steps": [[0.0, 0.05]], "duration_s": duration_s}
    drv = doc.setdefault("driver", {})
    if backend == "sim":
        drv["name"] = "sim"
        drv["sim"] = dict(drv.get("sim") or {}, load_disturbance_amperes=0.6, output_stage="process", da_log=str(folder / "da.csv"))
        doc["reference"] = {"profile": "zero", "duration_s": duration_s}
    else:
        lib = _stub(folder)
        drv["name"] = "pex"
        drv["pex"] = {"da_library": lib, "counter_library": lib, "output_stage": "process", "da_log": str(folder / "da.csv")}
        doc["controller"] = dict(doc.get("controller") or {}, kind="pid")
    path = folder / "config.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def measure(rows: list, stops: list) -> list[dict]:
    """Per stop window (t_stop, t_cont): the loop's last write before it and the watchdog's 0 A."""
    out = []
    for t_stop, t_cont in stops:
        before = [r for r in rows if r[2] == "loop" and r[0] <= t_stop + 0.002]
        if not before:
            continue
        last = before[-1]
        zero = next((r for r in rows if r[2] == "watchdog" and last[0] < r[0] <= t_cont + 0.05), None)
        out.append({"held_a": last[1], "last_write_s": last[0], "zero_s": zero[0] if zero else None,
                    "held_ms": 1e3 * (zero[0] - last[0]) if zero else None})
    return out


def _start(cfg_path: Path, folder: Path, out: str, env) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "khe_stage.tools.cli", "run", "--config", str(cfg_path), "--out", str(folder / out)],
                            stdout=subprocess.DEVNULL, stderr=open(folder / "run.err", "a"), env=env)


def kills(args) -> int:
    """SIGKILL of `run` with a current standing: the output stage sees its socket close."""
    folder = Path(tempfile.mkdtemp(prefix="khe-bench-watchdog-"))
    cfg_path = _config(args.config, args.backend, folder, 30.0)
    env = dict(os.environ, PEX_STUB_DIR=str(folder))
    after_write, after_kill = [], []
    for n in range(args.trials):
        run = _start(cfg_path, folder, f"out-{n}", env)
        time.sleep(3.5 + random.Random(n).uniform(0.0, 0.5))
        t_kill = time.monotonic()
        os.kill(run.pid, signal.SIGKILL)
        run.wait()
        time.sleep(0.5)  # the output stage zeroes, flushes its log and exits
        rows = _rows(folder / "da.csv")
        (folder / "da.csv").unlink()
        r = measure(rows, [(t_kill, t_kill + 0.5)])
        if r and abs(r[0]["held_a"]) >= STANDING_A and r[0]["zero_s"] is not None:
            after_write.append(r[0]["held_ms"])
            after_kill.append(1e3 * (r[0]["zero_s"] - t_kill))
    shutil.rmtree(folder, ignore_errors=True)
    if not after_write:
        print("bench-watchdog --kill: no measurable trial")
        return 1
    print(f"bench-watchdog --kill ({args.backend}): {len(after_write)} of {args.trials} SIGKILLs with ≥ {STANDING_A} A standing; "
          f"0 A after the loop's last write p50 {statistics.median(after_write):.1f} ms, max {max(after_write):.1f} ms; "
          f"after the SIGKILL p50 {statistics.median(after_kill):.2f} ms, max {max(after_kill):.2f} ms")
    return 0


def main(args) -> int:
    if args.kill:
        return kills(args)
    folder = Path(tempfile.mkdtemp(prefix="khe-bench-watchdog-"))
    duration = 5.0 + args.trials * (args.stop_s + 1.0) * 2
    cfg_path = _config(args.config, args.backend, folder, duration)
    cfg = yaml.safe_load(cfg_path.read_text())
    watchdog_ms = (cfg.get("daemon") or {}).get("watchdog_ms", 30.0)
    env = dict(os.environ, PEX_STUB_DIR=str(folder))
    run = _start(cfg_path, folder, "out", env)
    stops, results = [], []
    try:
        time.sleep(4.0)  # keys, controller, warm-up, and the current settled at its standing value
        rng = random.Random(1)
        while len([r for r in results if abs(r["held_a"]) >= STANDING_A]) < args.trials and len(stops) < 3 * args.trials:
            time.sleep(rng.uniform(0.4, 0.9))
            t_stop = time.monotonic()
            os.kill(run.pid, signal.SIGSTOP)
            time.sleep(args.stop_s)
            t_cont = time.monotonic()
            os.kill(run.pid, signal.SIGCONT)
            stops.append((t_stop, t_cont))
            if len(stops) % 5 == 0 or len(stops) >= args.trials:
                results = measure(_rows(folder / "da.csv"), stops)
    finally:
        os.kill(run.pid, signal.SIGCONT)
        run.terminate()
        run.wait(60)
    results = measure(_rows(folder / "da.csv"), stops)
    counted = [r for r in results if abs(r["held_a"]) >= STANDING_A]
    held = [r["held_ms"] for r in counted if r["held_ms"] is not None]
    report = {"backend": args.backend, "watchdog_ms": watchdog_ms, "stops": len(stops), "counted": len(counted),
              "never_zeroed": sum(1 for r in counted if r["held_ms"] is None),
              "held_a_min": min((abs(r["held_a"]) for r in counted), default=None),
              "held_ms_p50": statistics.median(held) if held else None, "held_ms_max": max(held) if held else None}
    print(f"bench-watchdog ({args.backend}): {len(counted)} SIGSTOPs of {args.stop_s:g} s with ≥ {STANDING_A} A standing "
          f"(of {len(stops)}); current from the loop's last write to the watchdog's 0 A: "
          f"p50 {report['held_ms_p50']:.1f} ms, max {report['held_ms_max']:.1f} ms (watchdog_ms {watchdog_ms:g}); "
          f"never zeroed: {report['never_zeroed']}" if held else f"bench-watchdog: no measurable stop ({report})")
    if args.json:
        print(json.dumps(report))
    shutil.rmtree(folder, ignore_errors=True)
    return 0 if held and not report["never_zeroed"] else 1


def _rows(path: Path) -> list:
    if not path.exists():
        return []
    with open(path) as f:
        return [(float(r["t_s"]), float(r["amperes"]), r["source"]) for r in csv.DictReader(f)]
