"""The CAN back end (`can`): a CANopen CiA 402 servo drive in cyclic synchronous torque mode.

Hand-written CANopen over python-can (a handful of frames; the canopen package would add an object
dictionary layer we do not need).  The drive must have this PDO mapping (the CiA 402 defaults
of many drives; set it with the vendor tool otherwise):

    RPDO1  0x200 + node   controlword 0x6040 (u16), target torque 0x6071 (i16, ‰ of rated torque)
    TPDO1  0x180 + node   statusword 0x6041 (u16), position actual value 0x6064 (i32), sent on SYNC

Each cycle the loop reads the position (the driver sends SYNC and waits for TPDO1, at most
``reply_timeout_s``) and writes the current (RPDO1, applied by the drive at the next SYNC).
Current → torque: ‰ = 1000 · I / rated_current (torque ∝ current in the drive's current loop).

State machine (CiA 402): open → NMT pre-operational, modes of operation 0x6060 = 10 (cyclic
synchronous torque) by SDO, NMT start, controlword Shutdown (0x06): "ready to switch on", power
stage off.  enable → Switch on (0x07), Enable operation (0x0F), waiting for statusword
"operation enabled".  disable / close / fault → target torque 0, Shutdown (0x06), and at close NMT
pre-operational.  A statusword with the fault bit, or an EMCY frame, is reported by `faults()`.
"""
from __future__ import annotations

import logging
import struct
import time

import can

from .base import Driver, DriverError, DriverFault
from .scaling import EncoderScale, Unwrap32

log = logging.getLogger("khe_stage.drivers.can")

NMT_START, NMT_PREOP = 0x01, 0x80
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OP, CW_FAULT_RESET = 0x06, 0x07, 0x0F, 0x80
MODE_CST = 10


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword encodes."""
    if statusword & 0x4F == 0x08:
        return "fault"
    if statusword & 0x4F == 0x40:
        return "switch on disabled"
    return {0x21: "ready to switch on", 0x23: "switched on", 0x27: "operation enabled", 0x07: "quick stop active"}.get(
        statusword & 0x6F, "not ready to switch on")


class CanDriver(Driver):
    name = "can"

    def __init__(self, section: dict, stage_params=None):
        super().__init__()
        self.s = section
        self.max_current_a = section["max_current_amperes"]
        self.node = section["node_id"]
        self.encoder_scale = EncoderScale(section["counts_per_rev"], section["lead_m"], section["position_sign"])
        self.bus: can.BusABC | None = None
        self.sim_node = None
        self.stage_params = stage_params
        self.controlword = CW_SHUTDOWN
        self.statusword = 0
        self._unwrap = Unwrap32()
        self._emcy: list[DriverFault] = []

    @classmethod
    def from_config(cls, cfg_driver: dict, **_) -> "CanDriver":
        from .stage_model import StageParams

        return cls(cfg_driver["can"], StageParams.from_config(cfg_driver["sim"]))

    # ---- frames --------------------------------------------------------------------------------
    def _send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        except can.CanError as exc:
            raise DriverError(f"can: send 0x{arbitration_id:03X} failed: {exc}") from None

    def _wait_for(self, arbitration_id: int, timeout_s: float):
        give_up = time.monotonic() + timeout_s
        while True:
            left = give_up - time.monotonic()
            if left <= 0:
                return None
            msg = self.bus.recv(left)
            if msg is None:
                return None
            if msg.arbitration_id == 0x80 + self.node and msg.dlc:
                self._emcy.append(DriverFault("EMCY", int.from_bytes(msg.data[:2], "little")))
                continue
            if msg.arbitration_id == arbitration_id:
                return msg

    def _sdo_write(self, index: int, sub: int, value: int, size: int) -> None:
        cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]  # expedited download of 1, 2 or 4 bytes
        data = bytes([cmd]) + index.to_bytes(2, "little") + bytes([sub]) + value.to_bytes(size, "little", signed=value < 0)
        self._send(0x600 + self.node, data.ljust(8, b"\0"))
        reply = self._wait_for(0x580 + self.node, self.s["sdo_timeout_s"])
        if reply is None:
            raise DriverError(f"can: no SDO answer from node {self.node} writing 0x{index:04X}:{sub}")
        if reply.data[0] == 0x80:
            code = int.from_bytes(reply.data[4:8], "little")
            raise DriverError(f"can: SDO write 0x{index:04X}:{sub} aborted with 0x{code:08X}")

    def _rpdo(self, controlword: int, amperes: float) -> None:
        rated = self.s["rated_current_amperes"]
        permille = int(round(1000.0 * amperes / rated))
        permille = max(-32768, min(32767, permille))
        self.controlword = controlword
        self._send(0x200 + self.node, struct.pack("<Hh", controlword, permille))

    def _sync_and_read(self) -> int:
        self._send(0x080, b"")
        msg = self._wait_for(0x180 + self.node, self.s["reply_timeout_s"])
        if msg is None:
            raise DriverError(f"can: no TPDO1 from node {self.node} within {self.s['reply_timeout_s'] * 1e3:.1f} ms after SYNC")
        self.statusword, raw = struct.unpack("<Hi", bytes(msg.data[:6]))
        return raw & 0xFFFFFFFF

    def _await_state(self, wanted: str, timeout_s: float = 0.5) -> None:
        give_up = time.monotonic() + timeout_s
        while time.monotonic() < give_up:
            self._sync_and_read()
            if state_of(self.statusword) == wanted:
                return
        raise DriverError(f"can: drive did not reach '{wanted}' (statusword 0x{self.statusword:04X}, {state_of(self.statusword)})")

    # ---- Driver hooks -------------------------------------------------------------------------
    def _open_hw(self) -> None:
        s = self.s
        try:
            self.bus = can.Bus(interface=s["interface"], channel=s["channel"], bitrate=s["bitrate"])
        except (can.CanError, OSError, ValueError) as exc:
            raise DriverError(f"can: cannot open {s['interface']} channel {s['channel']}: {exc}") from None
        if s["simulate_drive"]:
            from .can_sim_drive import SimulatedDrive

            self.sim_node = SimulatedDrive(s, self.stage_params).start()
        self._send(0x000, bytes([NMT_PREOP, self.node]))
        self._sdo_write(0x6060, 0, MODE_CST, 1)
        self._send(0x000, bytes([NMT_START, self.node]))
        self._rpdo(CW_SHUTDOWN, 0.0)
        self._await_state("ready to switch on")
        self._unwrap = Unwrap32()
        self._unwrap.update(self._sync_and_read())

    def _enable_hw(self, on: bool) -> None:
        if self.bus is None:
            return
        if on:
            if state_of(self.statusword) == "fault":
                self._rpdo(CW_FAULT_RESET, 0.0)
            self._rpdo(CW_SWITCH_ON, 0.0)
            self._await_state("switched on")
            self._rpdo(CW_ENABLE_OP, 0.0)
            self._await_state("operation enabled")
        else:
            self._rpdo(CW_SHUTDOWN, 0.0)

    def _write_current_hw(self, amperes: float) -> None:
        if self.bus is None:
            return
        lim = self.s["max_current_amperes"]
        self._rpdo(self.controlword, min(max(amperes, -lim), lim))

    def read_position_m(self) -> float:
        if self.bus is None:
            raise DriverError("can: read_position_m on a closed driver")
        return self.encoder_scale.metres(self._unwrap.update(self._sync_and_read()))

    def faults(self) -> list[DriverFault]:
        out = list(self._emcy)
        if state_of(self.statusword) == "fault":
            out.append(DriverFault("drive fault, statusword", self.statusword))
        return out

    def _close_hw(self) -> None:
        if self.bus is None:
            return
        try:
            self._rpdo(CW_SHUTDOWN, 0.0)
            self._send(0x000, bytes([NMT_PREOP, self.node]))
        finally:
            if self.sim_node is not None:
                self.sim_node.stop()
                self.sim_node = None
            self.bus.shutdown()
            self.bus = None
