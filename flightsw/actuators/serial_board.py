"""A PWM board on a serial port, through pyserial.

pyserial opens and configures the port (raw, 8N1, the configured baud); frames are
then written straight to its non-blocking file descriptor with ``os.write``, so a
write never waits and never allocates (pyserial's own ``write`` copies the data and
makes a timeout object each call). A frame the driver cannot take whole is counted
as dropped; the next one replaces it.

Framings (flightsw.wire): ``spot`` (SPOT's Teensy: 0xAA and 9 float32, 37 bytes) or
``checked`` (sync, version, count, sequence, CRC-16: 44 bytes for 8 valves). Frames
go out at ``actuator.serial.rate_hz`` (every k-th tick), within what the baud rate
carries (checked at start-up). The board's own watchdog turns every valve off when
no frame arrives for 2 s.

At start-up a closed frame goes out first; on close, closed frames are written and
drained before the port closes.
"""

from __future__ import annotations

import array
import os

from ..wire import FrameWriter

__all__ = ["SerialValves"]


class SerialValves:
    def __init__(self, cfg, n: int, loop_rate_hz: float, port=None):
        import serial   # pyserial

        self.n = n
        self.framing = cfg.framing
        self._frame = FrameWriter(cfg.framing, n)
        self.port = port if port is not None else serial.Serial(
            cfg.device, cfg.baud, timeout=0, write_timeout=0)
        self._fd = self.port.fileno()
        self._write = os.write
        self._every = max(1, round(loop_rate_hz / cfg.rate_hz))
        self._count = self._every - 1        # the first command goes out at once
        self._closed_cmd = [0.0] * (n + 1)
        # frames sent, dropped (driver full), errors
        self.counters = array.array("d", bytes(24))
        self._closed = False
        self._send(self._closed_cmd)         # closed before anything else

    def _send(self, command) -> None:
        frame = self._frame
        frame.fill(command, command[self.n] >= 0.5)
        try:
            sent = self._write(self._fd, frame.buffer)
        except BlockingIOError:
            self.counters[1] = self.counters[1] + 1.0
            return
        except OSError:
            self.counters[2] = self.counters[2] + 1.0
            return
        if sent == frame.size:
            self.counters[0] = self.counters[0] + 1.0
        else:
            self.counters[1] = self.counters[1] + 1.0

    def write(self, command) -> None:
        if self._closed:
            return
        self._count += 1
        if self._count < self._every:
            return
        self._count = 0
        self._send(command)

    def close(self) -> None:
        """Closed frames out, drained, port closed. Safe to call more than once."""
        if self._closed:
            return
        for _ in range(3):
            self._send(self._closed_cmd)
        try:
            self.port.flush()          # tcdrain: the bytes are on the wire
        except Exception:
            pass
        try:
            self.port.close()
        except Exception:
            pass
        self._closed = True
