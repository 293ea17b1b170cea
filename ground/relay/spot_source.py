"""Carleton SPOT's motion-capture server as a source (``relay.source = "spot"``): the
relay asks, the server answers (docs/interfaces.md; flightsw.wire
``unpack_spot_mocap``).

Request: a 1-byte datagram to ``relay.spot.server:port``, ``rate_hz`` times a second,
one at a time. Answer: 104 bytes, 13 float64 LE (time s, red x, y, theta, black x,
y, theta, six arm joints), the bodies in the table frame already (m, rad): the relay
does not transform them. Each request ends in exactly one of:

- a frame (``frames``): a new time;
- ``unchanged``: the same time as the last frame (SPOT has no tracked flag: a body
  the server does not see is sent as it was last seen, so a repeated time is "no
  new frame" and nothing is forwarded; the platform's pose timeout does the rest);
- ``decode_errors``: an answer that is not 104 bytes;

(a body whose three values are those of the last frame bit for bit, under a new time,
is counted ``repeated``; ``lost_after`` such frames in a row (2 by default) and it is
one the server no longer sees: in the frame untracked, never as a stale pose. A real
system's values always carry some noise; one repeat is let through because a
simulated plant at rest (the first tick, valves closed) repeats exactly once, and a
pose one frame old is no hazard)
- ``drops``: no answer within ``timeout_s`` (or the request refused: ICMP port
  unreachable, also counted in ``socket_errors``).

An answer to an earlier request that comes after its timeout is ``late`` and thrown
away (the next request's answer is newer). Platforms by index: the rigid_body "red"
or "0" is values 1..3, "black" or "1" values 4..6; the bodies are named as the
platforms name them, so a platform with ``rigid_body = "0"`` gets the red values.
"""

from __future__ import annotations

import math
import select
import socket
import time

from flightsw.wire import SPOT_MOCAP_SIZE, unpack_spot_mocap
from ground.relay.frames import Body, Frame, SourceError

__all__ = ["SpotDecoder", "SpotSource", "spot_index", "spot_bodies"]

REQUEST = b"\x01"
CONNECT_TIMEOUT_S = 2.0     # open(): the first answer must come within this
_INDEX = {"red": 0, "0": 0, "black": 1, "1": 1}


def spot_index(name: str) -> int | None:
    """0 (red), 1 (black), or None for a name that is neither."""
    return _INDEX.get(name.strip().lower())


def spot_bodies(platforms) -> dict[int, str]:
    """Index -> body name from the [[platform]] entries (their ``relay_body``). Raises
    SourceError (one line, key/expected/got) for a platform that names no SPOT body."""
    names: dict[int, str] = {}
    for i, p in enumerate(platforms):
        idx = spot_index(p.relay_body)
        if idx is None:
            raise SourceError(f"platform[{i}].rigid_body: expected 'red', 'black', '0' or "
                              f"'1' (relay.source = 'spot'), got {p.relay_body!r}")
        if idx in names:
            raise SourceError(f"platform[{i}].rigid_body: expected a SPOT body no other "
                              f"platform uses, got {p.relay_body!r} ({names[idx]!r} is the same)")
        names[idx] = p.relay_body
    return names


class SpotDecoder:
    """104-byte answers -> :class:`Frame` (the live source's decoder and a replay's).

    ``counters``: updated in place ("frames", "decode_errors", "unchanged", "repeated");
    ``lost_after``: identical answers in a row after which a body is lost; ``names``:
    index (0 red, 1 black) -> the body's name (default both, "red" and "black"; an
    index left out is not in the frames). :meth:`feed` never raises.
    """

    def __init__(self, counters: dict[str, int], names: dict[int, str] | None = None,
                 lost_after: int = 2):
        self.counters = counters
        self.lost_after = lost_after       # repeats in a row that make a body lost (0: never)
        self._repeats: dict[int, int] = {}
        for k in ("frames", "decode_errors", "unchanged", "repeated"):
            counters.setdefault(k, 0)
        self.names = {0: "red", 1: "black"} if names is None else dict(names)
        self._order = sorted(self.names.items())
        self.last_time: float | None = None
        self._last_values: dict[int, tuple] = {}

    @classmethod
    def from_description(cls, desc: dict, counters: dict[str, int] | None = None):
        names = {int(k): str(v) for k, v in (desc.get("names") or {}).items()}
        lost_after = desc.get("lost_after", 2)
        if not isinstance(lost_after, int) or not 0 <= lost_after <= 1000:
            lost_after = 2          # a recording's header is data: never trusted blindly
        return cls({} if counters is None else counters, names or None, lost_after)

    def describe(self) -> dict:
        return {"names": {str(k): v for k, v in self._order}, "lost_after": self.lost_after}

    def feed(self, data, arrival: float, arrival_ns: int) -> Frame | None:
        v = unpack_spot_mocap(data)
        if v is None:
            self.counters["decode_errors"] += 1
            return None
        t = v[0]
        # a repeated time is SPOT's "nothing new" (NaN never equals: each is new)
        if self.last_time is not None and t == self.last_time:
            self.counters["unchanged"] += 1
            return None
        self.last_time = t
        self.counters["frames"] += 1
        bodies = []
        last = self._last_values
        for i, name in self._order:
            planar = (v[1 + 3 * i], v[2 + 3 * i], v[3 + 3 * i])
            # the server repeats a body it does not see, bit for bit (no flag): a new
            # time with the same values is that body lost, sent untracked, never stale
            if planar == last.get(i):
                self.counters["repeated"] += 1
                n = self._repeats.get(i, 0) + 1
            else:
                n = 0
            self._repeats[i] = n
            seen = self.lost_after == 0 or n < self.lost_after
            last[i] = planar
            bodies.append(Body(name, seen, None, None, planar, 1.0 if seen else 0.0))
        return Frame(arrival, arrival_ns, t if math.isfinite(t) else math.nan, -1, bodies,
                     bytes(data))


class SpotSource:
    """The SPOT source, from a [relay.spot] section (ground.config.SpotSection:
    server, port, rate_hz, timeout_s); ``names``: as :class:`SpotDecoder`'s (from
    :func:`spot_bodies`)."""

    kind = "spot"

    def __init__(self, section, names: dict[int, str] | None = None,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S):
        self.section = section
        self.period = 1.0 / section.rate_hz
        self.timeout_s = section.timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.counters: dict[str, int] = {"frames": 0, "decode_errors": 0, "drops": 0,
                                         "unchanged": 0, "requests": 0, "late": 0,
                                         "socket_errors": 0}
        self.decoder = SpotDecoder(self.counters, names, section.lost_after)
        self.sock: socket.socket | None = None
        self._buf = bytearray(SPOT_MOCAP_SIZE + 1)      # one more: a long answer shows
        self._view = memoryview(self._buf)
        self._asked_at: float | None = None              # the request waiting, monotonic
        self._next_at = 0.0

    def open(self) -> None:
        s = self.section
        where = f"{s.server}:{s.port}"
        try:
            addr = socket.getaddrinfo(s.server, s.port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            # connected: only the server's datagrams come in, and ICMP errors show
            sock.connect(addr)
            sock.setblocking(False)
        except OSError as exc:
            raise SourceError(f"spot: {where}: {exc.strerror or exc}") from None
        self.sock = sock
        self._asked_at = None
        self._next_at = time.monotonic()
        self.decoder.last_time = None
        self.decoder._last_values.clear()
        # the server must answer once: a relay "running" on nothing helps nobody
        deadline = time.monotonic() + self.connect_timeout_s
        before = dict(self.counters)
        while time.monotonic() < deadline:
            frame = self.next_frame(min(0.1, max(0.0, deadline - time.monotonic())))
            if frame is not None or self.counters["decode_errors"] > before["decode_errors"]:
                self.counters.update(before)    # the probe is not part of the stream
                self.decoder.last_time = None
                self.decoder._last_values.clear()
                return
        self.close()
        self.counters.update(before)
        raise SourceError(f"spot: no answer from {where} within {self.connect_timeout_s:g} s "
                          f"(is the SPOT server running? relay.spot.server, port)")

    def _request(self, now: float) -> None:
        # an answer still queued now is late (its request timed out): not this one's
        self._drain()
        try:
            self.sock.send(REQUEST)
        except OSError:
            self.counters["socket_errors"] += 1
            self.counters["requests"] += 1
            self.counters["drops"] += 1
            self._asked_at = None
            return
        self.counters["requests"] += 1
        self._asked_at = now

    def _drain(self) -> None:
        for _ in range(64):
            try:
                self.sock.recv_into(self._buf)
            except BlockingIOError:
                return
            except OSError:
                self.counters["socket_errors"] += 1
                return
            self.counters["late"] += 1

    def next_frame(self, timeout: float) -> Frame | None:
        sock = self.sock
        if sock is None:
            raise SourceError("spot: not open")
        deadline = time.monotonic() + timeout
        while True:
            now = time.monotonic()
            if self._asked_at is None and now >= self._next_at:
                # on schedule; a relay that fell behind starts again from now, no burst
                self._next_at = max(self._next_at + self.period, now)
                self._request(now)
                continue
            if self._asked_at is not None and now >= self._asked_at + self.timeout_s:
                self.counters["drops"] += 1
                self._asked_at = None
                continue
            if now >= deadline:
                return None
            # wake for the answer's timeout, the next request or the caller's deadline
            until = (self._asked_at + self.timeout_s if self._asked_at is not None
                     else self._next_at)
            try:
                ready, _, _ = select.select([sock], [], [], max(0.0, min(until, deadline) - now))
            except (OSError, ValueError):
                self.counters["socket_errors"] += 1
                return None
            if not ready:
                continue
            try:
                n = sock.recv_into(self._buf)
            except BlockingIOError:
                continue
            except OSError:                 # ICMP port unreachable: no server there
                self.counters["socket_errors"] += 1
                if self._asked_at is not None:
                    self.counters["drops"] += 1
                    self._asked_at = None
                continue
            arrival, arrival_ns = time.time(), time.perf_counter_ns()
            if self._asked_at is None:
                self.counters["late"] += 1
                continue
            self._asked_at = None
            frame = self.decoder.feed(self._view[:n], arrival, arrival_ns)
            if frame is not None:
                return frame

    def close(self) -> None:
        s, self.sock = self.sock, None
        if s is not None:
            s.close()

    def describe(self) -> dict:
        return self.decoder.describe()
