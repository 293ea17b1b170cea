"""The motion-capture relay, as the simulator plays it: pose packets out over UDP.

Each pose is the plant's true x, y, theta (theta wrapped into (-pi, pi] as a
motion-capture system sends it), optionally

- delayed by ``latency_s`` (the packet carries the pose of that long ago, stamped
  when it is sent, as a relay that stamps on sending does);
- with Gaussian noise per axis (``noise``: position m, attitude rad);
- dropped at random with probability ``drop``;
- withheld in dropout bursts (``dropouts``: (start s, length s) pairs). In a
  dropout the relay sends the packet flagged untracked (the body lost), so that in
  lockstep the flight code's time still moves on; with ``dropout_silent`` nothing is
  sent at all (real time only);
- signed (``sign_key``: the platform's pose key, flightsw.wire.pose_key of its link
  key): 72-byte packets with the counter rule of docs/interfaces.md,
  ``max(last + 1, time.time_ns() // 1000)``.

Random draws come from one seeded generator, so a seed gives the same poses.
"""

from __future__ import annotations

import collections
import math
import socket
import time

import numpy as np

from flightsw.wire import pack_pose, sign_pose

__all__ = ["Relay", "ImperfectMocap"]

_TWO_PI = 2.0 * math.pi


class ImperfectMocap:
    """The motion capture's imperfections, for every output the shim has (pose packets
    here, vendor protocols in :mod:`hil.wire.vendor`): ``latency_s`` (the pose of that
    long ago), Gaussian ``noise`` (m, m, rad), random drops with probability ``drop``,
    ``dropouts`` ((start s, length s) pairs: the body untracked, or with
    ``dropout_silent`` nothing sent) and ``lose_at`` (s: the body gone from then on),
    drawn in one order from one seeded generator. A subclass sends in :meth:`_emit`."""

    def __init__(self, *, lose_at: float | None = None, **imperfect):
        self.lose_at = lose_at
        self.set_imperfections(**imperfect)

    def set_imperfections(self, *, latency_s: float = 0.0,
                          noise: tuple[float, float, float] = (0.0, 0.0, 0.0),
                          drop: float = 0.0, dropouts=(), dropout_silent: bool = False,
                          seed: int = 0, period_s: float = 0.002) -> None:
        """(Re)set them (the shim sets them on an output made, and bound, before)."""
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.drop = drop
        self.dropouts = [(float(a), float(a) + float(b)) for a, b in dropouts]
        self.silent = dropout_silent
        self.delay_ticks = int(round(latency_s / period_s))
        self._history = collections.deque(maxlen=self.delay_ticks + 1)
        self.sent = 0
        self.untracked = 0
        self.dropped = 0

    def in_dropout(self, t: float) -> bool:
        return (any(a <= t < b for a, b in self.dropouts)
                or (self.lose_at is not None and t >= self.lose_at))

    def lost(self, t: float) -> bool:
        return self.lose_at is not None and t >= self.lose_at

    def send(self, t: float, x: float, y: float, theta: float,
             stamp: float | None = None) -> bool:
        """The pose of the plant at simulated time ``t`` (m, m, rad), stamped ``stamp``
        (default ``t``; the wall clock's Unix time in real time, where the output
        stamps); returns whether something went out."""
        self._history.append((x, y, theta))
        x, y, theta = self._history[0]          # the pose of ``latency`` ago
        sx, sy, sth = self.noise
        if sx or sy or sth:
            nx, ny, nth = self.rng.normal(0.0, 1.0, 3)
            x, y, theta = x + sx * nx, y + sy * ny, theta + sth * nth
        if self.drop and self.rng.random() < self.drop:
            self.dropped += 1
            return False
        tracked = True
        if self.in_dropout(t):
            if self.silent:
                self.dropped += 1
                return False
            tracked = False
            self.untracked += 1
        ok = self._emit(t, t if stamp is None else stamp, x, y,
                        math.remainder(theta, _TWO_PI), tracked)
        if ok:
            self.sent += 1
        else:
            self.dropped += 1
        return ok

    def _emit(self, t: float, stamp: float, x: float, y: float, theta: float,
              tracked: bool) -> bool:
        raise NotImplementedError

    def resend_last(self) -> None:
        pass

    def wait_client(self, timeout: float) -> bool:
        return True

    def close(self) -> None:
        pass


class Relay(ImperfectMocap):
    """Pose packets (flightsw.wire) to ``address`` for body ``body_id``, signed with
    ``sign_key`` (the 32-byte pose key) if given; the imperfections' keywords as
    :class:`ImperfectMocap`'s."""

    def __init__(self, address: tuple[str, int], body_id: int, *,
                 sign_key: bytes | None = None, **imperfect):
        if sign_key is not None and len(sign_key) != 32:
            raise ValueError(f"Relay: sign_key: expected a 32-byte pose key, got "
                             f"{len(sign_key)} bytes")
        super().__init__(**imperfect)
        self.sign_key = sign_key
        self.counter = 0            # the last signed packet's counter (us since the epoch)
        self.address = address
        self.body = body_id
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1" if address[0].startswith("127.") else "0.0.0.0", 0))
        self.seq = 0

    def _emit(self, t, stamp, x, y, theta, tracked):
        self.seq += 1
        self._last = pack_pose(self.body, self.seq, stamp, x, y, theta,
                               1.0 if tracked else 0.0, tracked=tracked)
        if self.sign_key is not None:
            # the sender's counter rule: increasing, and across restarts too
            self.counter = max(self.counter + 1, time.time_ns() // 1000)
            self._last = sign_pose(self._last, self.sign_key, self.counter)
        self.sock.sendto(self._last, self.address)
        return True

    def resend_last(self) -> None:
        """The last packet again, byte for byte (the lockstep hand-shake repeats the
        first pose until the flight code answers; the repeat is dropped there: an old
        sequence, or, signed, a replayed counter)."""
        self.sock.sendto(self._last, self.address)

    def close(self) -> None:
        self.sock.close()
