"""Pose input over UDP: the pose packets of the ground relay (flightsw.wire, v1, signed
or not).

Every tick the non-blocking socket is drained; of the valid packets for the configured
body, the newest is handed to the estimator. Nothing is raised and nothing allocated
per datagram: each one is read into a preallocated buffer and checked through
memoryview casts of it. A datagram is rejected and counted (the record's "rx" group)
when, in this order:

- its sender is not in ``pose.allow`` (address, and port if given);
- its size is neither the packet's (56) nor the signed packet's (72);
- its magic or version is wrong; its signed flag (bit 1) and its size disagree
  (``rx_bad_size``);
- it is not authentic, judged before anything of its pose is read, so that a forged
  packet changes no state of the stream (last accepted pose, candidate of a new
  stream, counter): with a key (``pose.key_file``), a signed packet whose tag is not
  HMAC-SHA256(pose key, bytes 0..63)[:8] (``rx_bad_tag``; checked without allocation,
  :mod:`flightsw.io.hmac256`), then one whose counter is not above the last verified
  packet's (``rx_replayed``: the counter of a packet whose tag is right is kept even
  if the packet is refused further down, and for the source's life, across runs);
  an unsigned packet when ``pose.require_signed`` (``rx_unsigned``). Without a key a
  signed packet is judged on its pose alone;
- it is for another body; the body is not tracked;
- a value is NaN or infinite; its quality is below ``pose.min_quality``;
- it is implausible (:class:`flightsw.config.PoseLimits`): a position further than
  ``pose.table_margin_m`` outside the table (``rx_off_table``), an attitude beyond
  ``pose.max_abs_theta_rad`` (``rx_theta_range``), a capture time outside
  [0, 1e10] s;
- ``pose.max_age_s`` > 0 and its capture time is further than that from this host's
  capture clock (stale, or from a clock running ahead);
- it does not continue the stream of accepted packets: a sequence number not above
  the last accepted (``rx_old_sequence``) or more than ``pose.max_sequence_gap`` past
  it (``rx_sequence_jump``); a capture time less than ``pose.min_time_step_s`` or
  more than ``pose.max_time_step_s`` after the last accepted (``rx_time_step``); a
  position or attitude further from the last accepted than ``pose.max_speed_mps`` and
  ``pose.max_rate_radps`` allow over that step, plus 5 cm and 0.1 rad (``rx_jump``:
  a glitch of the motion capture, not the platform moving).

Valid packets replaced by a newer one within the same tick are counted as superseded.

**Following a new stream.** A sender that restarts (sequence from 1 again), a clock
that steps, a pose that jumps and stays there (the motion capture re-identified the
body), or a spoofed packet with sequence 2^32 - 1 all break continuity. The packets
that break it are counted, and the source watches them: when :data:`RESYNC_AFTER`
of them continue each other (a consistent stream of their own) and the accepted
stream has been silent for :data:`RESYNC_SILENCE` ticks (no packet of it in that
many polls), that stream is followed from then on (``rx_resynced``) and its first
pose is delivered with ``pose_fresh`` = 2, which the estimator takes as a new anchor.
So one implausible packet can never lock the real sender out, a real restart is
followed within a few packets, and while the accepted stream is alive no other (a
burst of spoofed packets between two of its packets included) can take its place.

**Reading allocates nothing.** ``ioctl(FIONREAD)`` says whether a datagram is
waiting (so an empty socket never raises ``BlockingIOError``), ``recv_into`` reads
it into the preallocated buffer. On Linux (>= 4.5) the kernel sorts the datagrams
before Python sees them: four sockets share the port (SO_REUSEPORT) and a
classic-BPF program attached to the group steers

    0  accepted: an allowed sender (any, without an allow-list), 56 or 72 bytes;
    1  a sender not in ``pose.allow`` (``rx_not_allowed``);
    2  an allowed sender, another size (``rx_bad_size``);
    3  zero-length datagrams, which a socket filter on that socket drops.

Sockets 1 and 2 are drained every few ticks (a bounded number each time) and only
counted. A zero-length datagram reads as "nothing waiting" to FIONREAD and would sit
in front of a queue, starving the poses behind it: here none ever reaches a queue
that is read; the kernel counts them (``SO_MEMINFO``), and :meth:`kernel_drops`
reports them with the datagrams dropped for a full buffer (the run's summary).

Where the steering program cannot be attached, one socket does it all:
``recvfrom_into`` and a check of the sender in Python (allocating an address per
datagram), and a socket filter that drops zero-length datagrams; where not even that
filter attaches (not Linux), a guarded read after five quiet ticks flushes them.
:attr:`UdpPoseSource.filtering` says how the allow-list is enforced ("kernel",
"python" or "none"), :attr:`UdpPoseSource.steering` whether the kernel sorts,
:attr:`UdpPoseSource.signing_backend` how tags are checked ("libcrypto", "hashlib"
or "off").

Requirements (tests/flightsw/io/test_posein.py): POSE-1 each rejection reason is
counted and none raises; POSE-2 arbitrary datagrams never raise and never pass an
invalid pose, and the source agrees with a plain model of these rules (tests/fuzz);
POSE-3 no allocation per tick (tests/flightsw/tick/test_hot_path.py, signed packets
too); POSE-4 zero-length and junk datagrams do not starve valid ones; POSE-5 no
single packet locks the sender out, a restarted sender is followed.

Requirements of signed packets (tests/flightsw/io/test_posein_signed.py): SIGN-1 a
packet with any byte of its tag or of its signed part changed is refused as
rx_bad_tag and changes no state of the stream; SIGN-2 a replayed packet (the same
bytes again, an older or equal counter) is rx_replayed; SIGN-3 an unsigned packet
where a tag is required is rx_unsigned; SIGN-4 a valid signed packet delivers exactly the pose sent, and without
a key a signed packet is taken on its pose; SIGN-5 configuration errors name the
key, what was expected and what was found; SIGN-6 the tag is checked through
libcrypto as hmac computes it, allocating nothing (flightsw.io.hmac256).
"""

from __future__ import annotations

import array
import ctypes
import fcntl
import math
import socket
import struct
import termios

from flightsw.config import (JUMP_SLACK_M, JUMP_SLACK_RAD, ConfigError, PoseConfig, PoseLimits,
                             parse_allow)
from flightsw.io.hmac256 import TagChecker
from flightsw.keyfile import read_key
from flightsw.tick.ports import (POSE_FRESH, POSE_QUALITY, POSE_SEQ, POSE_THETA, POSE_TIME,
                                 POSE_X, POSE_Y, PoseSourceBase)
from flightsw.tick.record import GROUPS
from flightsw.wire import (POSE_FLAG_SIGNED, POSE_FLAG_TRACKED, POSE_MAGIC, POSE_SIGNED_SIZE,
                           POSE_SIZE, POSE_VERSION, pose_key)

__all__ = ["UdpPoseSource", "RX_FIELDS", "REJECT_FIELDS", "RESYNC_AFTER", "allow_filter",
           "pose_signing_key"]

RX_FIELDS = tuple(f.name for f in GROUPS["rx"])
_RX = {name: i for i, name in enumerate(RX_FIELDS)}
(_DATAGRAMS, _ACCEPTED, _SUPERSEDED, _BAD_SIZE, _BAD_MAGIC, _BAD_VERSION, _OTHER_BODY,
 _UNTRACKED, _NON_FINITE, _OLD_SEQUENCE, _STALE, _LOW_QUALITY, _NOT_ALLOWED, _OFF_TABLE,
 _THETA_RANGE, _TIME_STEP, _SEQUENCE_JUMP, _RESYNCED, _JUMP, _UNSIGNED, _BAD_TAG,
 _REPLAYED) = (_RX[n] for n in (
    "rx_datagrams", "rx_accepted", "rx_superseded", "rx_bad_size", "rx_bad_magic",
    "rx_bad_version", "rx_other_body", "rx_untracked", "rx_non_finite", "rx_old_sequence",
    "rx_stale", "rx_low_quality", "rx_not_allowed", "rx_off_table", "rx_theta_range",
    "rx_time_step", "rx_sequence_jump", "rx_resynced", "rx_jump", "rx_unsigned",
    "rx_bad_tag", "rx_replayed"))
_TWO_PI = 2.0 * math.pi
_N_RX = len(RX_FIELDS)
# The counters that are rejections (their sum is the live frame's rx_rejected).
REJECT_FIELDS = tuple(n for n in RX_FIELDS if n not in (
    "rx_datagrams", "rx_accepted", "rx_superseded", "rx_resynced"))

RESYNC_AFTER = 5     # consistent packets of a new stream before it is followed ...
RESYNC_SILENCE = 10  # ... and polls (ticks: 20 ms at 500 Hz) the accepted one must be
                     # silent for: a live stream is never taken over
_BUF = 512           # the receive buffer
_READ = 256          # bytes read of a datagram: a pose is 56 or 72, "256 or more" is enough
                     # to reject one, and a count of at most 256 is never a new int
_MAX_PER_TICK = 64   # datagrams drained per tick at most (the rest wait a tick)
_FLUSH_AFTER = 5     # ticks without a datagram before one guarded read (no filter)
_REJECT_EVERY = 8    # the rejecting sockets are drained every 8th tick

# Classic BPF (linux/filter.h).
_SO_ATTACH_FILTER = 26
_SO_ATTACH_REUSEPORT_CBPF = 51
_SO_MEMINFO = 55
_SK_MEMINFO_DROPS = 8
_SKF_NET_OFF = -0x100000
(_LD_W_ABS, _LD_W_LEN, _LDX_B_MSH, _LD_H_IND, _JEQ_K, _RET_K) = (
    0x20, 0x80, 0xB1, 0x48, 0x15, 0x06)
_ACCEPT, _NOT_ALLOWED_SOCK, _BAD_SIZE_SOCK, _EMPTY_SOCK = 0, 1, 2, 3


def _assemble(code) -> bytes:
    return b"".join(struct.pack("HBBI", c, jt, jf, k & 0xFFFFFFFF) for c, jt, jf, k in code)


def allow_filter(allow: list[tuple[bytes, int | None]],
                 sizes: tuple[int, ...] = (POSE_SIZE, POSE_SIGNED_SIZE)) -> bytes:
    """The classic-BPF steering program (8-byte instructions) of the reuseport group:
    returns 3 for a zero-length datagram, 1 when the IPv4 source (and port if given)
    is not in ``allow`` (a non-empty list), 2 when the payload is none of ``sizes``
    bytes (a pose packet: 56, signed: 72), 0 otherwise (the accepting socket). In a
    reuseport program the packet's length is the UDP payload's, and ``SKF_NET_OFF``
    reaches the IPv4 header."""
    code = [(_LD_W_LEN, 0, 0, 0), (_JEQ_K, 0, 1, 0), (_RET_K, 0, 0, _EMPTY_SOCK)]
    if allow:
        blocks = []
        for addr, port in allow:
            ip = struct.unpack(">I", addr)[0]
            blk = [("ld_ip", 0), ("jeq_ip", ip)]
            if port is not None:
                blk += [("ldx_ihl", 0), ("ld_port", 0), ("jeq_port", port)]
            blocks.append(blk)
        base = len(code)
        total = sum(len(b) for b in blocks)
        refuse = base + total            # "ret 1"
        allowed = refuse + 1             # the size check after it
        pos = base
        for blk in blocks:
            nxt = pos + len(blk)
            for j, (op, k) in enumerate(blk):
                here = pos + j
                if op == "ld_ip":        # A = source address (IPv4 header, offset 12)
                    code.append((_LD_W_ABS, 0, 0, _SKF_NET_OFF + 12))
                elif op == "jeq_ip":
                    hit = here + 1 if len(blk) > 2 else allowed
                    code.append((_JEQ_K, hit - here - 1, nxt - here - 1, k))
                elif op == "ldx_ihl":    # X = IPv4 header length
                    code.append((_LDX_B_MSH, 0, 0, _SKF_NET_OFF))
                elif op == "ld_port":    # A = UDP source port
                    code.append((_LD_H_IND, 0, 0, _SKF_NET_OFF))
                else:
                    code.append((_JEQ_K, allowed - here - 1, nxt - here - 1, k))
            pos = nxt
        code.append((_RET_K, 0, 0, _NOT_ALLOWED_SOCK))
    code.append((_LD_W_LEN, 0, 0, 0))
    for i, size in enumerate(sizes):     # a hit jumps over the rest and "ret 2"
        code.append((_JEQ_K, len(sizes) - i, 0, size))
    code += [(_RET_K, 0, 0, _BAD_SIZE_SOCK), (_RET_K, 0, 0, _ACCEPT)]
    return _assemble(code)


# A socket filter: on a UDP socket its length includes the 8-byte UDP header.
_DROP_EMPTY = _assemble([(_LD_W_LEN, 0, 0, 0), (_JEQ_K, 0, 1, 8), (_RET_K, 0, 0, 0),
                         (_RET_K, 0, 0, 0xFFFFFFFF)])
_DROP_ALL = _assemble([(_RET_K, 0, 0, 0)])


def _attach(sock: socket.socket, option: int, prog: bytes) -> None:
    buf = ctypes.create_string_buffer(prog)
    fprog = struct.pack("HL", len(prog) // 8, ctypes.addressof(buf))
    sock.setsockopt(socket.SOL_SOCKET, option, fprog)


def _kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped on ``sock`` (a socket filter, a full buffer), or
    None where it does not say (SO_MEMINFO, Linux >= 4.12). Allocates: cold path."""
    try:
        info = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * 9)
    except OSError:
        return None
    return struct.unpack("9I", info)[_SK_MEMINFO_DROPS]


def pose_signing_key(cfg: PoseConfig) -> bytes | None:
    """The pose key (32 bytes, flightsw.wire.pose_key) of the key file ``cfg.key_file``
    names, or None without one. Read when a source is made (a run starts), never in a
    tick. Raises :class:`ConfigError`, one line naming the key, what was expected and
    what was found: an unreadable key file, one others may read, not 64 hex digits;
    ``require_signed`` without a key file, ``require_allow`` with an empty allow-list
    (the configuration's own checks, again for a section made in code)."""
    if cfg.require_signed and not cfg.key_file:
        raise ConfigError("pose.require_signed: expected false without pose.key_file (no "
                          "key to check a tag with), got true")
    if cfg.require_allow and not cfg.allow:
        raise ConfigError("pose.allow: expected at least one sender (pose.require_allow "
                          "is true), got []")
    if not cfg.key_file:
        return None
    try:
        return pose_key(read_key(cfg.key_file))
    except ValueError as exc:
        raise ConfigError(f"pose.key_file: {exc}") from None


class UdpPoseSource(PoseSourceBase):
    """The PoseSource of the platform (see flightsw.tick.ports).

    ``cfg``: the [pose] section. ``capture_time``: a callable giving now on the time
    base of the packets' capture times (the clock's ``capture_time``). ``limits``: what
    a plausible pose is (``cfg.pose_limits`` of the flight configuration; default:
    from ``cfg`` alone, the position not bounded). ``counters``: the record's "rx"
    group to count into, or None for a private array; :meth:`attach` re-points them.
    ``kernel_filter``: try the kernel's steering first (False: the fallback, tests).
    ``native_tags``: check tags through libcrypto where it loads (False: with
    :mod:`hmac`, which allocates; tests). The key file (``cfg.key_file``) is read here:
    :class:`ConfigError` if it cannot be used.

    :attr:`signing_backend` says how signed packets are checked: "libcrypto" (without
    allocation), "hashlib" (libcrypto not found: correct, allocating per signed
    packet) or "off" (no key: a signed packet is taken on its pose, its tag unchecked).
    """

    def __init__(self, cfg: PoseConfig, capture_time, counters=None,
                 kernel_filter: bool = True, limits: PoseLimits | None = None,
                 native_tags: bool = True):
        self.cfg = cfg
        key = pose_signing_key(cfg)      # before any socket: a bad key file opens nothing
        allow = [parse_allow(a) for a in cfg.allow]
        self._socks: list[socket.socket] = []
        self.steering = False
        self._empty_filtered = False
        self.sock = self._open(cfg, allow, kernel_filter)
        self.address = self.sock.getsockname()
        self._fd = self.sock.fileno()
        if self.steering:
            self._not_allowed = self._socks[_NOT_ALLOWED_SOCK]
            self._bad_size = self._socks[_BAD_SIZE_SOCK]
            self._nfd = self._not_allowed.fileno()
            self._bfd = self._bad_size.fileno()
        self._capture_time = capture_time
        self._raw = bytearray(_BUF)
        mv = memoryview(self._raw)
        self._mv = mv
        self._f64 = mv[16:POSE_SIZE].cast("d")   # time, x, y, theta, quality
        # recv_into takes its arguments as a tuple (METH_VARARGS): called as
        # fn(*args) with a tuple made once and a method bound once, CPython hands that
        # tuple over as it is; written out, every call would make one (off a free
        # list, unseen by tracemalloc, but made: flightsw.host.allocprobe)
        self._recv_args = (mv, _READ)
        self._recv = self.sock.recv_into
        if self.steering:
            self._recv_na = self._not_allowed.recv_into
            self._recv_bs = self._bad_size.recv_into
        # The tag of a signed packet is checked in this buffer, where it was read.
        self._tags = TagChecker(key, self._raw, native_tags) if key is not None else None
        self.signing_backend = "off" if self._tags is None else self._tags.backend
        self._require_signed = cfg.require_signed
        # The last verified counter, its high and low u32 halves (-1: none yet). Kept
        # across reset() and resyncs: a packet of an earlier run, replayed, stays refused.
        self._last_hi = -1.0
        self._last_lo = -1.0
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
        lim = limits if limits is not None else PoseLimits.of(cfg)
        self.limits = lim
        self._x_min = lim.x_min
        self._x_max = lim.x_max
        self._y_min = lim.y_min
        self._y_max = lim.y_max
        self._th_max = lim.theta_max
        self._t_max = lim.time_max
        self._step_min = lim.time_step_min
        self._step_max = lim.time_step_max
        self._gap_max = lim.sequence_gap_max
        self._speed = lim.speed_max
        self._rate = lim.rate_max
        self._hypot = math.hypot
        self._remainder = math.remainder
        self._isfinite = math.isfinite
        self._best = array.array("d", bytes(8 * 6))   # seq, time, x, y, theta, quality
        self.counters = counters if counters is not None else array.array(
            "d", bytes(8 * _N_RX))
        if len(self.counters) != _N_RX:
            raise ValueError(f"UdpPoseSource: counters: expected {_N_RX} values, "
                             f"got {len(self.counters)}")
        self.reset_stream()

    def _open(self, cfg: PoseConfig, allow, kernel_filter: bool) -> socket.socket:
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

        self.filtering = "none" if not allow else "python"
        if kernel_filter and hasattr(socket, "SO_REUSEPORT"):
            group = [udp(True) for _ in range(4)]
            try:
                group[0].bind((cfg.bind, cfg.port))
                port = group[0].getsockname()[1]
                for s in group[1:]:              # bound in order: indices 0..3
                    s.bind((cfg.bind, port))
                _attach(group[_EMPTY_SOCK], _SO_ATTACH_FILTER, _DROP_ALL)
                _attach(group[0], _SO_ATTACH_REUSEPORT_CBPF, allow_filter(allow))
                self._socks = group
                self.steering = True
                self._empty_filtered = True
                if allow:
                    self.filtering = "kernel"
                return group[0]
            except OSError:
                for s in group:
                    s.close()
        s = udp(False)
        s.bind((cfg.bind, cfg.port))
        try:
            _attach(s, _SO_ATTACH_FILTER, _DROP_EMPTY)
            self._empty_filtered = True
        except (OSError, AttributeError):
            pass
        self._socks = [s]
        return s

    def set_capture_clock(self, capture_time) -> None:
        """Judge capture times against ``capture_time()`` from now on (a lockstep clock
        made after the socket)."""
        self._capture_time = capture_time

    def attach(self, counters) -> None:
        """Count into ``counters`` (the record's "rx" group) from now on."""
        if len(counters) != _N_RX:
            raise ValueError(f"UdpPoseSource.attach: counters: expected {_N_RX} values, "
                             f"got {len(counters)}")
        i = 0
        while i < _N_RX:
            counters[i] = self.counters[i]
            i += 1
        self.counters = counters

    def reset_stream(self) -> None:
        """Forget the accepted stream: the next valid packet starts it."""
        self._last_seq = -1.0
        self._last_tc = 0.0
        self._last_x = 0.0
        self._last_y = 0.0
        self._last_th = 0.0
        self._cand_n = 0
        self._cand_seq = 0.0
        self._cand_tc = 0.0
        self._cand_x = 0.0
        self._cand_y = 0.0
        self._cand_th = 0.0
        self._silent = 0           # polls without a packet of the accepted stream
        self._resync = False

    def _continues(self, seq: float, tc: float, x: float, y: float, th: float,
                   seq0: float, tc0: float, x0: float, y0: float, th0: float) -> int:
        """-1 if (seq, tc, x, y, th) continues the packet (seq0, ...), else the counter
        of the reason it does not."""
        ds = seq - seq0
        if ds <= 0.0:
            return _OLD_SEQUENCE
        if ds > self._gap_max:
            return _SEQUENCE_JUMP
        dt = tc - tc0
        if not self._step_min <= dt <= self._step_max:
            return _TIME_STEP
        if (self._hypot(x - x0, y - y0) > self._speed * dt + JUMP_SLACK_M
                or abs(self._remainder(th - th0, _TWO_PI)) > self._rate * dt + JUMP_SLACK_RAD):
            return _JUMP
        return -1

    def reset(self) -> None:
        """A new run: forget the last sequence number, zero the counts."""
        self.reset_stream()
        c = self.counters
        i = 0
        while i < _N_RX:
            c[i] = 0.0
            i += 1

    def close(self) -> None:
        for s in self._socks:
            s.close()

    def kernel_drops(self) -> dict:
        """What the kernel dropped before this source could count it (cold path: the
        run's summary): ``empty`` zero-length datagrams, ``overflow`` datagrams for
        which a socket's buffer was full; None where the kernel does not say. Without
        the kernel's steering the two are one figure, ``empty_or_overflow``."""
        drops = [_kernel_drops(s) for s in self._socks]
        if self.steering:
            rest = drops[:_EMPTY_SOCK]
            return {"empty": drops[_EMPTY_SOCK],
                    "overflow": None if None in rest else sum(rest)}
        return {"empty_or_overflow": drops[0]}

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
        if n != POSE_SIZE and n != POSE_SIGNED_SIZE:
            c[_BAD_SIZE] = c[_BAD_SIZE] + 1.0
            return have
        m = self._magic
        if b[0] != m[0] or b[1] != m[1] or b[2] != m[2] or b[3] != m[3]:
            c[_BAD_MAGIC] = c[_BAD_MAGIC] + 1.0
            return have
        if b[4] != POSE_VERSION:
            c[_BAD_VERSION] = c[_BAD_VERSION] + 1.0
            return have
        # Authenticity before anything is read of the pose: a packet that fails here
        # has changed no state of the stream (continuity, resync candidate, best).
        if b[5] & POSE_FLAG_SIGNED:
            if n != POSE_SIGNED_SIZE:
                c[_BAD_SIZE] = c[_BAD_SIZE] + 1.0
                return have
            tags = self._tags
            if tags is not None:
                if not tags.check():
                    c[_BAD_TAG] = c[_BAD_TAG] + 1.0
                    return have
                # u64 little-endian as two u32 halves assembled in floats (no int
                # made; each half exact), compared high half first: exact over the
                # whole range (one float of 64 bits would round above 2**53 and refuse
                # a counter one above the last as a replay)
                hi = (b[60] + 256.0 * b[61] + 65536.0 * b[62] + 16777216.0 * b[63])
                lo = (b[56] + 256.0 * b[57] + 65536.0 * b[58] + 16777216.0 * b[59])
                if hi < self._last_hi or (hi == self._last_hi and lo <= self._last_lo):
                    c[_REPLAYED] = c[_REPLAYED] + 1.0
                    return have
                self._last_hi = hi
                self._last_lo = lo
        elif n != POSE_SIZE:
            c[_BAD_SIZE] = c[_BAD_SIZE] + 1.0
            return have
        elif self._require_signed:
            c[_UNSIGNED] = c[_UNSIGNED] + 1.0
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
        if not (self._x_min <= x <= self._x_max and self._y_min <= y <= self._y_max):
            c[_OFF_TABLE] = c[_OFF_TABLE] + 1.0
            return have
        if not -self._th_max <= th <= self._th_max:
            c[_THETA_RANGE] = c[_THETA_RANGE] + 1.0
            return have
        if not 0.0 <= tc <= self._t_max:
            c[_TIME_STEP] = c[_TIME_STEP] + 1.0
            return have
        if self._max_age > 0.0:
            age = self._capture_time() - tc
            if age > self._max_age or age < -self._max_age:
                c[_STALE] = c[_STALE] + 1.0
                return have
        # u32 little-endian, assembled in floats (exact below 2**53, no int made)
        seq = b[8] + 256.0 * b[9] + 65536.0 * b[10] + 16777216.0 * b[11]
        # Does it continue the accepted stream?
        if self._last_seq >= 0.0:
            reason = self._continues(seq, tc, x, y, th, self._last_seq, self._last_tc,
                                     self._last_x, self._last_y, self._last_th)
            if reason >= 0:
                # Not this stream: does it continue a stream of its own?
                if self._cand_n > 0 and self._continues(
                        seq, tc, x, y, th, self._cand_seq, self._cand_tc, self._cand_x,
                        self._cand_y, self._cand_th) < 0:
                    self._cand_n += 1
                else:
                    self._cand_n = 1
                self._cand_seq = seq
                self._cand_tc = tc
                self._cand_x = x
                self._cand_y = y
                self._cand_th = th
                if self._cand_n < RESYNC_AFTER or self._silent < RESYNC_SILENCE:
                    c[reason] = c[reason] + 1.0
                    return have
                # A consistent stream of its own, and ours silent: follow it.
                self._cand_n = 0
                c[_RESYNCED] = c[_RESYNCED] + 1.0
                self._resync = True
                self._last_seq = seq
                self._last_tc = tc
                self._last_x = x
                self._last_y = y
                self._last_th = th
                if have:
                    c[_SUPERSEDED] = c[_SUPERSEDED] + 1.0
                have = False                  # what this tick had was the old stream
            else:
                self._cand_n = 0              # ours is alive: no take-over
                self._silent = 0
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
        """Without the kernel's filters (not Linux), after a quiet spell: one guarded
        read, for a zero-length datagram that FIONREAD cannot see. The datagram read
        (of any size) is judged like any other. This path raises (and so allocates)
        when the socket is empty."""
        c = self.counters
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

    def _drain_rejects(self, recv, fd: int, counter: int) -> None:
        """Count what the kernel steered to a rejecting socket (at most a bounded
        number per call: a flood costs a bounded time per tick)."""
        c = self.counters
        k = 0
        while k < _MAX_PER_TICK and self._waiting(fd):
            recv(*self._recv_args)
            c[_DATAGRAMS] = c[_DATAGRAMS] + 1.0
            c[counter] = c[counter] + 1.0
            k += 1

    def poll(self, out) -> None:
        """Drain the socket; write the newest valid pose into ``out`` (the record's
        "pose" group) with ``out[0] = 1`` (2: the first of a new stream), or set
        ``out[0] = 0``."""
        c = self.counters
        b = self._mv
        have = False
        if self._silent < RESYNC_SILENCE:       # (counted up to where it matters only:
            self._silent += 1                   # no int above 256 is ever made)
        if self.steering:
            # The kernel's rejects wait in their own queues; count them every few
            # ticks (system calls saved on most ticks).
            self._reject_tick += 1
            if self._reject_tick >= _REJECT_EVERY:
                self._reject_tick = 0
                self._drain_rejects(self._recv_na, self._nfd, _NOT_ALLOWED)
                self._drain_rejects(self._recv_bs, self._bfd, _BAD_SIZE)
        j = 0
        seen = self.seen_waiting          # a lockstep clock has just seen one waiting
        self.seen_waiting = False
        while j < _MAX_PER_TICK and (seen or self._waiting(self._fd)):
            seen = False
            if self._check_sender:
                n, addr = self.sock.recvfrom_into(b, _READ)
            else:
                n = self._recv(*self._recv_args)
            j += 1
            c[_DATAGRAMS] = c[_DATAGRAMS] + 1.0
            if self._check_sender and not self._sender_allowed(addr):
                c[_NOT_ALLOWED] = c[_NOT_ALLOWED] + 1.0
                continue
            have = self._consider(n, have)
        if not self._empty_filtered:
            if j == 0:
                self._quiet += 1
                if self._quiet >= _FLUSH_AFTER:
                    self._quiet = 0
                    have = self._flush(have)
            else:
                self._quiet = 0
        self._deliver(have, out)

    def _deliver(self, have: bool, out) -> None:
        """The end of a poll: the best pose of it into ``out``, or nothing new."""
        c = self.counters
        if not have:
            out[POSE_FRESH] = 0.0
            return
        best = self._best
        self._last_seq = best[0]
        self._last_tc = best[1]
        self._last_x = best[2]
        self._last_y = best[3]
        self._last_th = best[4]
        c[_ACCEPTED] = c[_ACCEPTED] + 1.0
        if self._resync:
            self._resync = False
            out[POSE_FRESH] = 2.0
        else:
            out[POSE_FRESH] = 1.0
        out[POSE_SEQ] = best[0]
        out[POSE_TIME] = best[1]
        out[POSE_X] = best[2]
        out[POSE_Y] = best[3]
        out[POSE_THETA] = best[4]
        out[POSE_QUALITY] = best[5]
