"""Pose input over UDP: the pose packets of the ground relay (flightsw.wire, v1).

Every tick the non-blocking socket is drained; of the valid packets for the configured
body, the newest is handed to the estimator. Nothing is raised and nothing allocated
per datagram: each one is read into a preallocated buffer and checked through
memoryview casts of it. A datagram is rejected and counted (the record's "rx" group)
when:

- its sender is not in ``pose.allow`` (address, and port if given);
- its size is not the packet's;
- its magic or version is wrong; it is for another body; the body is not tracked;
- a value is NaN or infinite; its quality is below ``pose.min_quality``;
- its sequence number is not above the last one accepted (duplicate, out of order);
- ``pose.max_age_s`` > 0 and its capture time is further than that from this host's
  capture clock (stale, or from a clock running ahead).

Valid packets replaced by a newer one within the same tick are counted as superseded.

Reading allocates nothing: ``ioctl(FIONREAD)`` says whether a datagram is waiting (so
an empty socket never raises ``BlockingIOError``), ``recv_into`` reads it into the
preallocated buffer. The allow-list is enforced by the kernel (Linux >= 4.5): two
sockets share the port (SO_REUSEPORT) and a classic-BPF program attached to the
group steers datagrams from allowed senders to the first and every other to the
second, which is drained and counted. Where that cannot be attached, one socket and
``recvfrom_into`` do the same check in Python (allocating an address per datagram);
:attr:`UdpPoseSource.filtering` says which ("kernel", "python" or "none").

A zero-length datagram reads as "nothing waiting" to FIONREAD and would sit in front
of the queue; after five ticks without any datagram, one guarded read of each socket
flushes it (and judges whatever it reads like any other datagram). That read raises
``BlockingIOError`` when the socket is really empty, so while no poses come (before
the relay starts, in a dropout) one tick in five allocates an exception; while poses
flow, nothing does.

Requirements (tests/test_posein.py): POSE-1 each rejection reason is counted and none
raises; POSE-2 arbitrary datagrams never raise and never pass an invalid pose
(hypothesis); POSE-3 no allocation per tick (tests/test_alloc.py).
"""

from __future__ import annotations

import array
import ctypes
import fcntl
import math
import socket
import struct
import termios

from .config import PoseConfig, parse_allow
from .record import GROUPS
from .wire import POSE_FLAG_TRACKED, POSE_MAGIC, POSE_SIZE, POSE_VERSION

__all__ = ["UdpPoseSource", "RX_FIELDS", "allow_filter"]

RX_FIELDS = tuple(f.name for f in GROUPS["rx"])
(_DATAGRAMS, _ACCEPTED, _SUPERSEDED, _BAD_SIZE, _BAD_MAGIC, _BAD_VERSION, _OTHER_BODY,
 _UNTRACKED, _NON_FINITE, _OLD_SEQUENCE, _STALE, _LOW_QUALITY, _NOT_ALLOWED) = range(13)

_BUF = 512           # the receive buffer
_READ = 256          # bytes read of a datagram: a pose is 56, "256 or more" is enough
                     # to reject one, and a count of at most 256 is never a new int
_MAX_PER_TICK = 64   # datagrams drained per tick at most (the rest wait a tick)
_FLUSH_AFTER = 5     # ticks without a datagram before one guarded read
_REJECT_EVERY = 8    # the rejecting socket (kernel allow-list) is drained every 8th tick

# Classic BPF (linux/filter.h) for the reuseport group's steering program.
_SO_ATTACH_REUSEPORT_CBPF = 51
_SKF_NET_OFF = -0x100000
_LD_W_ABS, _LDX_B_MSH, _LD_H_IND, _JEQ_K, _RET_K = 0x20, 0xB1, 0x48, 0x15, 0x06


def allow_filter(allow: list[tuple[bytes, int | None]]) -> bytes:
    """The classic-BPF program (8-byte instructions) that returns 0 (the accepting
    socket) for a datagram whose IPv4 source, and port if given, is in ``allow``, and
    1 (the rejecting socket) otherwise."""
    blocks = []
    for addr, port in allow:
        ip = struct.unpack(">I", addr)[0]
        blk = [("ld_ip", 0), ("jeq_ip", ip)]
        if port is not None:
            blk += [("ldx_ihl", 0), ("ld_port", 0), ("jeq_port", port)]
        blocks.append(blk)
    total = sum(len(b) for b in blocks)
    accept = total + 1          # the instruction after "ret 1"
    code, pos = [], 0
    for blk in blocks:
        nxt = pos + len(blk)
        for j, (op, k) in enumerate(blk):
            here = pos + j
            if op == "ld_ip":        # A = source address (IPv4 header, offset 12)
                code.append((_LD_W_ABS, 0, 0, _SKF_NET_OFF + 12))
            elif op == "jeq_ip":
                hit = here + 1 if len(blk) > 2 else accept
                code.append((_JEQ_K, hit - here - 1, nxt - here - 1, k))
            elif op == "ldx_ihl":    # X = IPv4 header length
                code.append((_LDX_B_MSH, 0, 0, _SKF_NET_OFF))
            elif op == "ld_port":    # A = UDP source port
                code.append((_LD_H_IND, 0, 0, _SKF_NET_OFF))
            else:
                code.append((_JEQ_K, accept - here - 1, nxt - here - 1, k))
        pos = nxt
    code += [(_RET_K, 0, 0, 1), (_RET_K, 0, 0, 0)]
    return b"".join(struct.pack("HBBI", c, jt, jf, k & 0xFFFFFFFF) for c, jt, jf, k in code)


class UdpPoseSource:
    """The PoseSource of the platform (see flightsw.ports).

    ``cfg``: the [pose] section. ``capture_time``: a callable giving now on the time
    base of the packets' capture times (the clock's ``capture_time``). ``sock``: a
    bound UDP socket to use instead of binding ``cfg.bind:cfg.port`` (tests, HIL).
    ``counters``: 13 doubles to count into (the record's "rx" group), or None for
    a private array; :meth:`attach` re-points them.
    """

    def __init__(self, cfg: PoseConfig, capture_time, counters=None,
                 kernel_filter: bool = True):
        self.cfg = cfg
        allow = [parse_allow(a) for a in cfg.allow]
        self.sock, self._reject = self._open(cfg, allow, kernel_filter)
        self.address = self.sock.getsockname()
        self._fd = self.sock.fileno()
        self._rfd = self._reject.fileno() if self._reject is not None else -1
        self._capture_time = capture_time
        self._raw = bytearray(_BUF)
        mv = memoryview(self._raw)
        self._mv = mv
        self._f64 = mv[16:POSE_SIZE].cast("d")   # time, x, y, theta, quality
        self._pending = bytearray(4)         # FIONREAD's int, as bytes
        self._ioctl = fcntl.ioctl
        self._fionread = termios.FIONREAD
        self._quiet = 0
        self._reject_tick = _REJECT_EVERY - 1    # the first poll looks
        self.seen_waiting = False
        self._magic = list(POSE_MAGIC)
        self._body_lo = cfg.body_id & 0xFF
        self._body_hi = cfg.body_id >> 8
        self._allow_py = [(".".join(str(b) for b in a), p) for a, p in allow]
        self._check_sender = self.filtering == "python"
        self._max_age = cfg.max_age_s
        self._min_quality = cfg.min_quality
        self._isfinite = math.isfinite
        self._best = array.array("d", bytes(8 * 6))   # seq, time, x, y, theta, quality
        self._last_seq = -1.0
        self.counters = counters if counters is not None else array.array("d", bytes(8 * 13))
        if len(self.counters) != 13:
            raise ValueError(f"UdpPoseSource: counters: expected 13 values, "
                             f"got {len(self.counters)}")

    def _open(self, cfg: PoseConfig, allow, kernel_filter: bool):
        def udp(reuseport: bool) -> socket.socket:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if reuseport:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
            except OSError:
                pass
            s.setblocking(False)
            return s

        if not allow:
            s = udp(False)
            s.bind((cfg.bind, cfg.port))
            self.filtering = "none"
            return s, None
        if kernel_filter and hasattr(socket, "SO_REUSEPORT"):
            accept = udp(True)
            reject = udp(True)
            try:
                accept.bind((cfg.bind, cfg.port))
                reject.bind((cfg.bind, accept.getsockname()[1]))
                prog = allow_filter(allow)
                buf = ctypes.create_string_buffer(prog)
                fprog = struct.pack("HL", len(prog) // 8, ctypes.addressof(buf))
                accept.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_REUSEPORT_CBPF, fprog)
                self.filtering = "kernel"
                return accept, reject
            except OSError:
                accept.close()
                reject.close()
        s = udp(False)
        s.bind((cfg.bind, cfg.port))
        self.filtering = "python"
        return s, None

    def set_capture_clock(self, capture_time) -> None:
        """Judge capture times against ``capture_time()`` from now on (a lockstep clock
        made after the socket)."""
        self._capture_time = capture_time

    def attach(self, counters) -> None:
        """Count into ``counters`` (13 doubles: the record's "rx" group) from now on."""
        if len(counters) != 13:
            raise ValueError(f"UdpPoseSource.attach: counters: expected 13 values, "
                             f"got {len(counters)}")
        i = 0
        while i < 13:
            counters[i] = self.counters[i]
            i += 1
        self.counters = counters

    def reset(self) -> None:
        """A new run: forget the last sequence number, zero the counts."""
        self._last_seq = -1.0
        c = self.counters
        i = 0
        while i < 13:
            c[i] = 0.0
            i += 1

    def close(self) -> None:
        self.sock.close()
        if self._reject is not None:
            self._reject.close()

    # -- one datagram ------------------------------------------------------------

    def _waiting(self, fd: int) -> bool:
        """Whether a datagram of one byte or more waits on ``fd``. FIONREAD's count is
        looked at byte by byte: an int above 255 would be an allocation."""
        p = self._pending
        self._ioctl(fd, self._fionread, p, True)
        return p[0] != 0 or p[1] != 0 or p[2] != 0 or p[3] != 0

    def _sender_allowed(self, addr) -> bool:
        host, port = addr
        for h, p in self._allow_py:
            if h == host and (p is None or p == port):
                return True
        return False

    def _consider(self, n: int, have: bool) -> bool:
        """Check the datagram of ``n`` bytes in the buffer (a sender already allowed);
        make it the best of this tick if it is valid and newer. Returns ``have``."""
        c = self.counters
        b = self._mv
        if n != POSE_SIZE:
            c[_BAD_SIZE] = c[_BAD_SIZE] + 1.0
            return have
        m = self._magic
        if b[0] != m[0] or b[1] != m[1] or b[2] != m[2] or b[3] != m[3]:
            c[_BAD_MAGIC] = c[_BAD_MAGIC] + 1.0
            return have
        if b[4] != POSE_VERSION:
            c[_BAD_VERSION] = c[_BAD_VERSION] + 1.0
            return have
        if b[6] != self._body_lo or b[7] != self._body_hi:
            c[_OTHER_BODY] = c[_OTHER_BODY] + 1.0
            return have
        if not b[5] & POSE_FLAG_TRACKED:
            c[_UNTRACKED] = c[_UNTRACKED] + 1.0
            return have
        f = self._f64
        isfinite = self._isfinite
        tc = f[0]
        x = f[1]
        y = f[2]
        th = f[3]
        q = f[4]
        if not (isfinite(tc) and isfinite(x) and isfinite(y) and isfinite(th)
                and isfinite(q)):
            c[_NON_FINITE] = c[_NON_FINITE] + 1.0
            return have
        if q < self._min_quality:
            c[_LOW_QUALITY] = c[_LOW_QUALITY] + 1.0
            return have
        # u32 little-endian, assembled in floats (exact below 2**53, no int made)
        seq = b[8] + 256.0 * b[9] + 65536.0 * b[10] + 16777216.0 * b[11]
        if seq <= self._last_seq:
            c[_OLD_SEQUENCE] = c[_OLD_SEQUENCE] + 1.0
            return have
        if self._max_age > 0.0:
            age = self._capture_time() - tc
            if age > self._max_age or age < -self._max_age:
                c[_STALE] = c[_STALE] + 1.0
                return have
        best = self._best
        if have:
            c[_SUPERSEDED] = c[_SUPERSEDED] + 1.0     # one of the two is superseded
            if seq <= best[0]:
                return True
        best[0] = seq
        best[1] = tc
        best[2] = x
        best[3] = y
        best[4] = th
        best[5] = q
        return True

    def _flush(self, have: bool) -> bool:
        """After a quiet spell: one guarded read of each socket, for a zero-length
        datagram that FIONREAD cannot see. The datagram read (of any size) is judged
        like any other. This is the only path that can raise (and so allocate)."""
        c = self.counters
        if self._reject is not None:
            try:
                self._reject.recv_into(self._mv, _READ)
                c[_DATAGRAMS] = c[_DATAGRAMS] + 1.0
                c[_NOT_ALLOWED] = c[_NOT_ALLOWED] + 1.0
            except (BlockingIOError, InterruptedError):
                pass
        try:
            if self._check_sender:
                n, addr = self.sock.recvfrom_into(self._mv, _READ)
            else:
                n = self.sock.recv_into(self._mv, _READ)
        except (BlockingIOError, InterruptedError):
            return have
        c[_DATAGRAMS] = c[_DATAGRAMS] + 1.0
        if self._check_sender and not self._sender_allowed(addr):
            c[_NOT_ALLOWED] = c[_NOT_ALLOWED] + 1.0
            return have
        return self._consider(n, have)

    def poll(self, out) -> None:
        """Drain the socket; write the newest valid pose into ``out`` (the record's
        "pose" group) with ``out[0] = 1``, or set ``out[0] = 0``."""
        c = self.counters
        b = self._mv
        have = False
        k = 0
        if self._rfd >= 0:
            # The kernel's rejects wait in their own queue; count them every few ticks
            # (a system call saved on most ticks).
            self._reject_tick += 1
            if self._reject_tick >= _REJECT_EVERY:
                self._reject_tick = 0
                while k < _MAX_PER_TICK and self._waiting(self._rfd):
                    self._reject.recv_into(b, _READ)
                    c[_DATAGRAMS] = c[_DATAGRAMS] + 1.0
                    c[_NOT_ALLOWED] = c[_NOT_ALLOWED] + 1.0
                    k += 1
        j = 0
        seen = self.seen_waiting          # a lockstep clock has just seen one waiting
        self.seen_waiting = False
        while j < _MAX_PER_TICK and (seen or self._waiting(self._fd)):
            seen = False
            if self._check_sender:
                n, addr = self.sock.recvfrom_into(b, _READ)
            else:
                n = self.sock.recv_into(b, _READ)
            j += 1
            c[_DATAGRAMS] = c[_DATAGRAMS] + 1.0
            if self._check_sender and not self._sender_allowed(addr):
                c[_NOT_ALLOWED] = c[_NOT_ALLOWED] + 1.0
                continue
            have = self._consider(n, have)
        if j == 0:
            self._quiet += 1
            if self._quiet >= _FLUSH_AFTER:
                self._quiet = 0
                have = self._flush(have)
        else:
            self._quiet = 0
        if not have:
            out[0] = 0.0
            return
        best = self._best
        self._last_seq = best[0]
        c[_ACCEPTED] = c[_ACCEPTED] + 1.0
        out[0] = 1.0
        out[1] = best[0]
        out[2] = best[1]
        out[3] = best[2]
        out[4] = best[3]
        out[5] = best[4]
        out[6] = best[5]
