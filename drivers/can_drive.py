"""The CAN back end (`can`): a CANopen CiA 402 servo drive in cyclic synchronous torque mode.

**Configure (open, no torque)**, with the `canopen` library and the drive's EDS/DCF
(``driver.can.eds``): NMT pre-operational; a drive found in *fault* is refused with its error code
(0x603F), never reset unattended; then by SDO, each value read back and compared, naming
index:sub-index when the drive refuses it or answers differently:

    0x6060        modes of operation = 10 (cyclic synchronous torque)
    0x1005/0x1006 SYNC COB-ID 0x080, communication cycle period = controller.Ts (µs)
    0x1400/0x1600 RPDO1: controlword 0x6040 (u16), target torque 0x6071 (i16, ‰ of rated torque);
                  transmission type 255 (applied on receipt) or 1 (applied at SYNC), `rpdo_applies`
    0x1800/0x1A00 TPDO1: statusword 0x6041 (u16), position actual value 0x6064 (i32), on every SYNC
    0x1017        the drive's heartbeat, every `drive_heartbeat_ms`
    0x1016:01     the drive consumes ours: node `master_node_id`, lost after C (the watchdog, below)
    0x6007        abort connection option: what the drive does on its own when we are gone

then NMT operational, controlword Shutdown (0x06): *ready to switch on*, power stage off.

**Activate (enable)** walks the state machine to *operation enabled*: Shutdown 0x06, Switch On
0x07, Enable Operation 0x0F, each step confirmed by the statusword.  Deactivate: torque 0,
Shutdown; close: NMT pre-operational too.

**Who owns the receive path.**  canopen's notifier thread serves the set-up (SDO, NMT); then it
is stopped and the loop's own thread reads the bus directly: each cycle sends SYNC and waits for
TPDO1 with ``bus.recv``, handling EMCY and heartbeat frames met on the way.  The notifier path
adds a thread hand-off to every reply: `khe-stage bench-can` (README) measured it 1.02–1.20× the
direct path's median round trip (+9 to +69 µs); the direct path also keeps the cycle on one thread.

**How 0 A reaches the motor in time.**  With ``rpdo_applies: on_receipt`` (transmission type 255,
the default) a target written by the loop — 0 A at a fault included — acts when the frame
arrives, about 0.1 ms at 1 Mbit/s.  A drive that applies RPDOs only at SYNC
(``rpdo_applies: at_sync``, type 1) would hold a fault's 0 A until the next period's SYNC, up to
10 ms late; so in that mode every write is followed at once by its own SYNC (and its TPDO is read
as the confirmation), which applies the target within the same bound.

**Faults, per CiA 301/402.**  An EMCY whose error register (byte 2) is non-zero is an error: it
forces 0 A and is a `DriverFault("EMCY", code)` until the drive sends EMCY 0x0000 ("error reset
or no error"), which clears them; an EMCY with error register 0 is a warning, said in the log and
never forcing 0 A.  The statusword's fault bit (*fault*, *fault reaction active*), a drive that
left *operation enabled* while enabled, a drive heartbeat missing for 3 × `drive_heartbeat_ms`,
or a heartbeat saying it left NMT operational, are faults too.  `reset_faults()` (the loop calls
it on re-arm under ``on_fault: latch``, and by itself under ``resume``, at most every
`fault_reset_retry_s`) walks the standard's transitions, one step per cycle, with torque 0:
controlword 0x80 (a rising edge of bit 7; 0x00 first if bit 7 was already set), then Shutdown
0x06, Switch On 0x07, Enable Operation 0x0F.

**The drive's heartbeat consumer is the output watchdog.**  A current stands at most
``daemon.watchdog_ms`` (W, passed as ``watchdog_s``) after the loop stops calling the driver,
whether the loop stalls with the process alive or the process dies or is stopped.  Three numbers
make the bound, each derived at open() from W, the loop period Ts (``controller.Ts``) and the
configured keys, which act as upper limits:

    consumer time  C = min(drive_consumer_timeout_ms, ⌊W/3⌋)   whole ms, written to 0x1016:01
    loop stall     S = min(loop_stall_s, W − C)
    heartbeat      P = min(master_heartbeat_ms, C/3)

The daemon produces its heartbeat (0x700 + `master_node_id`) from a thread of its own every P —
but while a non-zero current stands, only while the loop has called the driver (a read or a write)
within the last S.  So the last heartbeat leaves less than S after the loop's last call, and the
drive, missing heartbeats for C, takes its 0x6007 action: the current stands at most
S + C ≤ W after the last call (a process that is killed or stopped takes its heartbeat with
it, so then C after that moment, and still S + C after its last call at most), plus the drive's
own reaction (its consumer's resolution: the simulated drive checks every 2 ms; with 0x6007 = 3
a real drive's quick-stop ramp).  Defaults (W = 30 ms, Ts = 10 ms): C = 10 ms, S = 20 ms,
P = 3.3 ms.

Why these: S must exceed the longest gap between the loop's calls, one period, or a running loop
would stop its own heartbeat; a whole period more covers a late start (beside CPU-bound processes
cycles were seen to start up to 20–30 ms late), so open() requires S ≥ 2·Ts (W ≥ 3·Ts with the
defaults).  P ≤ C/3 lets two heartbeats in a row be late or lost
before the drive acts (the heartbeat thread's own jitter, or ticks skipped while the loop ran a
little late).  C is the heartbeat thread's margin, S the loop's: a FIFO thread above the loop
needs little, a loop that must not trip on a late period needs more, so C takes a third of W.  open()
refuses, with a one-line error naming the keys, S < 1.5·Ts, C < 3 ms (a heartbeat under 1 ms) and
0x6007 = 0 (a drive that does nothing when the heartbeat stops bounds nothing).  0x6007 = 2 (the
default, disable voltage) leaves no fault to reset, so a restarted daemon can enable it again.

**The heartbeat thread runs at a realtime priority.**  When the thread that opens the driver, or
later enables it (the daemon's loop, after `realtime.apply`), runs SCHED_FIFO at priority p, the
heartbeat thread puts itself (``os.sched_setscheduler(0, ...)`` from inside: on Linux it applies
to the calling thread only) under SCHED_FIFO at p + 1, capped at 99; it goes back to SCHED_OTHER
when the caller is not FIFO.  It waits with blocking sleeps (``Event.wait``) on absolute
``time.monotonic`` deadlines, never spinning, and after a late wake-up it skips the missed
deadlines instead of sending a burst.  It is the only thread the driver leaves behind: canopen's
notifier thread serves the set-up and is stopped (open() fails if it does not end), and python-can
starts none for the buses used here (socketcan, virtual).  A simulated drive (``simulate_drive``)
stands for another device: its threads are not the driver's and are not raised.

**SYNC after skipped periods.**  SYNC goes out when the loop reads, once per period; an overrun
skips periods and so skips their SYNCs.  The overrun path has already written 0 A (applied on
receipt), so the drive holds 0 A through the gap.  A drive that supervises SYNC against 0x1006
may report a SYNC error by EMCY (often 0x8700): that is an error EMCY like any other (0 A until
it clears).  The simulated drive does not supervise SYNC.

Current → torque: ‰ = 1000 · I / rated_current (torque ∝ current in the drive's current loop).
"""
from __future__ import annotations

import logging
import math
import os
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can

from khe_stage.daemon.ops.journal import RateLimited

from .base import Driver, DriverError, DriverFault
from .scaling import EncoderScale, Unwrap32

log = logging.getLogger("khe_stage.drivers.can")

CW_DISABLE_VOLTAGE, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OP, CW_FAULT_RESET = 0x00, 0x06, 0x07, 0x0F, 0x80
MODE_CST = 10
SYNC_COB = 0x080
NMT_OPERATIONAL, NMT_PREOP_CMD, NMT_START_CMD = 0x05, 0x80, 0x01
TRANS_ON_RECEIPT, TRANS_EVERY_SYNC = 255, 1
RPDO1_MAP = (0x60400010, 0x60710010)  # controlword u16, target torque i16
TPDO1_MAP = (0x60410010, 0x60640020)  # statusword u16, position actual value i32
HEARTBEAT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}

# The objects the driver configures or maps; the EDS must have them all.
REQUIRED_OBJECTS = {
    0x1005: "COB-ID SYNC", 0x1006: "communication cycle period", 0x1016: "consumer heartbeat time",
    0x1017: "producer heartbeat time", 0x1400: "RPDO1 communication", 0x1600: "RPDO1 mapping",
    0x1800: "TPDO1 communication", 0x1A00: "TPDO1 mapping", 0x6007: "abort connection option code",
    0x603F: "error code", 0x6040: "controlword", 0x6041: "statusword", 0x6060: "modes of operation",
    0x6061: "modes of operation display", 0x6064: "position actual value", 0x6071: "target torque",
}


DEFAULT_WATCHDOG_S = 0.030  # daemon.watchdog_ms's default, for a driver created without it
STALL_PERIODS = 2.0  # the loop-stall gate S is at least this many loop periods (module docstring)
MIN_HEARTBEAT_MS = 1.0  # our heartbeat period P is at least this (so the consumer time C ≥ 3 ms)


@dataclass(frozen=True)
class WatchdogTiming:
    """The three numbers behind the output watchdog on CAN (module docstring)."""

    consumer_ms: int  # C: 0x1016:01, the drive acts when our heartbeat is missing this long
    stall_s: float  # S: while a current stands, the heartbeat stops when the loop has not called for this long
    heartbeat_s: float  # P: our heartbeat period

    @property
    def bound_s(self) -> float:
        """How long a current stands at most after the loop's last call (the drive's own reaction aside)."""
        return self.stall_s + self.consumer_ms / 1000.0


def watchdog_timing(section: dict, watchdog_s: float, period_s: float) -> WatchdogTiming:
    """C, S and P from ``daemon.watchdog_ms`` (``watchdog_s``), the loop period and the
    ``driver.can`` keys (upper limits); a `DriverError` naming the keys when they cannot meet
    the bound."""
    w_ms, ts_ms = watchdog_s * 1e3, period_s * 1e3
    if section["abort_connection_option"] == 0:
        raise DriverError(f"can: driver.can.abort_connection_option is 0 (the drive does nothing when our heartbeat stops), "
                          f"so daemon.watchdog_ms ({w_ms:g} ms) cannot bound the current: use 1 (fault), 2 (disable voltage) "
                          "or 3 (quick stop)")
    consumer_ms = min(int(section["drive_consumer_timeout_ms"]), math.floor(w_ms / 3 + 1e-9))
    if consumer_ms < 3 * MIN_HEARTBEAT_MS:
        raise DriverError(f"can: daemon.watchdog_ms ({w_ms:g} ms) and driver.can.drive_consumer_timeout_ms "
                          f"({section['drive_consumer_timeout_ms']} ms) leave the drive a consumer time of {consumer_ms} ms: "
                          f"at least {3 * MIN_HEARTBEAT_MS:g} ms is needed (our heartbeat, a third of it, at least "
                          f"{MIN_HEARTBEAT_MS:g} ms)")
    need_ms = STALL_PERIODS * ts_ms
    if section["loop_stall_s"] * 1e3 < need_ms - 1e-9:
        raise DriverError(f"can: driver.can.loop_stall_s ({section['loop_stall_s'] * 1e3:g} ms) is below {STALL_PERIODS:g} × "
                          f"controller.Ts ({need_ms:g} ms): a loop calling the driver once per period would stop its own heartbeat")
    stall_ms = min(section["loop_stall_s"] * 1e3, w_ms - consumer_ms)
    if stall_ms < need_ms - 1e-9:
        least_w = min(math.ceil(1.5 * need_ms), need_ms + section["drive_consumer_timeout_ms"])  # W − min(C, ⌊W/3⌋) ≥ need
        raise DriverError(f"can: daemon.watchdog_ms ({w_ms:g} ms) is too short for controller.Ts ({ts_ms:g} ms): the loop-stall "
                          f"gate (driver.can.loop_stall_s, at most watchdog_ms − consumer time {consumer_ms} ms = "
                          f"{w_ms - consumer_ms:g} ms) must be at least {STALL_PERIODS:g} × Ts = {need_ms:g} ms; "
                          f"set daemon.watchdog_ms ≥ {least_w:g} ms or a shorter controller.Ts")
    heartbeat_ms = min(float(section["master_heartbeat_ms"]), consumer_ms / 3.0)
    return WatchdogTiming(consumer_ms, stall_ms / 1e3, heartbeat_ms / 1e3)


def next_deadline(deadline: float, now: float, period: float) -> float:
    """The heartbeat's next deadline after ``deadline``: one period on, on the same grid of
    absolute times; a thread woken a period or more late (starved, or its process stopped) goes
    to the first grid point after ``now`` instead of sending a burst to catch up."""
    deadline += period
    if deadline <= now:
        deadline += (math.floor((now - deadline) / period) + 1) * period
    return deadline


def fifo_priority_for_heartbeat() -> int | None:
    """The heartbeat thread's SCHED_FIFO priority when the calling thread runs SCHED_FIFO at p:
    p + 1, capped at 99 (None: the caller is not FIFO).

    Why above the loop: two SCHED_FIFO threads of equal priority on one CPU run in turn only when
    the running one blocks, and a loop that spins (``realtime.wait: spin``) or runs a long cycle
    would keep a same-priority heartbeat from running at all — the drive would then stop a healthy
    loop.  One above, the heartbeat preempts the loop for the few microseconds a frame takes and
    blocks again, so it cannot starve the loop.  It still needs the GIL, which the loop hands over
    within the switch interval (`realtime.bound_gil_handover`); a loop that stalls holding the GIL
    stops the heartbeat, as a stalled loop should."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return None
        return min(99, os.sched_getparam(0).sched_priority + 1)
    except (AttributeError, OSError):  # not Linux
        return None


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword encodes (bits 6, 5, 3, 2, 1, 0)."""
    for mask, value, name in ((0x4F, 0x00, "not ready to switch on"), (0x4F, 0x40, "switch on disabled"),
                              (0x6F, 0x21, "ready to switch on"), (0x6F, 0x23, "switched on"),
                              (0x6F, 0x27, "operation enabled"), (0x6F, 0x07, "quick stop active"),
                              (0x4F, 0x0F, "fault reaction active"), (0x4F, 0x08, "fault")):
        if statusword & mask == value:
            return name
    return "unknown"


def next_controlword(state: str, previous_cw: int) -> int:
    """The controlword that moves a drive in ``state`` one step toward *operation enabled*."""
    if state in ("fault", "fault reaction active"):
        return CW_DISABLE_VOLTAGE if previous_cw & 0x80 else CW_FAULT_RESET  # bit 7 must rise
    return {"switch on disabled": CW_SHUTDOWN, "ready to switch on": CW_SWITCH_ON,
            "switched on": CW_ENABLE_OP, "operation enabled": CW_ENABLE_OP,
            "quick stop active": CW_DISABLE_VOLTAGE}.get(state, CW_SHUTDOWN)


class CanDriver(Driver):
    name = "can"

    def __init__(self, section: dict, stage_params=None, period_s: float = 0.01, watchdog_s: float | None = None):
        super().__init__()
        self.s = section
        self.watchdog_s = DEFAULT_WATCHDOG_S if watchdog_s is None else float(watchdog_s)
        self.timing: WatchdogTiming | None = None  # derived at open()
        self.max_current_a = section["max_current_amperes"]
        self.node_id = section["node_id"]
        self.period_s = period_s
        self.encoder_scale = EncoderScale(section["counts_per_rev"], section["lead_m"], section["position_sign"])
        self.stage_params = stage_params
        self.bus: can.BusABC | None = None
        self.network = None  # canopen's, for the set-up only
        self.sim_node = None
        self.controlword = CW_SHUTDOWN
        self.statusword = 0
        self._last_raw = 0
        self.errors: dict[int, int] = {}  # active error EMCYs: code → error register
        self.warnings: set[int] = set()
        self._unwrap = Unwrap32()
        self._want_enabled = False
        self._resetting = False
        self._reset_edge_sent = False
        self._last_reset_at = -float("inf")
        self._drive_hb_at: float | None = None
        self._drive_nmt: int | None = None
        self._last_call = time.monotonic()
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._hb_priority: int | None = None  # what the heartbeat thread should run at (None: SCHED_OTHER)
        self._warn_log = RateLimited(log, burst=5, window_s=10.0)

    @classmethod
    def from_config(cls, cfg_driver: dict, period_s: float = 0.01, watchdog_s: float | None = None, **_) -> "CanDriver":
        """``watchdog_s``: ``daemon.watchdog_ms`` / 1000, the bound on a standing current (module
        docstring); without it, that key's default."""
        from .stage_model import StageParams

        return cls(cfg_driver["can"], StageParams.from_config(cfg_driver["sim"]), period_s, watchdog_s)

    # ---- frames on the loop's own path ----------------------------------------------------------
    def _send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        except (can.CanError, OSError) as exc:
            raise DriverError(f"can: send 0x{arbitration_id:03X} failed: {exc}") from None

    def _take(self, msg: can.Message) -> bool:
        """EMCY and heartbeat frames update the driver's view; True for this node's TPDO1."""
        cid = msg.arbitration_id
        if cid == 0x80 + self.node_id and msg.dlc >= 3:
            code, register = int.from_bytes(msg.data[:2], "little"), msg.data[2]
            if code == 0x0000:
                if self.errors or self.warnings:
                    log.warning("can: drive node %d cleared its errors (EMCY 0x0000)", self.node_id)
                self.errors.clear()
                self.warnings.clear()
            elif register:
                if code not in self.errors:
                    log.error("can: drive node %d EMCY 0x%04X (error register 0x%02X): 0 A", self.node_id, code, register)
                self.errors[code] = register
            elif code not in self.warnings and len(self.warnings) < 32:
                self.warnings.add(code)
                self._warn_log.log(logging.WARNING, "can: drive node %d warning EMCY 0x%04X (no error present)", self.node_id, code)
        elif cid == 0x700 + self.node_id and msg.dlc >= 1:
            self._drive_hb_at, self._drive_nmt = time.monotonic(), msg.data[0] & 0x7F
        return cid == 0x180 + self.node_id

    def _drain(self) -> None:
        """Frames that arrived since the last cycle (a late TPDO1 is stale and dropped)."""
        while (msg := self.bus.recv(0)) is not None:
            if self._take(msg):
                self.statusword = struct.unpack_from("<H", bytes(msg.data))[0]

    def _sync_and_read(self) -> int:
        """SYNC, then this node's TPDO1: the statusword and the raw 32-bit position."""
        self._drain()
        self._send(SYNC_COB, b"")
        give_up = time.monotonic() + self.s["reply_timeout_s"]
        while (left := give_up - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is not None and self._take(msg):
                if msg.dlc < 6:
                    raise DriverError(f"can: TPDO1 from node {self.node_id} has {msg.dlc} bytes, not 6 (mapping changed?)")
                self.statusword, raw = struct.unpack_from("<Hi", bytes(msg.data))
                self._last_raw = raw & 0xFFFFFFFF
                return self._last_raw
        raise DriverError(f"can: no TPDO1 from node {self.node_id} within {self.s['reply_timeout_s'] * 1e3:.1f} ms after SYNC")

    def _rpdo(self, controlword: int, amperes: float) -> None:
        permille = int(round(1000.0 * amperes / self.s["rated_current_amperes"]))
        self.controlword = controlword
        self._send(0x200 + self.node_id, struct.pack("<Hh", controlword, max(-32768, min(32767, permille))))
        if self.s["rpdo_applies"] == "at_sync":  # its own SYNC applies it now, not a period later
            self._sync_and_read()

    def _read_state(self, give_up: float) -> int:
        """The statusword by SYNC and TPDO1; a late TPDO1 is retried until ``give_up`` (the set-up
        walks are not the loop: one late frame must not abort a start)."""
        while True:
            try:
                self._sync_and_read()
                return self.statusword
            except DriverError:
                if time.monotonic() > give_up:
                    raise

    def _await_state(self, wanted: str, timeout_s: float = 0.5) -> None:
        give_up = time.monotonic() + timeout_s
        while time.monotonic() < give_up:
            if state_of(self._read_state(give_up)) == wanted:
                return
            time.sleep(0.002)
        raise DriverError(f"can: drive node {self.node_id} did not reach '{wanted}' "
                          f"(statusword 0x{self.statusword:04X}, {state_of(self.statusword)}{self._error_text()})")

    def _error_text(self) -> str:
        return "".join(f"; EMCY 0x{c:04X}" for c in sorted(self.errors))

    # ---- the master heartbeat -----------------------------------------------------------------
    def _heartbeat(self) -> None:
        """Every P on absolute deadlines, with blocking waits; gated on the loop's calls while a
        current stands (module docstring)."""
        cob = 0x700 + self.s["master_node_id"]
        period, stall = self.timing.heartbeat_s, self.timing.stall_s
        applied = object()  # the priority this thread last put itself at (nothing yet)
        deadline = time.monotonic()
        while True:
            wanted = self._hb_priority
            if wanted != applied:
                applied = wanted
                self._set_own_priority(wanted)
            # while a current stands, only a loop that is still calling us keeps the drive on
            if self.last_current_a == 0.0 or time.monotonic() - self._last_call < stall:
                try:
                    self.bus.send(can.Message(arbitration_id=cob, data=bytes([NMT_OPERATIONAL]), is_extended_id=False))
                except (can.CanError, OSError, AttributeError):
                    pass  # the bus is going away, or briefly full: the drive's consumer times out
            now = time.monotonic()
            deadline = next_deadline(deadline, now, period)
            if self._hb_stop.wait(deadline - now):  # a blocking sleep until the deadline (or close())
                return

    def _set_own_priority(self, priority: int | None) -> None:
        """From inside the heartbeat thread (on Linux, sched_setscheduler(0) is this thread only)."""
        try:
            if priority is None:
                if os.sched_getscheduler(0) != os.SCHED_OTHER:
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                return
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except PermissionError:  # an RLIMIT_RTPRIO that allows the loop's priority only
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))
                log.warning("can: the master heartbeat runs at SCHED_FIFO %d, not %d (refused)", max(1, priority - 1), priority)
        except (AttributeError, OSError) as exc:
            log.warning("can: the master heartbeat thread stays under its scheduler (SCHED_FIFO %s refused: %s)", priority, exc)

    def _follow_caller_priority(self) -> None:
        """The heartbeat's priority from the calling thread's (the loop's), set on the heartbeat
        thread at once by its thread id: left to its next wake-up, a heartbeat thread that another
        setting put below a busy loop (a warm-up) would never wake to raise itself."""
        self._hb_priority = fifo_priority_for_heartbeat()
        tid = self._hb_thread.native_id if self._hb_thread is not None else None
        if self._hb_priority is not None and tid is not None:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self._hb_priority))
            except OSError:
                pass  # it applies it itself when it next wakes (and says so if refused)

    # ---- set-up with canopen ------------------------------------------------------------------
    def _object_dictionary(self):
        try:
            import canopen
        except ImportError:
            raise DriverError("can: the CAN back end needs the canopen package: pip install 'khe-stage[can]'") from None
        eds = self.s["eds"]
        if not eds:
            raise DriverError("can: driver.can.eds is required: the drive's EDS or DCF file")
        if not Path(eds).is_file():
            raise DriverError(f"can: driver.can.eds: no such file {eds}")
        try:
            od = canopen.import_od(eds, self.node_id)
        except Exception as exc:  # a malformed EDS: configparser and canopen raise many kinds
            raise DriverError(f"can: driver.can.eds {eds}: cannot read it: {exc}") from None
        missing = [f"0x{i:04X} ({name})" for i, name in REQUIRED_OBJECTS.items() if i not in od]
        if missing:
            raise DriverError(f"can: the EDS {eds} lacks {', '.join(missing)}")
        return od

    def _sdo_write_checked(self, node, index: int, sub: int, value: int) -> None:
        import canopen

        var = node.sdo[index] if sub is None else node.sdo[index][sub]
        where = f"0x{index:04X}" if sub is None else f"0x{index:04X}:{sub:02X}"
        try:
            var.raw = value
            got = var.raw
        except canopen.SdoAbortedError as exc:
            raise DriverError(f"can: drive node {self.node_id} refused {where} ({var.od.name}) = 0x{value & 0xFFFFFFFF:X}: "
                              f"SDO abort 0x{exc.code:08X} ({canopen.SdoAbortedError.CODES.get(exc.code, 'unknown')})") from None
        except canopen.SdoCommunicationError as exc:
            raise DriverError(f"can: no SDO answer from node {self.node_id} for {where}: {exc}") from None
        if got != value:
            raise DriverError(f"can: drive node {self.node_id} reads back {where} ({var.od.name}) as 0x{got & 0xFFFFFFFF:X}, "
                              f"not 0x{value & 0xFFFFFFFF:X}")

    def _configure_pdo(self, node, comm: int, mapping: int, cob: int, trans: int, entries) -> None:
        self._sdo_write_checked(node, comm, 1, 0x80000000 | cob)  # disabled while it changes (CiA 301)
        self._sdo_write_checked(node, comm, 2, trans)
        self._sdo_write_checked(node, mapping, 0, 0)
        for sub, entry in enumerate(entries, 1):
            self._sdo_write_checked(node, mapping, sub, entry)
        self._sdo_write_checked(node, mapping, 0, len(entries))
        self._sdo_write_checked(node, comm, 1, cob)

    def _set_up(self, od) -> None:
        import canopen

        s, n = self.s, self.node_id
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.connect()
        node = self.network.add_node(n, od)
        node.sdo.RESPONSE_TIMEOUT = s["sdo_timeout_s"]
        node.nmt.state = "PRE-OPERATIONAL"
        try:
            statusword = node.sdo[0x6041].raw
        except canopen.SdoCommunicationError:
            raise DriverError(f"can: no SDO answer from node {n} on {s['interface']} {s['channel']} "
                              "(is the drive powered, and is its node id right?)") from None
        if state_of(statusword) in ("fault", "fault reaction active"):
            code = node.sdo[0x603F].raw
            raise DriverError(f"can: drive node {n} is in fault, error code 0x{code:04X} (statusword 0x{statusword:04X}); "
                              "khe-stage does not reset a drive it finds faulted: clear the cause, reset it at the drive, then start")
        self._sdo_write_checked(node, 0x6060, None, MODE_CST)
        self._sdo_write_checked(node, 0x1005, None, SYNC_COB)
        self._sdo_write_checked(node, 0x1006, None, int(round(self.period_s * 1e6)))
        trans = TRANS_ON_RECEIPT if s["rpdo_applies"] == "on_receipt" else TRANS_EVERY_SYNC
        self._configure_pdo(node, 0x1400, 0x1600, 0x200 + n, trans, RPDO1_MAP)
        self._configure_pdo(node, 0x1800, 0x1A00, 0x180 + n, TRANS_EVERY_SYNC, TPDO1_MAP)
        self._sdo_write_checked(node, 0x1017, None, s["drive_heartbeat_ms"])
        self._sdo_write_checked(node, 0x1016, 1, (s["master_node_id"] << 16) | self.timing.consumer_ms)
        self._sdo_write_checked(node, 0x6007, None, s["abort_connection_option"])
        notifier, self.network.notifier = self.network.notifier, None
        notifier.stop(1.0)  # from here on the loop's thread owns the receive path
        if any(isinstance(r, threading.Thread) and r.is_alive() for r in getattr(notifier, "_readers", ())):
            raise DriverError("can: canopen's notifier thread did not stop after the set-up")
        node.nmt.state = "OPERATIONAL"

    # ---- Driver hooks -------------------------------------------------------------------------
    def _open_hw(self) -> None:
        s = self.s
        self.timing = watchdog_timing(s, self.watchdog_s, self.period_s)  # refused before the bus is touched
        od = self._object_dictionary()
        try:
            self.bus = can.Bus(interface=s["interface"], channel=s["channel"], bitrate=s["bitrate"])
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DriverError(f"can: cannot open {s['interface']} channel {s['channel']}: {exc}") from None
        try:
            if s["simulate_drive"]:
                from .can_sim_drive import SimulatedDrive

                self.sim_node = SimulatedDrive(s["eds"], self.node_id, s["interface"], s["channel"], self.stage_params,
                                               s["rated_current_amperes"]).start()
            self._set_up(od)
            self._follow_caller_priority()
            self._last_call = time.monotonic()
            self._hb_stop.clear()
            self._hb_thread = threading.Thread(target=self._heartbeat, daemon=True, name="can-master-heartbeat")
            self._hb_thread.start()
            self._drive_hb_at = time.monotonic()  # its first heartbeat is due within 3 periods
            self._rpdo(CW_SHUTDOWN, 0.0)
            self._await_state("ready to switch on")
            self._unwrap = Unwrap32()
            self._read_state(time.monotonic() + 0.5)
            self._unwrap.update(self._last_raw)
            self._await_drive_heartbeat()
        except BaseException:
            self._close_hw()
            raise

    def _await_drive_heartbeat(self) -> None:
        """The drive's first heartbeat after 0x1017 was set, saying NMT operational: a drive that
        sends none would read as 'heartbeat lost' in every cycle, so it is refused here instead.
        (A heartbeat sent just before the drive took the NMT start still says pre-operational: the
        next one is waited for, rather than reported as a fault in the first cycles.)"""
        wait_s = 3 * self.s["drive_heartbeat_ms"] / 1000.0 + 0.1
        give_up = time.monotonic() + wait_s
        while self._drive_nmt != NMT_OPERATIONAL and time.monotonic() < give_up:
            msg = self.bus.recv(max(0.0, give_up - time.monotonic()))
            if msg is not None:
                self._take(msg)
        if self._drive_nmt is None:
            raise DriverError(f"can: no heartbeat from drive node {self.node_id} within {wait_s * 1e3:.0f} ms of setting "
                              f"0x1017 to {self.s['drive_heartbeat_ms']} ms")
        if self._drive_nmt != NMT_OPERATIONAL:
            raise DriverError(f"can: drive node {self.node_id} did not start: its heartbeat says NMT "
                              f"{HEARTBEAT_STATES.get(self._drive_nmt, hex(self._drive_nmt))}, not operational")

    def _enable_hw(self, on: bool) -> None:
        if self.bus is None:
            return
        self._want_enabled = on
        if on:
            self._follow_caller_priority()  # the daemon's loop enables after `realtime.apply`, opened before it
            if self.errors or state_of(self.statusword) in ("fault", "fault reaction active"):
                raise DriverError(f"can: drive node {self.node_id} is faulted (statusword 0x{self.statusword:04X}"
                                  f"{self._error_text()}); not enabling")
            give_up = time.monotonic() + 1.0
            while (state := state_of(self._read_state(give_up))) != "operation enabled":
                if time.monotonic() > give_up or state in ("fault", "fault reaction active"):
                    raise DriverError(f"can: drive node {self.node_id} did not reach 'operation enabled' "
                                      f"(statusword 0x{self.statusword:04X}, {state}{self._error_text()})")
                self._rpdo(next_controlword(state, self.controlword), 0.0)  # 0x06, 0x07, 0x0F as the state asks
                time.sleep(0.002)
        else:
            self._resetting = False
            self._rpdo(CW_SHUTDOWN, 0.0)

    def reset_faults(self) -> None:
        """Start the standard's fault-reset walk (one step per cycle, torque 0); at most every
        ``fault_reset_retry_s``, so a persistent fault is not hammered."""
        now = time.monotonic()
        if self.bus is None or self._resetting or now - self._last_reset_at < self.s["fault_reset_retry_s"]:
            return
        self._last_reset_at, self._resetting, self._reset_edge_sent = now, True, False
        log.warning("can: drive node %d: fault reset (statusword 0x%04X%s)", self.node_id, self.statusword, self._error_text())

    def _write_current_hw(self, amperes: float) -> None:
        if self.bus is None:
            return
        self._last_call = time.monotonic()
        state = state_of(self.statusword)
        if self._want_enabled and self._resetting and state != "operation enabled":
            cw = next_controlword(state, self.controlword)
            if cw == CW_FAULT_RESET and self._reset_edge_sent:  # one edge per walk: still faulted after it
                self._resetting = False
                log.error("can: drive node %d: the fault reset did not clear the fault (statusword 0x%04X%s)",
                          self.node_id, self.statusword, self._error_text())
                cw = CW_DISABLE_VOLTAGE  # bit 7 low, so that the next walk makes a rising edge
            self._reset_edge_sent |= cw == CW_FAULT_RESET
            self._rpdo(cw, 0.0)  # one step of the walk, no torque
            return
        if self._resetting and state == "operation enabled":
            self._resetting = False
            log.warning("can: drive node %d back in operation enabled", self.node_id)
        lim = self.s["max_current_amperes"]
        self._rpdo(self.controlword, min(max(amperes, -lim), lim) if not self.errors else 0.0)

    def read_position_m(self) -> float:
        if self.bus is None:
            raise DriverError("can: read_position_m on a closed driver")
        self._last_call = time.monotonic()
        return self.encoder_scale.metres(self._unwrap.update(self._sync_and_read()))

    def faults(self) -> list[DriverFault]:
        out = [DriverFault("EMCY", code) for code in sorted(self.errors)]
        state = state_of(self.statusword)
        if state in ("fault", "fault reaction active"):
            out.append(DriverFault(f"drive {state}, statusword", self.statusword))
        elif self._want_enabled and state != "operation enabled":
            out.append(DriverFault(f"drive left operation enabled ({state}), statusword", self.statusword))
        lapse_s = 3 * self.s["drive_heartbeat_ms"] / 1000.0
        if self._drive_hb_at is not None and time.monotonic() - self._drive_hb_at > lapse_s:
            out.append(DriverFault(f"drive heartbeat lost (none for {time.monotonic() - self._drive_hb_at:.2f} s)"))
        elif self._drive_nmt is not None and self._drive_nmt != NMT_OPERATIONAL:
            out.append(DriverFault(f"drive NMT state {HEARTBEAT_STATES.get(self._drive_nmt, hex(self._drive_nmt))}"))
        return out

    def zero_output(self) -> None:
        """0 torque without the set-up (systemd's ExecStopPost after a crash): RPDO1 with
        Shutdown and torque 0, a SYNC (for a drive that applies RPDOs at SYNC), then NMT
        pre-operational (the drive takes its 0x6007 action).  Needs no SDO and no EDS."""
        s = self.s
        try:
            bus = can.Bus(interface=s["interface"], channel=s["channel"], bitrate=s["bitrate"])
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DriverError(f"can: cannot open {s['interface']} channel {s['channel']}: {exc}") from None
        try:
            for cid, data in ((0x200 + self.node_id, struct.pack("<Hh", CW_SHUTDOWN, 0)), (SYNC_COB, b""),
                              (0x000, bytes([NMT_PREOP_CMD, self.node_id]))):
                bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        except (can.CanError, OSError) as exc:
            raise DriverError(f"can: zero-output: send failed: {exc}") from None
        finally:
            bus.shutdown()

    def _close_hw(self) -> None:
        if self.bus is None:
            return
        try:
            self._rpdo(CW_SHUTDOWN, 0.0)
            self._send(0x000, bytes([NMT_PREOP_CMD, self.node_id]))
        except DriverError as exc:
            log.error("%s", exc)
        finally:
            self._hb_stop.set()
            if self._hb_thread is not None:
                self._hb_thread.join(1.0)
            if self.network is not None and self.network.notifier is not None:
                self.network.notifier.stop(1.0)
            if self.sim_node is not None:
                self.sim_node.stop()
                self.sim_node = None
            self.bus.shutdown()
            self.bus, self.network = None, None
