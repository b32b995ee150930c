"""The plant-side loop: a fixed-period scheduler around the encrypted controller.

Of ξ(t) = [x̌(t); r(t); y(t)] only y(t) is new at the sampling instant: x̌(t) was decrypted in
the previous cycle and r(t) is a known schedule.  So each product Φ_ij ξ_j with j < n is
evaluated ahead, and only the y column runs between reading the encoder and writing the DA:

  at t_k = t_0 + k T_s (absolute deadline, CLOCK_MONOTONIC):
    1. read y (m) from the driver
    2. Enc(ȳ) (2 Enc), send EVAL for column n (seq 2k+1), u row first
    3. receive the u-row part by t_k + reply_deadline; Dec of 2 products; ǔ = Dcd(pre_u + new)
    4. write the current: ǔ, or exactly 0 A on any fault       ← sensor-to-actuator ends here
    5. receive the state rows of column n; Dec; x̌(t+1) = Dcd(pre + new), or x̌ held on a fault
       (a fault found here writes 0 A at once)
  then, still inside the period ("pre" phase, for cycle k+1):
    6. Enc of [x̌(t+1); r(t+1)], send EVAL for columns 1…n−1 (seq 2k+2), receive all rows,
       Dec+ into exact partial sums (`DecPlusResult.acc`) kept for step 3 and 5 of cycle k+1
    7. prepare the next period's randomizers; hand the record to the log thread

The sums are exact integers, so splitting the columns changes nothing in ψ̌ (tests compare with
the single-request oracle).  Every ⊥, from either phase, counts against cycle k+1's output.

Faults (each forces 0 A for the cycle and holds x̌; the reason is logged):
    bottom      ⊥ in any component, from Eval (reported by the controller) or from Dec
    timeout     a reply missed its deadline
    lost        no connection to the controller (reconnected with back-off meanwhile)
    refused     the controller answered with an error
    bounds      ξ, a decoded x̌(t+1) or ǔ outside the configured bounds (treated like ⊥)
    driver      the driver raised
    consistency the plant-side check Dec(Ψ̄) = Φ̄·ξ̄ failed (optional, see `consistency.py`)
    latched     policy 'latch': held at 0 A since an earlier fault, until re-armed (SIGUSR1)

A cycle that ends after t_{k+1} is an overrun: 0 A is written at once (the cycle's current has
outlived its period), each skipped period counts as a deadline miss, and the schedule goes on at
the next future deadline rather than running the missed cycles back to back.  So
``deadline_misses`` = replies later than their deadline + periods skipped after overruns.
"""
from __future__ import annotations

import logging
import math
import signal
import time

import numpy as np

from khe_stage.daemon.net import protocol
from khe_stage.daemon.ops import realtime
from khe_stage.daemon.ops.cyclelog import CycleLog, summarize
from khe_stage.daemon.encrypted.engines import PlantCrypto
from khe_stage.daemon.encrypted.matrix import DecPlusResult
from khe_stage.daemon.net.client import ControllerClient, ControllerRefused, ControllerUnavailable, ReplyTimeout

log = logging.getLogger("khe_stage.daemon")

# Request sequence numbers: cycle k sends its pre-evaluation as SEQ_BASE + 2k and its y column as
# SEQ_BASE + 2k + 1; the numbers below SEQ_BASE are warm-up exchanges before the clock starts.
SEQ_BASE = 8
WARMUP_EXCHANGES = SEQ_BASE - 1


def cycle_of_seq(seq: int) -> int | None:
    """The cycle a request belongs to (None for a warm-up)."""
    return None if seq < SEQ_BASE else (seq - SEQ_BASE) // 2


class PlantLoop:
    def __init__(self, cfg: dict, driver, pk, skd, design, reference, xi_bounds, *, cyclelog: CycleLog | None = None,
                 metrics=None, notifier=None, consistency=None, clock=time.monotonic):
        self.cfg = cfg
        c = cfg["controller"]
        d = cfg["daemon"]
        self.Ts = c["Ts"]
        self.driver = driver
        self.design = design
        self.Phi = design.Phi
        self.m, self.n = self.Phi.shape
        self.u_row = design.u_row
        self.rows_order = [self.u_row] + [i for i in range(self.m) if i != self.u_row]
        self.reference = reference
        self.xi_bounds = list(xi_bounds)
        self.u_bound = cfg["crypto"]["u_bound_amperes"]
        self.crypto = PlantCrypto(pk, skd, cfg["crypto"]["gamma_phi"], cfg["crypto"]["gamma_xi"], self.n)
        self.width = pk.width
        rt = d["realtime"]
        self.spin_s = rt["spin_before_deadline_s"] if realtime.spins(rt) else 0.0
        self.client = ControllerClient(
            cfg["transport"]["address"], protocol.Hello(pk.width, self.m, self.n, pk.fingerprint()), cfg["transport"]["max_frame_bytes"],
            spin=realtime.spins(rt),
        )
        self.reply_deadline = d["reply_deadline_s"]
        self.state_deadline = 0.95 * self.Ts
        self.latch_policy = d["on_fault"] == "latch"
        self.ignore_detection = bool((cfg.get("experiment") or {}).get("ignore_detection"))
        self.backoff0, self.backoff_max = d["reconnect_initial_s"], d["reconnect_max_s"]
        self.cyclelog = cyclelog
        self.metrics = metrics
        self.notifier = notifier
        self.consistency = consistency
        self.clock = clock
        self.x_check = np.zeros(design.n_state)  # x̌(0) = 0: e(−1) = w(−1) = 0, x̂ = 0, d̂ = 0
        self.latched = False
        self.deadline_misses = 0
        self.overruns = 0
        self.skipped_periods = 0
        self._backoff = self.backoff0
        self._next_connect = 0.0
        self._stop = False
        self.dhat_index = 4 if design.kind == "dob_pid" else None
        self.pre: Phase | None = None

    # ---- control from outside -----------------------------------------------------------------
    def stop(self, *_):
        self._stop = True

    def rearm(self, *_):
        """Operator re-arm after a latched fault (SIGUSR1)."""
        if self.latched:
            log.warning("re-armed by operator")
        self.latched = False

    # ---- connection ---------------------------------------------------------------------------
    def _ensure_connected(self, now: float, budget_s: float) -> bool:
        if self.client.connected:
            return True
        if now < self._next_connect:
            return False
        try:
            self.client.connect(now + budget_s)
            log.info("connected to controller at %s", self.client.address)
            self._backoff = self.backoff0
            return True
        except ControllerUnavailable as exc:
            log.debug("%s", exc)
            self._next_connect = now + self._backoff
            self._backoff = min(2 * self._backoff, self.backoff_max)
            return False

    def _lost(self, why: str) -> str:
        log.warning("controller connection lost: %s", why)
        self.client.close()
        self._next_connect = self.clock() + self._backoff
        return f"lost:{why}"

    # ---- one cycle ------------------------------------------------------------------------
    def _in_bounds(self, values, bounds) -> int | None:
        for j, (v, b) in enumerate(zip(values, bounds)):
            if not (abs(v) <= b):  # also catches NaN
                return j
        return None

    def _exchange(self, seq: int, cols: list, values, first_deadline: float, last_deadline: float, on_first=None, after_send=None):
        """One EVAL for the given columns: Enc, send, receive every part, Dec+.

        Returns (fault or None, Phase).  ``on_first(phase)`` runs as soon as the first part (the
        u row) is decrypted, before the remaining parts are read: that is where the loop actuates.
        """
        ph = Phase(cols)
        t0 = self.clock()
        enc_xi = self.crypto.encrypt_xi(values)
        ph.xi_plain = self.crypto.last_plain
        ph.enc_xi = enc_xi
        ph.enc_ms = 1e3 * (self.clock() - t0)
        try:
            self.client.send_eval(seq, self.rows_order, cols, enc_xi, self.width)
            if after_send is not None:
                after_send()  # own work that overlaps the controller's (the reply is not needed for it)
            deadline = first_deadline
            while True:
                t1 = self.clock()
                part = self.client.read_part(seq, deadline, len(cols), self.width)
                t2 = self.clock()
                ph.wait_ms += 1e3 * (t2 - t1)
                ph.eval_bottoms.update(part.eval_bottoms)
                ph.forced.update(part.computed_anyway)
                res = self.crypto.dec_plus(part.rows, cols)
                ph.dec_ms += 1e3 * (self.clock() - t2)
                ph.rows.update(part.rows)
                ph.absorb(res)
                if on_first is not None and self.u_row in ph.acc:
                    on_first(ph)
                    on_first = None
                if part.last or len(ph.acc) == self.m:
                    return None, ph
                deadline = last_deadline
        except ReplyTimeout:
            return "timeout", ph
        except ControllerUnavailable as exc:
            return self._lost(str(exc)), ph
        except (ControllerRefused, protocol.ProtocolError) as exc:
            return f"refused:{exc}", ph

    def _combine(self, pre: "Phase", main: "Phase", i: int):
        """ψ̌_i from the two phases' exact sums; None where either failed."""
        if self.ignore_detection and (pre.bottoms() or main.bottoms()):
            from khe_stage.tools.unchecked import dec_plus_unchecked

            a = dec_plus_unchecked(self.crypto, {i: pre.rows[i]}, _only_row(pre.forced, i))[i]
            b = dec_plus_unchecked(self.crypto, {i: main.rows[i]}, _only_row(main.forced, i))[i]
            return self.crypto.value(a + b)
        a, b = pre.acc.get(i), main.acc.get(i)
        return None if a is None or b is None else self.crypto.value(a + b)

    def _check(self, pre: "Phase", main: "Phase", rows) -> str | None:
        """Fault of a set of rows: ⊥ anywhere, or a failed consistency check."""
        if pre.bottoms() or main.bottoms():
            return None if self.ignore_detection else "bottom"
        if self.consistency is not None:
            failed = self.consistency.check(pre, rows) + self.consistency.check(main, rows)
            if failed:
                main.consistency_failures.extend(failed)
                return "consistency"
        return None

    def cycle(self, k: int, t_sched: float) -> dict:
        t0 = self.clock()
        t_s = k * self.Ts
        row = {"k": k, "t_s": t_s, "start_jitter_ms": 1e3 * (t0 - t_sched)}
        fault = None
        r = self.reference(t_s)
        try:
            y = self.driver.read_position_m()
            reported = self.driver.faults()  # e.g. a drive's fault state, an end stop
            if reported:
                fault = "driver:" + "; ".join(reported)
        except Exception as exc:
            y = math.nan
            fault = f"driver:{exc}"
        row.update(r_m=r, y_m=y, e_m=r - y)
        xi = np.concatenate([self.x_check, [r, y]])
        pre, self.pre = self.pre, None
        if fault is None:
            bad = self._in_bounds(xi, self.xi_bounds)
            if bad is not None:
                fault = f"bounds:xi_{bad + 1}={xi[bad]:.6g}"
        if fault is None and (pre is None or pre.k != k or pre.fault):
            fault = pre.fault if pre is not None and pre.fault else "lost:no pre-evaluation"
        if fault is None and not self.client.connected:
            fault = "lost:not connected"
        u_check = math.nan
        main = None
        acted = {"u": 0.0, "t": None}

        def actuate(ph):
            nonlocal fault, u_check
            f = self._check(pre, ph, [self.u_row])
            u_val = self._combine(pre, ph, self.u_row)
            if u_val is not None:
                u_check = u_val
            if f is None and (u_val is None or not abs(u_val) <= self.u_bound):
                f = f"bounds:u={u_val}"
            if f is None and self.latched:
                f = "latched"
            fault = fault or f
            self._write(0.0 if fault else u_check, acted)

        if fault is None:
            f, main = self._exchange(SEQ_BASE + 2 * k + 1, [self.n - 1], [y], t_sched + self.reply_deadline,
                                     t_sched + self.state_deadline, on_first=actuate)
            if f is not None:
                fault = fault or (f + (":u row" if acted["t"] is None else ":state rows"))
                if f == "timeout":
                    self.deadline_misses += 1
            row["enc_ms"], row["wait_u_ms"], row["dec_ms"] = main.enc_ms, main.wait_ms, main.dec_ms
            row["enc_y1"], row["enc_y2"] = int(main.enc_xi[0][0].eps), int(main.enc_xi[0][1].eps)
        if acted["t"] is None:
            self._write(0.0, acted)  # never actuated: a fault before the u row → 0 A
        if acted.get("error"):
            fault = fault or f"driver:{acted['error']}"
        row["latency_ms"] = 1e3 * (acted["t"] - t0)
        # ---- after actuation: the state rows, then the next cycle's known columns ----------------
        if fault is None:
            state_rows = [i for i in range(self.m) if i != self.u_row]
            f = self._check(pre, main, state_rows)
            new_x = np.array([self._combine(pre, main, i) if f is None else np.nan for i in state_rows], dtype=float)
            if f is None:
                bad = self._in_bounds(new_x, self.xi_bounds[: len(new_x)])
                if bad is not None:
                    f = f"bounds:x_{bad + 1}={new_x[bad]:.6g}"
            if f is not None:
                fault = f
                self._write(0.0, acted)  # a fault found after actuation: 0 A now
            else:
                self.x_check = new_x
        bottoms = sorted((pre.bottoms() if pre else set()) | (main.bottoms() if main else set())
                         | ({(i, j, t, "consistency") for i, j, t in main.consistency_failures} if main else set()))
        if fault is not None and self.latch_policy and not fault.startswith("latched") and not self.ignore_detection:
            self.latched = True
        t_pre = self.clock()
        self.pre = self._pre_phase(k + 1, t_sched)
        row["pre_ms"] = 1e3 * (self.clock() - t_pre)
        row["pre_wait_ms"], row["pre_dec_ms"] = self.pre.wait_ms, self.pre.dec_ms
        self.crypto.refill()  # a no-op unless the pre-evaluation could not run
        row.update(
            u_a=acted["u"],
            u_check_a=u_check,
            u_plain_a=float(self.Phi[self.u_row] @ xi),
            dhat_a=float(self.x_check[self.dhat_index]) if self.dhat_index is not None else math.nan,
            zeroed=fault is not None,
            fault=fault or "",
            ignored=self.ignore_detection and bool(bottoms),
            bottoms=" ".join(f"{i}.{j}.{t}@{w}" for i, j, t, w in bottoms),
            cycle_ms=1e3 * (self.clock() - t0),
        )
        return row

    def _write(self, amperes: float, acted: dict) -> None:
        try:
            self.driver.write_current_a(amperes)
            acted["u"] = amperes
        except Exception as exc:  # the driver base class has already tried to write 0 A
            log.error("driver write failed: %s", exc)
            acted["u"] = 0.0
            acted["error"] = str(exc)
        if acted["t"] is None:
            acted["t"] = self.clock()

    def _pre_phase(self, k: int, t_sched: float, seq: int | None = None) -> "Phase":
        """Evaluate the columns known before cycle k samples: x̌(t) and r(t)."""
        cols = list(range(self.n - 1))
        now = self.clock()
        if not self._ensure_connected(now, max(1e-3, t_sched + 0.5 * self.Ts - now)):
            ph = Phase(cols)
            ph.k, ph.fault = k, "lost:not connected"
            return ph
        values = list(self.x_check) + [self.reference(k * self.Ts)]
        deadline = t_sched + self.state_deadline
        # The next period's Enc randomizers are prepared while the controller evaluates.
        f, ph = self._exchange(SEQ_BASE + 2 * k if seq is None else seq, cols, values, deadline, deadline,
                               after_send=self.crypto.refill)
        ph.k = k
        if f is not None:
            ph.fault = f + ":pre-evaluation"
            if f == "timeout":
                self.deadline_misses += 1
        return ph

    # ---- the scheduler -----------------------------------------------------------------------
    def run(self, duration_s: float, connect_timeout_s: float = 10.0) -> dict:
        n_cycles = int(round(duration_s / self.Ts))
        rt = self.cfg["daemon"]["realtime"]
        refused = realtime.apply(rt)
        realtime.bound_gil_handover()
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)
        signal.signal(signal.SIGUSR1, self.rearm)
        give_up = self.clock() + connect_timeout_s
        while not self.client.connected and self.clock() < give_up and not self._stop:
            self._next_connect = 0.0
            if not self._ensure_connected(self.clock(), 0.5):
                time.sleep(0.05)
        self._backoff = self.backoff0
        self.crypto.refill()
        self.driver.enable()
        # Warm-up: a few full exchanges before the clock starts, so that the first cycles do not
        # pay for cold caches and first-time allocations in either process.
        for seq in range(1, 1 + WARMUP_EXCHANGES):
            if self.client.connected:
                self._pre_phase(0, self.clock(), seq=seq)
                self.crypto.refill()
        realtime.freeze_gc(rt["gc_freeze"])  # its full collection must not eat into cycle 0
        t_start = self.t_start = self.clock() + self.Ts
        self.pre = self._pre_phase(0, t_start - self.Ts)
        self.crypto.refill()
        if self.notifier:
            self.notifier.ready(f"running {n_cycles} cycles")
        k = 0
        try:
            while k < n_cycles and not self._stop:
                t_sched = t_start + k * self.Ts
                realtime.sleep_until(t_sched, self.spin_s, self.clock)
                row = self.cycle(k, t_sched)
                if self.cyclelog is not None:
                    self.cyclelog.append(row)
                if self.metrics is not None:
                    self.metrics.cycle_done(row, self.deadline_misses)
                if self.notifier is not None:
                    self.notifier.cycle_done(k)
                end = self.clock()
                next_k = k + 1
                if end > t_start + next_k * self.Ts:
                    # Overrun: the current written this cycle has outlived its period, so 0 A
                    # now (never a stale command); count every period whose sample is skipped,
                    # and go on at the next deadline still in the future rather than bursting.
                    self._write(0.0, {"t": None})
                    self.overruns += 1
                    next_k = int(math.floor((end - t_start) / self.Ts)) + 1
                    self.skipped_periods += next_k - k - 1
                    self.deadline_misses += next_k - k - 1
                    # The pre-evaluation was for a skipped cycle: redo it in the time left
                    # before the next deadline (if that is too short, the next cycle is zeroed).
                    self.pre = self._pre_phase(next_k, t_start + (next_k - 1) * self.Ts)
                    if self.metrics is not None:
                        self.metrics.overrun(next_k - k - 1)
                k = next_k
        finally:
            try:
                self.driver.write_current_a(0.0)
            finally:
                self.driver.disable()
                realtime.unfreeze_gc(rt["gc_freeze"])
                self.client.close()
        rows = self.cyclelog.rows if self.cyclelog is not None else []
        return summarize(rows, self.Ts, self.deadline_misses, self.overruns, skipped_periods=self.skipped_periods, extra=
                         {"realtime_refused": refused, "key_bits": self.crypto.pk.bits, "controller": self.design.kind})


def _only_row(forced: dict, i: int) -> dict:
    return {key: c for key, c in forced.items() if key[0] == i}


class Phase:
    """What one EVAL exchange brought back: per-row exact sums, ⊥s, timings."""

    def __init__(self, cols):
        self.cols = cols
        self.k = None
        self.fault = None
        self.acc: dict = {}  # row -> exact sum, or None if any product failed
        self.rows: dict = {}  # row -> [(ct or ⊥, ct or ⊥)] (kept for the unchecked experiment path)
        self.plains: dict = {}  # (row, j, t) -> decrypted product
        self.dec_bottoms: set = set()
        self.eval_bottoms: set = set()
        self.forced: dict = {}
        self.enc_xi = None
        self.xi_plain = None
        self.consistency_failures: list = []
        self.enc_ms = self.wait_ms = self.dec_ms = 0.0

    def absorb(self, res: DecPlusResult) -> None:
        self.acc.update(res.acc)
        self.plains.update(res.plains)
        self.dec_bottoms.update(b[:3] for b in res.bottoms if b[3] != "eval")

    def bottoms(self) -> set:
        """{(i, j, θ, where)}: Eval's reports for this request, and Dec's own findings."""
        return {(*b, "eval") for b in self.eval_bottoms} | {(*b, "dec") for b in self.dec_bottoms - self.eval_bottoms}
