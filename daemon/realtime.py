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

from .errors import UserError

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
