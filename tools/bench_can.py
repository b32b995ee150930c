"""`khe-stage bench-can`: SYNC → TPDO1 round trip by the two receive paths, side by side.

The CAN driver's choice (drivers/can_drive.py, "Who owns the receive path"): after the set-up,
canopen's notifier thread is stopped and the loop's own thread waits for TPDO1 with
``bus.recv``.  This measures what that choice saves.  One simulated drive on python-can's virtual
bus answers both paths; blocks of samples alternate between them (only the measured path's
receiver is on the bus during its block):

    direct    the driver's own cycle read: drain, SYNC, ``bus.recv`` until TPDO1
    notifier  a canopen `Network` with its notifier thread: SYNC, then wait on an event that the
              notifier's TPDO1 callback sets (what using canopen's PDO objects in the loop does)

Both include the simulated drive's own thread hand-off, so their difference is the notifier's
cost.  On real hardware (socketcan) the drive's answer time adds to both.
"""
from __future__ import annotations

import contextlib
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("--samples", type=int, default=2000, help="round trips by each path")
    p.add_argument("--block", type=int, default=100, help="samples per block; the blocks alternate between the paths")
    p.add_argument("--bus", choices=("virtual", "udp_multicast"), default="virtual",
                   help="virtual: the drive in this process; udp_multicast: in a process of its own (needs msgpack)")
    p.add_argument("--eds", default=str(Path(__file__).resolve().parent.parent / "config" / "cia402-drive.eds")
                   if (Path(__file__).resolve().parent.parent / "config").is_dir() else None,
                   help="the simulated drive's EDS (default: config/cia402-drive.eds of the checkout)")


def _p99(v):
    v = sorted(v)
    return v[min(len(v) - 1, int(0.99 * len(v)))]


def main(args) -> int:
    import canopen

    from khe_stage.daemon.errors import UserError
    from khe_stage.daemon.ops import config
    from khe_stage.drivers import create

    if not args.eds or not Path(args.eds).is_file():
        raise UserError("bench-can: give --eds (the shipped config/cia402-drive.eds)")
    if args.samples < 10:
        raise UserError("bench-can: --samples must be at least 10")
    separate = args.bus == "udp_multicast"
    channel = "239.74.163.%d" % (2 + time.monotonic_ns() % 200) if separate else f"bench-can-{time.monotonic_ns()}"
    drive = None
    if separate:
        drive = subprocess.Popen([sys.executable, "-m", "khe_stage.drivers.can_sim_drive", "--eds", args.eds,
                                  "--interface", args.bus, "--channel", channel], stdout=subprocess.PIPE, text=True)
        if not drive.stdout.readline():
            raise UserError("bench-can: the simulated drive process did not start (msgpack installed?)")
    cfg = config.validate({"driver": {"name": "can", "can": {"interface": args.bus, "channel": channel, "simulate_drive": not separate,
                                                               "eds": args.eds, "reply_timeout_s": 0.05}}})
    drv = create(cfg["driver"])
    got = threading.Event()
    direct, notifier = [], []
    with contextlib.ExitStack() as stack:
        if drive is not None:
            stack.callback(drive.wait, 5)
            stack.callback(drive.terminate)
        stack.enter_context(drv)
        # Alternating blocks, with only the measured path's receiver on the bus: a notifier
        # thread left listening during the direct block would wake for the same TPDO1 and
        # compete for the GIL at the moment being timed.
        for block in range(2 * -(-args.samples // args.block)):
            if block % 2 == 0:
                drv._drain()  # what queued up for the driver while the notifier block ran
                for _ in range(args.block):
                    time.sleep(0.002)
                    t0 = time.perf_counter()
                    drv._sync_and_read()
                    direct.append(time.perf_counter() - t0)
            else:
                net = canopen.Network()
                net.subscribe(0x180 + drv.node_id, lambda *_: got.set())
                net.connect(interface=args.bus, channel=channel)
                try:
                    for _ in range(args.block):
                        time.sleep(0.002)
                        got.clear()
                        t0 = time.perf_counter()
                        net.send_message(0x080, b"")
                        if got.wait(0.05):
                            notifier.append(time.perf_counter() - t0)
                finally:
                    net.disconnect()
    us = 1e6
    where = "in a process of its own" if separate else "in this process"
    print(f"SYNC → TPDO1 on the {args.bus} bus, {len(direct)} / {len(notifier)} samples, alternating blocks of {args.block} "
          f"(simulated drive {where})")
    print(f"  {'path':<9} {'median µs':>10} {'p99 µs':>8}")
    for name, v in (("direct", direct), ("notifier", notifier)):
        print(f"  {name:<9} {statistics.median(v) * us:>10.0f} {_p99(v) * us:>8.0f}")
    print(f"  notifier / direct: median {statistics.median(notifier) / statistics.median(direct):.2f}, "
          f"p99 {_p99(notifier) / _p99(direct):.2f}; notifier − direct: median "
          f"{(statistics.median(notifier) - statistics.median(direct)) * us:.0f} µs")
    return 0
