"""`khe-stage bench-rotation`: does live key rotation cost a cycle?  (issue 25, docs/rotation.md)

Two real-time runs of one config through `khe-stage run`'s machinery (controller process, plant
loop in this process), one after the other: without rotation, then with ``keys.rotate_s``.  For
each switch of the second run it prints the cycles around it (``--window`` either side): which
were zeroed (and by what) and which periods were missed (a skipped period has no record), and
the same cycles of the run without rotation beside them, so that what the host did to both runs
is told apart from what a switch did.  Then the totals of both runs, ρ (the summary's tracking
metric) of each, and the CPU share of key generation on each side: the generator process, the
daemon's own rotation steps, the controller's work on key sets (KEYS_REPLY reports it).  Last,
what a switch costs where nothing faults: the median busy time (and pre-evaluation) of the clean
cycles at each offset from the switch cycles, against the clean cycles away from every switch.
"""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from khe_stage.daemon.ops import config
from khe_stage.tools.cli import positive_seconds


def add_arguments(p) -> None:
    p.add_argument("--config", default="config/sim-dob-pid.yaml", help="the run's config (default: the main config)")
    p.add_argument("--rotate-s", type=positive_seconds, default=10.0, help="keys.rotate_s of the rotating run (s)")
    p.add_argument("--duration", type=positive_seconds, default=600.0, help="length of each of the two runs (s)")
    p.add_argument("--out", default="runs/bench-rotation", help="folder for the two runs (plain/, rotating/) and report.json")
    p.add_argument("--window", type=int, default=5, help="cycles shown either side of each switch")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def _rows(path: Path) -> dict:
    with open(path) as f:
        return {int(r["k"]): r for r in csv.DictReader(f)}


def _around(rows: dict, k0: int, w: int) -> dict:
    """Cycles k0 − w … k0 + w: zeroed ones (k: first fault) and missed ones (no record)."""
    zeroed, missed = {}, []
    for k in range(k0 - w, k0 + w + 1):
        r = rows.get(k)
        if r is None:
            missed.append(k)
        elif r.get("zeroed") in ("1", "True"):
            zeroed[k] = r.get("fault") or "?"
    return {"zeroed": zeroed, "missed": missed}


PHASES = ("cycle_ms", "pre_ms", "pre_wait_ms")  # the log's columns the cost at a switch is read from (ms)


def _by_offset(rows: dict, switch_cycles: list, w: int) -> dict:
    """Median of each of `PHASES` over the clean cycles at each offset −w … +w from the switch
    cycles, and ("rest") over the clean cycles more than w from every switch."""
    from statistics import median

    def clean(r):
        return r is not None and not r.get("fault") and all(r.get(c) not in (None, "") for c in PHASES)

    def medians(ks):
        got = [rows[k] for k in ks if clean(rows.get(k))]
        return {"n": len(got), **{c: (median(float(r[c]) for r in got) if got else None) for c in PHASES}}

    near = {k for s in switch_cycles for k in range(s - w, s + w + 1)}
    out = {"rest": medians(k for k in rows if k not in near)}
    for off in range(-w, w + 1):
        out[f"{off:+d}"] = medians(s + off for s in switch_cycles)
    return out


def main(args) -> int:
    from khe_stage.tools.run_cmd import run

    cfg = config.load(args.config)
    out = Path(args.out)
    plain = run(config.replace(cfg, {"keys.rotate_s": None}), out / "plain", args.duration)
    rotating = run(config.replace(cfg, {"keys.rotate_s": args.rotate_s}), out / "rotating", args.duration)
    rot = rotating.get("rotation") or {}
    rows_p, rows_r = _rows(out / "plain" / "log.csv"), _rows(out / "rotating" / "log.csv")
    last_k = max(rows_r, default=0)
    switches = []
    for s in rot.get("switches", []):
        k = s["cycle"]
        if k > last_k:
            continue
        switches.append({**s, "rotating": _around(rows_r, k, args.window), "plain": _around(rows_p, k, args.window)})
    total = {side: {"zeroed": sum(len(s[side]["zeroed"]) for s in switches), "missed": sum(len(s[side]["missed"]) for s in switches)}
             for side in ("rotating", "plain")}
    report = {
        "config": cfg.source, "rotate_s": args.rotate_s, "duration_s": args.duration, "window_cycles": args.window,
        "switches": switches, "around_switches": total,
        "runs": {name: {key: s.get(key) for key in ("rho", "cycles", "deadline_misses", "zeroed_cycles", "zeroed_by_reason",
                                                    "host_steal_fraction", "verdict")}
                 for name, s in (("plain", plain), ("rotating", rotating))},
        "cpu_share": {key: rot.get(key) for key in ("generator_cpu_s", "generator_startup_cpu_s", "generator_cpu_share", "daemon_rotation_cpu_s",
                                                   "daemon_rotation_cpu_share", "controller_keys_cpu_s", "controller_keys_cpu_share", "wall_s")},
        "late_switches": rot.get("late_switches"), "link": rot.get("link"),
        "by_offset": _by_offset(rows_r, [s["cycle"] for s in switches], min(3, args.window)),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"{len(switches)} switches in {args.duration:g} s (rotate_s {args.rotate_s:g}); cycles ±{args.window} around each:")
    print(f"{'epoch':>5} {'cycle':>7}  {'rotating: zeroed / missed':<44} {'plain, same cycles: zeroed / missed':<40}")
    for s in switches:
        def cell(side):
            z, m = s[side]["zeroed"], s[side]["missed"]
            return (", ".join(f"{k}:{v}" for k, v in z.items()) or "-") + " / " + (",".join(map(str, m)) or "-")
        print(f"{s['epoch']:>5} {s['cycle']:>7}  {cell('rotating'):<44} {cell('plain'):<40}")
    print(f"around switches: rotating {total['rotating']['zeroed']} zeroed, {total['rotating']['missed']} missed; "
          f"plain (same cycles) {total['plain']['zeroed']} zeroed, {total['plain']['missed']} missed; late switches {rot.get('late_switches')}")
    for name in ("plain", "rotating"):
        r = report["runs"][name]
        print(f"{name:>9}: rho {r['rho']}, {r['cycles']} cycles, {r['deadline_misses']} missed, {r['zeroed_cycles']} zeroed "
              f"{r['zeroed_by_reason']}, steal {r['host_steal_fraction']}")
    c = report["cpu_share"]
    if c.get("wall_s"):
        print(f"key generation CPU over {c['wall_s']:.1f} s: generator process {c['generator_cpu_s'] - c['generator_startup_cpu_s']:.3f} s "
              f"({100 * c['generator_cpu_share']:.3f} % of a CPU; its start-up {c['generator_startup_cpu_s']:.3f} s besides), "
              f"daemon {c['daemon_rotation_cpu_s']:.3f} s ({100 * c['daemon_rotation_cpu_share']:.3f} %), "
              f"controller {c['controller_keys_cpu_s']:.3f} s ({100 * c['controller_keys_cpu_share']:.3f} %)")
    print("clean cycles' medians (ms) by offset from the switch cycle K: " + "  ".join(PHASES))
    for off, m in report["by_offset"].items():
        cells = "  ".join("-" if m[c] is None else f"{m[c]:.3f}" for c in PHASES)
        print(f"  {'K' + off if off != 'rest' else 'rest':>6} ({m['n']} cycles)  {cells}")
    print(f"report: {out / 'report.json'}", file=sys.stderr)
    return 0
