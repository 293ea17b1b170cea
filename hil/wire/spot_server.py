"""SPOT's motion-capture server, as ``hil serve --mocap spot`` plays it.

Carleton's SPOT ground PC answers each request datagram (any 1..64 bytes, default
port 2000) with 13 float64 little-endian (docs/interfaces.md; flightsw.wire
``pack_spot_mocap``): time s, red x, y, theta, black x, y, theta, six arm joints.

Here the simulated platform is the red body (``rigid_body`` "red"/"0", the default)
or the black one ("black"/"1"); the other body stands still at ``other`` (x, y, theta),
the arm joints are zeros, the time is the simulated time. The bodies are in the table
frame already (m, rad): SPOT's server does the transform itself.

A thread answers the requests with the current answer, which :meth:`set` replaces
(one bytes object, swapped whole, so that an answer is never half old, half new).
Until the first :meth:`set` requests go unanswered (``counters["unanswered"]``), as a
server with no frame yet; requests of 0 or more than 64 bytes are counted
(``counters["bad_requests"]``) and not answered.
"""

from __future__ import annotations

import socket
import threading

from flightsw.wire import SPOT_MOCAP_REQUEST_MAX, pack_spot_mocap
from hil.wire.udp import server_socket

__all__ = ["SpotServer", "spot_index"]


def spot_index(name: str) -> int:
    """0 (red) or 1 (black) from a rigid-body name; ValueError otherwise."""
    key = name.strip().lower()
    if key in ("red", "0", "platform"):       # "platform": hil serve's default body name
        return 0
    if key in ("black", "1"):
        return 1
    raise ValueError(f"--rigid-body: expected 'red', 'black', '0' or '1' with --mocap spot, "
                     f"got {name!r}")


class SpotServer:
    """The server on ``(host, port)`` (port 0: any free; ``address`` says which)."""

    def __init__(self, host: str, port: int, index: int = 0,
                 other: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.index = index
        self.other = other
        self.sock = server_socket(host, port, "SPOT mocap port")
        self.address = self.sock.getsockname()
        self.answer: bytes | None = None
        self.counters = dict.fromkeys(("requests", "answers", "unanswered", "bad_requests",
                                       "send_errors"), 0)
        self._requested = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="hil-spot", daemon=True)
        self._thread.start()

    def values(self, t: float, x: float, y: float, theta: float) -> list[float]:
        """The 13 values of an answer with the platform at (x, y, theta) at time t."""
        mine, other = [x, y, theta], list(self.other)
        bodies = mine + other if self.index == 0 else other + mine
        return [t] + bodies + [0.0] * 6

    def set(self, t: float, x: float, y: float, theta: float) -> None:
        self.answer = pack_spot_mocap(self.values(t, x, y, theta))

    def wait_request(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a first request; True once one came."""
        return self._requested.wait(timeout)

    def _serve(self) -> None:
        c = self.counters
        while not self._closed:
            try:
                data, addr = self.sock.recvfrom(2048)
            except (socket.timeout, BlockingIOError, InterruptedError):
                continue
            except OSError:
                if self._closed:
                    return
                continue
            if not 1 <= len(data) <= SPOT_MOCAP_REQUEST_MAX:
                c["bad_requests"] += 1
                continue
            c["requests"] += 1
            self._requested.set()
            answer = self.answer
            if answer is None:
                c["unanswered"] += 1
                continue
            try:
                self.sock.sendto(answer, addr)
                c["answers"] += 1
            except OSError:
                c["send_errors"] += 1

    def close(self) -> None:
        self._closed = True
        self._thread.join(1.0)
        self.sock.close()
