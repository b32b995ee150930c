"""The simulated stage back end (`sim`): the stage model, seen through board-like quantization.

The model runs on the same monotonic clock as the loop: every read or write first advances the
stage by the time elapsed since the last one, with the current held, so a late write moves the
stage just as late as on hardware.  The current goes out as a 16-bit DA code and comes back as
the current the amplifier would make of it; the position comes back as a wrapping 32-bit
encoder count, unwrapped and scaled by the lead and counts per revolution.
"""
from __future__ import annotations

import time

from .base import Driver, DriverFault
from .scaling import CurrentScale, EncoderScale, Unwrap32
from .stage_model import StageModel, StageParams


class SimDriver(Driver):
    name = "sim"

    def __init__(self, params: StageParams | None = None, clock=time.monotonic):
        super().__init__()
        self.params = params or StageParams()
        self.stage = StageModel(self.params)
        self.max_current_a = self.params.max_current_amperes
        self.clock = clock
        self.current_scale = CurrentScale(self.params.amperes_per_volt, self.params.da_range_volts, self.params.da_bits)
        self.encoder_scale = EncoderScale(self.params.counts_per_rev, self.params.lead_m)
        self._unwrap = Unwrap32()
        self.last_code = None

    @classmethod
    def from_config(cls, cfg_driver: dict, clock=time.monotonic, **_) -> "SimDriver":
        return cls(StageParams.from_config(cfg_driver["sim"]), clock=clock)

    def _sync(self) -> None:
        self.stage.advance_to(self.clock())

    def _open_hw(self) -> None:
        self._sync()
        self._unwrap.update(self.stage.counts() & 0xFFFFFFFF)  # start tracking the wrap from here

    def _close_hw(self) -> None:
        self._sync()

    def _write_current_hw(self, amperes: float) -> None:
        self._sync()
        code = self.current_scale.code(amperes)
        self.last_code = code
        self.stage.set_current(self.current_scale.amperes_of_code(code))

    def read_position_m(self) -> float:
        self._sync()
        return self.encoder_scale.metres(self._unwrap.update(self.stage.counts() & 0xFFFFFFFF))

    def faults(self) -> list[DriverFault]:
        return [DriverFault("end stop")] if self.stage.at_end_stop else []
