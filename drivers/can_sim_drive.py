"""A simulated CiA 402 drive node running the stage model, for python-can's virtual bus.

It answers what `can_drive.CanDriver` asks: NMT, expedited SDO writes (it keeps the values),
RPDO1 (controlword and target torque) and SYNC (it advances the stage by the time elapsed and
sends TPDO1 with the statusword and the position in counts, as a wrapping int32).  The current
reaches the stage only in "operation enabled"; any other state means no torque.
"""
from __future__ import annotations

import math
import struct
import threading
import time

import can

from .stage_model import StageModel, StageParams


class SimulatedDrive:
    def __init__(self, section: dict, params: StageParams | None = None, clock=time.monotonic):
        self.s = section
        self.node = section["node_id"]
        self.stage = StageModel(params or StageParams())
        self.clock = clock
        self.state = "switch on disabled"
        self.nmt = "pre-operational"
        self.objects: dict = {}
        self.target_permille = 0
        self._stop = threading.Event()
        self.bus = can.Bus(interface=section["interface"], channel=section["channel"])

    def start(self) -> "SimulatedDrive":
        self._thread = threading.Thread(target=self._run, daemon=True, name="sim-cia402")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.bus.shutdown()

    @property
    def statusword(self) -> int:
        return {"switch on disabled": 0x0040, "ready to switch on": 0x0021, "switched on": 0x0023,
                "operation enabled": 0x0027, "fault": 0x0008}[self.state]

    def _controlword(self, cw: int) -> None:
        if self.state == "fault":  # only a fault reset leaves the fault state
            if cw & 0x80:
                self.state = "switch on disabled"
            return
        if cw & 0x80:
            return
        if cw & 0x0F == 0x06 or cw & 0x87 == 0x06:
            self.state = "ready to switch on"
        elif cw & 0x0F == 0x07 and self.state in ("ready to switch on", "operation enabled", "switched on"):
            self.state = "switched on"
        elif cw & 0x0F == 0x0F and self.state in ("switched on", "operation enabled"):
            self.state = "operation enabled"
        elif cw & 0x02 == 0:
            self.state = "switch on disabled"

    def _apply_current(self) -> None:
        on = self.state == "operation enabled" and self.nmt == "operational"
        amperes = self.target_permille / 1000.0 * self.s["rated_current_amperes"] if on else 0.0
        self.stage.set_current(amperes)

    def _run(self) -> None:
        while True:
            msg = self.bus.recv(0.02)
            if msg is None:
                if self._stop.is_set():
                    return  # stop only once the bus is quiet, so a last command is not lost
                continue
            self.stage.advance_to(self.clock())
            cid = msg.arbitration_id
            if cid == 0x000 and len(msg.data) >= 2 and msg.data[1] in (0, self.node):
                self.nmt = {0x01: "operational", 0x80: "pre-operational", 0x02: "stopped"}.get(msg.data[0], self.nmt)
                self._apply_current()
            elif cid == 0x600 + self.node:
                d = bytes(msg.data)
                index, sub = int.from_bytes(d[1:3], "little"), d[3]
                size = {0x2F: 1, 0x2B: 2, 0x23: 4}.get(d[0])
                if size is None:
                    reply = bytes([0x80]) + d[1:4] + (0x05040001).to_bytes(4, "little")  # command not valid
                else:
                    self.objects[(index, sub)] = int.from_bytes(d[4 : 4 + size], "little", signed=True)
                    reply = bytes([0x60]) + d[1:4] + b"\0\0\0\0"
                self.bus.send(can.Message(arbitration_id=0x580 + self.node, data=reply, is_extended_id=False))
            elif cid == 0x200 + self.node and self.nmt == "operational":
                cw, self.target_permille = struct.unpack("<Hh", bytes(msg.data[:4]))
                self._controlword(cw)
                self._apply_current()
            elif cid == 0x080 and self.nmt == "operational":
                counts = math.floor(self.stage.x / self.stage.p.lead_m * self.stage.p.counts_per_rev + 0.5)
                raw = ((counts + 2**31) % 2**32) - 2**31
                self.bus.send(can.Message(arbitration_id=0x180 + self.node, data=struct.pack("<Hi", self.statusword, raw) + b"\0\0",
                                          is_extended_id=False))
