"""The plant-side loop: a fixed-period scheduler around the encrypted controller.

Of ξ(t) = [x̌(t); r(t); y(t)] only y(t) is new at the sampling instant: x̌(t) was decrypted in
the previous cycle and r(t) is a known schedule.  So the products of the known columns are
evaluated ahead ("pre-evaluation"), and only the y column runs between encoder and DA.  One cycle,
at t_k = t_0 + k T_s (absolute deadline on the loop's clock), is five stages:

    sense        read y (m); check ξ against its bounds; take over the pre-evaluation done for
                 this cycle in the previous period (its fault, if any, is this cycle's)
    exchange     Enc(ȳ), EVAL of the y column, u row first; each reply part is decrypted and
                 checked (⊥, consistency) as it arrives
    actuate      on the u row, by t_k + reply_deadline_s: ǔ = Dcd(pre + new), saturated to the
                 driver's current limit, written to the DA          ← sensor-to-actuator ends here
    update       the state rows, by t_k + state_deadline_s: x̌(t+1) = Dcd(pre + new), with
                 anti-windup when ǔ was saturated
    prepare      the pre-evaluation for cycle k+1 (Enc of [x̌(t+1); r(t+1)], EVAL answered a
                 part per column, Dec+ of each part into exact partial sums while the next is
                 evaluated), the next period's randomizers; the record goes to the log

**One fault path.**  A fault is a `Fault` value (record.py).  Every stage reports it through
`_Output.fail`, which writes exactly 0 A *at that instant* (if the cycle has not already written
0 A for an earlier fault) and from then on refuses any non-zero current for the cycle.  So a
⊥ found in a state row after actuation, a connection lost after the u row, or state rows withheld
until the state deadline all zero the DA the moment they are known — never later than that
cycle's state deadline.  A fault of the pre-evaluation for cycle k+1, found after cycle k wrote
a valid current, belongs to cycle k+1 and zeroes at its sample.  A faulted cycle holds x̌.

**Saturation is not a fault.**  A ǔ with valid tags beyond the driver's current limit is clamped
and recorded as saturated, with anti-windup (`ControllerDesign.anti_windup`).  A ǔ beyond
``crypto.u_bound_amperes`` (wider than the limit) is a decoding sanity fault, like ⊥.

**Every attacked component is named.**  A cycle whose pre-evaluation brought ⊥ or a failed
consistency check (or that is latched) still asks for and checks the y column — at 0 A — so that
every falsified (i, j, θ) of the cycle is named, not only the pre-evaluation's.

**Recovery.**  Under ``on_fault: resume`` the loop tracks again on the next valid reply.  If the
held state itself keeps failing its bounds (``daemon.reinit_after_cycles`` consecutive cycles),
x̌ is re-initialised from the measurement (`ControllerDesign.initial_state`) — never in answer to
⊥ or a consistency failure: an attacked window stays at 0 A to its end.  Under ``latch`` the
first fault latches 0 A until SIGUSR1 (`rearm`), which clears every held fault and restarts x̌
from the measurement: the cycle that takes the re-arm stays at 0 A (its pre-evaluation is the
held state's), and the first current comes from the re-initialised state (bumpless).

**When the loop itself stops** (SIGSTOP, a deadlock, SIGKILL) the output stage's watchdog
(drivers/output_stage.py), or a CAN drive's heartbeat consumer, zeroes the output within
``daemon.watchdog_ms``; every catchable way out (`STOP_SIGNALS`, an exception in any thread)
ends the schedule at 0 A with the summary written.

An overrun (a cycle that ends after t_{k+1}) writes 0 A at once, counts every skipped period,
and the schedule goes on at the next future deadline rather than bursting.
"""
from __future__ import annotations

import logging
import math
import os
import signal
import threading

import numpy as np

from khe_stage.daemon.encrypted.engines import PlantCrypto
from khe_stage.daemon.ops import journal
from khe_stage.daemon.plant import verdict
from khe_stage.daemon.encrypted.matrix import DecPlusResult
from khe_stage.daemon.net import protocol
from khe_stage.daemon.net.client import ControllerRefused, ControllerUnavailable, ReplayedReply, ReplyTimeout
from khe_stage.daemon.ops import realtime
from khe_stage.daemon.encrypted.component import Component, Where
from khe_stage.daemon.plant.record import CycleRecord, Fault, FaultKind, Phase
from khe_stage.daemon.plant.stats import RunStats

log = logging.getLogger("khe_stage.daemon")

# Request sequence numbers (protocol docstring): cycle k sends its pre-evaluation as
# SEQ_BASE + 2(k − k0) and its y column as SEQ_BASE + 2(k − k0) + 1, k0 the connection's
# first_cycle; the numbers below SEQ_BASE are warm-up exchanges before the clock starts.
SEQ_BASE = protocol.SEQ_BASE
WARMUP_EXCHANGES = SEQ_BASE - 1
cycle_of_seq = protocol.cycle_of_seq
# Signals that end a run: each stops the schedule after the current cycle, writes 0 A and leaves
# the summary.  SIGHUP too (a dropped SSH session), SIGQUIT and SIGABRT (kill -ABRT; an abort()
# inside C code kills the process, and the output stage's watchdog zeroes).  SIGPIPE is not a way
# out: Python ignores it, so a pipe or socket closing under the loop is an I/O error the loop
# handles (a lost controller is a fault, not an exit).  SIGKILL and SIGSTOP cannot be caught:
# they are the output stage's (drivers/output_stage.py).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT, signal.SIGABRT)
# The pre-evaluation for cycle k+1 must be complete by this fraction of cycle k's period.
PRE_DEADLINE_FRACTION = 0.95


class Detection:
    """What the loop makes of a ⊥: a fault, and 0 A.  The loop's one extension point for the
    paper's 'detection ignored' runs, whose policy lives behind the experiment fence
    (`tools.hazmat.unchecked.IgnoreDetection`); nothing here knows of it."""

    by_column = True  # the pre-evaluation asks for its reply by column (protocol: reply order)

    def bottom_faults(self, bottoms: set, phase: Phase, now: float) -> list[Fault]:
        """The faults of components newly found ⊥ in a reply."""
        return [Fault(FaultKind.BOTTOM, phase, tuple(sorted(bottoms, key=_order)), known_at=now)]

    def ignored(self, bottoms) -> bool:
        """Whether a cycle's ⊥s were recorded but not acted on (never, here)."""
        return False

    def row_sum(self, crypto, ex: "Exchange", i: int):
        """Row i's exact Dec+ accumulator in this exchange, or None where it failed."""
        return ex.acc.get(i)

    def latches_on(self, fault: Fault) -> bool:
        """Under ``on_fault: latch``, which faults latch: every one."""
        return True


class Exchange:
    """What one EVAL exchange brought back: per-row exact sums, ⊥s, timings, and its fault."""

    def __init__(self, cols: list[int], k: int | None = None, by_column: bool = False):
        self.cols = cols
        self.k = k
        self.by_column = by_column  # the reply comes a part per column (each: all rows, one pair)
        self.fault: Fault | None = None
        self.cells: set = set()  # (row, column) pairs received so far
        self.acc: dict = {}  # row -> exact Σ (ζ/3)_L z over the cells received, or None if any product failed
        self.parts: list = []  # the reply parts as received (a `Detection` policy may read them again)
        self.plains: dict = {}  # (row, j, θ) -> decrypted product (for the consistency check)
        self.bottoms: set = set()  # {Component}: Eval's reports and Dec's own findings
        self.enc_xi = None
        self.xi_plain = None
        self.enc_ms = self.wait_ms = self.dec_ms = 0.0

    def part_columns(self, part: protocol.Part) -> list[int]:
        """The columns a part carries: all of the request's (by row), or cols[part] (by column)."""
        if not self.by_column:
            return self.cols
        if not 0 <= part.part < len(self.cols):
            raise protocol.ProtocolError(protocol.E_MALFORMED, f"part {part.part} of a request for {len(self.cols)} columns")
        return [self.cols[part.part]]

    def check_new(self, part: protocol.Part, cols: list[int]) -> None:
        """A cell (row, column) may arrive once per exchange: a part repeated within it (replayed,
        or relabelled onto another) would be added twice into a sum of valid products."""
        cells = {(i, j) for i in part.rows for j in cols}
        if cells & self.cells:
            raise protocol.ProtocolError(protocol.E_MALFORMED, f"part {part.part} repeats products already received")
        self.cells |= cells

    def row_complete(self, i: int) -> bool:
        return all((i, j) in self.cells for j in self.cols)

    def absorb(self, part: protocol.Part, res: DecPlusResult) -> set:
        """Take in one reply part and its Dec+; return the components it newly found ⊥.  Partial
        sums over column subsets add exactly (a row's sum by column is the sum by row)."""
        before = set(self.bottoms)
        self.bottoms.update(Component(i, j, t, Where.EVAL) for i, j, t in part.eval_bottoms)
        evals = {(c.i, c.j, c.theta) for c in self.bottoms if c.where == Where.EVAL}
        self.bottoms.update(Component(i, j, t, w) for i, j, t, w in res.bottoms if w != Where.EVAL and (i, j, t) not in evals)
        self.parts.append(part)
        for i, v in res.acc.items():
            if i not in self.acc:
                self.acc[i] = v
            elif self.acc[i] is not None:
                self.acc[i] = None if v is None else self.acc[i] + v
        self.plains.update(res.plains)
        return self.bottoms - before


class _Output:
    """The DA of one cycle.  `fail` is the one way into a fault: it writes 0 A at once."""

    def __init__(self, loop: "PlantLoop", rec: CycleRecord):
        self.loop, self.rec = loop, rec

    def _write(self, amperes: float):
        try:
            self.loop.driver.write_current_a(amperes)
            applied, error = amperes, None
        except Exception as exc:  # the driver base class has already tried to write 0 A
            applied, error = 0.0, exc
        now = self.loop.now()
        rec = self.rec
        if rec.first_write_at is None:
            rec.first_write_at, rec.first_write_a = now, applied
        rec.u_a = applied
        return now, error

    def write(self, amperes: float, phase: Phase) -> None:
        """Write a valid current; after a fault in this cycle, or once the run is stopping, only
        0 A is ever written."""
        _, error = self._write(0.0 if self.rec.faults or self.loop._stop else amperes)
        if error is not None:
            self.fail(Fault(FaultKind.DRIVER, phase, detail=f"write failed: {error}", known_at=self.loop.now()))

    def fail(self, fault: Fault) -> None:
        rec = self.rec
        first = not rec.faults
        rec.faults.append(fault)
        if first:
            t, error = self._write(0.0)
            rec.zero_write_at = t
            if error is not None:
                log.error("driver: could not write 0 A: %s", error)
                rec.faults.append(Fault(FaultKind.DRIVER, fault.phase, detail=f"0 A write failed: {error}", known_at=t))


class PlantLoop:
    def __init__(self, settings, Ts: float, driver, crypto: PlantCrypto, design, reference, xi_bounds, u_bound_a: float, link, *,
                 clock=None, cyclelog=None, metrics=None, notifier=None, consistency=None, detection: Detection | None = None):
        """``settings`` is the config's daemon section (`config.DaemonConfig`), ``Ts`` the period in
        seconds, ``crypto`` the plant's Enc/Dec+ (`PlantCrypto`), ``link`` the controller link
        (`ControllerClient`, or an in-process stand-in), ``u_bound_a`` the decoding bound in amperes."""
        d = settings
        self.settings = settings
        self.Ts = Ts
        self.driver = driver
        self.design = design
        self.Phi = design.Phi
        self.m, self.n = self.Phi.shape
        self.u_row = design.u_row
        self.state_rows = [i for i in range(self.m) if i != self.u_row]
        self.rows_order = [self.u_row] + self.state_rows
        self.reference = reference
        self.xi_bounds = list(xi_bounds)
        self.u_bound = u_bound_a
        self.u_limit = float(getattr(driver, "max_current_a", math.inf))
        self.crypto = crypto
        self.width = crypto.pk.width
        self.clock = clock or realtime.MonotonicClock()  # how it waits is decided in run()
        self.now = self.clock.now
        self.detection = detection or Detection()
        self.link = link
        self._last_connect_error = None
        self.reply_deadline = d.reply_deadline_s
        self.state_deadline = d.state_deadline_s
        self.latch_policy = d.on_fault == "latch"
        self.reinit_after = d.reinit_after_cycles
        self.backoff0, self.backoff_max = d.reconnect_initial_s, d.reconnect_max_s
        self.cyclelog = cyclelog
        self.metrics = metrics
        self.notifier = notifier
        self.consistency = consistency
        self.x_check = np.zeros(design.n_state)  # x̌(0) = 0: e(−1) = w(−1) = 0, x̂ = 0, d̂ = 0
        self.latched = False
        self.stats = RunStats(self.Ts, on_episode_start=self._episode_started, on_episode_end=self._episode_ended)
        self._bounds_run = 0  # consecutive cycles in which the held state failed its bounds
        self._rearm_requests = self._rearm_taken = 0  # SIGUSR1s counted, and the count taken (`_take_rearm`)
        self._backoff = self.backoff0
        self._next_connect = 0.0
        self._stop = False
        self._journal = journal.RateLimited(log, burst=20, window_s=10.0, clock=lambda: self.clock.now())
        self._link_journal = journal.RateLimited(log, burst=10, window_s=10.0, clock=lambda: self.clock.now())
        self._connect_journal = journal.RateLimited(log, burst=3, window_s=10.0, clock=lambda: self.clock.now())
        self.last_connect_cause: str | None = None  # why the last failed connect failed (the summary's)
        self.stopped_by: str | None = None
        self._interrupted: str | None = None  # what stopped the schedule before its last cycle
        self._link_up_at_end: bool | None = None
        self._host_steal: tuple | None = None  # (seconds stolen, CPU-seconds of the run) on a real clock
        self.first_cycle = 0  # k0 of the current connection
        self.pre: Exchange | None = None
        self.rotation = None  # live key rotation (plant/rotation.py), set by make_plant_loop: its two hooks below

    # ---- control from outside -----------------------------------------------------------------
    def stop(self, signum=None, _frame=None):
        """Stop after the current cycle (a signal of `STOP_SIGNALS`, or a call); the summary says
        by what.  The current the cycle may still write is 0 A (`_Output.write`)."""
        self._stop = True
        if self.stopped_by is None:
            self.stopped_by = signal.Signals(signum).name if signum else "a stop request"

    def _thread_failed(self, args) -> None:
        """An exception in any other thread of this process: 0 A now, and the run ends (its
        summary says which thread).  The loop thread's own exceptions end `run` directly."""
        log.error("thread %s failed: %s: %s; output set to 0 A, the run stops", getattr(args.thread, "name", "?"),
                  args.exc_type.__name__, args.exc_value)
        self.stopped_by = f"an exception in thread {getattr(args.thread, 'name', '?')}"
        self._stop = True
        try:
            self.driver.write_current_a(0.0)
        except Exception as exc:  # noqa: BLE001 - the loop's own exit writes 0 A again
            log.error("driver: could not write 0 A: %s", exc)

    def rearm(self, *_):
        """Operator re-arm (SIGUSR1): clears every held fault and restarts x̌ from the measurement.

        Here only a request is counted (a signal handler runs between any two steps of a cycle);
        the next cycle takes it at its start (`_take_rearm`): the latch is cleared, the drive asked
        to reset its faults, and x̌ re-initialised from that cycle's measurement
        (`ControllerDesign.initial_state`).  **Bumpless, one cycle at 0 A:** that cycle's
        pre-evaluation was made from the held x̌, so the cycle writes 0 A (a LATCHED fault saying
        so) while the pre-evaluation of the re-initialised state is prepared; the first current
        after a re-arm is the next cycle's, from the re-initialised state (for a stage at rest,
        (K_p + K_i T_s) e: no derivative kick), never one from the held state."""
        self._rearm_requests += 1

    def _take_rearm(self) -> bool:
        """At a cycle's start: whether a re-arm was requested since the last one taken; if so,
        clear the latch and the held faults, and ask the drive to reset (only now, under latch)."""
        n = self._rearm_requests
        if n == self._rearm_taken:
            return False
        self._rearm_taken = n
        log.warning("re-armed by operator%s", " (was latched)" if self.latched else "")
        self.latched = False
        self._bounds_run = 0
        try:
            self.driver.reset_faults()  # a drive's fault reset
        except Exception as exc:  # noqa: BLE001 - the cycle then reads the drive's faults as usual
            log.error("driver: fault reset failed: %s", exc)
        return True

    # ---- connection ---------------------------------------------------------------------------
    def _ensure_connected(self, now: float, budget_s: float, first_cycle: int = 0) -> bool:
        """Connected, or (re)connect now unless backing off; the new connection's requests are
        numbered from ``first_cycle`` (protocol: sequence numbers)."""
        if self.link.connected:
            return True
        if now < self._next_connect:
            return False
        try:
            self.link.connect(now + budget_s, first_cycle=first_cycle)
            self.first_cycle = first_cycle
            self._link_journal.log(logging.INFO, "connected to controller at %s", self.link.address)
            self._last_connect_error = None
            self._backoff = self.backoff0
            return True
        except ControllerUnavailable as exc:
            # Why, from the first attempt: a new cause at once (a refused handshake as an error),
            # the same cause again rate-limited; the summary keeps the last one.
            why = str(exc)
            if why != self._last_connect_error:
                log.log(logging.ERROR if exc.refused else logging.WARNING, "%s", why)
            else:
                self._connect_journal.log(logging.WARNING, "%s (again)", why)
            self._last_connect_error = self.last_connect_cause = why
            self._next_connect = now + self._backoff
            self._backoff = min(2 * self._backoff, self.backoff_max)
            return False

    def _lost(self, why: str) -> None:
        self._link_journal.log(logging.WARNING, "controller connection lost: %s", why)  # a flapping link: a few lines
        self.link.close()
        self._next_connect = self.now() + self._backoff

    # ---- one exchange ---------------------------------------------------------------------------
    def _exchange(self, seq: int, cols: list, values, first_deadline: float, last_deadline: float, phase_of,
                  on_part=None, after_send=None, by_column: bool = False) -> Exchange:
        """One EVAL for the given columns: Enc, send, then every part as it comes, Dec+.

        ``on_part(ex, part)`` runs after each part is decrypted (the y column checks and actuates
        there); ``phase_of(ex)`` names the phase a link fault falls in.  A link fault ends the
        exchange and is left in ``ex.fault`` (a missed reply is known at its deadline).  With
        ``by_column`` the reply comes a part per column (protocol: EVAL's order)."""
        ex = Exchange(cols, by_column=by_column)
        t0 = self.now()
        ex.enc_xi = self.crypto.encrypt_xi(values)
        ex.xi_plain = self.crypto.last_plain
        ex.enc_ms = 1e3 * (self.now() - t0)
        deadline = first_deadline
        try:
            self.link.send_eval(seq, self.rows_order, cols, ex.enc_xi, self.width, by_column)
            if after_send is not None:
                after_send()  # own work that overlaps the controller's
            while True:
                t1 = self.now()
                part = self.link.read_part(seq, deadline, 1 if by_column else len(cols), self.width)
                t2 = self.now()
                ex.wait_ms += 1e3 * (t2 - t1)
                part_cols = ex.part_columns(part)
                ex.check_new(part, part_cols)
                res = self.crypto.dec_plus(part.rows, part_cols)
                ex.dec_ms += 1e3 * (self.now() - t2)
                new_bottoms = ex.absorb(part, res)
                if on_part is not None:
                    on_part(ex, part, new_bottoms)
                if ex.row_complete(self.u_row):
                    deadline = last_deadline
                if part.last or len(ex.cells) == self.m * len(cols):
                    break
            missing = [i for i in self.rows_order if not ex.row_complete(i)]
            if missing:
                what = f"rows {missing}" if not by_column else f"columns {[j for j in cols if any((i, j) not in ex.cells for i in self.rows_order)]}"
                ex.fault = Fault(FaultKind.REFUSED, phase_of(ex), detail=f"reply ended without {what}", known_at=self.now())
        except ReplyTimeout:
            ex.fault = Fault(FaultKind.TIMEOUT, phase_of(ex), detail=f"no reply by {1e3 * (deadline - t0):.2f} ms", known_at=deadline)
        except ControllerUnavailable as exc:
            self._lost(str(exc))
            ex.fault = Fault(FaultKind.LOST, phase_of(ex), detail=str(exc), known_at=self.now())
        except ReplayedReply as exc:  # key rotation: a part of another epoch, refused before Dec
            ex.fault = Fault(FaultKind.REPLAY, phase_of(ex), detail=str(exc), known_at=self.now())
        except (ControllerRefused, protocol.ProtocolError) as exc:
            if isinstance(exc, protocol.ProtocolError):
                self._lost(f"broken reply: {exc}")  # framing can no longer be trusted
            ex.fault = Fault(FaultKind.REFUSED, phase_of(ex), detail=str(exc), known_at=self.now())
        return ex

    def _check_rows(self, ex: Exchange, rows, new_bottoms: set, phase: Phase) -> list[Fault]:
        """Faults of some freshly decrypted rows: ⊥ anywhere, or a failed consistency check."""
        faults = []
        if new_bottoms:
            faults += self.detection.bottom_faults(new_bottoms, phase, self.now())
        if self.consistency is not None:
            failed = self.consistency.check(ex, rows)
            if failed:
                ex.bottoms.update(failed)
                faults.append(Fault(FaultKind.CONSISTENCY, phase, tuple(sorted(failed, key=_order)), known_at=self.now()))
        return faults

    def _row_value(self, pre: Exchange, main: Exchange, i: int) -> float | None:
        """ψ̌_i from the two exchanges' exact sums; None where either failed."""
        a, b = self.detection.row_sum(self.crypto, pre, i), self.detection.row_sum(self.crypto, main, i)
        return None if a is None or b is None else self.crypto.value(a + b)

    # ---- one cycle -------------------------------------------------------------------------------
    def cycle(self, k: int, t_sched: float) -> CycleRecord:
        t0 = self.now()
        rec = CycleRecord(k, t_sched, k * self.Ts, start_jitter_ms=1e3 * (t0 - t_sched))
        out = _Output(self, rec)
        pre, self.pre = self.pre, None
        xi = self._sense(rec, out, pre, rearmed=self._take_rearm())
        main = None
        if self._wants_y(rec, pre):
            main = self._exchange_y(rec, out, pre, xi, t_sched)
        if rec.first_write_at is None:  # nothing wrote: cannot happen, but never leave the DA as it was
            out.fail(Fault(FaultKind.REFUSED, Phase.U_ROW, detail="the cycle produced no current", known_at=self.now()))
        if not rec.faults:
            self._update(rec, out, pre, main, xi)
        self._after_fault(rec, xi)
        rec.bottoms = tuple(sorted((pre.bottoms if pre else set()) | (main.bottoms if main else set()), key=_order))
        rec.ignored = self.detection.ignored(rec.bottoms)
        rec.dhat_a = float(self.x_check[self.design.dhat_index]) if self.design.dhat_index is not None else math.nan
        # ---- prepare the next cycle ----
        t_pre = self.now()
        self.pre = self._pre_phase(k + 1, t_sched)
        rec.pre_ms = 1e3 * (self.now() - t_pre)
        rec.pre_wait_ms, rec.pre_dec_ms = self.pre.wait_ms, self.pre.dec_ms
        self.crypto.refill()  # a no-op unless the pre-evaluation could not run
        if self.rotation is not None:
            # one small step of the next epoch's preparation, only in a period with room left
            self.rotation.idle(self, k, until=t_sched + self.Ts - self.rotation.idle_reserve_s)
        rec.cycle_ms = 1e3 * (self.now() - t0)
        return rec

    def _sense(self, rec: CycleRecord, out: _Output, pre: Exchange | None, rearmed: bool = False):
        """Read y, build ξ, and take over the pre-evaluation; any fault zeroes now.  In the cycle
        that takes a re-arm, x̌ is re-initialised from this y and the cycle held at 0 A (`rearm`)."""
        r = rec.r_m = self.reference(rec.t_s)
        try:
            y = self.driver.read_position_m()
            reported = self.driver.faults()
        except Exception as exc:
            y, reported = math.nan, []
            out.fail(Fault(FaultKind.DRIVER, Phase.SENSE, detail=f"read failed: {exc}", known_at=self.now()))
        for f in reported:
            out.fail(Fault(FaultKind.DRIVER, Phase.SENSE, detail=str(f), known_at=self.now()))
        if reported and not self.latch_policy:
            self.driver.reset_faults()  # resume: the device is asked to recover by itself (rate-limited there)
        rec.y_m = y
        if rearmed and not math.isnan(y):
            self.x_check = self.design.initial_state(r, y)
            rec.reinitialised = True
            log.warning("controller state re-initialised from the measurement (y = %.6g m)", y)
        xi = np.concatenate([self.x_check, [r, y]])
        rec.u_plain_a = float(self.Phi[self.u_row] @ xi) if not math.isnan(y) else math.nan
        if not rec.faults:
            for j, (v, b) in enumerate(zip(xi, self.xi_bounds)):
                if not abs(v) <= b:  # also catches NaN
                    out.fail(Fault(FaultKind.BOUNDS, Phase.SENSE, detail=f"|ξ_{j + 1}| = |{v:.6g}| > {b:g} ({self.design.xi_names[j]})",
                                   known_at=self.now()))
                    break
        if self.latched:
            out.fail(Fault(FaultKind.LATCHED, Phase.SENSE, detail="held at 0 A until re-armed (SIGUSR1)", known_at=self.now()))
        elif rearmed:
            out.fail(Fault(FaultKind.LATCHED, Phase.SENSE, known_at=self.now(),
                           detail="re-armed: 0 A for this cycle, whose pre-evaluation is the held state's; the next one "
                                  "runs from the state re-initialised from this measurement"))
        if pre is None or pre.k != rec.k:
            out.fail(Fault(FaultKind.LOST, Phase.PRE, detail="no pre-evaluation for this cycle", known_at=self.now()))
        elif pre.fault is not None:
            out.fail(pre.fault.with_known_at(self.now()))  # found last period; it zeroes at this sample
        elif not self.link.connected:
            out.fail(Fault(FaultKind.LOST, Phase.SENSE, detail="not connected", known_at=self.now()))
        return xi

    def _wants_y(self, rec: CycleRecord, pre: Exchange | None) -> bool:
        """Whether the cycle requests its y column: without a fault, and also when its only faults
        are what its pre-evaluation detected (⊥, consistency) or the latch — the output stays at
        0 A (`_Output`), but the y column is checked, so that every attacked (i, j, θ) of the cycle
        is named.  Not when y is unknown or out of its bound, the driver failed, there is no
        connection, or the pre-evaluation did not come back whole (a timeout: a late controller
        is not given more work)."""
        if not rec.faults:
            return True
        if pre is None or pre.k != rec.k or not self.link.connected:
            return False
        return all(f.kind is FaultKind.LATCHED or (f.phase is Phase.PRE and f.kind in (FaultKind.BOTTOM, FaultKind.CONSISTENCY))
                   for f in rec.faults)

    def _exchange_y(self, rec: CycleRecord, out: _Output, pre: Exchange, xi, t_sched: float) -> Exchange:
        """The y column: every part checked as it arrives; the u row actuates (unless the cycle
        has already faulted: then it is only checked)."""
        actuated = []

        def phase_of(ex):
            return Phase.STATE_ROWS if actuated else Phase.U_ROW

        def on_part(ex, part, new_bottoms):
            phase = phase_of(ex)
            for f in self._check_rows(ex, list(part.rows), new_bottoms, phase):
                out.fail(f)
            if self.u_row in part.rows and not actuated:
                actuated.append(True)
                self._actuate(rec, out, pre, ex)

        yc = self.design.y_column
        main = self._exchange(protocol.seq_of(rec.k, True, self.first_cycle), [yc], [xi[yc]], t_sched + self.reply_deadline,
                              t_sched + self.state_deadline, phase_of, on_part=on_part)
        if main.fault is not None:
            out.fail(main.fault)
        rec.enc_ms, rec.wait_u_ms, rec.dec_ms = main.enc_ms, main.wait_ms, main.dec_ms
        rec.enc_y1, rec.enc_y2 = int(main.enc_xi[0][0].eps), int(main.enc_xi[0][1].eps)
        return main

    def _actuate(self, rec: CycleRecord, out: _Output, pre: Exchange, main: Exchange) -> None:
        # a faulted pre-evaluation's sums are partial or ⊥: no ǔ from them (the cycle is at 0 A)
        u = self._row_value(pre, main, self.u_row) if pre.fault is None else None
        rec.u_check_a = math.nan if u is None else u
        if rec.faults:
            return  # already at 0 A
        if u is None or not abs(u) <= self.u_bound:
            out.fail(Fault(FaultKind.BOUNDS, Phase.U_ROW, detail=f"|ǔ| = |{u}| A > u_bound_amperes {self.u_bound:g} A", known_at=self.now()))
            return
        u_applied = min(self.u_limit, max(-self.u_limit, u))
        rec.saturated = u_applied != u
        out.write(u_applied, Phase.U_ROW)

    def _update(self, rec: CycleRecord, out: _Output, pre: Exchange, main: Exchange, xi) -> None:
        """x̌(t+1) from the state rows (all decrypted and checked by now)."""
        values = [self._row_value(pre, main, i) for i in self.state_rows]
        new_x = np.array([math.nan if v is None else v for v in values], dtype=float)
        for j, (v, b) in enumerate(zip(new_x, self.xi_bounds)):
            if not abs(v) <= b:
                out.fail(Fault(FaultKind.BOUNDS, Phase.UPDATE, detail=f"|x̌_{j + 1}(t+1)| = |{v:.6g}| > {b:g} ({self.design.xi_names[j]})",
                               known_at=self.now()))
                return
        if rec.saturated:
            new_x = self.design.anti_windup(new_x, xi, rec.u_check_a, rec.u_a)
        self.x_check = new_x

    def _after_fault(self, rec: CycleRecord, xi) -> None:
        """Latch, or count the held state's own failures and re-initialise it (docstring).  A
        re-arm re-initialises in `_sense`, before this cycle's ξ is built."""
        f = rec.fault
        if f is None:
            self._bounds_run = 0
        elif f.kind is FaultKind.BOUNDS and (f.phase is not Phase.SENSE or self._state_bound_failed(xi)):
            self._bounds_run += 1  # the held x̌ itself is out of range (not y, not r)
        elif f.kind in (FaultKind.BOTTOM, FaultKind.CONSISTENCY):
            self._bounds_run = 0  # an attack: never re-initialise in answer to it
        # the first fault that is not the latch's own hold (in a re-arm's cycle, a ⊥ latches again)
        self._latch_on(next((g for g in rec.faults if g.kind is not FaultKind.LATCHED), None))
        if not self.latch_policy and self.reinit_after and self._bounds_run >= self.reinit_after:
            if not math.isnan(rec.y_m):
                self.x_check = self.design.initial_state(rec.r_m, rec.y_m)
                rec.reinitialised = True
                self._bounds_run = 0
                log.warning("controller state re-initialised from the measurement (y = %.6g m)", rec.y_m)

    def _latch_on(self, f: Fault | None) -> None:
        """Policy 'latch': the first fault (of any kind, an overrun too) holds 0 A until re-armed."""
        if (f is not None and self.latch_policy and not self.latched and f.kind is not FaultKind.LATCHED
                and self.detection.latches_on(f)):
            self.latched = True
            log.warning("latched at 0 A after %s; SIGUSR1 re-arms", f)

    def _state_bound_failed(self, xi) -> bool:
        n = self.design.n_state
        return any(not abs(v) <= b for v, b in zip(xi[:n], self.xi_bounds[:n]))

    def _pre_phase(self, k: int, t_sched: float, seq: int | None = None) -> Exchange:
        """Evaluate the columns known before cycle k samples: x̌(t) and r(t)."""
        cols = self.design.known_columns
        if self.rotation is not None:
            self.rotation.before_request(self, k)  # at the agreed cycle: the next epoch's key set (a pointer swap)
        now = self.now()
        if self.link.connected and seq is None and protocol.seq_of(k, True, self.first_cycle) > protocol.SEQ_LIMIT:
            log.info("sequence numbers used up: a new connection numbered from cycle %d", k)
            self.link.close()
            self._next_connect = 0.0
        if not self._ensure_connected(now, max(1e-3, t_sched + 0.5 * self.Ts - now), first_cycle=k):
            ex = Exchange(cols, k)
            ex.fault = Fault(FaultKind.LOST, Phase.PRE, detail="not connected", known_at=now)
            return ex
        values = list(self.x_check) + [self.reference(k * self.Ts)]
        deadline = t_sched + PRE_DEADLINE_FRACTION * self.Ts
        # The next period's Enc randomizers are prepared while the controller evaluates.
        # By column: the controller's first part then waits for one column's verification, not
        # six, and the plant decrypts each part while the next is evaluated (unless the ⊥ policy
        # needs whole rows: `Detection.by_column`).
        ex = self._exchange(protocol.seq_of(k, False, self.first_cycle) if seq is None else seq, cols, values, deadline, deadline,
                            lambda ex: Phase.PRE, after_send=self.crypto.refill, by_column=self.detection.by_column)
        ex.k = k
        if ex.fault is None:
            faults = self._check_rows(ex, self.rows_order, set(ex.bottoms), Phase.PRE)
            ex.fault = faults[0] if faults else None
            if len(faults) > 1:  # ⊥ and a consistency failure together: name both
                ex.fault = Fault(FaultKind.BOTTOM, Phase.PRE, faults[0].components + faults[1].components, known_at=faults[0].known_at)
        return ex

    # ---- the journal -------------------------------------------------------------------------
    # One line per episode as it begins and ends, rate-limited (journal.RateLimited): a storm of
    # short episodes on a bad day costs a few lines and a count, never a line per cycle.
    @staticmethod
    def _episode_what(ep) -> str:
        c = ep.component
        return ep.kind.value + (f" (i, j, θ) = ({c.i}, {c.j}, {c.theta}) at {c.where}" if c is not None else "")

    def _episode_started(self, ep) -> None:
        what = self._episode_what(ep)
        self._journal.log(logging.WARNING, "fault episode: %s from t = %.2f s (cycle %d)%s", what, ep.t_s, ep.first_k,
                          " [detection ignored]" if ep.ignored else "")

    def _episode_ended(self, ep) -> None:
        what = self._episode_what(ep)
        self._journal.log(logging.INFO, "fault episode ended: %s, %d cycles from t = %.2f s", what, ep.cycles, ep.t_s)

    # ---- the scheduler -----------------------------------------------------------------------
    def _report(self, rec: CycleRecord) -> None:
        """Metrics and the watchdog: part of the period's work (an overrun check follows)."""
        if self.metrics is not None:
            self.metrics.cycle_done(rec)
        if self.notifier is not None:
            self.notifier.cycle_done(rec.k)

    def _record(self, rec: CycleRecord) -> None:
        """The finished record, overrun included, to the summary and the log (a queue)."""
        self.stats.add(rec)
        if self.cyclelog is not None:
            self.cyclelog.append(rec)
        if self.metrics is not None:  # the state panels: link, latch, open episodes (after this cycle)
            open_kinds: dict = {}
            for kind, _component in self.stats.episodes.open:
                open_kinds[kind.value] = open_kinds.get(kind.value, 0) + 1
            self.metrics.state(self.link.connected, self.latched, open_kinds)

    def run(self, duration_s: float, connect_timeout_s: float = 10.0, pending_stop=None) -> dict:
        """Configure (signals, realtime), activate (connect, enable the driver, warm up), run the
        schedule for ``duration_s``, then deactivate: 0 A, driver disabled — whatever happened.
        ``pending_stop()``, if given, names a stop signal the caller received before the loop's
        handlers took over (`shutdown.StopSignals.pending`): the loop then stops at once."""
        rt = self.settings.realtime
        handlers = {}
        previous_hook = threading.excepthook
        # the handlers first: realtime.apply starts a process, and a signal that lands in its
        # at-fork callbacks would otherwise be swallowed (shutdown.py)
        try:
            for sig in STOP_SIGNALS:
                handlers[sig] = signal.signal(sig, self.stop)
            handlers[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, self.rearm)
        except ValueError:
            pass  # not the main thread (a test driving the loop from a worker): no signals
        name = pending_stop() if pending_stop is not None else None
        if name is not None:
            self.stop(signal.Signals[name])
        rt_state = None
        try:
            rt_state = realtime.apply(rt, "daemon")
            if isinstance(self.clock, realtime.MonotonicClock):
                self.clock.spin_s = rt.spin_before_deadline_s if rt_state.spin else 0.0
            if hasattr(self.link, "spin"):
                self.link.spin = rt_state.spin
            realtime.bound_gil_handover()
            previous_hook, threading.excepthook = threading.excepthook, self._thread_failed
            # The log's, the metrics', the driver's threads at a realtime priority below the loop's,
            # before the warm-up and again for any the activation started; not in virtual time,
            # where the loop never blocks and a helper below it would never run.
            real_time = isinstance(self.clock, realtime.MonotonicClock)
            if real_time:
                realtime.cover_threads(rt, rt_state)
            if not self._stop:  # (stopped before it began: no activation, no cycle)
                self._activate(connect_timeout_s)
            if real_time:
                realtime.cover_threads(rt, rt_state)
            # no full collection here: it would hold the GIL from a CAN heartbeat thread for tens of
            # milliseconds; make_plant_loop collected before the driver started any thread
            realtime.freeze_gc(rt.gc_freeze, collect=False)
            steal0, t0 = realtime.host_steal_s() if real_time else None, self.now()
            try:
                self._schedule(int(round(duration_s / self.Ts)))
            finally:
                steal1 = realtime.host_steal_s() if real_time else None
                if steal0 is not None and steal1 is not None:
                    self._host_steal = (steal1 - steal0, max(1e-9, self.now() - t0) * (os.cpu_count() or 1))
        finally:
            for step in (lambda: self.driver.write_current_a(0.0), self.driver.disable):
                try:  # each step, whatever the one before did: the rest of the shut-down must run
                    step()
                except Exception as exc:  # noqa: BLE001 - the output stage / drive zero by themselves
                    log.error("driver: %s at the end of the run", exc)
            realtime.unfreeze_gc(rt.gc_freeze)
            self._link_up_at_end = bool(self.link.connected)
            self.link.close()
            self.stats.finish()
            if self.rotation is not None:
                self.rotation.close()  # the generator stopped, every epoch's keys erased
            if rt_state is not None:
                rt_state.release()
            threading.excepthook = previous_hook
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
        return self.summary(rt_state)

    def _activate(self, connect_timeout_s: float) -> None:
        give_up = self.now() + connect_timeout_s
        while not self.link.connected and self.now() < give_up and not self._stop:
            self._next_connect = 0.0
            if not self._ensure_connected(self.now(), 0.5):
                self.clock.sleep_until(self.now() + 0.05)
        self._backoff = self.backoff0
        self.crypto.refill()
        self.driver.enable()
        # Warm-up: a few full exchanges before the clock starts, so that the first cycles do not
        # pay for cold caches and first-time allocations in either process.
        for seq in range(1, 1 + WARMUP_EXCHANGES):
            if self.link.connected:
                self._pre_phase(0, self.now(), seq=seq)
                self.crypto.refill()

    def _schedule(self, n_cycles: int) -> None:
        """Cycles at t_0 + k T_s (absolute deadlines); an overrun zeroes and skips ahead."""
        self.pre = self._pre_phase(0, self.now())
        self.crypto.refill()
        # the schedule starts once cycle 0's pre-evaluation is in hand, not a fixed period after
        # it began: a slow first exchange must not make cycle 0 start late and overrun
        t_start = self.t_start = self.now() + 0.2 * self.Ts
        if self.notifier:
            self.notifier.ready(f"running {n_cycles} cycles")
        k = 0
        while k < n_cycles and not self._stop:
            t_sched = t_start + k * self.Ts
            self.clock.sleep_until(t_sched)
            rec = self.cycle(k, t_sched)
            self._report(rec)
            next_k = k + 1
            next_deadline = t_start + next_k * self.Ts
            if self.now() > next_deadline:
                # Overrun: the current written this cycle has outlived its period, so 0 A now
                # (never a stale command); count every period whose sample is skipped, and go on
                # at the next deadline still in the future rather than bursting.
                first, missed = not rec.faults, rec.timed_out
                _Output(self, rec).fail(Fault(FaultKind.OVERRUN, Phase.SCHEDULE, detail="the cycle ended after the next period began",
                                              known_at=next_deadline))
                self._latch_on(rec.fault)
                next_k = int(math.floor((self.now() - t_start) / self.Ts)) + 1
                self.stats.skipped(k + 1, next_k - k - 1)
                if self.metrics is not None:
                    self.metrics.overrun(next_k - k - 1, newly_missed=not missed, zeroed_by_it=first)
                # The pre-evaluation was for a skipped cycle: redo it in the time left before the
                # next deadline (if that is too short, the next cycle is zeroed).
                self.pre = self._pre_phase(next_k, t_start + (next_k - 1) * self.Ts)
            self._record(rec)
            k = next_k
        if k < n_cycles:
            self._interrupted = self.stopped_by

    def summary(self, rt_state=None, **extra) -> dict:
        """The run's summary (plant/stats.py) with its verdict (plant/verdict.py)."""
        rt = {"fifo": rt_state.fifo, "wait": rt_state.wait, "refused": list(rt_state.refused)} if rt_state else None
        steal = {}
        if self._host_steal is not None:  # how quiet the host was (realtime.host_steal_s)
            steal = {"host_steal_s": self._host_steal[0], "host_steal_fraction": self._host_steal[0] / self._host_steal[1]}
        s = self.stats.summary(extra={"realtime": rt, "key_bits": self.crypto.pk.bits, "kernel": self.crypto.kernel_name,
                                      "arith": self.crypto.arith, "controller": self.design.kind,
                                      "interrupted": self._interrupted, "link_up_at_end": self._link_up_at_end,
                                      "last_connect_error": self.last_connect_cause, **steal,
                                      **({"rotation": self.rotation.summary()} if self.rotation is not None else {}), **extra})
        return verdict.judge(s, self.settings.verdict)


def _order(c: Component):
    return (c.i, c.j, c.theta, c.where)
