"""systemd's notify protocol, hand-written: one datagram per message to $NOTIFY_SOCKET.

    READY=1          startup finished (Type=notify units become active)
    STATUS=...       one line shown by `systemctl status`
    WATCHDOG=1       keep-alive; must come more often than WatchdogSec, or systemd restarts us
    STOPPING=1       shutting down

The address is a filesystem path or, starting with '@', a Linux abstract socket.  Without
$NOTIFY_SOCKET every call is a no-op, so the same code runs under systemd, `khe-stage run` and
a terminal.  The watchdog is fed from the loop's own progress (`cycle_done`), never from a timer
thread, so a stuck loop stops feeding it and systemd restarts the service.
"""
from __future__ import annotations

import os
import socket
import time


class Notifier:
    def __init__(self, env=os.environ, clock=time.monotonic):
        addr = env.get("NOTIFY_SOCKET")
        self._addr = None
        self._sock = None
        if addr:
            self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        enabled = usec and usec.isdigit() and (not pid or pid == str(os.getpid()))
        # Feed at twice the rate systemd needs.
        self.watchdog_interval_s = int(usec) / 2e6 if enabled else None
        self._clock = clock
        self._last_feed = -1e18

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, message: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode(), self._addr)
            return True
        except OSError:  # a vanished manager must never break the loop
            return False

    def ready(self, status: str = "") -> None:
        self.send("READY=1\nSTATUS=" + status if status else "READY=1")

    def status(self, text: str) -> None:
        self.send("STATUS=" + text.replace("\n", " "))

    def stopping(self) -> None:
        self.send("STOPPING=1")

    def watchdog(self) -> None:
        """Feed the watchdog if it is due (cheap to call every cycle)."""
        if self.watchdog_interval_s is None:
            return
        now = self._clock()
        if now - self._last_feed >= self.watchdog_interval_s:
            self._last_feed = now
            self.send("WATCHDOG=1")

    def cycle_done(self, k: int) -> None:
        self.watchdog()
