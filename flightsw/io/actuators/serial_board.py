"""A PWM board on a serial port, through pyserial.

pyserial opens and configures the port (raw, 8N1, the configured baud); frames are
then written straight to its non-blocking file descriptor with ``os.write``, so a
write never waits and never allocates (pyserial's own ``write`` copies the data and
makes a timeout object each call). Only whole frames go on the wire: when the
driver takes part of a frame (its buffer is nearly full), the rest is sent first
at the next write, before any new frame; while that rest cannot go, new frames are
dropped and counted.

Framings (flightsw.wire): ``spot`` (SPOT's Teensy: 0xAA and 9 float32, 37 bytes) or
``checked`` (sync, version, count, sequence, CRC-16: 44 bytes for 8 valves). Frames
go out at ``actuator.serial.rate_hz`` (every k-th tick), within what the baud rate
carries (checked at start-up). The board's own watchdog turns every valve off when
no frame arrives for 2 s.

At start-up a closed frame goes out first. On close, whatever is still queued in the
driver (stale commands) is discarded, three closed frames are written (waiting up to
a second for room) and drained before the port closes.
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import termios
import time

from flightsw.io.actuators.framed import FramedValves
from flightsw.schema import ConfigError

__all__ = ["SerialValves", "serial_open_reason"]


class SerialValves(FramedValves):
    def __init__(self, cfg, n: int, loop_rate_hz: float, port=None):
        import serial   # pyserial

        super().__init__(cfg.framing, n, loop_rate_hz, cfg.rate_hz)
        if port is None:
            try:
                port = serial.Serial(cfg.device, cfg.baud, timeout=0, write_timeout=0)
            except (serial.SerialException, OSError) as exc:
                # One line and exit status 2 (the CLI's ConfigError), not a traceback.
                raise ConfigError(f"actuator.serial.device: cannot open {cfg.device!r}: "
                                  f"{serial_open_reason(exc)}") from None
        self.port = port
        self._fd = self.port.fileno()
        self._write = os.write
        self._clock = time.perf_counter
        self._frame_mv = memoryview(self._frame.buffer)
        self._inflight = memoryview(bytearray(self._frame.size))  # a frame part-sent
        self._rest_off = 0          # where the unsent rest of it starts (0: none)
        self._send(self._closed_cmd)         # closed before anything else

    def _finish(self) -> bool:
        """Send the rest of a part-sent frame; True once nothing is left of it."""
        try:
            sent = self._write(self._fd, self._inflight[self._rest_off:])
        except BlockingIOError:
            return False
        except OSError:
            self.counters[2] = self.counters[2] + 1.0
            return False
        self._rest_off += sent
        if self._rest_off < self._frame.size:
            return False
        self._rest_off = 0
        self.counters[0] = self.counters[0] + 1.0
        return True

    def _send(self, command) -> None:
        if self._rest_off and not self._finish():
            self.counters[1] = self.counters[1] + 1.0
            return
        frame = self._frame
        frame.fill(command, command[self.n] >= 0.5)
        give_up = 0.0
        while True:
            try:
                sent = self._write(self._fd, frame.buffer)
                break
            except BlockingIOError:
                # A tty refuses a non-blocking write while another writer holds it,
                # not only when it is full: try again for up to 0.3 ms (bounded;
                # this path is taken only when the line is busy).
                now = self._clock()
                if give_up == 0.0:
                    give_up = now + 3e-4
                elif now > give_up:
                    self.counters[1] = self.counters[1] + 1.0
                    return
            except OSError:
                self.counters[2] = self.counters[2] + 1.0
                return
        if sent == frame.size:
            self.counters[0] = self.counters[0] + 1.0
        elif sent > 0:
            # Part of it is on its way: keep the rest, to go before any new frame.
            self._inflight[:] = self._frame_mv
            self._rest_off = sent
        else:
            self.counters[1] = self.counters[1] + 1.0

    def _send_blocking(self, data, deadline: float) -> bool:
        view = memoryview(data)
        while view:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                _, ready, _ = select.select([], [self._fd], [], left)
            except (OSError, ValueError):
                return False
            if not ready:
                return False
            try:
                view = view[os.write(self._fd, view):]
            except BlockingIOError:
                continue
            except OSError:
                return False
        return True

    def _shut_down(self) -> None:
        """Stale commands discarded, closed frames out and drained, port closed."""
        try:
            termios.tcflush(self._fd, termios.TCOFLUSH)
        except (termios.error, OSError):
            pass
        # A frame cut short by the flush leaves a fragment on the wire; the closed
        # frames that follow are found again by the board (its sync byte; zeros
        # cannot be taken for one) and by a checked reader (its CRC).
        self._rest_off = 0
        deadline = time.monotonic() + 1.0
        frame = self._frame
        for _ in range(3):
            frame.fill(self._closed_cmd, False)
            if self._send_blocking(frame.buffer, deadline):
                self.counters[0] = self.counters[0] + 1.0
            else:
                self.counters[2] = self.counters[2] + 1.0
        # The bytes on the wire before the port closes, waiting at most until the
        # deadline (tcdrain would wait for ever on a line held by flow control or a
        # wedged adapter): the driver's output queue, polled until it is empty.
        outq = bytearray(4)
        while time.monotonic() < deadline:
            try:
                fcntl.ioctl(self._fd, termios.TIOCOUTQ, outq, True)
            except OSError:
                break
            if outq == b"\0\0\0\0":
                break
            time.sleep(0.002)
        try:
            self.port.close()
        except Exception:
            pass


_REASONS = {
    errno.ENOENT: "no such device (is the PWM board plugged in? ls /dev/ttyUSB* /dev/ttyACM*)",
    errno.ENXIO: "no such device (is the PWM board plugged in?)",
    errno.ENODEV: "no such device (is the PWM board plugged in?)",
    errno.EACCES: "permission denied (the dialout group, or root; README: Permissions)",
    errno.EPERM: "permission denied (the dialout group, or root; README: Permissions)",
    errno.EBUSY: "busy (another process has it open)",
    errno.ENOTTY: "not a serial port (a terminal device is expected)",
    errno.EISDIR: "a directory, not a serial port",
}


def serial_open_reason(exc: Exception) -> str:
    """Why pyserial could not open or configure a port, in words: its errno (an
    open's; a configuration's is in the termios error it wraps), else its message.
    (Also hil's, for the port it opens as the board: one wording for both.)"""
    code = getattr(exc, "errno", None)
    if code is None:
        inner = exc.__context__
        if isinstance(inner, termios.error) and inner.args and isinstance(inner.args[0], int):
            code = inner.args[0]
        elif isinstance(inner, OSError):
            code = inner.errno
    if code in _REASONS:
        return _REASONS[code]
    if code is not None:
        return os.strerror(code)
    return str(exc) or type(exc).__name__
