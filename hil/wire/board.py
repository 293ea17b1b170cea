"""The PWM board, as the simulator plays it: valve frames in, the latest command out.

Transports (what the flight code's actuator back-end writes to):

- ``serial``: a pseudo-terminal the board creates (its slave path is what the flight
  configuration's ``actuator.serial.device`` names), or a real serial port (a Pi on
  the bench, through a USB-serial adapter), opened with pyserial;
- ``udp``: checked frames as datagrams on a bound port.

A real serial port that cannot be opened is a :class:`~flightsw.config.ConfigError`
naming ``--device``, the device and why (flightsw's wording: one line, exit status 2).

Frames are decoded with the readers of flightsw.wire (SPOT or checked framing), which
resynchronise after lost or injected bytes and count what they drop. Like SPOT's
board, every valve is turned off when no frame has arrived for ``watchdog_s`` (2 s).

Requirements (tests/e2e/test_hil.py): BOARD-1 frames from the flight code are decoded
in both framings and transports; BOARD-2 garbage in the stream is skipped and
counted; BOARD-3 the watchdog zeroes the valves after 2 s of silence.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time
import tty

from flightsw.config import ConfigError
from flightsw.io import serial_open_reason
from flightsw.wire import CheckedReader, SpotReader, ValveFrame, decode_checked

__all__ = ["Board"]


# busy_poll: non-blocking reads before sleeping in the kernel (about 0.3 us each: a
# few milliseconds, far longer than a lockstep round trip's usual wait of ~0.1 ms; a
# thousand did as well on a quiet machine, less evenly)
SPIN_READS = 20000


class Board:
    """``n`` valves. ``latest`` is the command in force: n duties (%) then the air
    bearing (1.0 / 0.0). ``frames`` counts decoded frames."""

    def __init__(self, n: int, transport: str, framing: str = "checked", *,
                 device: str | None = None, baud: int = 115200, udp_port: int = 0,
                 udp_host: str = "127.0.0.1", watchdog_s: float = 2.0,
                 garbage: float = 0.0, seed: int = 0, busy_poll: bool = False):
        if transport not in ("serial", "udp"):
            raise ValueError(f"Board: transport: expected 'serial' or 'udp', got {transport!r}")
        if transport == "udp" and framing != "checked":
            raise ValueError(f"Board: framing: expected 'checked' over UDP, got {framing!r}")
        self.n = n
        self.transport = transport
        self.framing = framing
        self.watchdog_s = watchdog_s
        self.latest = [0.0] * (n + 1)
        self.frames = 0
        self.watchdog_trips = 0
        self.last_seq: int | None = None
        self.last_frame_t: float | None = None
        self._reader = CheckedReader(n) if framing == "checked" else SpotReader()
        # Fault injection (serial): with probability ``garbage`` per read, random bytes
        # (a sync pattern among them) go in front of what was read, as line noise
        # between frames would.
        self.garbage = garbage
        self.injected_bytes = 0
        import random

        self._rng = random.Random(seed)
        self._pty = None
        self._serial = None
        self.sock = None
        self._pending = b""          # a datagram wait() already read
        # UDP: wait() spins on non-blocking reads instead of sleeping in the kernel
        # (lockstep's round trip is mostly two wake-ups; a core kept busy for it)
        self.busy_poll = bool(busy_poll) and transport == "udp"
        if transport == "udp":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((udp_host, udp_port))
            # Blocking, with a 50 ms kernel timeout (SO_RCVTIMEO): wait() is then a
            # single recv; draining reads pass MSG_DONTWAIT.
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                 struct.pack("ll", 0, 50_000))
            self.address = self.sock.getsockname()
            self.device = None
            self._fd = self.sock.fileno()
        elif device is None:
            master, slave = os.openpty()
            tty.setraw(master)
            os.set_blocking(master, False)
            self._pty = (master, slave)
            self._fd = master
            self.device = os.ttyname(slave)
            self.address = None
        else:
            import serial

            try:
                self._serial = serial.Serial(device, baud, timeout=0)
            except (serial.SerialException, OSError) as exc:
                # One line and exit status 2 (the CLI's ConfigError), in flightsw's words
                # for the same failure; ``device`` is the --device of hil serve and
                # hil bench-run, so the message names that option.
                raise ConfigError(f"--device: cannot open {device!r}: "
                                  f"{serial_open_reason(exc)}") from None
            self._fd = self._serial.fileno()
            self.device = device
            self.address = None

    # -- counts ----------------------------------------------------------------------

    @property
    def bad_frames(self) -> int:
        return self._reader.bad_frames

    @property
    def skipped_bytes(self) -> int:
        return self._reader.skipped_bytes

    # -- receiving -------------------------------------------------------------------

    def _read_bytes(self) -> bytes:
        try:
            data = os.read(self._fd, 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:          # the pty's other end closed (no writer yet, or gone)
            return b""
        if self.garbage and data and self._rng.random() < self.garbage:
            junk = bytes(self._rng.randrange(256) for _ in range(self._rng.randrange(1, 40)))
            junk = junk[:len(junk) // 2] + b"\xa5\x5a\xaa" + junk[len(junk) // 2:]
            self.injected_bytes += len(junk)
            data = junk + data
        return data

    def _udp_frames(self) -> list[ValveFrame]:
        """Over UDP a datagram is a frame: decoded on its own, a bad one counted."""
        out = []
        if self._pending:
            data, self._pending = self._pending, b""
            datagrams = [data]
        else:
            datagrams = []
            while True:
                try:
                    datagrams.append(self.sock.recv(4096, socket.MSG_DONTWAIT))
                except (BlockingIOError, InterruptedError):
                    break
        for d in datagrams:
            f = decode_checked(d, self.n)
            if f is None:
                self._reader.bad_frames += 1
                self._reader.skipped_bytes += len(d)
            else:
                out.append(f)
        return out

    def poll(self, now: float) -> list[ValveFrame]:
        """Take every frame that has arrived; apply the last; run the watchdog."""
        if self.transport == "udp":
            frames = self._udp_frames()
        else:
            frames = self._reader.feed(self._read_bytes())
        for f in frames:
            self._apply(f, now)
        if (self.last_frame_t is not None and now - self.last_frame_t >= self.watchdog_s
                and any(self.latest)):
            self.latest = [0.0] * (self.n + 1)
            self.watchdog_trips += 1
        return frames

    def wait(self, timeout_s: float) -> bool:
        """Block until bytes arrive (True) or ``timeout_s`` passes (False)."""
        if self.transport == "udp":
            if self.busy_poll:
                return self._spin(timeout_s)
            # one blocking read (at most 50 ms) instead of select + read: lockstep's
            # round trip sets the bench's pace, and every system call counts
            try:
                self._pending = self.sock.recv(4096)
                return True
            except (BlockingIOError, InterruptedError):
                return False
        r, _, _ = select.select([self._fd], [], [], timeout_s)
        return bool(r)

    def _spin(self, timeout_s: float) -> bool:
        """Busy-poll: non-blocking reads until a datagram (True) or ``timeout_s`` (the
        clock read every 1024 empty reads)."""
        recv, flag = self.sock.recv, socket.MSG_DONTWAIT
        for _ in range(SPIN_READS):
            try:
                self._pending = recv(4096, flag)
                return True
            except (BlockingIOError, InterruptedError):
                pass
        try:                              # then sleep for it, as without busy_poll
            self._pending = self.sock.recv(4096)
            return True
        except (BlockingIOError, InterruptedError):
            return False

    def _apply(self, f: ValveFrame, now: float) -> None:
        self.frames += 1
        self.last_seq = f.seq
        self.last_frame_t = now
        self.latest = list(f.duties) + [1.0 if f.air_bearing else 0.0]

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self._pty is not None:
            for fd in self._pty:
                try:
                    os.close(fd)
                except OSError:
                    pass
        if self._serial is not None:
            self._serial.close()
