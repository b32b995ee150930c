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
    0x1016:01     the drive consumes ours: node `master_node_id`, lost after `drive_consumer_timeout_ms`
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

**The drive detects a lost master.**  The daemon produces its heartbeat (0x700 + master node)
from a thread, every `master_heartbeat_ms` — but while a non-zero current stands, only as long
as the loop keeps calling the driver (within `loop_stall_s`): a stalled loop or a dead process
stops the heartbeat, and after `drive_consumer_timeout_ms` the drive takes its 0x6007 action
(default 2, disable voltage: torque off, no fault to reset, so a restarted daemon can enable it
again).

**SYNC after skipped periods.**  SYNC goes out when the loop reads, once per period; an overrun
skips periods and so skips their SYNCs.  The overrun path has already written 0 A (applied on
receipt), so the drive holds 0 A through the gap.  A drive that supervises SYNC against 0x1006
may report a SYNC error by EMCY (often 0x8700): that is an error EMCY like any other (0 A until
it clears).  The simulated drive does not supervise SYNC.

Current → torque: ‰ = 1000 · I / rated_current (torque ∝ current in the drive's current loop).
"""
from __future__ import annotations

import logging
import struct
import threading
import time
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

    def __init__(self, section: dict, stage_params=None, period_s: float = 0.01):
        super().__init__()
        self.s = section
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
        self._warn_log = RateLimited(log, burst=5, window_s=10.0)

    @classmethod
    def from_config(cls, cfg_driver: dict, period_s: float = 0.01, **_) -> "CanDriver":
        from .stage_model import StageParams

        return cls(cfg_driver["can"], StageParams.from_config(cfg_driver["sim"]), period_s)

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
        period = self.s["master_heartbeat_ms"] / 1000.0
        cob = 0x700 + self.s["master_node_id"]
        while not self._hb_stop.wait(period):
            # while a current stands, only a loop that is still calling us keeps the drive on
            if self.last_current_a == 0.0 or time.monotonic() - self._last_call < self.s["loop_stall_s"]:
                try:
                    self.bus.send(can.Message(arbitration_id=cob, data=bytes([NMT_OPERATIONAL]), is_extended_id=False))
                except (can.CanError, OSError, AttributeError):
                    pass  # the bus is going away, or briefly full: the drive's consumer times out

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
        self._sdo_write_checked(node, 0x1016, 1, (s["master_node_id"] << 16) | s["drive_consumer_timeout_ms"])
        self._sdo_write_checked(node, 0x6007, None, s["abort_connection_option"])
        self.network.notifier.stop(1.0)  # from here on the loop's thread owns the receive path
        self.network.notifier = None
        node.nmt.state = "OPERATIONAL"

    # ---- Driver hooks -------------------------------------------------------------------------
    def _open_hw(self) -> None:
        s = self.s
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
        """The drive's first heartbeat after 0x1017 was set: a drive that sends none would read as
        'heartbeat lost' in every cycle, so it is refused here instead."""
        wait_s = 3 * self.s["drive_heartbeat_ms"] / 1000.0 + 0.1
        give_up = time.monotonic() + wait_s
        while self._drive_nmt is None and time.monotonic() < give_up:
            msg = self.bus.recv(max(0.0, give_up - time.monotonic()))
            if msg is not None:
                self._take(msg)
        if self._drive_nmt is None:
            raise DriverError(f"can: no heartbeat from drive node {self.node_id} within {wait_s * 1e3:.0f} ms of setting "
                              f"0x1017 to {self.s['drive_heartbeat_ms']} ms")

    def _enable_hw(self, on: bool) -> None:
        if self.bus is None:
            return
        self._want_enabled = on
        if on:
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
