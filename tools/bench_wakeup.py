"""`khe-stage bench-wakeup`: how late this machine wakes a sleeping process, blocked against spinning.

The two waits of the loop, each measured both ways side by side in one run, at the loop's
period (a cyclictest in miniature, for the choice of `realtime.wait`):

    socket_rtt   a request over a Unix socket pair to a responder process pinned to another
                 CPU, which waits for it in select (block) or by polling (spin); microseconds
                 from send to reply
    wake_late    how late the process starts after sleeping to an absolute deadline on
                 CLOCK_MONOTONIC: time.sleep all the way (block), or sleep to 0.5 ms before
                 and spin the rest (spin); microseconds after the deadline

Each sample happens once a period, with some busy work between, as in the loop.  Printed as
JSON: p50, p99, p99.9 and max in microseconds, and the count of samples above 1 ms.
"""
from __future__ import annotations

import json
import os
import socket
import time

from khe_stage.daemon.ops.realtime import sleep_until

SPIN_MARGIN_S = 0.0005


def add_arguments(p) -> None:
    p.add_argument("--samples", type=int, default=2000, help="samples per measurement (one per period)")
    p.add_argument("--period", type=float, default=0.01, help="seconds between samples")
    p.add_argument("--cpus", default="0,1", help="CPU of the measuring process and of the responder")


def _stats(samples_s: list[float]) -> dict:
    us = sorted(1e6 * s for s in samples_s)
    n = len(us)
    return {"p50": us[n // 2], "p99": us[min(n - 1, int(0.99 * n))], "p99_9": us[min(n - 1, int(0.999 * n))],
            "max": us[-1], "over_1ms": sum(1 for v in us if v > 1000.0), "samples": n}


def _pin(cpu: int | None) -> None:
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass


def _responder(sock: socket.socket, spin: bool) -> None:
    sock.setblocking(not spin)
    while True:
        try:
            data = sock.recv(64)
        except BlockingIOError:
            continue
        if not data:
            return
        sock.send(data)


def _busy(seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


def socket_rtt(spin: bool, samples: int, period: float, cpus) -> list[float]:
    a, b = socket.socketpair()
    pid = os.fork()
    if pid == 0:  # the responder: nothing but the wait under test
        try:
            a.close()
            _pin(cpus[1])
            _responder(b, spin)
        finally:
            os._exit(0)
    b.close()
    out = []
    try:
        t0 = time.monotonic() + 0.05
        for k in range(samples):
            sleep_until(t0 + k * period, SPIN_MARGIN_S)  # the requester's own wake-up is not measured
            t = time.monotonic()
            a.send(b"x" * 16)
            a.recv(64)
            out.append(time.monotonic() - t)
            _busy(0.3 * period)
    finally:
        a.close()
        os.waitpid(pid, 0)
    return out


def wake_late(spin: bool, samples: int, period: float) -> list[float]:
    out = []
    t0 = time.monotonic() + 0.05
    for k in range(samples):
        deadline = t0 + k * period
        sleep_until(deadline, SPIN_MARGIN_S if spin else 0.0)
        out.append(time.monotonic() - deadline)
        _busy(0.3 * period)
    return out


def main(args) -> int:
    cpus = [int(c) for c in args.cpus.split(",")] if args.cpus else [None, None]
    _pin(cpus[0])
    result = {"period_s": args.period, "samples": args.samples, "spin_margin_s": SPIN_MARGIN_S}
    for name, fn in (("socket_rtt_us", lambda s: socket_rtt(s, args.samples, args.period, cpus)),
                     ("wake_late_us", lambda s: wake_late(s, args.samples, args.period))):
        result[name] = {mode: _stats(fn(mode == "spin")) for mode in ("block", "spin")}
    print(json.dumps(result, indent=1))
    return 0
