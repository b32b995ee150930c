"""The per-cycle log (``log.csv``) and the run summary (``summary.json``).

The loop hands each cycle's record to `CycleLog.append`, which only queues it: a writer thread
formats and writes, flushing at least every `FLUSH_EVERY_S`, so file I/O never runs on the loop's
thread.  `close()` drains the queue and flushes, and is called from a ``finally`` so a run that
fails still leaves its log on disk.

Columns (units in the names): see `COLUMNS`.  ``bottoms`` lists failing components as
``i.j.θ@where`` separated by spaces; ``fault`` is the reason the output was forced to 0 A
(empty when the cycle was clean).
"""
from __future__ import annotations

import csv
import json
import math
import queue
import statistics
import threading
from pathlib import Path

COLUMNS = [
    "k", "t_s", "r_m", "y_m", "u_a", "u_check_a", "u_plain_a", "dhat_a", "e_m",
    "enc_ms", "wait_u_ms", "dec_ms", "latency_ms", "pre_ms", "pre_wait_ms", "pre_dec_ms", "cycle_ms",
    "start_jitter_ms", "zeroed", "ignored", "fault", "bottoms", "enc_y1", "enc_y2",
]
FLUSH_EVERY_S = 0.5


class CycleLog:
    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", newline="", buffering=1 << 16)
        self._csv = csv.writer(self._fh)
        self._csv.writerow(COLUMNS)
        self._fh.flush()
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._writer, name="cyclelog", daemon=True)
        self._thread.start()
        self.rows: list[dict] = []  # kept in memory for the summary

    def append(self, row: dict) -> None:
        self.rows.append(row)
        self._q.put(row)

    def _writer(self) -> None:
        while True:
            try:
                row = self._q.get(timeout=FLUSH_EVERY_S)
            except queue.Empty:
                self._fh.flush()
                continue
            if row is None:
                break
            self._csv.writerow([_fmt(row.get(c)) for c in COLUMNS])
        self._fh.flush()

    def close(self) -> None:
        if self._fh.closed:
            return
        self._q.put(None)
        self._thread.join(timeout=10)
        self._fh.flush()
        self._fh.close()


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, bool):
        return int(v)
    return v


def _quantiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    v = sorted(values)
    return {"p50": statistics.median(v), "p99": v[min(len(v) - 1, math.ceil(0.99 * len(v)) - 1)], "max": v[-1]}


def detection_episodes(rows: list[dict]) -> list[dict]:
    """One entry per component and contiguous run of cycles in which it was reported ⊥."""
    active: dict = {}
    out = []
    prev_k = None
    for row in rows:
        seen = set()
        for item in (row.get("bottoms") or "").split():
            comp, _, where = item.partition("@")
            i, j, t = (int(x) for x in comp.split("."))
            seen.add(((i, j, t), where))
        for key in seen:
            if key not in active or active[key] != prev_k:
                out.append({"t": round(row["t_s"], 6), "component": list(key[0]), "where": key[1]})
            active[key] = row["k"]
        prev_k = row["k"]
    return out


def summarize(rows: list[dict], period_s: float, deadline_misses: int, overruns: int, skipped_periods: int = 0,
              extra: dict | None = None) -> dict:
    """The run's summary.  ``deadline_misses`` counts late replies and skipped periods; its fraction
    is of all scheduled periods (the cycles run plus the periods skipped, which have no row)."""
    # ρ(e) over cycles 200…999 by their index k (a skipped cycle has no sample and is left out).
    window = [r for r in rows if 200 <= r["k"] < 1000]
    rho = sum(abs(r["r_m"] - r["y_m"]) for r in window) / len(window) if rows and rows[-1]["k"] >= 999 and window else None
    summary = {
        "cycles": len(rows),
        "period_s": period_s,
        "deadline_misses": deadline_misses,
        "overruns": overruns,
        "skipped_periods": skipped_periods,
        "deadline_miss_fraction": deadline_misses / max(1, len(rows) + skipped_periods),
        "zeroed_cycles": sum(1 for r in rows if r["zeroed"]),
        "zeroed_by_reason": {},
        "rho": rho,
        "rho_samples": len(window),
        "latency_ms": _quantiles([r["latency_ms"] for r in rows if r.get("latency_ms") is not None]),
        "cycle_ms": _quantiles([r["cycle_ms"] for r in rows if r.get("cycle_ms") is not None]),
        "phase_ms": {
            name: _quantiles([r[name] for r in rows if r.get(name) is not None])
            for name in ("enc_ms", "wait_u_ms", "dec_ms", "pre_ms", "pre_wait_ms", "pre_dec_ms", "start_jitter_ms")
        },
        "detections": detection_episodes(rows),
        # Cycles that began more than 1 ms after their deadline: the loop was not running when it
        # should have woken (on a VM, the host did not schedule it).  Tells machine stalls from
        # the loop's own overruns when reading deadline_misses.
        "late_starts_over_1ms": sum(1 for r in rows if (r.get("start_jitter_ms") or 0.0) > 1.0),
    }
    for r in rows:
        if r["zeroed"]:
            reason = (r["fault"] or "unknown").split(":")[0]
            summary["zeroed_by_reason"][reason] = summary["zeroed_by_reason"].get(reason, 0) + 1
    if extra:
        summary.update(extra)
    return summary


def write_summary(path, summary: dict) -> None:
    Path(path).write_text(json.dumps(summary, indent=1) + "\n")
