"""Every byte layout that crosses a wire or a disk: one module, documented in
docs/interfaces.md, imported by flightsw, hil and ground alike.

Layouts:

- pose packet v1 (ground relay -> platform, UDP), 56 bytes, little-endian;
- PWM-board frames (platform -> valves): SPOT's Teensy framing (0xAA + 9 float32, no
  checksum) and the checked framing v1 (sync, version, count, sequence, CRC-16);
  the checked frame is also the UDP actuator datagram;
- live telemetry frame v1 (platform -> ground, UDP): msgpack;
- onboard log v1 (file): a header, then self-checking blocks of tick records.

Writers on the 500 Hz path fill preallocated buffers (``struct.pack_into``, byte by
byte where an int object would otherwise be made) and read through memoryview casts
(numpy scalars would allocate). Readers here (used off the hot path: by the HIL
shim, the ground and the tests) reject and count, never raise on bad bytes.

Integers larger than 256 are avoided on the hot path: CPython caches only the small
ones, every other int is an allocation. That is why sequence numbers are written and
compared byte by byte below, and CRC-16 is computed on two 8-bit halves.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import math
import struct
import sys
from dataclasses import dataclass

import numpy as np

__all__ = [
    "POSE_MAGIC", "POSE_VERSION", "POSE_SIZE", "POSE_DTYPE", "pack_pose", "unpack_pose",
    "PoseFields", "SPOT_SYNC", "SPOT_FRAME_SIZE", "pack_spot_frame", "SpotReader",
    "CHECKED_SYNC", "CHECKED_VERSION", "checked_frame_size", "pack_checked_frame",
    "CheckedReader", "decode_checked", "crc16", "Crc16", "FrameWriter", "ValveFrame",
    "LIVE_VERSION", "LIVE_FIELDS", "LIVE_MAX_VALVES", "F32_MAX", "LiveFrame", "decode_live",
    "LOG_MAGIC", "LOG_VERSION", "BLOCK_MAGIC", "BLOCK_HEADER", "END_MAGIC", "END_RECORD",
    "LOG_MAX_BLOCK_RECORDS", "RELEASE_ENV", "POSE_FLAG_TRACKED", "POSE_FLAG_SIGNED",
    "POSE_SIGNED_SIZE", "POSE_TAG_SIZE", "POSE_SIGNED_PART", "pose_key", "pose_tag",
    "sign_pose", "SPOT_MOCAP_PORT", "SPOT_MOCAP_VALUES", "SPOT_MOCAP_SIZE", "SPOT_MOCAP_REQUEST_MAX",
    "pack_spot_mocap", "unpack_spot_mocap",
    "RECORDING_MAGIC", "RECORDING_VERSION", "RECORDING_HEADER", "RECORDING_RECORD",
    "RECORDING_MAX_RAW", "RECORDING_MAX_HEADER", "RECORDING_MC_COUNT", "RECORDING_MC_BODY",
]

if sys.byteorder != "little":  # pragma: no cover - every Pi and PC we target is LE
    raise ImportError("flightsw.wire: the hot-path readers assume a little-endian host")

# ----------------------------------------------------------------------------------
# Pose packet v1 (56 bytes, little-endian)
#
#   off size type    field
#   0   4    u8[4]   magic b"FSWP"
#   4   1    u8      version (1)
#   5   1    u8      flags: bit 0 = tracked (the motion capture sees the body)
#   6   2    u16     body id
#   8   4    u32     sequence number, increasing per body
#   12  4    u32     reserved, 0
#   16  8    f64     capture time, s (the relay's clock: CLOCK_REALTIME, or simulated time)
#   24  8    f64     x, m, table frame
#   32  8    f64     y, m, table frame
#   40  8    f64     theta, rad
#   48  8    f64     quality, 0..1 (1: every marker seen)

POSE_MAGIC = b"FSWP"
POSE_VERSION = 1
POSE_SIZE = 56
POSE_FLAG_TRACKED = 0x01
_POSE = struct.Struct("<4sBBHII5d")
assert _POSE.size == POSE_SIZE

POSE_DTYPE = np.dtype([("magic", "S4"), ("version", "u1"), ("flags", "u1"), ("body", "<u2"),
                       ("seq", "<u4"), ("reserved", "<u4"), ("time", "<f8"), ("x", "<f8"),
                       ("y", "<f8"), ("theta", "<f8"), ("quality", "<f8")])
assert POSE_DTYPE.itemsize == POSE_SIZE


@dataclass(frozen=True)
class PoseFields:
    version: int
    flags: int
    body: int
    seq: int
    time: float
    x: float
    y: float
    theta: float
    quality: float


def pack_pose(body: int, seq: int, time: float, x: float, y: float, theta: float,
              quality: float = 1.0, tracked: bool = True, version: int = POSE_VERSION,
              out: bytearray | None = None) -> bytes | bytearray:
    """A pose packet (the relay and the simulator send these). With ``out`` (a
    bytearray of POSE_SIZE), fills it and returns it."""
    flags = POSE_FLAG_TRACKED if tracked else 0
    if out is None:
        return _POSE.pack(POSE_MAGIC, version, flags, body, seq & 0xFFFFFFFF, 0,
                          time, x, y, theta, quality)
    _POSE.pack_into(out, 0, POSE_MAGIC, version, flags, body, seq & 0xFFFFFFFF, 0,
                    time, x, y, theta, quality)
    return out


# ----------------------------------------------------------------------------------
# Signed pose packet (72 bytes): a pose packet v1 with flag bit 1 set, then
#
#   56  8    u64     counter: increasing with every packet of the key (the relay uses
#                    microseconds since the epoch, at least the last + 1, so that it
#                    keeps increasing across restarts, as MAVLink 2's signing timestamp)
#   64  8    u8[8]   tag: HMAC-SHA256(pose key, bytes 0..63), its first 8 bytes
#
# The pose key is derived from the platform's link key (the 32-byte key of the
# command link, ``ground keygen``): HMAC-SHA256(link key, POSE_KEY_LABEL). So one key
# file per platform serves both, and a pose key seen on the wire does not reveal the
# link key.

POSE_FLAG_SIGNED = 0x02
POSE_SIGNED_SIZE = 72
POSE_SIGNED_PART = 64          # the bytes the tag covers
POSE_TAG_SIZE = 8
POSE_KEY_LABEL = b"flightsw pose signing v1"
_COUNTER = struct.Struct("<Q")


def pose_key(link_key: bytes) -> bytes:
    """The 32-byte pose-signing key of a platform, from its 32-byte link key."""
    if len(link_key) != 32:
        raise ValueError(f"pose_key: expected a 32-byte link key, got {len(link_key)} bytes")
    return hmac.new(link_key, POSE_KEY_LABEL, hashlib.sha256).digest()


def pose_tag(key: bytes, signed_part) -> bytes:
    """The 8-byte tag of the first POSE_SIGNED_PART bytes of a signed packet."""
    return hmac.new(key, bytes(signed_part[:POSE_SIGNED_PART]), hashlib.sha256).digest()[
        :POSE_TAG_SIZE]


def sign_pose(packet, key: bytes, counter: int) -> bytes:
    """A signed pose packet (POSE_SIGNED_SIZE bytes) from a pose packet v1 (POSE_SIZE
    bytes; its signed flag is set here), the pose key and the counter (0 < counter
    < 2**64). Off the 500 Hz path of the platform: the relay and the simulator sign."""
    if len(packet) != POSE_SIZE:
        raise ValueError(f"sign_pose: expected a {POSE_SIZE}-byte pose packet, "
                         f"got {len(packet)} bytes")
    if not 0 < counter < 1 << 64:
        raise ValueError(f"sign_pose: counter: expected 1 .. 2**64 - 1, got {counter}")
    body = bytearray(packet)
    body[5] |= POSE_FLAG_SIGNED
    body += _COUNTER.pack(counter)
    return bytes(body) + pose_tag(key, body)


def unpack_pose(data: bytes) -> PoseFields | None:
    """Decode a pose packet, signed or not (the tag is not checked here), or None if
    its size or magic is wrong (off the hot path)."""
    if len(data) not in (POSE_SIZE, POSE_SIGNED_SIZE) or data[:4] != POSE_MAGIC:
        return None
    _, ver, flags, body, seq, _, t, x, y, th, q = _POSE.unpack_from(data)
    return PoseFields(ver, flags, body, seq, t, x, y, th, q)


# ----------------------------------------------------------------------------------
# CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor):
# binascii.crc_hqx(data, 0xFFFF) computes the same. The hot-path version works on
# two 8-bit halves from tables, so no int above 255 is ever made.


def _tables() -> tuple[list[int], list[int]]:
    hi, lo = [], []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
        hi.append(c >> 8)
        lo.append(c & 0xFF)
    return hi, lo


_CRC_HI, _CRC_LO = _tables()


def crc16(data) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (off the hot path)."""
    return binascii.crc_hqx(bytes(data), 0xFFFF)


class Crc16:
    """CRC-16/CCITT-FALSE computed into two bytes of a buffer, allocation-free."""

    def __init__(self):
        self._hi = _CRC_HI
        self._lo = _CRC_LO

    def into(self, buf, start: int, end: int, at: int) -> None:
        """Write the CRC of ``buf[start:end]`` little-endian at ``buf[at:at + 2]``."""
        hi = 0xFF
        lo = 0xFF
        th = self._hi
        tl = self._lo
        i = start
        while i < end:
            idx = hi ^ buf[i]
            hi = lo ^ th[idx]
            lo = tl[idx]
            i += 1
        buf[at] = lo
        buf[at + 1] = hi


# ----------------------------------------------------------------------------------
# PWM-board frames.
#
# SPOT (the public Carleton SPOT code, Teensy firmware), 37 bytes at 115200 baud:
#   off size type     field
#   0   1    u8       sync 0xAA
#   1   32   f32[8]   duty cycle of valves 1..8, percent, little-endian
#   33  4    f32      air bearing: >= 0.5 on
# No checksum and no length: a dropped byte shifts every later frame. The board turns
# every valve off when no frame arrives for 2 s.
#
# Checked framing v1, for new boards, the UDP actuator stream and the HIL:
#   off      size type     field
#   0        2    u8[2]    sync 0xA5 0x5A
#   2        1    u8       version (1)
#   3        1    u8       n, number of valve duties
#   4        2    u16      sequence number (wraps at 65536), little-endian
#   6        4n   f32[n]   duty cycles, percent
#   6+4n     4    f32      air bearing: >= 0.5 on
#   10+4n    2    u16      CRC-16/CCITT-FALSE of bytes 2 .. 10+4n-1, little-endian
# Size 12 + 4n (44 bytes for eight valves).

# ----------------------------------------------------------------------------------
# SPOT's motion-capture server (Carleton's SPOT lab; ground PC -> platform, UDP): the
# client sends any datagram (a request, at most SPOT_MOCAP_REQUEST_MAX bytes) to the
# server's port (2000), the server answers with 13 little-endian float64:
#
#   0 time (s), 1..3 red x, y (m), attitude (rad), 4..6 black x, y, attitude,
#   7..12 the arm's joint positions (rad)
#
# A body the server does not see is sent as it was last seen (SPOT has no flag): the
# relay takes a repeated time as "no new frame".

SPOT_MOCAP_PORT = 2000
SPOT_MOCAP_VALUES = 13
SPOT_MOCAP_SIZE = 8 * SPOT_MOCAP_VALUES
SPOT_MOCAP_REQUEST_MAX = 64
_SPOT_MOCAP = struct.Struct("<13d")


def pack_spot_mocap(values) -> bytes:
    """The server's answer from 13 floats (see above)."""
    if len(values) != SPOT_MOCAP_VALUES:
        raise ValueError(f"pack_spot_mocap: expected {SPOT_MOCAP_VALUES} values, "
                         f"got {len(values)}")
    return _SPOT_MOCAP.pack(*values)


def unpack_spot_mocap(data) -> tuple | None:
    """The 13 floats of an answer, or None if it is not SPOT_MOCAP_SIZE bytes."""
    if len(data) != SPOT_MOCAP_SIZE:
        return None
    return _SPOT_MOCAP.unpack(data)


SPOT_SYNC = 0xAA
SPOT_FRAME_SIZE = 37
_SPOT = struct.Struct("<B9f")
CHECKED_SYNC = b"\xa5\x5a"
CHECKED_VERSION = 1
_F32 = struct.Struct("<f")


def checked_frame_size(n: int) -> int:
    return 12 + 4 * n


def pack_spot_frame(duties, air_bearing: bool) -> bytes:
    """A SPOT Teensy frame for 8 duties (percent) and the air bearing (off the hot path)."""
    if len(duties) != 8:
        raise ValueError(f"pack_spot_frame: duties: expected 8 values, got {len(duties)}")
    return _SPOT.pack(SPOT_SYNC, *[float(d) for d in duties], 1.0 if air_bearing else 0.0)


def pack_checked_frame(duties, air_bearing: bool, seq: int) -> bytes:
    """A checked frame (off the hot path; the flight code uses :class:`FrameWriter`)."""
    n = len(duties)
    body = struct.pack(f"<BBH{n}ff", CHECKED_VERSION, n, seq & 0xFFFF,
                       *[float(d) for d in duties], 1.0 if air_bearing else 0.0)
    return CHECKED_SYNC + body + struct.pack("<H", crc16(body))


class FrameWriter:
    """Builds valve frames in one preallocated buffer, allocation-free.

    ``framing`` is "spot" (8 valves) or "checked". ``fill(duties, air)`` writes the
    frame for ``duties`` (n floats, percent) and the air bearing (bool) into
    :attr:`buffer` (a bytearray of :attr:`size` bytes) and advances the sequence.
    """

    def __init__(self, framing: str, n: int):
        if framing == "spot":
            if n != 8:
                raise ValueError(f"FrameWriter: n: expected 8 valves for the spot framing, got {n}")
            self.size = SPOT_FRAME_SIZE
            self.buffer = bytearray(self.size)
            self.buffer[0] = SPOT_SYNC
            self._first = 1
        elif framing == "checked":
            if not 1 <= n <= 255:
                raise ValueError(f"FrameWriter: n: expected 1..255 valves, got {n}")
            self.size = checked_frame_size(n)
            self.buffer = bytearray(self.size)
            self.buffer[0:2] = CHECKED_SYNC
            self.buffer[2] = CHECKED_VERSION
            self.buffer[3] = n
            self._first = 6
        else:
            raise ValueError(f"FrameWriter: framing: expected 'spot' or 'checked', got {framing!r}")
        self.framing = framing
        self.n = n
        self._checked = framing == "checked"
        self._pack = _F32.pack_into
        self._crc = Crc16()
        self._seq_lo = 0
        self._seq_hi = 0

    def fill(self, duties, air_bearing: bool) -> None:
        buf = self.buffer
        pack = self._pack
        off = self._first
        i = 0
        n = self.n
        while i < n:
            pack(buf, off, duties[i])
            off += 4
            i += 1
        pack(buf, off, 1.0 if air_bearing else 0.0)
        if self._checked:
            buf[4] = self._seq_lo
            buf[5] = self._seq_hi
            lo = self._seq_lo + 1
            if lo == 256:
                lo = 0
                self._seq_hi = (self._seq_hi + 1) & 0xFF
            self._seq_lo = lo
            self._crc.into(buf, 2, off + 4, off + 4)


@dataclass(frozen=True)
class ValveFrame:
    """A decoded valve frame."""

    duties: tuple[float, ...]
    air_bearing: bool
    seq: int | None      # None for the SPOT framing (it has none)


class _Reader:
    """Common part of the stream readers: bytes in, frames out, garbage counted."""

    def __init__(self):
        self._buf = bytearray()
        self.frames = 0
        self.bad_frames = 0       # candidate frames rejected (checksum, values)
        self.skipped_bytes = 0    # bytes dropped while looking for a frame start

    def feed(self, data: bytes) -> list[ValveFrame]:
        self._buf += data
        out = []
        while True:
            frame = self._next()
            if frame is None:
                break
            out.append(frame)
            self.frames += 1
        return out

    def _skip(self, n: int = 1) -> None:
        del self._buf[:n]
        self.skipped_bytes += n


class CheckedReader(_Reader):
    """Reads checked frames from a byte stream; resynchronises after lost or injected
    bytes: any candidate whose version, count or CRC is wrong costs one byte and the
    search goes on, so a good frame is found again at the latest one frame later."""

    def __init__(self, n: int):
        super().__init__()
        self.n = n
        self.size = checked_frame_size(n)

    def _next(self) -> ValveFrame | None:
        buf = self._buf
        while True:
            i = buf.find(CHECKED_SYNC)
            if i < 0:
                keep = 1 if buf[-1:] == CHECKED_SYNC[:1] else 0
                if len(buf) > keep:
                    self._skip(len(buf) - keep)
                return None
            if i:
                self._skip(i)
            if len(buf) < self.size:
                return None
            body = bytes(buf[2:self.size - 2])
            crc = buf[self.size - 2] | (buf[self.size - 1] << 8)
            if body[0] != CHECKED_VERSION or body[1] != self.n or crc16(body) != crc:
                self.bad_frames += 1
                self._skip(1)
                continue
            seq = body[2] | (body[3] << 8)
            vals = struct.unpack_from(f"<{self.n}ff", body, 4)
            del buf[:self.size]
            return ValveFrame(tuple(vals[:-1]), vals[-1] >= 0.5, seq)


def decode_checked(data: bytes, n: int) -> ValveFrame | None:
    """One checked frame that is a whole datagram (the UDP transport), or None if the
    datagram is not exactly a valid frame for ``n`` valves (off the hot path)."""
    size = checked_frame_size(n)
    if len(data) != size or data[:2] != CHECKED_SYNC or data[2] != CHECKED_VERSION \
            or data[3] != n:
        return None
    if binascii.crc_hqx(data[2:size - 2], 0xFFFF) != data[size - 2] | (data[size - 1] << 8):
        return None
    vals = struct.unpack_from(f"<{n}ff", data, 6)
    return ValveFrame(vals[:-1], vals[-1] >= 0.5, data[4] | (data[5] << 8))


class SpotReader(_Reader):
    """Reads SPOT frames from a byte stream. Without a checksum, a frame is accepted
    when it starts with 0xAA, its values are finite duties in [0, 100] and an air
    bearing of 0 or 1, and (if the bytes are there) the next frame starts with 0xAA;
    otherwise one byte is dropped and the search goes on."""

    def _next(self) -> ValveFrame | None:
        buf = self._buf
        n = SPOT_FRAME_SIZE
        while True:
            i = buf.find(bytes([SPOT_SYNC]))
            if i < 0:
                if buf:
                    self._skip(len(buf))
                return None
            if i:
                self._skip(i)
            if len(buf) < n:
                return None
            vals = _SPOT.unpack_from(buf, 0)[1:]
            ok = all(math.isfinite(v) and 0.0 <= v <= 100.0 for v in vals[:8]) and vals[8] in (0.0, 1.0)
            if ok and len(buf) > n and buf[n] != SPOT_SYNC:
                ok = False
            if not ok:
                self.bad_frames += 1
                self._skip(1)
                continue
            del buf[:n]
            return ValveFrame(tuple(vals[:8]), vals[8] >= 0.5, None)


# ----------------------------------------------------------------------------------
# Live telemetry frame v1 (platform -> ground, UDP, one datagram per frame): a
# msgpack map with five keys, in this order:
#
#   "v": 1                     schema version (positive fixint)
#   "q": u32                   frame sequence number, per run (msgpack uint 32, 0xce)
#   "r": u32                   the run's token, given by the ground when it starts the
#                              run (0 otherwise): frames of runs are told apart by it
#   "n": u8                    number of valves
#   "d": bin8                  (len(LIVE_FIELDS) + n) float32, little-endian:
#                              LIVE_FIELDS in order, then the n valve duties (%)
#
# The layout is fixed by (v, n), so the ground decodes every frame on its own. A
# frame is 117 + 4n bytes; at most 256 (so that the size a send returns is a cached
# small int): up to 34 valves (LIVE_MAX_VALVES).
#
# Every value in "d" is finite: float32 holds neither NaN nor what lies beyond its
# range, so the sender (flightsw.io.telemetry.LiveStream) sends NaN as 0.0 and anything
# beyond +-F32_MAX (3.4028234663852886e38, the largest float32), infinities included,
# as +-F32_MAX. A NaN in the estimate or a command is not hidden by this: it is a
# fault, and the frame's "faults" carries the NON_FINITE bit (flightsw.tick.safety.Fault).
#
# A receiver (decode_live) accepts a datagram only if it is a msgpack fixmap (0x85) of
# exactly the keys v, q, r, n, d (a duplicated or extra key is not a frame), v is 1,
# q and r are integers in [0, 2^32), n an integer in [0, LIVE_MAX_VALVES], d a bin of
# 4 * (len(LIVE_FIELDS) + n) bytes and every float32 in it finite; anything else is
# counted and dropped.

LIVE_VERSION = 1
LIVE_FIELDS = (
    "t",            # s, tick time since the run started
    "state",        # 0 idle, 1 armed, 2 running, 3 safe
    "faults",       # bit field, see flightsw.tick.safety.Fault
    "x", "y", "theta",            # estimate, m, rad
    "vx", "vy", "omega",          # m/s, rad/s
    "des_x", "des_y", "des_theta",
    "track_err",    # m, distance of the estimate from the circle
    "cmd_fx", "cmd_fy", "cmd_tau",
    "slips",        # count
    "late_us",      # wake-up lateness of this tick, us
    "compute_us",   # compute time of the previous tick, us
    "rx_accepted", "rx_rejected", "pose_missing",   # counts
    "sat_force",    # count
)
_LIVE_HEAD = 25     # bytes before the payload: map, "v", "q" (u32), "r" (u32), "n", "d" (bin 8)
_LIVE_SEQ = 7       # offset of the sequence number's first (most significant) byte
LIVE_MAX_VALVES = (256 - _LIVE_HEAD) // 4 - len(LIVE_FIELDS)     # 34: 256-byte frames
F32_MAX = 3.4028234663852886e38     # the largest finite float32, (2 - 2^-23) 2^127
_LIVE_KEYS = frozenset(("v", "q", "r", "n", "d"))


class LiveFrame:
    """One live frame in a preallocated buffer; ``values`` is a float32 memoryview of
    its payload (len(LIVE_FIELDS) + n values) that the caller fills; ``stamp()`` writes
    the next sequence number. Nothing here allocates per frame."""

    def __init__(self, n_valves: int, token: int = 0):
        count = len(LIVE_FIELDS) + n_valves
        payload = 4 * count
        if not 0 <= n_valves <= LIVE_MAX_VALVES:
            raise ValueError(f"LiveFrame: n_valves: expected 0 to {LIVE_MAX_VALVES}, "
                             f"got {n_valves}")
        if not 0 <= token < 2 ** 32:
            raise ValueError(f"LiveFrame: token: expected an integer in [0, 2^32), got {token!r}")
        head = bytearray()
        head += b"\x85"                       # fixmap, 5 entries
        head += b"\xa1v" + bytes([LIVE_VERSION])
        head += b"\xa1q" + b"\xce\x00\x00\x00\x00"
        head += b"\xa1r" + b"\xce" + struct.pack(">I", token)
        head += b"\xa1n" + bytes([n_valves])
        head += b"\xa1d" + b"\xc4" + bytes([payload])
        assert len(head) == _LIVE_HEAD
        self.buffer = bytearray(head) + bytearray(payload)
        self.size = len(self.buffer)
        self.n_valves = n_valves
        self.values = memoryview(self.buffer)[_LIVE_HEAD:].cast("f")
        self._seq = [0, 0, 0, 0]   # big-endian bytes of the sequence number
        assert self.buffer[_LIVE_SEQ - 1] == 0xCE

    def stamp(self) -> None:
        """Advance the sequence number (first frame: 1) and write it."""
        s = self._seq
        b = self.buffer
        i = 3
        while i >= 0:
            v = s[i] + 1
            if v < 256:
                s[i] = v
                break
            s[i] = 0
            i -= 1
        b[7] = s[0]
        b[8] = s[1]
        b[9] = s[2]
        b[10] = s[3]

    def reset(self) -> None:
        self._seq = [0, 0, 0, 0]


def decode_live(data: bytes) -> dict | None:
    """Decode a live frame into {"v", "q", "r", "n", field: value..., "valves": [...]}
    (values: finite floats, in LIVE_FIELDS' units; "valves": n duties, %), or None if
    it is not a valid v1 frame (see above). Never raises (off the hot path)."""
    import msgpack

    try:
        if bytes(data[:1]) != b"\x85":   # a fixmap of 5: no duplicate or extra key
            return None
        m = msgpack.unpackb(data, raw=False)
    except Exception:
        return None
    if type(m) is not dict or m.keys() != _LIVE_KEYS:
        return None
    v, n, q, r, d = m["v"], m["n"], m["q"], m["r"], m["d"]
    # type() and not isinstance(): True is an int to isinstance
    if type(v) is not int or type(n) is not int or type(q) is not int or type(r) is not int:
        return None
    if v != LIVE_VERSION or not 0 <= n <= LIVE_MAX_VALVES or not 0 <= q <= 0xFFFFFFFF \
            or not 0 <= r <= 0xFFFFFFFF:
        return None
    count = len(LIVE_FIELDS) + n
    if type(d) is not bytes or len(d) != 4 * count:
        return None
    vals = struct.unpack(f"<{count}f", d)
    if not all(map(math.isfinite, vals)):
        return None
    out = {"v": LIVE_VERSION, "q": q, "r": r, "n": n}
    out.update(zip(LIVE_FIELDS, vals))
    out["valves"] = list(vals[len(LIVE_FIELDS):])
    return out


# ----------------------------------------------------------------------------------
# Onboard log v1. A file is:
#
#   header:  8 bytes magic b"FSWLOG1\n", u32 LE header length H, H bytes of msgpack: a
#            map with string keys and JSON-like values (str, int, float, bool, nil,
#            arrays and string-keyed maps of those, nested at most 16 deep):
#              "v": 1                        int
#              "fields": [names]             distinct non-empty strings, at least one
#              "units": [units]              strings, one per field (optional)
#              "record_bytes": 8 * len(fields)   int
#              "n_nozzles": int              0 .. 255 (optional)
#              "block_records": int          1 .. LOG_MAX_BLOCK_RECORDS (optional)
#              "flightsw_version": str       the writer's flightsw.__version__
#              "release": str                the release id the platform daemon ran the
#                                            run from (RELEASE_ENV), "none" by hand
#              "run", "started_utc", "config" (TOML text), ...: anything JSON-like
#   blocks:  repeated:
#            off size type   field
#            0   4    u8[4]  magic b"BLK1"
#            4   4    u32    block number, from 0
#            8   4    u32    record count r, 1 .. block_records
#            12  4    u32    CRC-32 (zlib.crc32) of the payload
#            16  r*record_bytes  the payload: r records, float64 little-endian, the
#                        fields of the tick record in order
#   end:     written once, by LogWriter.close(), after the last block (END_RECORD, 28 B):
#            off size type   field
#            0   4    u8[4]  magic b"END1"
#            4   4    u32    blocks in the file (the number of the next block)
#            8   8    u64    records in the file (sum of the blocks' r)
#            16  8    u64    records the writer dropped (ring full, disk error)
#            24  4    u32    CRC-32 (zlib.crc32) of bytes 0 .. 23
#            and nothing after it.
#
# A reader takes blocks while they are whole, numbered in sequence and their CRC
# matches, and stops at the first one that is not: after a crash the file is readable
# up to its last whole block. The log is complete only if the end record follows the
# last block, its CRC and its counts match the blocks read, and it ends the file: a
# process killed (SIGKILL, power cut) before it closed the log leaves no end record. A
# log written before the end record existed reads the same, as incomplete (that is
# why the version stays 1: old readers stop at b"END1" as at any damaged tail).
# flightsw.io.telemetry.read_log is the reader.

LOG_MAGIC = b"FSWLOG1\n"
LOG_VERSION = 1
BLOCK_MAGIC = b"BLK1"
BLOCK_HEADER = struct.Struct("<4sIII")
END_MAGIC = b"END1"
END_RECORD = struct.Struct("<4sIQQI")
assert END_RECORD.size == 28
LOG_MAX_BLOCK_RECORDS = 65536
# How the platform daemon tells a run (``flightsw run``, its child) the release it
# runs from: the release id in this environment variable (flightsw.service.releases,
# Releases.env), written into the log header's "release".
RELEASE_ENV = "FLIGHTSW_RELEASE"


# ----------------------------------------------------------------------------------
# Relay recording v1 (file: ``relay.record``, written by ground.relay.record, read by
# ``relay.source = "replay"``, ground.relay.replay_source). Little-endian.
#
#   header:  off size type   field
#            0   8    u8[8]  magic b"FSWREC1\n"
#            8   4    u32    n: bytes of JSON that follow (at most RECORDING_MAX_HEADER)
#            12  n    utf-8  {"version": 1, "kind": "natnet"|"spot"|"motioncapture",
#                            "describe": the source's describe(), "started_at": unix s}
#   record:  0   4    u32    L: bytes of the raw frame (1 .. RECORDING_MAX_RAW)
#            4   8    f64    arrival, s (the relay's time.time() when the frame came)
#            12  L    u8[L]  the raw frame as the source had it (natnet: the datagram;
#                            spot: the 104-byte answer; motioncapture: RECORDING_MC_*)
#
# A file is a header, then records; a header may come again (the source opened again,
# its description changed): the records after it are decoded by it. Read as a u32, a
# header's first 4 bytes (b"FSWR", 1381454662) exceed RECORDING_MAX_RAW, so a reader
# tells a header from a record by its first 4 bytes. A reader stops at the first
# record that is neither (corrupt) or runs past the end of the file (truncated: a
# relay killed mid-write).
#
# motioncapture's raw frame (libmotioncapture hands over decoded bodies, no bytes):
#   u16 count, then per body: u8 name length k, k bytes utf-8 name, 7 f64 x, y, z
#   (source units, mocap frame), qx, qy, qz, qw.

RECORDING_MAGIC = b"FSWREC1\n"
RECORDING_VERSION = 1
RECORDING_HEADER = struct.Struct("<8sI")
RECORDING_RECORD = struct.Struct("<Id")
RECORDING_MAX_RAW = 65536
RECORDING_MAX_HEADER = 1 << 20
RECORDING_MC_COUNT = struct.Struct("<H")
RECORDING_MC_BODY = struct.Struct("<7d")
assert RECORDING_HEADER.size == 12 and RECORDING_RECORD.size == 12
