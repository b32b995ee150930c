"""The run's summary, accumulated cycle by cycle in bounded memory (no log file needed).

Definitions (the summary's keys):

    cycles                  cycles run (each has a record and a row in log.csv, if logged)
    skipped_periods         periods skipped after overruns (no sample, no record)
    deadline_misses         periods that missed a deadline: cycles with a timeout (u row, state
                            rows or their pre-evaluation) or an overrun, plus skipped periods.
                            Each period counts at most once, so
    deadline_miss_fraction  = deadline_misses / (cycles + skipped_periods) ≤ 1
    zeroed_cycles           cycles forced to 0 A; ``zeroed_by_reason`` by the kind of their
                            first fault
    fault_to_zero_ms        from the instant a cycle's first fault became known (for a missing
                            reply, its deadline) to its 0 A write: p50, p99, max
    detections              ⊥ and consistency episodes, one per component (record.py defines an
                            episode); ``fault_episodes`` every episode of any kind
    deadline_misses_by_design  of deadline_misses, those inside fault windows asked for (an
                            attack or MITM window and a short margin after it: `fault_windows`);
                            ``periods_by_design`` the periods inside them (plant/verdict.py)
    rho                     ρ(e) over cycles 200…999 (2 s to 10 s), when the run's schedule reached
                            period 999; a skipped period has no sample and is left out of the mean

Quantiles are over the whole run, from fixed-bin histograms (`LogHistogram`): bins 1 % wide
on a log scale from 1 µs to 100 s, so a quantile is within ±0.5 % of the exact order statistic
(nearest rank), and ``max`` is exact.  Memory is fixed (15 kB per quantity) however long the
service runs.
"""
from __future__ import annotations

import math
from array import array

from khe_stage.daemon.plant.record import CycleRecord, EpisodeTracker, FaultKind

PHASES = ("enc_ms", "wait_u_ms", "dec_ms", "pre_ms", "pre_wait_ms", "pre_dec_ms", "start_jitter_ms")


class LogHistogram:
    """Counts of non-negative values (milliseconds) in log-spaced bins, in fixed memory.

    Bin i holds values in [LOW·RATIO^i, LOW·RATIO^(i+1)); values below LOW count as zero-ish
    (their own bin, reported as 0 or the exact max), above HIGH in the last bin.  A quantile is
    the geometric centre of the bin holding its nearest-rank order statistic, capped at the exact
    maximum: relative error ≤ √RATIO − 1 ≈ 0.5 %."""

    LOW, HIGH, RATIO = 1e-3, 1e5, 1.01  # ms: 1 µs … 100 s, 1 % bins
    _LOG_RATIO = math.log(RATIO)
    N_BINS = math.ceil(math.log(HIGH / LOW) / _LOG_RATIO)

    def __init__(self):
        self.counts = array("q", bytes(8 * self.N_BINS))
        self.below = 0  # values < LOW (a fault zeroed in the same microsecond, say)
        self.n = 0
        self.max = None

    def add(self, v) -> None:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return
        self.n += 1
        self.max = v if self.max is None or v > self.max else self.max
        if v < self.LOW:
            self.below += 1
            return
        i = min(self.N_BINS - 1, int(math.log(v / self.LOW) / self._LOG_RATIO))
        self.counts[i] += 1

    def quantile(self, q: float):
        if not self.n:
            return None
        rank = max(1, math.ceil(q * self.n))  # nearest rank, 1-based
        seen = self.below
        if rank <= seen:
            return min(0.0, self.max)
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return min(self.LOW * self.RATIO ** (i + 0.5), self.max)
        return self.max

    def quantiles(self) -> dict:
        return {"p50": self.quantile(0.5), "p99": self.quantile(0.99), "max": self.max}


def quantiles(values: list[float]) -> dict:
    """Exact p50 (median), p99 (nearest rank) and max of a list (for small samples)."""
    if not values:
        return {"p50": None, "p99": None, "max": None}
    v = sorted(values)
    mid = len(v) // 2
    p50 = v[mid] if len(v) % 2 else 0.5 * (v[mid - 1] + v[mid])
    return {"p50": p50, "p99": v[min(len(v) - 1, math.ceil(0.99 * len(v)) - 1)], "max": v[-1]}


class RunStats:
    def __init__(self, period_s: float, on_episode_start=None, on_episode_end=None):
        self.period_s = period_s
        self.cycles = self.skipped_periods = self.missed_cycles = self.overruns = 0
        self.zeroed = self.saturated = self.reinitialised = self.late_starts = 0
        self.zeroed_by_reason: dict[str, int] = {}
        self.rho_sum, self.rho_n, self.last_k = 0.0, 0, -1
        self.histograms = {name: LogHistogram() for name in ("latency_ms", "cycle_ms", "fault_to_zero_ms", *PHASES)}
        self.episodes = EpisodeTracker(on_episode_start, on_episode_end)
        self.fault_windows: list[tuple[float, float]] = []  # [t0, t1) in schedule time, seconds
        self.missed_by_design = self.periods_by_design = 0

    def _by_design(self, t_s: float) -> bool:
        return any(t0 - 1e-9 <= t_s < t1 - 1e-9 for t0, t1 in self.fault_windows)

    def add(self, rec: CycleRecord) -> None:
        self.cycles += 1
        self.last_k = max(self.last_k, rec.k)
        if rec.timed_out:
            self.missed_cycles += 1
        if self.fault_windows and self._by_design(rec.t_s):
            self.periods_by_design += 1
            self.missed_by_design += rec.timed_out
        if any(f.kind is FaultKind.OVERRUN for f in rec.faults):
            self.overruns += 1
        if rec.faults:
            self.zeroed += 1
            reason = rec.fault.kind.value
            self.zeroed_by_reason[reason] = self.zeroed_by_reason.get(reason, 0) + 1
        self.saturated += rec.saturated
        self.reinitialised += rec.reinitialised
        # A cycle that began more than 1 ms after its deadline: the machine did not run the loop
        # when it should have woken (on a VM, the host did not schedule it).
        self.late_starts += (rec.start_jitter_ms or 0.0) > 1.0
        if 200 <= rec.k < 1000 and not math.isnan(rec.y_m):
            self.rho_sum += abs(rec.r_m - rec.y_m)
            self.rho_n += 1
        h = self.histograms
        h["latency_ms"].add(rec.latency_ms)
        h["cycle_ms"].add(rec.cycle_ms)
        h["fault_to_zero_ms"].add(rec.fault_to_zero_ms)
        for name in PHASES:
            h[name].add(getattr(rec, name))
        self.episodes.add(rec)

    def skipped(self, first_k: int, n: int) -> None:
        """Periods first_k … first_k + n − 1 were skipped (no sample, no record)."""
        self.skipped_periods += n
        self.last_k = max(self.last_k, first_k + n - 1)
        if self.fault_windows:
            inside = sum(self._by_design(k * self.period_s) for k in range(first_k, first_k + n))
            self.periods_by_design += inside
            self.missed_by_design += inside

    def finish(self) -> None:
        self.episodes.close_all()

    @property
    def deadline_misses(self) -> int:
        return self.missed_cycles + self.skipped_periods

    def summary(self, extra: dict | None = None) -> dict:
        periods = self.cycles + self.skipped_periods
        eps = self.episodes.episodes()
        s = {
            "cycles": self.cycles,
            "period_s": self.period_s,
            "deadline_misses": self.deadline_misses,
            "deadline_miss_fraction": self.deadline_misses / periods if periods else 0.0,
            "deadline_misses_by_design": self.missed_by_design,
            "periods_by_design": self.periods_by_design,
            "overruns": self.overruns,
            "skipped_periods": self.skipped_periods,
            "zeroed_cycles": self.zeroed,
            "zeroed_by_reason": dict(sorted(self.zeroed_by_reason.items())),
            "saturated_cycles": self.saturated,
            "reinitialisations": self.reinitialised,
            "fault_to_zero_ms": self.histograms["fault_to_zero_ms"].quantiles(),
            "rho": self.rho_sum / self.rho_n if self.last_k >= 999 and self.rho_n else None,
            "rho_samples": self.rho_n,
            "latency_ms": self.histograms["latency_ms"].quantiles(),
            "cycle_ms": self.histograms["cycle_ms"].quantiles(),
            "phase_ms": {name: self.histograms[name].quantiles() for name in PHASES},
            # How much of the period each phase uses, at its median and its p99 (fractions of T_s).
            "share_of_period": {name: {q: (v / (1e3 * self.period_s) if v is not None else None) for q, v in self.histograms[name].quantiles().items() if q != "max"}
                                for name in ("latency_ms", "cycle_ms", *PHASES[:-1])},
            "detections": [e.as_dict(self.period_s) for e in eps if e.kind in (FaultKind.BOTTOM, FaultKind.CONSISTENCY)],
            "fault_episodes": [e.as_dict(self.period_s) for e in eps],
            "fault_episodes_total": self.episodes.total,
            "late_starts_over_1ms": self.late_starts,
        }
        if extra:
            s.update(extra)
        return s
