"""One platform's end of the relay: its pose packets, packed, signed and sent.

Each :class:`PlatformOut` owns its sequence number (1, 2, ... per packet, as the
platform's pose input expects of a stream), its signing counter (microseconds since
the epoch, at least the last + 1: it keeps increasing across restarts) and its
counters (the status's per-platform numbers).
"""

from __future__ import annotations

import socket
import time

from flightsw.wire import POSE_SIZE, pack_pose, pose_key, sign_pose

__all__ = ["PlatformOut", "resolve"]


def resolve(host: str, port: int) -> tuple[str, int]:
    """``(ip, port)`` of ``host``, resolved once at start (never per packet: a DNS
    lookup would stall the frame that pays for it). Raises ValueError (one line)."""
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        raise ValueError(f"pose address {host!r}: cannot resolve it ({exc.strerror or exc})"
                         ) from None
    return info[0][4][0], port


class PlatformOut:
    """The pose stream of one platform.

    ``name``: the platform; ``body``: the pose packet's body field; ``addr``: (ip,
    port) it goes to; ``key``: its 32-byte pose key (``flightsw.wire.pose_key`` of its
    link key), or None to send unsigned packets.
    """

    __slots__ = ("name", "body", "addr", "key", "seq", "counter", "buf", "poses_out",
                 "untracked_out", "lost", "send_errors", "last_tracked")

    def __init__(self, name: str, body: int, addr: tuple[str, int], link_key: bytes | None):
        self.name = name
        self.body = body
        self.addr = addr
        self.key = pose_key(link_key) if link_key is not None else None
        self.seq = 0
        self.counter = 0
        self.buf = bytearray(POSE_SIZE)
        self.poses_out = 0          # tracked poses sent
        self.untracked_out = 0      # UNTRACKED packets sent (lost or untracked bodies)
        self.lost = 0               # frames without this platform's rigid body
        self.send_errors = 0        # sendto failed (no route, buffer full, ...)
        self.last_tracked = None    # time.time() of the frame of the last tracked pose

    def packet(self, t: float, x: float, y: float, theta: float, quality: float,
               tracked: bool) -> bytes:
        """The next packet of the stream (56 bytes, or 72 signed): capture time ``t``
        (s, the platform's clock), table-frame pose (m, m, rad), quality 0..1."""
        self.seq += 1
        pkt = pack_pose(self.body, self.seq, t, x, y, theta, quality, tracked, out=self.buf)
        if self.key is None:
            return bytes(pkt)
        self.counter = max(self.counter + 1, time.time_ns() // 1000)
        return sign_pose(pkt, self.key, self.counter)

    def send(self, sock: socket.socket, t: float, x: float, y: float, theta: float,
             quality: float, tracked: bool) -> None:
        """Pack and send one packet; an OSError is counted (send_errors), not raised:
        the next frame tries again."""
        data = self.packet(t, x, y, theta, quality, tracked)
        try:
            sock.sendto(data, self.addr)
        except OSError:
            self.send_errors += 1
            return
        if tracked:
            self.poses_out += 1
        else:
            self.untracked_out += 1

    def counters(self) -> dict:
        return {"poses_out": self.poses_out, "untracked_out": self.untracked_out,
                "lost": self.lost, "send_errors": self.send_errors}
