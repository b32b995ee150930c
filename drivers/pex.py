"""The real stage PC back end (`pex`): Interface PEX-340216 DA and PEX-632104 counter boards.

Through ctypes on Interface's Linux libraries (GPG-3300 `libgpg3300.so`, header fbida.h, and
GPG-6204 `libgpg6204.so`, header fbipenc.h).  Signatures as the hardware notes give them; every
call's unsigned return code is checked, and a non-zero code raises `DriverError` naming the call,
its arguments and the code in hex.  Check them against the headers installed on the stage PC.

    DA:      DaOpen(dev) · DaGetDeviceInfo(dev, DABOARDSPEC*) · DaOutputDA(dev, n, DASMPLCHREQ*, void*)
             · DaClose(dev)        DASMPLCHREQ = {unsigned long channel (1-based), range}
    counter: PencOpen(dev, flags) · PencSetMode(dev, ch, mode, direction, equal, latch)
             · PencSetCounter(dev, ch, value) · PencGetCounter(dev, ch, unsigned long*) · PencClose(dev)

Units: the current command I (A) becomes V = polarity · I / amperes_per_volt, then the 16-bit code
round((V + 10) / 20 · 65535) on the ±10 V range (`scaling.CurrentScale`).  For the MR-J5-A torque
input, amperes_per_volt = I_max / 8 V · (PC13 / 100) (hardware notes; not confirmed for MR-J5).
The count is read as signed 32-bit and unwrapped (`scaling.Unwrap32`), then
x = direction · counts · lead / counts_per_rev.  Nothing is hard-coded: every constant is a key
of the ``driver.pex`` config section.
"""
from __future__ import annotations

import ctypes
import logging

from .base import Driver, DriverError
from .scaling import CurrentScale, EncoderScale, Unwrap32

log = logging.getLogger("khe_stage.drivers.pex")

RANGE_IDS = {"bipolar_10v": 0x00080000, "bipolar_5v": 0x00040000, "unipolar_10v": 0x00000008}
RANGE_VOLTS = {"bipolar_10v": 10.0, "bipolar_5v": 5.0}


class DASMPLCHREQ(ctypes.Structure):
    _fields_ = [("ulChNo", ctypes.c_ulong), ("ulRange", ctypes.c_ulong)]


class DABOARDSPEC(ctypes.Structure):
    _fields_ = [(name, ctypes.c_ulong) for name in (
        "ulBoardType", "ulBoardID", "ulSamplingMode", "ulChCount", "ulResolution", "ulRange", "ulIsolation", "ulDi", "ulDo")]


def _bind(lib, name, argtypes):
    fn = getattr(lib, name)
    fn.argtypes = argtypes
    fn.restype = ctypes.c_uint  # unsigned: error codes have the high bit set (0xC000....)
    return fn


class PexDriver(Driver):
    name = "pex"

    def __init__(self, section: dict):
        super().__init__()
        self.s = section
        rng = section["da_range"]
        if rng not in RANGE_VOLTS:
            raise DriverError(f"pex: da_range {rng!r} is not bipolar; a current command needs ±V")
        self.current_scale = CurrentScale(section["amperes_per_volt"], RANGE_VOLTS[rng], section["da_bits"], section["current_polarity"])
        self.encoder_scale = EncoderScale(section["counts_per_rev"], section["lead_m"], section["position_sign"])
        self.max_current = self.max_current_a = section["max_current_amperes"]
        self._unwrap = Unwrap32()
        self._da = self._pc = None
        self.zero_code = self.current_scale.code(0.0)

    @classmethod
    def from_config(cls, cfg_driver: dict, **_) -> "PexDriver":
        return cls(cfg_driver["pex"])

    # ---- library binding ------------------------------------------------------------------
    def _load(self) -> None:
        try:
            da = ctypes.CDLL(self.s["da_library"])
            pc = da if self.s["counter_library"] == self.s["da_library"] else ctypes.CDLL(self.s["counter_library"])
        except OSError as exc:
            raise DriverError(f"pex: cannot load the board libraries: {exc}") from None
        i, ul, vp = ctypes.c_int, ctypes.c_ulong, ctypes.c_void_p
        self._DaOpen = _bind(da, "DaOpen", [i])
        self._DaClose = _bind(da, "DaClose", [i])
        self._DaGetDeviceInfo = _bind(da, "DaGetDeviceInfo", [i, ctypes.POINTER(DABOARDSPEC)])
        self._DaOutputDA = _bind(da, "DaOutputDA", [i, ul, ctypes.POINTER(DASMPLCHREQ), vp])
        self._PencOpen = _bind(pc, "PencOpen", [i, ul])
        self._PencClose = _bind(pc, "PencClose", [i])
        self._PencSetMode = _bind(pc, "PencSetMode", [i, i, ctypes.c_uint, i, i, i])
        self._PencSetCounter = _bind(pc, "PencSetCounter", [i, i, ul])
        self._PencGetCounter = _bind(pc, "PencGetCounter", [i, i, ctypes.POINTER(ul)])
        self._req = DASMPLCHREQ(self.s["da_channel"], RANGE_IDS[self.s["da_range"]])
        self._code = ctypes.c_ushort(self.zero_code)
        self._count = ctypes.c_ulong(0)

    def _call(self, name: str, *args) -> None:
        rc = getattr(self, "_" + name)(*args)
        if rc != 0:
            shown = ", ".join(str(a) if isinstance(a, int) else type(a).__name__ for a in args)
            raise DriverError(f"pex: {name}({shown}) returned 0x{rc:08X}")

    # ---- Driver hooks -----------------------------------------------------------------------
    def _open_hw(self) -> None:
        self._load()
        s = self.s
        self._call("DaOpen", s["da_device"])
        self._da = s["da_device"]
        spec = DABOARDSPEC()
        self._call("DaGetDeviceInfo", self._da, ctypes.byref(spec))
        if spec.ulResolution != s["da_bits"] or spec.ulChCount < s["da_channel"]:
            self._write_current_hw(0.0)
            raise DriverError(f"pex: DA board reports {spec.ulResolution} bits and {spec.ulChCount} channels; "
                              f"config has da_bits {s['da_bits']}, da_channel {s['da_channel']}")
        self._write_current_hw(0.0)
        self._call("PencOpen", s["counter_device"], s["counter_open_flags"])
        self._pc = s["counter_device"]
        self._call("PencSetMode", self._pc, s["counter_channel"], s["counter_mode"], s["counter_direction"], 0, 0)
        if s["reset_counter_on_open"]:
            self._call("PencSetCounter", self._pc, s["counter_channel"], 0)
        self._unwrap = Unwrap32()
        self._unwrap.update(self._raw_count())

    def _close_hw(self) -> None:
        errors = []
        if self._da is not None:
            try:
                self._write_current_hw(0.0)
                self._call("DaClose", self._da)
            except DriverError as exc:
                errors.append(str(exc))
            self._da = None
        if self._pc is not None:
            try:
                self._call("PencClose", self._pc)
            except DriverError as exc:
                errors.append(str(exc))
            self._pc = None
        if errors:
            raise DriverError("; ".join(errors))

    def _write_current_hw(self, amperes: float) -> None:
        if self._da is None:
            return
        amperes = min(max(amperes, -self.max_current), self.max_current)
        self._code.value = self.current_scale.code(amperes)
        self._call("DaOutputDA", self._da, 1, ctypes.byref(self._req), ctypes.byref(self._code))

    def _raw_count(self) -> int:
        self._call("PencGetCounter", self._pc, self.s["counter_channel"], ctypes.byref(self._count))
        return self._count.value

    def read_position_m(self) -> float:
        if self._pc is None:
            raise DriverError("pex: read_position_m on a closed driver")
        return self.encoder_scale.metres(self._unwrap.update(self._raw_count()))
