"""Realtime settings for the loop's process: SCHED_FIFO, CPU affinity, mlockall, gc freeze.

Each setting the machine refuses (no CAP_SYS_NICE, no RLIMIT_MEMLOCK, ...) logs a warning, or
raises `RealtimeRefused` when the config says realtime is required.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import time

from khe_stage.daemon.errors import UserError

log = logging.getLogger("khe_stage.realtime")
MCL_CURRENT, MCL_FUTURE = 1, 2


class RealtimeRefused(UserError):
    pass


def apply(rt: dict) -> list[str]:
    """Apply the ``daemon.realtime`` section; return what was refused (empty if all took)."""
    refused = []

    def refuse(what: str, why: str):
        msg = f"realtime: {what} refused ({why})"
        if rt["required"]:
            raise RealtimeRefused(msg + "; daemon.realtime.required is true")
        log.warning(msg)
        refused.append(what)

    if rt["cpus"]:
        try:
            os.sched_setaffinity(0, {int(c) for c in rt["cpus"]})
        except (OSError, ValueError) as exc:
            refuse(f"CPU affinity {rt['cpus']}", str(exc))
    if rt["priority"]:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt["priority"]))
        except (OSError, PermissionError) as exc:
            refuse(f"SCHED_FIFO priority {rt['priority']}", str(exc))
    if rt["mlockall"]:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            refuse("mlockall", os.strerror(ctypes.get_errno()))
    return refused


# Python hands the GIL between threads only every "switch interval" (5 ms by default): a log or
# metrics thread that holds it when the loop's reply arrives would delay the loop by up to that.
# 0.2 ms bounds the delay at a small cost in throughput for the helper threads.
GIL_SWITCH_INTERVAL_S = 0.0002


def bound_gil_handover() -> None:
    import sys

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


def spins(rt: dict) -> bool:
    """Whether a process waits by spinning (`wait`: spin, or auto with a CPU of its own).

    Why: a sleeping CPU takes time to wake.  On this project's 2-core VM (`khe-stage bench-wakeup
    --samples 3000`) a blocked process answered a socket in 179 µs median (p99.9 2.4 ms) against
    38 µs (0.28 ms) when it spun, and a sleep to the period's start woke 162 µs late median against
    2 µs with the last 0.5 ms spun.  The cost is a busy core, which is why auto spins only for a
    process pinned to CPUs of its own.  A SCHED_FIFO process that spins starves everything else on
    its CPU: give it ``wait: block`` unless the CPU is isolated for it.
    """
    return rt["wait"] == "spin" or (rt["wait"] == "auto" and bool(rt["cpus"]))


def sleep_until(deadline: float, spin_s: float = 0.0, clock=time.monotonic) -> None:
    """Sleep until ``deadline`` (seconds on ``clock``); the last ``spin_s`` seconds are spun."""
    while True:
        left = deadline - clock()
        if left <= spin_s:
            break
        time.sleep(left - spin_s)
    while clock() < deadline:
        pass


def freeze_gc(enabled: bool) -> None:
    """Move everything allocated so far out of the collector's reach and stop automatic runs,
    so that no collection pause lands inside a cycle (the loop collects between runs instead)."""
    if enabled:
        gc.collect()
        gc.freeze()
        gc.disable()


def unfreeze_gc(enabled: bool) -> None:
    if enabled:
        gc.unfreeze()
        gc.enable()


class MonotonicClock:
    """The loop's clock: CLOCK_MONOTONIC seconds, and absolute-deadline sleeps that spin the
    last ``spin_s`` (see `spins`).  `control.simulate.VirtualClock` has the same interface."""

    def __init__(self, spin_s: float = 0.0):
        self.spin_s = spin_s
        self.now = time.monotonic

    def sleep_until(self, deadline: float) -> None:
        sleep_until(deadline, self.spin_s, self.now)
