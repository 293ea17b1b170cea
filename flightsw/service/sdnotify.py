"""systemd's notify protocol (sd_notify(3)) without libsystemd: a datagram to the
socket in $NOTIFY_SOCKET ("@" starts an abstract name). Outside systemd (no
$NOTIFY_SOCKET) every call does nothing."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
from typing import Callable

__all__ = ["notify", "watchdog_interval", "until_stopped"]


def notify(message: str) -> bool:
    """Send e.g. "READY=1", "WATCHDOG=1", "STATUS=..."; True if it was sent."""
    path = os.environ.get("NOTIFY_SOCKET")
    if not path:
        return False
    if path.startswith("@"):
        path = "\0" + path[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(path)
            # Never block: the daemons call this from their event loop, and a notify
            # socket nobody reads (a full queue: a test harness, a systemd too busy)
            # would freeze the loop, SIGTERM handling included. A notification that
            # does not fit is dropped (the next WATCHDOG=1 follows in half a period).
            s.send(message.encode(), socket.MSG_DONTWAIT)
        return True
    except OSError:
        return False


def watchdog_interval() -> float | None:
    """Half of systemd's WatchdogSec for this process (s), or None without one."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return int(usec) / 2e6
    except ValueError:
        return None


async def until_stopped(ready: str, housekeeping: Callable[[], None] | None = None) -> None:
    """The life of a Type=notify service in an asyncio loop, shared by both daemons:
    ``ready`` (e.g. "READY=1") is sent now; WATCHDOG=1 every half WatchdogSec, from the
    event loop itself, so a stuck loop is noticed; ``housekeeping()`` at least every
    2 s; returns after SIGTERM or SIGINT, once STOPPING=1 is sent."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    interval = watchdog_interval()

    async def pings() -> None:
        if interval is None and housekeeping is None:
            return
        period = min(interval or 2.0, 2.0) if housekeeping else interval
        while True:
            if housekeeping is not None:
                housekeeping()
            if interval is not None:
                notify("WATCHDOG=1")
            await asyncio.sleep(period)

    notify(ready)
    task = asyncio.create_task(pings())
    try:
        await stop.wait()
    finally:
        task.cancel()
        notify("STOPPING=1")
