"""What the frame-sending back-ends (serial board, UDP) share: a frame every k-th
command, so that frames go out at ``rate_hz`` (never faster) whatever the loop rate,
and the counters."""

from __future__ import annotations

import array
import math

from ..wire import FrameWriter

__all__ = ["FramedValves"]


class FramedValves:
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
        self._closed = False

    def _send(self, command) -> None:
        raise NotImplementedError

    def write(self, command) -> None:
        if self._closed:
            return
        self._count += 1
        if self._count < self._every:
            return
        self._count = 0
        self._send(command)
