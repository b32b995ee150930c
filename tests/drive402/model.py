"""An independent model of a CANopen CiA 402 servo drive, on raw CAN frames.

Written from CiA 301 (communication profile) and CiA 402 (drive profile) and from habits of
real drives, *not* from the project's own simulated drive or driver, and without canopen's
LocalNode/ObjectDictionary: every protocol (NMT, SDO, PDO, SYNC, EMCY, heartbeat) is handled
here on python-can frames.  See README.md next to this file for the list of behaviours, the
sections they follow and the options.

Times are ``time.monotonic()`` seconds throughout (records and accessors).
"""
from __future__ import annotations

import random
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import can

# --------------------------------------------------------------------------------------------
# CiA 301 constants
# --------------------------------------------------------------------------------------------
# SDO abort codes (CiA 301 §7.2.4.3.17, table 22)
ABORT_TOGGLE = 0x05030000            # toggle bit not alternated
ABORT_COMMAND = 0x05040001           # client/server command specifier not valid or unknown
ABORT_UNSUPPORTED = 0x06010000       # unsupported access to an object
ABORT_WRITE_ONLY = 0x06010001        # attempt to read a write only object
ABORT_READ_ONLY = 0x06010002         # attempt to write a read only object
ABORT_NO_OBJECT = 0x06020000         # object does not exist in the object dictionary
ABORT_NOT_MAPPABLE = 0x06040041      # object cannot be mapped to the PDO
ABORT_PDO_LENGTH = 0x06040042        # number and length of mapped objects would exceed PDO length
ABORT_INCOMPATIBLE = 0x06040043      # general parameter incompatibility
ABORT_LENGTH = 0x06070010            # data type does not match, length of service parameter does not match
ABORT_NO_SUBINDEX = 0x06090011       # sub-index does not exist
ABORT_VALUE = 0x06090030             # invalid value for parameter (download only)
ABORT_VALUE_HIGH = 0x06090031        # value of parameter written too high
ABORT_VALUE_LOW = 0x06090032         # value of parameter written too low
ABORT_GENERAL = 0x08000000           # general error
ABORT_STATE = 0x08000022             # data cannot be transferred because of the present device state

# Data types (CiA 301 §7.4.7.1, table 44) -> (struct format, size in bytes)
BOOLEAN, INT8, INT16, INT32, UNS8, UNS16, UNS32, VISIBLE_STRING = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x09
_FMT = {BOOLEAN: "<?", INT8: "<b", INT16: "<h", INT32: "<i", UNS8: "<B", UNS16: "<H", UNS32: "<I"}

# NMT (CiA 301 §7.2.8.3.1): command specifiers and heartbeat state codes
NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
INITIALISING, PRE_OPERATIONAL, OPERATIONAL, STOPPED = "INITIALISING", "PRE-OPERATIONAL", "OPERATIONAL", "STOPPED"
_HB_CODE = {INITIALISING: 0x00, STOPPED: 0x04, OPERATIONAL: 0x05, PRE_OPERATIONAL: 0x7F}

COBID_INVALID = 1 << 31   # bit 31 of a PDO/EMCY COB-ID: 1 = not valid / does not exist
COBID_NO_RTR = 1 << 30    # bit 30 of a TPDO COB-ID: 1 = no RTR allowed
COBID_FRAME = 1 << 29     # bit 29: 1 = 29-bit CAN-ID (not supported here)

# EMCY error codes used by the model itself (CiA 301 table 21)
EMCY_NO_ERROR = 0x0000
EMCY_HEARTBEAT = 0x8130        # life guard error or heartbeat error
EMCY_PDO_LENGTH = 0x8210       # PDO not processed due to length error

# --------------------------------------------------------------------------------------------
# CiA 402 constants (power drive system, §6 in CiA 402-2)
# --------------------------------------------------------------------------------------------
NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

# Statusword state coding (bits 0,1,2,3,5,6) plus bit 4 "voltage enabled" as a real drive with
# mains present shows it; bit 9 "remote" is always set (the drive is controlled over CAN).
_SW_STATE = {
    NOT_READY: 0x0000,
    SWITCH_ON_DISABLED: 0x0040,
    READY_TO_SWITCH_ON: 0x0031,
    SWITCHED_ON: 0x0033,
    OPERATION_ENABLED: 0x0037,
    QUICK_STOP_ACTIVE: 0x0017,
    FAULT_REACTION_ACTIVE: 0x001F,
    FAULT: 0x0008,
}
SW_WARNING, SW_REMOTE, SW_TARGET_REACHED, SW_INTERNAL_LIMIT, SW_OMS12 = 1 << 7, 1 << 9, 1 << 10, 1 << 11, 1 << 12

# Controlword commands (CiA 402-2 table "command coding"), decoded from bits 0..3
CMD_DISABLE_VOLTAGE, CMD_QUICK_STOP, CMD_SHUTDOWN, CMD_SWITCH_ON, CMD_ENABLE = "dv", "qs", "shutdown", "switch on", "enable"
CW_FAULT_RESET, CW_HALT = 1 << 7, 1 << 8

MODE_PV, MODE_TQ, MODE_CST = 3, 4, 10
SUPPORTED_MODES = {0, MODE_PV, MODE_TQ, MODE_CST}
SUPPORTED_MODES_BITS = (1 << 2) | (1 << 3) | (1 << 9)   # 0x6502: pv, tq, cst

FAULT_REACTION_S = 0.010   # time the model spends in Fault reaction active (transition 13 -> 14)
QUICK_STOP_S = 0.050       # time in Quick stop active before transition 12 (0x605A = 1..4)


# --------------------------------------------------------------------------------------------
# Options, plant, records
# --------------------------------------------------------------------------------------------
@dataclass
class DriveOptions:
    """Variant behaviours of real drives; every one is off (standard behaviour) by default."""
    boot_delay_s: float = 0.0                      # 1. boot-up late; SDOs before it unanswered
    operational_delay_s: Union[float, Tuple[float, float]] = 0.0  # 2. NMT start takes effect late
    controlword_twice: bool = False                # 3. a controlword value counts when received twice in a row
    cobid_bit30_forced: bool = False               # 4. PDO COB-IDs always read back with bit 30 set
    tpdo_cobid_read_only: bool = False             # 5. TPDO COB-IDs read-only (pre-defined defaults)
    emcy_cobid: Optional[int] = None               # 6. EMCY COB-ID default other than 0x80 + node id
    mode_stuck: Optional[int] = None               # 7. 0x6061 stays at this mode whatever 0x6060 says
    sdo_delay_s: float = 0.0                       # 8. SDO server answers this late
    start_enabled_with_torque: Optional[int] = None  # 9. found in Operation enabled with this target (‰)
    internal_limit_above_permille: Optional[int] = None  # 10. internal torque limit -> bit 11
    has_60c2: bool = True                          # 11. objects that exist (abort 0x06020000 if not)
    has_6072: bool = True
    has_6075: bool = True
    has_6076: bool = True
    rated_current_ma: int = 3000                   # 12. default of 0x6075 / rated current if absent
    rated_torque_mnm: int = 1000                   #     default of 0x6076
    max_torque_permille: int = 2000                #     default of 0x6072 / peak limit if absent
    sync_window: Optional[int] = None              # 13. SYNC interval tolerance (µs) against 0x1006
    pv_standstill_current_a: float = 0.18          # current drawn by the velocity loop of mode 3 at rest
    pv_gain_a_per_count_s: float = 1e-4            # velocity loop gain in mode 3
    vendor_id: int = 0x0000_0402
    product_code: int = 0x0000_D402


class MotionPlant:
    """A double integrator with viscous friction: J·dω/dt = k_t·I − b·ω (SI units).

    Called as ``plant(dt, current_a, torque_nm)`` it integrates over ``dt`` and returns
    ``(position_counts, velocity_counts_per_s)`` as the encoder sees them: multiplied by
    ``sign`` (an encoder mounted the other way round) and by ``counts_per_rev``.  Optional
    ``end_stops_rev`` (lo, hi) stop the motion there like a mechanical stop.  The torque from the
    drive (rated torque · ‰) is used; ``torque_constant`` overrides it with k_t · current.
    """

    def __init__(self, inertia_kgm2: float = 2e-4, viscous_nms: float = 2e-3, counts_per_rev: int = 10000,
                 sign: int = 1, end_stops_rev: Optional[Tuple[float, float]] = None,
                 torque_constant: Optional[float] = None):
        self.inertia, self.viscous, self.counts_per_rev, self.sign = inertia_kgm2, viscous_nms, counts_per_rev, sign
        self.end_stops_rev, self.torque_constant = end_stops_rev, torque_constant
        self.angle_rad = 0.0
        self.omega = 0.0

    def __call__(self, dt: float, current_a: float, torque_nm: float) -> Tuple[int, int]:
        torque = self.torque_constant * current_a if self.torque_constant is not None else torque_nm
        steps = max(1, int(dt / 0.0005))     # sub-steps keep the explicit integration stable
        h = dt / steps
        for _ in range(steps):
            self.omega += h * (torque - self.viscous * self.omega) / self.inertia
            self.angle_rad += h * self.omega
            if self.end_stops_rev is not None:
                lo, hi = (x * 2 * 3.141592653589793 for x in self.end_stops_rev)
                if self.angle_rad < lo or self.angle_rad > hi:
                    self.angle_rad = min(max(self.angle_rad, lo), hi)
                    self.omega = 0.0
        per_rad = self.counts_per_rev / (2 * 3.141592653589793)
        return int(round(self.sign * self.angle_rad * per_rad)), int(round(self.sign * self.omega * per_rad))


@dataclass(frozen=True)
class EmcyRecord:
    t: float
    cob_id: int
    code: int
    register: int
    data: bytes


@dataclass(frozen=True)
class NmtRecord:
    t: float
    command: int
    node: int


@dataclass(frozen=True)
class SdoRecord:
    t: float
    index: int
    subindex: int
    access: str                 # "read" or "write"
    abort: Optional[int]        # abort code sent, None when the transfer succeeded
    data: bytes = b""


@dataclass(frozen=True)
class RpdoRecord:
    t: float
    number: int                 # 1..4
    cob_id: int
    data: bytes
    outcome: str                # "applied", "buffered" (applied at next SYNC), "dropped: <why>"


@dataclass
class _Var:
    """One object dictionary entry (a VAR, or one sub-index of a RECORD/ARRAY)."""
    dtype: int
    access: str                 # "ro", "rw", "wo", "const"
    default: Any
    pdo: bool = False
    lo: Optional[int] = None
    hi: Optional[int] = None
    maxlen: int = 0             # VISIBLE_STRING
    value: Any = None

    def encode(self) -> bytes:
        if self.dtype == VISIBLE_STRING:
            return self.value.encode("latin-1")
        return struct.pack(_FMT[self.dtype], self.value)

    @property
    def bits(self) -> int:
        return struct.calcsize(_FMT[self.dtype]) * 8 if self.dtype in _FMT else 0


class _SdoAbort(Exception):
    def __init__(self, code: int):
        super().__init__(hex(code))
        self.code = code


# --------------------------------------------------------------------------------------------
# The drive
# --------------------------------------------------------------------------------------------
class Drive402:
    """A CiA 402 servo drive node on a python-can bus (virtual by default).

    ``start()`` opens the bus and runs the node in its own thread (power-on); ``stop()`` closes
    it (power-off).  All record accessors return copies and may be called from any thread.
    """

    def __init__(self, channel: str, node_id: int = 1, interface: str = "virtual",
                 options: Optional[DriveOptions] = None,
                 plant: Optional[Callable[[float, float, float], Tuple[int, int]]] = None):
        if not 1 <= node_id <= 127:
            raise ValueError("node id must be 1..127")
        self.channel, self.node_id, self.interface = channel, node_id, interface
        self.options = options or DriveOptions()
        self.plant = plant
        self._lock = threading.RLock()
        self._bus: Optional[can.BusABC] = None
        self._thread: Optional[threading.Thread] = None
        self._running = False
        # records
        self._current_log: List[Tuple[float, float, int]] = []   # (t, amperes, ‰ applied)
        self._sync_times: List[float] = []
        self._sync_deviations: List[Tuple[float, float, int]] = []  # (t, interval µs, 0x1006 µs)
        self._emcy_log: List[EmcyRecord] = []
        self._nmt_log: List[NmtRecord] = []
        self._sdo_log: List[SdoRecord] = []
        self._rpdo_log: List[RpdoRecord] = []
        self._cw_log: List[Tuple[float, int, str, bool]] = []    # (t, value, source, took effect)
        self._state_log: List[Tuple[float, str]] = []
        self._nmt_state_log: List[Tuple[float, str]] = []
        self._sent: List[Tuple[float, int, bytes]] = []
        # causes of errors: code -> (register bits, is a fault); they survive resets (hardware)
        self._errors: Dict[int, Tuple[int, bool]] = {}
        self._started_once = False
        self._power_on()                  # the object dictionary exists (and may be set) before start()
        self._state_log.clear()
        self._nmt_state_log.clear()
        self._current_log.clear()

    # ---------------------------------------------------------------- life cycle
    def start(self) -> "Drive402":
        with self._lock:
            if self._running:
                return self
            self._bus = can.Bus(interface=self.interface, channel=self.channel, receive_own_messages=False)
            self._running = True
            now = time.monotonic()
            if self._started_once:
                self._power_on()                              # switched on again after stop()
            else:                                             # keep what set() prepared
                self._boot_at = now + self.options.boot_delay_s
                self._plant_t = self._hb_next = now
                self._current_log.append((now, 0.0, 0))
                self._state_log.append((now, self._state))
                self._nmt_state_log.append((now, self._nmt))
            self._started_once = True
            if self.options.start_enabled_with_torque is not None:
                self._found_enabled(now)
        self._thread = threading.Thread(target=self._run, name=f"drive402-{self.channel}-{self.node_id}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            if self._bus is not None:
                self._bus.shutdown()
                self._bus = None
            self._record_output(time.monotonic(), 0.0, 0)   # power off: no current

    def __enter__(self) -> "Drive402":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def power_cycle(self) -> None:
        """Switch the drive off and on again (application and communication reset, boot-up)."""
        with self._lock:
            self._power_on()

    def _run(self) -> None:
        while self._running:
            try:
                msg = self._bus.recv(timeout=0.001)
            except Exception:           # bus shut down under us
                break
            now = time.monotonic()
            with self._lock:
                if msg is not None and not msg.is_error_frame:
                    self._on_frame(msg, now)
                self._tick(now)

    def _power_on(self) -> None:
        """Power-on / NMT reset node: every object to its default, NMT initialising, boot later."""
        now = time.monotonic()
        o = self.options
        self._errors.pop(EMCY_HEARTBEAT, None)    # a communication error does not survive a reset
        self._od: Dict[int, Dict[int, _Var]] = {}
        self._is_var: Dict[int, bool] = {}
        self._build_comm_objects()
        self._build_402_objects()
        self._boot_at: Optional[float] = now + o.boot_delay_s
        self._operational_at: Optional[float] = None
        self._sdo_queue: List[Tuple[float, bytes]] = []
        self._sdo_transfer: Optional[dict] = None
        self._hb_next = now
        self._hb_consumers: Dict[int, Optional[float]] = {}     # sub -> last heartbeat time (None = not yet)
        self._hb_timed_out: Dict[int, bool] = {}
        self._tpdo_last: Dict[int, Optional[bytes]] = {n: None for n in range(4)}
        self._tpdo_last_t: Dict[int, float] = {n: 0.0 for n in range(4)}
        self._tpdo_sync_count: Dict[int, int] = {n: 0 for n in range(4)}
        self._rpdo_pending: Dict[int, bytes] = {}
        self._state = NOT_READY
        self._state_timer: Optional[Tuple[float, str]] = None
        self._cw_effective = 0
        self._cw_last_received: Optional[int] = None
        self._mode_display = 0
        self._last_sync: Optional[float] = None
        self._plant_t = now
        self._position = 0
        self._velocity = 0
        self._record_output(now, 0.0, 0)          # a reset drops the power stage
        self._limited = False
        self._state_log.append((now, NOT_READY))
        self._set_nmt(INITIALISING, now)
        if o.mode_stuck is not None:
            self._od[0x6060][0].value = o.mode_stuck
            self._mode_display = o.mode_stuck
        self._refresh(now)

    def _found_enabled(self, now: float) -> None:
        """Option 9: found as an earlier master left it: NMT operational (so no boot-up),
        Operation enabled in CST with a target torque, and 0x6007 = 0."""
        o = self.options
        self._boot_at = None
        self._set_nmt(OPERATIONAL, now)
        self._od[0x6007][0].value = 0
        self._od[0x6060][0].value = MODE_CST
        self._mode_display = MODE_CST if o.mode_stuck is None else o.mode_stuck
        self._od[0x6071][0].value = int(o.start_enabled_with_torque)
        self._cw_effective = self._cw_last_received = 0x000F
        self._od[0x6040][0].value = 0x000F
        if self._state == NOT_READY:
            self._set_state(SWITCH_ON_DISABLED, now)
        self._set_state(OPERATION_ENABLED, now)
        self._refresh(now)

    # ---------------------------------------------------------------- object dictionary
    def _add(self, index: int, sub: int, dtype: int, access: str, default: Any, **kw) -> None:
        self._od.setdefault(index, {})[sub] = _Var(dtype, access, default, value=default, **kw)

    def _add_var(self, index: int, *args, **kw) -> None:
        self._add(index, 0, *args, **kw)
        self._is_var[index] = True

    def _build_comm_objects(self) -> None:
        """CiA 301 §7.5.2: the communication profile area 0x1000..0x1FFF, at its defaults."""
        n, o = self.node_id, self.options
        for index in [i for i in self._od if 0x1000 <= i <= 0x1FFF]:
            del self._od[index]
        self._add_var(0x1000, UNS32, "ro", 0x00020192)          # device type: CiA 402, servo drive
        self._add_var(0x1001, UNS8, "ro", self._error_register())
        self._add(0x1003, 0, UNS8, "rw", 0)                     # pre-defined error field: count
        for s in range(1, 9):
            self._add(0x1003, s, UNS32, "ro", 0)
        self._add_var(0x1005, UNS32, "rw", 0x80)                # COB-ID SYNC (consumer only)
        self._add_var(0x1006, UNS32, "rw", 0)                   # communication cycle period, µs
        self._add_var(0x1007, UNS32, "rw", 0)                   # synchronous window length, µs
        self._add_var(0x1008, VISIBLE_STRING, "const", "Drive402 model servo drive")
        self._add_var(0x100A, VISIBLE_STRING, "const", "model 1.0")
        self._add_var(0x1014, UNS32, "rw", o.emcy_cobid if o.emcy_cobid is not None else 0x80 + n)
        self._add(0x1016, 0, UNS8, "const", 4)                  # consumer heartbeat time
        for s in range(1, 5):
            self._add(0x1016, s, UNS32, "rw", 0)
        self._add_var(0x1017, UNS16, "rw", 0)                   # producer heartbeat time, ms
        self._add(0x1018, 0, UNS8, "const", 4)                  # identity
        for s, v in enumerate((o.vendor_id, o.product_code, 0x00010000, 0x00000001), 1):
            self._add(0x1018, s, UNS32, "ro", v)
        # PDOs (CiA 301 §7.5.2.35-38); pre-defined connection set COB-IDs (§7.3.5).
        # Default mapping as in CiA 402 (RPDO1 = controlword, TPDO1 = statusword); PDO 2..4
        # exist but are not valid.
        for k in range(4):
            self._add(0x1400 + k, 0, UNS8, "const", 5)
            self._add(0x1400 + k, 1, UNS32, "rw", (0x200 + 0x100 * k + n) | (0 if k == 0 else COBID_INVALID))
            self._add(0x1400 + k, 2, UNS8, "rw", 255)
            self._add(0x1400 + k, 3, UNS16, "rw", 0)
            self._add(0x1400 + k, 5, UNS16, "rw", 0)
            self._add(0x1600 + k, 0, UNS8, "rw", 1 if k == 0 else 0)
            for s in range(1, 9):
                self._add(0x1600 + k, s, UNS32, "rw", 0x60400010 if (k, s) == (0, 1) else 0)
            # With read-only TPDO COB-IDs all four are valid on their pre-defined COB-IDs.
            tx_default = (0x180 + 0x100 * k + n) | (0 if k == 0 or o.tpdo_cobid_read_only else COBID_INVALID)
            if o.cobid_bit30_forced:
                tx_default |= COBID_NO_RTR
            self._add(0x1800 + k, 0, UNS8, "const", 6)
            self._add(0x1800 + k, 1, UNS32, "ro" if o.tpdo_cobid_read_only else "rw", tx_default)
            self._add(0x1800 + k, 2, UNS8, "rw", 255)
            self._add(0x1800 + k, 3, UNS16, "rw", 0)            # inhibit time, 100 µs
            self._add(0x1800 + k, 5, UNS16, "rw", 0)            # event timer, ms
            self._add(0x1800 + k, 6, UNS8, "rw", 0)             # SYNC start value (stored only)
            self._add(0x1A00 + k, 0, UNS8, "rw", 1 if k == 0 else 0)
            for s in range(1, 9):
                self._add(0x1A00 + k, s, UNS32, "rw", 0x60410010 if (k, s) == (0, 1) else 0)
            if o.cobid_bit30_forced:
                self._od[0x1400 + k][1].value |= COBID_NO_RTR
                self._od[0x1400 + k][1].default = self._od[0x1400 + k][1].value

    def _build_402_objects(self) -> None:
        """CiA 402-2 objects (and two manufacturer-specific ones)."""
        o = self.options
        for index in [i for i in self._od if i >= 0x2000]:
            del self._od[index]
        self._add_var(0x2000, UNS32, "wo", 0)                   # manufacturer "command" object, write-only
        self._add_var(0x2001, VISIBLE_STRING, "rw", "", maxlen=32)   # user label (segmented transfers)
        self._add_var(0x603F, UNS16, "ro", 0, pdo=True)         # error code
        self._add_var(0x6007, INT16, "rw", 1, lo=0, hi=3)       # abort connection option code
        self._add_var(0x6040, UNS16, "rw", 0, pdo=True)         # controlword
        self._add_var(0x6041, UNS16, "ro", 0, pdo=True)         # statusword
        self._add_var(0x605A, INT16, "rw", 2, lo=0, hi=8)       # quick stop option code
        self._add_var(0x6060, INT8, "rw", 0, pdo=True)          # modes of operation
        self._add_var(0x6061, INT8, "ro", 0, pdo=True)          # modes of operation display
        self._add_var(0x6064, INT32, "ro", 0, pdo=True)         # position actual value
        self._add_var(0x606C, INT32, "ro", 0, pdo=True)         # velocity actual value
        self._add_var(0x6071, INT16, "rw", 0, pdo=True)         # target torque, ‰ of rated torque
        if o.has_6072:
            self._add_var(0x6072, UNS16, "rw", o.max_torque_permille, pdo=True)
        self._add_var(0x6074, INT16, "ro", 0, pdo=True)         # torque demand
        if o.has_6075:
            self._add_var(0x6075, UNS32, "rw", o.rated_current_ma, lo=1)
        if o.has_6076:
            self._add_var(0x6076, UNS32, "rw", o.rated_torque_mnm, lo=1)
        self._add_var(0x6077, INT16, "ro", 0, pdo=True)         # torque actual value
        self._add_var(0x6078, INT16, "ro", 0, pdo=True)         # current actual value, ‰ of rated current
        if o.has_60c2:
            self._add(0x60C2, 0, UNS8, "const", 2)              # interpolation time period
            self._add(0x60C2, 1, UNS8, "rw", 1)                 # value
            self._add(0x60C2, 2, INT8, "rw", -3, lo=-128, hi=63)  # index: 10^index s (-3 = ms)
        self._add_var(0x60FF, INT32, "rw", 0, pdo=True)         # target velocity (mode 3)
        self._add_var(0x6502, UNS32, "ro", SUPPORTED_MODES_BITS)

    def _entry(self, index: int, sub: int) -> _Var:
        if index not in self._od:
            raise _SdoAbort(ABORT_NO_OBJECT)
        if sub not in self._od[index]:
            raise _SdoAbort(ABORT_NO_SUBINDEX)
        return self._od[index][sub]

    def _read(self, index: int, sub: int) -> bytes:
        var = self._entry(index, sub)
        if var.access == "wo":
            raise _SdoAbort(ABORT_WRITE_ONLY)
        return var.encode()

    def _write(self, index: int, sub: int, data: bytes, source: str) -> None:
        """Write from the network (SDO or RPDO): checks of CiA 301 §7.2.4 and the objects' rules."""
        var = self._entry(index, sub)
        if var.access in ("ro", "const"):
            raise _SdoAbort(ABORT_READ_ONLY)
        if var.dtype == VISIBLE_STRING:
            if len(data) > var.maxlen:
                raise _SdoAbort(ABORT_LENGTH)
            value: Any = data.decode("latin-1")
        else:
            if len(data) != struct.calcsize(_FMT[var.dtype]):
                raise _SdoAbort(ABORT_LENGTH)
            value = struct.unpack(_FMT[var.dtype], data)[0]
            if var.hi is not None and value > var.hi:
                raise _SdoAbort(ABORT_VALUE_HIGH)
            if var.lo is not None and value < var.lo:
                raise _SdoAbort(ABORT_VALUE_LOW)
        value = self._check_object(index, sub, value, source)
        var.value = value
        self._after_write(index, sub, value, source)

    def _check_object(self, index: int, sub: int, value: int, source: str) -> Any:
        """Object-specific rules; returns the value to store or raises _SdoAbort."""
        now = time.monotonic()
        if index == 0x1003:                         # only 0 may be written: clears the history
            if value != 0:
                raise _SdoAbort(ABORT_VALUE)
            for s in range(1, 9):
                self._od[0x1003][s].value = 0
        elif index == 0x1005:                       # a consumer cannot become SYNC producer
            if value & (COBID_NO_RTR | COBID_FRAME) or value & 0x1FFFF800:
                raise _SdoAbort(ABORT_VALUE)
        elif index == 0x1014:                       # §7.5.2.17: CAN-ID frozen while EMCY valid
            old = self._od[0x1014][0].value
            if value & COBID_FRAME or value & 0x1FFFF800 or value & COBID_NO_RTR:
                raise _SdoAbort(ABORT_VALUE)
            if not old & COBID_INVALID and not value & COBID_INVALID and (old ^ value) & 0x7FF:
                raise _SdoAbort(ABORT_VALUE)
        elif index == 0x1016:                       # §7.5.2.20: one entry per producer node
            node = (value >> 16) & 0xFF
            if value & 0xFF000000:
                raise _SdoAbort(ABORT_VALUE)
            for s, var in self._od[0x1016].items():
                if s not in (0, sub) and value & 0xFFFF and var.value & 0xFFFF and (var.value >> 16) & 0xFF == node:
                    raise _SdoAbort(ABORT_INCOMPATIBLE)
            self._hb_consumers.pop(sub, None)       # restart monitoring: wait for a first heartbeat
            if self._hb_timed_out.pop(sub, False):
                self._clear_error_internal(EMCY_HEARTBEAT, now)
        elif 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
            value = self._check_pdo_comm(index, sub, value)
        elif 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            self._check_pdo_map(index, sub, value)
        elif index == 0x2000:                       # manufacturer command: 1 = clear error history
            if value != 1:
                raise _SdoAbort(ABORT_GENERAL)      # unknown command: the device cannot say more
            for s in range(0, 9):
                self._od[0x1003][s].value = 0
        elif index == 0x6060 and value not in SUPPORTED_MODES:
            raise _SdoAbort(ABORT_VALUE)
        elif index == 0x60C2 and sub == 1 and value == 0:
            raise _SdoAbort(ABORT_VALUE_LOW)
        return value

    def _check_pdo_comm(self, index: int, sub: int, value: int) -> int:
        """CiA 301 §7.5.2.35/37: PDO communication parameter rules."""
        tx = index >= 0x1800
        if sub == 1:
            old = self._od[index][1].value
            if value & COBID_FRAME:
                raise _SdoAbort(ABORT_VALUE)          # 29-bit CAN-IDs not supported
            can_id = value & 0x7FF
            if value & 0x1FFFF800 or (not value & COBID_INVALID and self._restricted(can_id)):
                raise _SdoAbort(ABORT_VALUE)
            if not old & COBID_INVALID and not value & COBID_INVALID and (old ^ value) & 0x3FFFFFFF:
                raise _SdoAbort(ABORT_VALUE)          # bits 0..29 may change only while invalid
            if self.options.cobid_bit30_forced:
                value |= COBID_NO_RTR                 # the device fixes bit 30: no RTR support
            if tx and old & COBID_INVALID and not value & COBID_INVALID:
                self._tpdo_last[index - 0x1800] = None   # newly valid: send at the next event
        elif sub == 2:
            if 241 <= value <= 251 or (not tx and value in (252, 253)):
                raise _SdoAbort(ABORT_VALUE)
        return value

    @staticmethod
    def _restricted(can_id: int) -> bool:
        """Restricted CAN-IDs, CiA 301 §7.3.5 table 42."""
        return (can_id <= 0x7F or 0x101 <= can_id <= 0x180 or 0x581 <= can_id <= 0x5FF
                or 0x601 <= can_id <= 0x67F or 0x6E0 <= can_id <= 0x6FF or can_id >= 0x701)

    def _check_pdo_map(self, index: int, sub: int, value: int) -> None:
        """CiA 301 §7.5.2.36/38: the mapping may change only while the PDO is invalid, and
        entries only while sub-index 0 is 0; sub-index 0 = n checks entries 1..n."""
        tx = index >= 0x1A00
        comm = index - 0x200
        # Drives with read-only TPDO COB-IDs let the mapping change in pre-operational instead.
        relaxed = tx and self.options.tpdo_cobid_read_only and self._nmt == PRE_OPERATIONAL
        if not self._od[comm][1].value & COBID_INVALID and not relaxed:
            raise _SdoAbort(ABORT_STATE)
        if sub == 0:
            if value > 8:
                raise _SdoAbort(ABORT_VALUE_HIGH)
            bits = 0
            for s in range(1, value + 1):
                bits += self._mapped_var(self._od[index][s].value, tx)[1]
            if bits > 64:
                raise _SdoAbort(ABORT_PDO_LENGTH)
        else:
            if self._od[index][0].value != 0:
                raise _SdoAbort(ABORT_STATE)
            if value != 0:
                self._mapped_var(value, tx)

    def _mapped_var(self, entry: int, tx: bool) -> Tuple[_Var, int]:
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if index not in self._od or sub not in self._od[index]:
            raise _SdoAbort(ABORT_NO_OBJECT)
        var = self._od[index][sub]
        if not var.pdo or (tx and var.access == "wo") or (not tx and var.access != "rw"):
            raise _SdoAbort(ABORT_NOT_MAPPABLE)
        if bits != var.bits:
            raise _SdoAbort(ABORT_INCOMPATIBLE)      # only whole objects, byte-aligned
        return var, bits

    def _after_write(self, index: int, sub: int, value: Any, source: str) -> None:
        now = time.monotonic()
        if index == 0x6040:
            self._receive_controlword(value, source, now)
        elif index == 0x6060 and self.options.mode_stuck is None:
            self._mode_display = value                 # 0x6061 follows 0x6060 at once
        elif index == 0x1017:
            self._hb_next = now
        self._refresh(now)

    # ---------------------------------------------------------------- frames in
    def _on_frame(self, msg: can.Message, now: float) -> None:
        cob, data = msg.arbitration_id, bytes(msg.data)
        if msg.is_extended_id:
            return
        if cob == 0x000:
            self._on_nmt(data, now)
            return
        if self._nmt == INITIALISING:
            return                                      # nothing but the boot is going on
        if 0x701 <= cob <= 0x77F:
            self._on_heartbeat(cob - 0x700, now)
        sync_cob = self._od[0x1005][0].value & 0x7FF
        if cob == sync_cob and not msg.is_remote_frame:
            self._on_sync(now)
            return
        if cob == 0x600 + self.node_id and not msg.is_remote_frame:
            if self._nmt in (PRE_OPERATIONAL, OPERATIONAL):
                self._sdo_queue.append((now + self.options.sdo_delay_s, data.ljust(8, b"\0")))
            return
        if self._nmt != OPERATIONAL and self._operational_at is None:
            return
        for k in range(4):
            c = self._od[0x1400 + k][1].value
            if not c & COBID_INVALID and cob == c & 0x7FF and not msg.is_remote_frame:
                if self._nmt != OPERATIONAL:        # option 2: NMT start not yet effective
                    self._rpdo_log.append(RpdoRecord(now, k + 1, cob, data, "dropped: not yet operational"))
                else:
                    self._on_rpdo(k, cob, data, now)
        if self._nmt != OPERATIONAL:
            return
        for k in range(4):
            t = self._od[0x1800 + k][1].value
            if msg.is_remote_frame and not t & COBID_INVALID and not t & COBID_NO_RTR and cob == t & 0x7FF:
                self._send_tpdo(k, now)

    def _on_nmt(self, data: bytes, now: float) -> None:
        """CiA 301 §7.2.8.3.1 NMT node control; node 0 addresses all nodes."""
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cs = data[0]
        self._nmt_log.append(NmtRecord(now, cs, data[1]))
        if self._nmt == INITIALISING:
            return                                      # not yet booted: commands are lost
        if cs == NMT_START:
            delay = self.options.operational_delay_s
            if isinstance(delay, tuple):
                delay = random.uniform(*delay)
            if delay and self._nmt != OPERATIONAL:
                self._operational_at = now + delay
            else:
                self._enter_operational(now)
        elif cs == NMT_STOP:
            self._operational_at = None
            self._set_nmt(STOPPED, now)
        elif cs == NMT_PREOP:
            self._operational_at = None
            self._set_nmt(PRE_OPERATIONAL, now)
        elif cs == NMT_RESET_NODE:
            self._power_on()
        elif cs == NMT_RESET_COMM:
            self._reset_communication(now)

    def _reset_communication(self, now: float) -> None:
        """NMT reset communication: 0x1000..0x1FFF to defaults, boot-up, pre-operational.
        The application (CiA 402 state, target torque) is not touched."""
        self._errors.pop(EMCY_HEARTBEAT, None)    # monitoring restarts from scratch, silently
        self._build_comm_objects()
        self._od[0x603F][0].value = max(self._errors) if self._errors else 0
        self._operational_at = None
        self._sdo_queue.clear()
        self._sdo_transfer = None
        self._hb_consumers.clear()
        self._hb_timed_out.clear()
        self._rpdo_pending.clear()
        self._tpdo_last = {n: None for n in range(4)}
        self._set_nmt(INITIALISING, now)
        self._boot_at = now

    def _boot(self, now: float) -> None:
        """Boot-up (CiA 301 §7.2.8.3.2.1): 0x700+id, data 0x00; then pre-operational."""
        self._boot_at = None
        self._send(0x700 + self.node_id, b"\x00", now)
        self._set_nmt(PRE_OPERATIONAL, now)
        self._hb_next = now
        if self._state == NOT_READY:
            self._set_state(SWITCH_ON_DISABLED, now)       # transition 1 after self-test
            # Causes still present after a reset are detected again by the self-test.
            for code, (bits, fault) in sorted(self._errors.items()):
                self._signal_error(code, bits, fault, now)

    def _enter_operational(self, now: float) -> None:
        self._operational_at = None
        self._set_nmt(OPERATIONAL, now)
        self._tpdo_last = {n: None for n in range(4)}      # event-driven TPDOs go out once

    def _set_nmt(self, state: str, now: float) -> None:
        if getattr(self, "_nmt", None) != state or not self._nmt_state_log:
            self._nmt_state_log.append((now, state))
        self._nmt = state

    def _on_heartbeat(self, node: int, now: float) -> None:
        for sub in range(1, 5):
            v = self._od[0x1016][sub].value
            if v & 0xFFFF and (v >> 16) & 0xFF == node:
                self._hb_consumers[sub] = now
                if self._hb_timed_out.pop(sub, False):
                    self._clear_error_internal(EMCY_HEARTBEAT, now)

    def _on_sync(self, now: float) -> None:
        """CiA 301 §7.2.5: record, check against 0x1006, apply synchronous RPDOs, send TPDOs."""
        self._sync_times.append(now)
        period = self._od[0x1006][0].value
        if self._last_sync is not None and period and self.options.sync_window is not None:
            interval_us = (now - self._last_sync) * 1e6
            if abs(interval_us - period) > self.options.sync_window:
                self._sync_deviations.append((now, interval_us, period))
        self._last_sync = now
        if self._nmt != OPERATIONAL:
            return
        for k, data in sorted(self._rpdo_pending.items()):
            self._apply_rpdo(k, data, now)
        self._rpdo_pending.clear()
        self._refresh(now)
        for k in range(4):
            cob = self._od[0x1800 + k][1].value
            tt = self._od[0x1800 + k][2].value
            if cob & COBID_INVALID:
                continue
            if 1 <= tt <= 240:
                self._tpdo_sync_count[k] += 1
                if self._tpdo_sync_count[k] >= tt:
                    self._tpdo_sync_count[k] = 0
                    self._send_tpdo(k, now)
            elif tt == 0 and self._tpdo_data(k) != self._tpdo_last[k]:
                self._send_tpdo(k, now)

    def _on_rpdo(self, k: int, cob: int, data: bytes, now: float) -> None:
        length = sum(self._od[0x1600 + k][s].value & 0xFF for s in range(1, self._od[0x1600 + k][0].value + 1)) // 8
        if len(data) < length:                      # §7.2.2.2: not processed, EMCY 8210h
            self._rpdo_log.append(RpdoRecord(now, k + 1, cob, data, "dropped: too short"))
            self._emcy(EMCY_PDO_LENGTH, self._error_register() | 0x11, now)
            return
        tt = self._od[0x1400 + k][2].value
        if tt <= 240:
            self._rpdo_pending[k] = data
            self._rpdo_log.append(RpdoRecord(now, k + 1, cob, data, "buffered"))
        else:
            self._rpdo_log.append(RpdoRecord(now, k + 1, cob, data, "applied"))
            self._apply_rpdo(k, data, now)

    def _apply_rpdo(self, k: int, data: bytes, now: float) -> None:
        offset = 0
        for s in range(1, self._od[0x1600 + k][0].value + 1):
            entry = self._od[0x1600 + k][s].value
            index, sub, nbytes = entry >> 16, (entry >> 8) & 0xFF, (entry & 0xFF) // 8
            try:
                self._write(index, sub, data[offset:offset + nbytes], source="rpdo")
            except _SdoAbort:
                pass                                # e.g. an unsupported mode: value not taken
            offset += nbytes
        self._refresh(now)

    # ---------------------------------------------------------------- SDO server
    def _process_sdo(self, req: bytes, now: float) -> None:
        """CiA 301 §7.2.4.3: expedited and segmented transfers (block transfer not supported)."""
        ccs = req[0] >> 5
        index, sub = struct.unpack_from("<HB", req, 1)
        tr = self._sdo_transfer
        if ccs in (0, 3):                               # segments carry no index: the transfer's
            index, sub = (tr["index"], tr["sub"]) if tr else (0, 0)
        try:
            if ccs == 1:                                # initiate download
                self._sdo_transfer = None
                e, s, n = (req[0] >> 1) & 1, req[0] & 1, (req[0] >> 2) & 3
                if e:
                    data = req[4:8 - n] if s else req[4:8]
                    if not s:                           # size not indicated: the type's size
                        var = self._entry(index, sub)
                        data = data[:max(1, var.bits // 8)] if var.dtype in _FMT else data.rstrip(b"\0")
                    self._sdo_write(index, sub, data, now)
                    self._sdo_reply(bytes([0x60]) + req[1:4] + b"\0\0\0\0", now)
                else:
                    var = self._entry(index, sub)       # report a missing object at once
                    if var.access in ("ro", "const"):
                        raise _SdoAbort(ABORT_READ_ONLY)
                    size = struct.unpack_from("<I", req, 4)[0] if s else None
                    self._sdo_transfer = dict(kind="down", index=index, sub=sub, size=size, data=b"", toggle=0)
                    self._sdo_reply(bytes([0x60]) + req[1:4] + b"\0\0\0\0", now)
            elif ccs == 0:                              # download segment
                if tr is None or tr["kind"] != "down":
                    raise _SdoAbort(ABORT_COMMAND)
                index, sub = tr["index"], tr["sub"]
                t = (req[0] >> 4) & 1
                if t != tr["toggle"]:
                    raise _SdoAbort(ABORT_TOGGLE)
                n, c = (req[0] >> 1) & 7, req[0] & 1
                tr["data"] += req[1:8 - n]
                tr["toggle"] ^= 1
                if c:
                    self._sdo_transfer = None
                    if tr["size"] is not None and tr["size"] != len(tr["data"]):
                        raise _SdoAbort(ABORT_LENGTH)
                    self._sdo_write(index, sub, tr["data"], now)
                self._sdo_reply(bytes([0x20 | (t << 4)]) + b"\0" * 7, now)
            elif ccs == 2:                              # initiate upload
                self._sdo_transfer = None
                data = self._read(index, sub)
                self._sdo_log.append(SdoRecord(now, index, sub, "read", None, data))
                if len(data) <= 4:
                    cmd = 0x43 | ((4 - len(data)) << 2)
                    self._sdo_reply(bytes([cmd]) + req[1:4] + data.ljust(4, b"\0"), now)
                else:
                    self._sdo_transfer = dict(kind="up", index=index, sub=sub, data=data, toggle=0)
                    self._sdo_reply(bytes([0x41]) + req[1:4] + struct.pack("<I", len(data)), now)
            elif ccs == 3:                              # upload segment
                if tr is None or tr["kind"] != "up":
                    raise _SdoAbort(ABORT_COMMAND)
                index, sub = tr["index"], tr["sub"]
                t = (req[0] >> 4) & 1
                if t != tr["toggle"]:
                    raise _SdoAbort(ABORT_TOGGLE)
                chunk, tr["data"] = tr["data"][:7], tr["data"][7:]
                tr["toggle"] ^= 1
                c = 0 if tr["data"] else 1
                if c:
                    self._sdo_transfer = None
                self._sdo_reply(bytes([(t << 4) | ((7 - len(chunk)) << 1) | c]) + chunk.ljust(7, b"\0"), now)
            elif ccs == 4:                              # abort from the client
                self._sdo_transfer = None
            else:                                       # block transfers and unknown
                raise _SdoAbort(ABORT_COMMAND)
        except _SdoAbort as exc:
            self._sdo_transfer = None
            access = "read" if ccs in (2, 3) else "write"
            self._sdo_log.append(SdoRecord(now, index, sub, access, exc.code))
            self._sdo_reply(bytes([0x80]) + struct.pack("<HBI", index, sub, exc.code), now)

    def _sdo_write(self, index: int, sub: int, data: bytes, now: float) -> None:
        self._write(index, sub, data, source="sdo")
        self._sdo_log.append(SdoRecord(now, index, sub, "write", None, data))

    def _sdo_reply(self, data: bytes, now: float) -> None:
        self._send(0x580 + self.node_id, data, now)

    # ---------------------------------------------------------------- PDOs out
    def _tpdo_data(self, k: int) -> bytes:
        out = b""
        for s in range(1, self._od[0x1A00 + k][0].value + 1):
            entry = self._od[0x1A00 + k][s].value
            out += self._od[entry >> 16][(entry >> 8) & 0xFF].encode()
        return out

    def _send_tpdo(self, k: int, now: float) -> None:
        data = self._tpdo_data(k)
        self._tpdo_last[k], self._tpdo_last_t[k] = data, now
        self._send(self._od[0x1800 + k][1].value & 0x7FF, data, now)

    def _event_tpdos(self, now: float) -> None:
        """Transmission types 254/255: on change of the mapped data (respecting the inhibit
        time, 100 µs units) and on expiry of the event timer (ms)."""
        for k in range(4):
            cob = self._od[0x1800 + k][1].value
            if cob & COBID_INVALID or self._od[0x1800 + k][2].value < 254 or not self._od[0x1A00 + k][0].value:
                continue
            since = now - self._tpdo_last_t[k]
            inhibit = self._od[0x1800 + k][3].value * 1e-4
            timer = self._od[0x1800 + k][5].value * 1e-3
            data = self._tpdo_data(k)
            if (data != self._tpdo_last[k] and since >= inhibit) or (timer and since >= timer):
                self._send_tpdo(k, now)

    def _send(self, cob: int, data: bytes, now: float) -> None:
        if self._bus is None:
            return
        self._sent.append((now, cob, data))
        try:
            self._bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        except can.CanError:
            pass

    # ---------------------------------------------------------------- errors and EMCY
    def _error_register(self) -> int:
        """0x1001 = OR of the active errors' register bits; bit 0 (generic) with any error."""
        reg = 0
        for bits, _ in self._errors.values():
            reg |= bits
        return reg | 0x01 if self._errors else 0

    def _emcy(self, code: int, register: int, now: float, extra: bytes = b"") -> None:
        """CiA 301 §7.2.7: EMCY on the COB-ID of 0x1014 if valid, not in NMT stopped."""
        cob = self._od[0x1014][0].value
        if cob & COBID_INVALID or self._nmt not in (PRE_OPERATIONAL, OPERATIONAL):
            return
        data = struct.pack("<HB", code, register) + extra[:5].ljust(5, b"\0")
        self._emcy_log.append(EmcyRecord(now, cob & 0x7FF, code, register, data))
        self._send(cob & 0x7FF, data, now)

    def _signal_error(self, code: int, bits: int, fault: bool, now: float) -> None:
        self._od[0x1001][0].value = self._error_register()
        hist = self._od[0x1003]
        for s in range(8, 1, -1):
            hist[s].value = hist[s - 1].value
        hist[1].value = code
        hist[0].value = min(8, hist[0].value + 1)
        self._od[0x603F][0].value = code
        self._emcy(code, self._error_register(), now)
        if fault and self._state not in (FAULT, FAULT_REACTION_ACTIVE):
            self._set_state(FAULT_REACTION_ACTIVE, now)    # transition 13
            self._state_timer = (now + FAULT_REACTION_S, FAULT)
        self._refresh(now)

    def _inject(self, code: int, bits: int, fault: bool, now: float) -> None:
        if code in self._errors:
            return
        self._errors[code] = (bits, fault)
        if self._nmt != INITIALISING:
            self._signal_error(code, bits, fault, now)

    def _clear_error_internal(self, code: int, now: float) -> bool:
        if self._errors.pop(code, None) is None:
            return False
        self._od[0x1001][0].value = self._error_register()
        self._od[0x603F][0].value = max(self._errors) if self._errors else 0
        if self._nmt != INITIALISING:
            self._emcy(EMCY_NO_ERROR, self._error_register(), now)   # 0000h + remaining register
        self._refresh(now)
        return True

    # ---------------------------------------------------------------- CiA 402 state machine
    def _receive_controlword(self, value: int, source: str, now: float) -> None:
        if self._operational_at is not None:
            # Option 2: the application is not running yet; the value is stored but not acted on.
            self._cw_log.append((now, value, source, False))
            return
        if self.options.controlword_twice and value != self._cw_last_received:
            self._cw_last_received = value
            self._cw_log.append((now, value, source, False))
            return
        self._cw_last_received = value
        self._cw_log.append((now, value, source, True))
        self._apply_controlword(value, now)

    @staticmethod
    def _command(cw: int) -> str:
        if not cw & 0x02:
            return CMD_DISABLE_VOLTAGE          # xxxx xx0x
        if not cw & 0x04:
            return CMD_QUICK_STOP               # xxxx x01x
        if not cw & 0x01:
            return CMD_SHUTDOWN                 # xxxx x110
        if not cw & 0x08:
            return CMD_SWITCH_ON                # xxxx 0111 (also "disable operation")
        return CMD_ENABLE                       # xxxx 1111

    def _apply_controlword(self, cw: int, now: float) -> None:
        """CiA 402-2 §6 (figure "state machine", table "transitions")."""
        prev, self._cw_effective = self._cw_effective, cw
        s = self._state
        if s == FAULT:
            if cw & CW_FAULT_RESET and not prev & CW_FAULT_RESET:      # 0 -> 1 edge
                if not any(f for _, f in self._errors.values()):
                    self._set_state(SWITCH_ON_DISABLED, now)            # transition 15
            return
        if s in (NOT_READY, FAULT_REACTION_ACTIVE) or cw & CW_FAULT_RESET:
            return
        self._execute(self._command(cw), now)

    def _execute(self, cmd: str, now: float) -> None:
        s = self._state
        qs_option = self._od[0x605A][0].value
        if s == SWITCH_ON_DISABLED:
            if cmd == CMD_SHUTDOWN:
                self._set_state(READY_TO_SWITCH_ON, now)                # 2
        elif s == READY_TO_SWITCH_ON:
            if cmd == CMD_SWITCH_ON:
                self._set_state(SWITCHED_ON, now)                       # 3
            elif cmd == CMD_ENABLE:
                self._set_state(SWITCHED_ON, now)                       # 3 + 4
                self._set_state(OPERATION_ENABLED, now)
            elif cmd in (CMD_DISABLE_VOLTAGE, CMD_QUICK_STOP):
                self._set_state(SWITCH_ON_DISABLED, now)                # 7
        elif s == SWITCHED_ON:
            if cmd == CMD_ENABLE:
                self._set_state(OPERATION_ENABLED, now)                 # 4
            elif cmd == CMD_SHUTDOWN:
                self._set_state(READY_TO_SWITCH_ON, now)                # 6
            elif cmd in (CMD_DISABLE_VOLTAGE, CMD_QUICK_STOP):
                self._set_state(SWITCH_ON_DISABLED, now)                # 10
        elif s == OPERATION_ENABLED:
            if cmd == CMD_SWITCH_ON:
                self._set_state(SWITCHED_ON, now)                       # 5
            elif cmd == CMD_SHUTDOWN:
                self._set_state(READY_TO_SWITCH_ON, now)                # 8
            elif cmd == CMD_DISABLE_VOLTAGE:
                self._set_state(SWITCH_ON_DISABLED, now)                # 9
            elif cmd == CMD_QUICK_STOP:
                self._set_state(QUICK_STOP_ACTIVE, now)                 # 11
                if qs_option == 0:
                    self._set_state(SWITCH_ON_DISABLED, now)            # disable drive function at once
                elif qs_option <= 4:
                    self._state_timer = (now + QUICK_STOP_S, SWITCH_ON_DISABLED)
        elif s == QUICK_STOP_ACTIVE:
            if cmd == CMD_DISABLE_VOLTAGE:
                self._set_state(SWITCH_ON_DISABLED, now)                # 12
            elif cmd == CMD_ENABLE and qs_option >= 5:
                self._set_state(OPERATION_ENABLED, now)                 # 16
        self._refresh(now)

    def _set_state(self, state: str, now: float) -> None:
        if state != self._state:
            self._state = state
            self._state_timer = None
            self._state_log.append((now, state))

    def _abort_connection(self, now: float) -> None:
        """CiA 402 0x6007 action on a heartbeat consumer timeout (CiA 301 §7.2.8.3.2.2)."""
        action = self._od[0x6007][0].value
        self._inject(EMCY_HEARTBEAT, 0x10, fault=(action == 1), now=now)
        if action == 2:
            self._execute(CMD_DISABLE_VOLTAGE, now)
        elif action == 3:
            self._execute(CMD_QUICK_STOP, now)

    # ---------------------------------------------------------------- periodic work
    def _tick(self, now: float) -> None:
        if self._boot_at is not None and now >= self._boot_at:
            self._boot(now)
        if self._operational_at is not None and now >= self._operational_at:
            self._enter_operational(now)
        while self._sdo_queue and self._sdo_queue[0][0] <= now:
            _, req = self._sdo_queue.pop(0)
            if self._nmt in (PRE_OPERATIONAL, OPERATIONAL):
                self._process_sdo(req, now)
        if self._nmt == INITIALISING:
            self._refresh(now)
            return
        period = self._od[0x1017][0].value
        if period and now >= self._hb_next:
            self._send(0x700 + self.node_id, bytes([_HB_CODE[self._nmt]]), now)
            nxt = self._hb_next + period * 1e-3
            self._hb_next = nxt if nxt > now else now + period * 1e-3
        for sub in range(1, 5):
            v = self._od[0x1016][sub].value
            last = self._hb_consumers.get(sub)
            if v & 0xFFFF and last is not None and not self._hb_timed_out.get(sub) \
                    and now - last > (v & 0xFFFF) * 1e-3:
                self._hb_timed_out[sub] = True
                self._abort_connection(now)
        if self._state_timer is not None and now >= self._state_timer[0]:
            self._set_state(self._state_timer[1], now)
        self._refresh(now)
        if self._nmt == OPERATIONAL and self._operational_at is None:
            self._event_tpdos(now)

    def _rated_current_a(self) -> float:
        if 0x6075 in self._od:
            return self._od[0x6075][0].value / 1000.0
        return self.options.rated_current_ma / 1000.0

    def _rated_torque_nm(self) -> float:
        if 0x6076 in self._od:
            return self._od[0x6076][0].value / 1000.0
        return self.options.rated_torque_mnm / 1000.0

    def _torque_limit(self) -> int:
        limit = self._od[0x6072][0].value if 0x6072 in self._od else self.options.max_torque_permille
        if self.options.internal_limit_above_permille is not None:
            limit = min(limit, self.options.internal_limit_above_permille)
        return limit

    def _demand(self) -> Tuple[int, float, bool, bool]:
        """(‰ of rated torque, amperes, limited, target followed) the power stage produces now."""
        if self._state != OPERATION_ENABLED:
            return 0, 0.0, False, False
        rated = self._rated_current_a()
        mode = self._mode_display
        if mode in (MODE_CST, MODE_TQ):
            if mode == MODE_TQ and self._cw_effective & CW_HALT:
                return 0, 0.0, False, False
            target, limit = self._od[0x6071][0].value, self._torque_limit()
            permille = max(-limit, min(limit, target))
            return permille, permille / 1000.0 * rated, permille != target, True
        if mode == MODE_PV:
            # The drive's own velocity loop: it holds 0x60FF and draws a standstill current
            # (friction, offset); 0x6071 plays no part here.
            err = self._od[0x60FF][0].value - self._velocity
            amps = max(-rated, min(rated, self.options.pv_gain_a_per_count_s * err)) + self.options.pv_standstill_current_a
            return int(round(amps / rated * 1000)), amps, False, True
        return 0, 0.0, False, False

    def _refresh(self, now: float) -> None:
        """Integrate the plant, recompute the output and the statusword (0x6041)."""
        permille, amps, limited, follows = self._demand()
        if self.plant is not None:
            dt = now - self._plant_t
            if dt > 0:
                torque_nm = self._applied[1] / 1000.0 * self._rated_torque_nm()
                self._position, self._velocity = self.plant(dt, self._applied[0], torque_nm)
                self._od[0x6064][0].value = max(-2**31, min(2**31 - 1, self._position))
                self._od[0x606C][0].value = max(-2**31, min(2**31 - 1, self._velocity))
        self._plant_t = now
        if (amps, permille) != self._applied:
            self._record_output(now, amps, permille)
        self._limited = limited
        self._od[0x6061][0].value = self._mode_display
        self._od[0x6074][0].value = permille
        self._od[0x6077][0].value = permille
        rated = self._rated_current_a()
        self._od[0x6078][0].value = max(-32768, min(32767, int(round(amps / rated * 1000)))) if rated else 0
        sw = _SW_STATE[self._state] | SW_REMOTE
        if any(not f for _, f in self._errors.values()):
            sw |= SW_WARNING
        if self._state == OPERATION_ENABLED:
            mode = self._mode_display
            if limited:
                sw |= SW_INTERNAL_LIMIT
            if mode in (MODE_CST, MODE_TQ) and not limited and follows:
                sw |= SW_TARGET_REACHED
            if mode == MODE_CST and follows:
                sw |= SW_OMS12                      # CST: target torque is used (not ignored)
            if mode == MODE_PV:
                if abs(self._od[0x60FF][0].value - self._velocity) < 10:
                    sw |= SW_TARGET_REACHED
                if abs(self._velocity) < 10:
                    sw |= SW_OMS12                  # pv: speed = 0
        self._od[0x6041][0].value = sw

    def _record_output(self, now: float, amps: float, permille: int) -> None:
        self._applied = (amps, permille)
        if not self._current_log or self._current_log[-1][1:] != (amps, permille):
            self._current_log.append((now, amps, permille))

    # ================================================================ public inspection API
    @property
    def nmt_state(self) -> str:
        with self._lock:
            return self._nmt

    @property
    def state(self) -> str:
        """CiA 402 state, named as canopen's BaseNode402 names them."""
        with self._lock:
            return self._state

    @property
    def statusword(self) -> int:
        with self._lock:
            return self._od[0x6041][0].value

    @property
    def mode_display(self) -> int:
        with self._lock:
            return self._mode_display

    @property
    def position(self) -> int:
        with self._lock:
            return self._od[0x6064][0].value

    @property
    def error_register(self) -> int:
        with self._lock:
            return self._error_register()

    def active_errors(self) -> Dict[int, Tuple[int, bool]]:
        """code -> (error register bits, is a fault)"""
        with self._lock:
            return dict(self._errors)

    def get(self, index: int, sub: int = 0) -> Any:
        """Local read of an object (not an SDO, not recorded); raises KeyError if absent."""
        with self._lock:
            return self._od[index][sub].value

    def set(self, index: int, sub: int, value: Any) -> None:
        """Local write of an object bypassing every check (test set-up)."""
        with self._lock:
            self._od[index][sub].value = value
            self._refresh(time.monotonic())

    def inject_error(self, code: int, register_bits: int = 0x01, fault: bool = True) -> None:
        """An error arises: 0x1001/0x1003/0x603F updated, EMCY sent, and for a fault the CiA 402
        fault reaction (transitions 13, 14: torque 0, Fault); otherwise only warning bit 7."""
        with self._lock:
            self._inject(code, register_bits, fault, time.monotonic())

    def clear_error(self, code: int) -> bool:
        """The cause of an error is gone: EMCY 0000h with the remaining error register. A fault
        still needs a fault reset (controlword bit 7, 0 -> 1) to leave Fault."""
        with self._lock:
            return self._clear_error_internal(code, time.monotonic())

    # ---- timestamped records
    def current_log(self) -> List[Tuple[float, float, int]]:
        """[(t, amperes, ‰ of rated torque)] each time the applied current changed."""
        with self._lock:
            return list(self._current_log)

    def current_at(self, t: float) -> float:
        """The current (A) the power stage applied at monotonic time t."""
        with self._lock:
            value = 0.0
            for ts, amps, _ in self._current_log:
                if ts > t:
                    break
                value = amps
            return value

    def nonzero_current_after(self, t: float, threshold_a: float = 1e-9) -> bool:
        """True if any current above threshold_a was applied at any moment after t."""
        return self.max_abs_current_after(t) > threshold_a

    def max_abs_current_after(self, t: float) -> float:
        with self._lock:
            peak = abs(self.current_at(t))
            for ts, amps, _ in self._current_log:
                if ts > t:
                    peak = max(peak, abs(amps))
            return peak

    def sync_times(self) -> List[float]:
        with self._lock:
            return list(self._sync_times)

    def sync_intervals(self) -> List[float]:
        """Seconds between consecutive SYNCs."""
        times = self.sync_times()
        return [b - a for a, b in zip(times, times[1:])]

    def sync_deviations(self) -> List[Tuple[float, float, int]]:
        """With options.sync_window and 0x1006 set: [(t, interval µs, 0x1006 µs)] of SYNCs
        whose interval deviated from 0x1006 by more than the window."""
        with self._lock:
            return list(self._sync_deviations)

    def emcy_log(self) -> List[EmcyRecord]:
        with self._lock:
            return list(self._emcy_log)

    def nmt_log(self) -> List[NmtRecord]:
        with self._lock:
            return list(self._nmt_log)

    def nmt_state_log(self) -> List[Tuple[float, str]]:
        with self._lock:
            return list(self._nmt_state_log)

    def sdo_log(self) -> List[SdoRecord]:
        with self._lock:
            return list(self._sdo_log)

    def rpdo_log(self) -> List[RpdoRecord]:
        with self._lock:
            return list(self._rpdo_log)

    def controlword_log(self) -> List[Tuple[float, int, str, bool]]:
        """[(t, value, "sdo"/"rpdo", took effect)]"""
        with self._lock:
            return list(self._cw_log)

    def state_log(self) -> List[Tuple[float, str]]:
        """[(t, CiA 402 state)] on every transition."""
        with self._lock:
            return list(self._state_log)

    def sent_frames(self) -> List[Tuple[float, int, bytes]]:
        with self._lock:
            return list(self._sent)

    def wait_for(self, predicate: Callable[["Drive402"], bool], timeout: float = 2.0) -> bool:
        """Poll predicate(self) until true or timeout; returns the last result."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate(self):
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)
