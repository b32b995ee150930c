"""Unit conversions shared by the real and the simulated boards, every constant from config.

Current command → volts:  V = polarity · I / (amperes per volt), clamped to ±range.
   For the MR-J5-A torque input: amperes_per_volt = I_max / 8 V · PC13 / 100 (see hardware notes).
Volts → DA code (bipolar, 2^bits − 1 full scale):  code = round((V + R) / 2R · (2^bits − 1)).
Encoder counts → metres:  x = direction · counts · lead / counts_per_rev.
The counter is 32 bits wide: `Unwrap32` turns successive raw reads into an unbounded count.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CurrentScale:
    amperes_per_volt: float
    range_volts: float = 10.0
    bits: int = 16
    polarity: int = 1  # −1 flips the current's sign

    @property
    def full(self) -> int:
        return (1 << self.bits) - 1

    def volts(self, amperes: float) -> float:
        v = self.polarity * amperes / self.amperes_per_volt
        return min(max(v, -self.range_volts), self.range_volts)

    def code(self, amperes: float) -> int:
        c = round((self.volts(amperes) + self.range_volts) / (2 * self.range_volts) * self.full)
        return min(max(c, 0), self.full)

    def amperes_of_code(self, code: int) -> float:
        v = code / self.full * 2 * self.range_volts - self.range_volts
        return self.polarity * v * self.amperes_per_volt


@dataclass(frozen=True)
class EncoderScale:
    counts_per_rev: int
    lead_m: float
    direction: int = 1  # −1 flips the axis

    def metres(self, counts: int) -> float:
        return self.direction * counts * self.lead_m / self.counts_per_rev


def signed32(raw: int) -> int:
    """The board's 32-bit count reinterpreted as signed."""
    raw &= 0xFFFFFFFF
    return raw - (1 << 32) if raw & 0x80000000 else raw


class Unwrap32:
    """Unbounded count from a wrapping 32-bit counter (valid while a period moves < 2^31 counts)."""

    def __init__(self):
        self._last = None
        self.count = 0

    def update(self, raw: int) -> int:
        s = signed32(raw)
        if self._last is None:
            self.count = s
        else:
            self.count += signed32(s - self._last)
        self._last = s
        return self.count
