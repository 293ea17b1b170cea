"""What the frame-sending back-ends (serial board, UDP) share: a frame every k-th
command, so that frames go out at ``rate_hz`` (never faster) whatever the loop rate,
and the counters."""

from __future__ import annotations

import array
import math
import threading

from flightsw.tick.ports import ActuatorBase
from flightsw.wire import FrameWriter

__all__ = ["FramedValves"]


class FramedValves(ActuatorBase):
    """Subclasses send ``self._frame`` (a FrameWriter) in ``_send(command)``.

    ``counters``: frames sent, dropped (the transport was full), errors.
    """

    def __init__(self, framing: str, n: int, loop_rate_hz: float, rate_hz: float):
        self.n = n
        self.framing = framing
        self._frame = FrameWriter(framing, n)
        self._every = max(1, math.ceil(loop_rate_hz / rate_hz - 1e-9))
        self._count = self._every - 1        # the first command goes out at once
        self._closed_cmd = [0.0] * (n + 1)
        self.counters = array.array("d", bytes(24))
        # close() may come from another thread (the tick watchdog) while the loop
        # writes: _closed stops new writes at once, _busy lets one in flight finish,
        # _closing makes a second close wait for the first to be done.
        self._closed = False
        self._shut = False
        self._busy = threading.Lock()
        self._closing = threading.Lock()

    def _send(self, command) -> None:
        raise NotImplementedError

    def _shut_down(self) -> None:
        """Close the transport with every valve closed (once, under the locks)."""
        raise NotImplementedError

    def write(self, command) -> None:
        if self._closed:
            return
        self._count += 1
        if self._count < self._every:
            return
        self._count = 0
        busy = self._busy
        if not busy.acquire(False):       # being closed: nothing more goes out
            return
        try:
            if not self._closed:
                self._send(command)
        finally:
            busy.release()

    def close(self) -> None:
        """Every valve closed, the transport closed. Idempotent and thread-safe: from
        any thread, while the loop writes; a second call returns once the first is
        done."""
        self._closed = True
        with self._closing:
            if self._shut:
                return
            got = self._busy.acquire(timeout=0.05)    # a write in flight: bounded wait
            try:
                self._shut_down()
            finally:
                self._shut = True
                if got:
                    self._busy.release()
