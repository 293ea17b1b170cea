"""Byte layouts of flightsw.wire, independent of any port: pose packet, CRC-16, SPOT
Teensy frame, checked frame, the stream readers and the live telemetry frame.

Every expected byte string is built here by hand with ``struct`` (and ``binascii`` for
the CRC) from the layouts written down in flightsw/wire.py, never with the code under
test.
"""

from __future__ import annotations

import binascii
import math
import random
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from flightsw import wire
from flightsw.wire import (LIVE_FIELDS, POSE_DTYPE, POSE_SIZE, CheckedReader, Crc16,
                           FrameWriter, LiveFrame, SpotReader, ValveFrame, decode_live,
                           pack_checked_frame, pack_pose, pack_spot_frame, unpack_pose)


def f32(x: float) -> float:
    """``x`` rounded to float32, as a frame carries it."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def crc_ccitt_false(data: bytes) -> int:
    return binascii.crc_hqx(bytes(data), 0xFFFF)


def checked_by_hand(duties, air: bool, seq: int) -> bytes:
    """Checked frame v1: a5 5a, version 1, n, seq u16 LE, n f32, air f32, CRC u16 LE of
    bytes 2 .. end-2."""
    n = len(duties)
    head = b"\xa5\x5a" + struct.pack("<BBH", 1, n, seq % 65536)
    payload = struct.pack(f"<{n}f", *duties) + struct.pack("<f", 1.0 if air else 0.0)
    frame = head + payload
    return frame + struct.pack("<H", crc_ccitt_false(frame[2:]))


def spot_by_hand(duties, air: bool) -> bytes:
    return b"\xaa" + struct.pack("<9f", *duties, 1.0 if air else 0.0)


# ----------------------------------------------------------------------------------
# Pose packet v1


POSE_CASES = [
    # body, seq, time, x, y, theta, quality, tracked
    (1, 0, 0.0, 0.0, 0.0, 0.0, 1.0, True),
    (7, 123456, 1712345678.123456, 1.752, -1.206, math.pi, 0.75, False),
    (65535, 0xFFFFFFFF, -3.5, 1e300, -1e-300, -2.0, 0.0, True),
]


@pytest.mark.parametrize("case", POSE_CASES)
def test_pose_bytes_written_out_by_hand(case):
    body, seq, t, x, y, th, q, tracked = case
    expected = struct.pack("<4sBBHII5d", b"FSWP", 1, 1 if tracked else 0, body, seq, 0,
                           t, x, y, th, q)
    assert len(expected) == 56 == POSE_SIZE
    got = pack_pose(body, seq, t, x, y, th, quality=q, tracked=tracked)
    assert bytes(got) == expected
    out = bytearray(POSE_SIZE)
    assert pack_pose(body, seq, t, x, y, th, quality=q, tracked=tracked, out=out) is out
    assert bytes(out) == expected
    # field by field, at the documented offsets
    assert expected[0:4] == b"FSWP" and expected[4] == 1
    assert expected[5] == (1 if tracked else 0)
    assert expected[6:8] == body.to_bytes(2, "little")
    assert expected[8:12] == seq.to_bytes(4, "little")
    assert expected[12:16] == b"\x00" * 4
    assert struct.unpack_from("<5d", expected, 16) == (t, x, y, th, q)


@pytest.mark.parametrize("case", POSE_CASES)
def test_pose_round_trip_and_numpy_dtype(case):
    body, seq, t, x, y, th, q, tracked = case
    data = bytes(pack_pose(body, seq, t, x, y, th, quality=q, tracked=tracked))
    p = unpack_pose(data)
    assert p == wire.PoseFields(1, 1 if tracked else 0, body, seq, t, x, y, th, q)
    rec = np.frombuffer(data, dtype=POSE_DTYPE)
    assert rec.shape == (1,) and POSE_DTYPE.itemsize == POSE_SIZE
    r = rec[0]
    assert (r["magic"], int(r["version"]), int(r["flags"]), int(r["body"]), int(r["seq"]),
            int(r["reserved"])) == (b"FSWP", 1, 1 if tracked else 0, body, seq, 0)
    assert [float(r[k]) for k in ("time", "x", "y", "theta", "quality")] == [t, x, y, th, q]
    # several packets end to end
    many = np.frombuffer(data * 3, dtype=POSE_DTYPE)
    assert len(many) == 3 and int(many["seq"][2]) == seq


def test_pose_sequence_is_written_modulo_2_32():
    data = pack_pose(1, 2**32 + 5, 0.0, 0.0, 0.0, 0.0)
    assert data[8:12] == (5).to_bytes(4, "little")


@given(body=st.integers(0, 65535), seq=st.integers(0, 2**32 - 1),
       vals=st.lists(st.floats(allow_nan=False), min_size=5, max_size=5),
       tracked=st.booleans())
def test_pose_round_trip_hypothesis(body, seq, vals, tracked):
    data = pack_pose(body, seq, *vals[:4], quality=vals[4], tracked=tracked)
    assert data == struct.pack("<4sBBHII5d", b"FSWP", 1, int(tracked), body, seq, 0, *vals)
    assert unpack_pose(data) == wire.PoseFields(1, int(tracked), body, seq, *vals)


def test_unpack_pose_rejects_wrong_size_or_magic():
    good = bytes(pack_pose(1, 1, 0.0, 1.0, 2.0, 3.0))
    assert unpack_pose(good) is not None
    assert unpack_pose(good[:-1]) is None
    assert unpack_pose(good + b"\x00") is None
    assert unpack_pose(b"") is None
    assert unpack_pose(b"FSWP") is None
    assert unpack_pose(b"FSWQ" + good[4:]) is None
    assert unpack_pose(b"fswp" + good[4:]) is None
    assert unpack_pose(b"\x00" * POSE_SIZE) is None


@given(st.binary(max_size=120))
def test_unpack_pose_never_raises(data):
    p = unpack_pose(data)
    assert p is None or (len(data) == POSE_SIZE and data[:4] == b"FSWP")


# ----------------------------------------------------------------------------------
# CRC-16/CCITT-FALSE


def test_crc_check_value():
    assert binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1
    assert wire.crc16(b"123456789") == 0x29B1
    buf = bytearray(b"123456789\x00\x00")
    Crc16().into(buf, 0, 9, 9)
    assert buf[9:] == b"\xb1\x29"        # little-endian
    assert buf[:9] == b"123456789"


def test_crc_of_nothing_is_the_initial_value():
    buf = bytearray(2)
    Crc16().into(buf, 0, 0, 0)
    assert buf == b"\xff\xff"


@given(data=st.binary(max_size=600), pre=st.binary(max_size=5), post=st.binary(max_size=5))
def test_crc_equals_crc_hqx(data, pre, post):
    expected = binascii.crc_hqx(data, 0xFFFF)
    assert wire.crc16(data) == expected
    buf = bytearray(pre + data + post + b"\x00\x00")
    crc = Crc16()
    crc.into(buf, len(pre), len(pre) + len(data), len(buf) - 2)
    assert buf[-2:] == struct.pack("<H", expected)
    assert buf[:-2] == pre + data + post          # nothing else touched
    crc.into(buf, len(pre), len(pre) + len(data), len(buf) - 2)   # reusable
    assert buf[-2:] == struct.pack("<H", expected)


# ----------------------------------------------------------------------------------
# SPOT Teensy frame


SPOT_DUTIES = [
    [0.0] * 8,
    [100.0] * 8,
    [0.0, 12.5, 50.0, 100.0, 33.3, 66.7, 1e-3, 99.999],
]


@pytest.mark.parametrize("duties", SPOT_DUTIES)
@pytest.mark.parametrize("air", [True, False])
def test_spot_frame_bytes(duties, air):
    expected = spot_by_hand(duties, air)
    assert len(expected) == 37 == wire.SPOT_FRAME_SIZE
    assert expected[0] == 0xAA
    assert struct.unpack_from("<f", expected, 33)[0] == (1.0 if air else 0.0)
    assert pack_spot_frame(duties, air) == expected
    w = FrameWriter("spot", 8)
    assert w.size == 37 and len(w.buffer) == 37
    w.fill(duties, air)
    assert bytes(w.buffer) == expected
    w.fill(duties, air)                     # no sequence: the same bytes again
    assert bytes(w.buffer) == expected


def test_spot_frame_writer_is_reused_and_takes_a_command_list():
    w = FrameWriter("spot", 8)
    buf = w.buffer
    for k in range(5):
        duties = [float(k * 10 + i) for i in range(8)]
        command = duties + [1.0 if k % 2 else 0.0]   # the n + 1 command of the pipeline
        w.fill(command, bool(k % 2))
        assert w.buffer is buf
        assert bytes(buf) == spot_by_hand(duties, bool(k % 2))


@pytest.mark.parametrize("n", [0, 1, 6, 7, 9, 16])
def test_spot_framing_needs_eight_valves(n):
    with pytest.raises(ValueError, match=rf"\bn\b.*\b8\b.*got {n}\b"):
        FrameWriter("spot", n)


def test_pack_spot_frame_needs_eight_duties():
    with pytest.raises(ValueError, match="got 6"):
        pack_spot_frame([0.0] * 6, False)


def test_unknown_framing_rejected():
    with pytest.raises(ValueError, match="framing"):
        FrameWriter("cobs", 8)


# ----------------------------------------------------------------------------------
# Checked frame v1


@pytest.mark.parametrize("n", [1, 2, 8, 255])
def test_checked_frame_layout(n):
    duties = [(i * 7.25) % 100.0 for i in range(n)]
    frame = checked_by_hand(duties, True, 0x1234)
    assert len(frame) == 12 + 4 * n == wire.checked_frame_size(n)
    assert frame[0:2] == b"\xa5\x5a" and frame[2] == 1 and frame[3] == n
    assert frame[4:6] == b"\x34\x12"
    assert struct.unpack_from("<f", frame, 6 + 4 * n)[0] == 1.0
    assert frame[-2:] == struct.pack("<H", binascii.crc_hqx(frame[2:-2], 0xFFFF))
    assert pack_checked_frame(duties, True, 0x1234) == frame
    assert pack_checked_frame(duties, True, 0x1234 + 65536) == frame
    w = FrameWriter("checked", n)
    assert w.size == len(frame)
    w.fill(duties, False)
    assert bytes(w.buffer) == checked_by_hand(duties, False, 0)


def test_checked_frame_eight_valves_is_44_bytes():
    assert wire.checked_frame_size(8) == 44
    assert len(pack_checked_frame([0.0] * 8, False, 0)) == 44
    assert FrameWriter("checked", 8).size == 44


def test_checked_writer_sequence_wraps_at_65536():
    """n = 1: fill 65538 times; every frame equals the hand-built one and
    pack_checked_frame, seq 0, 1, ..., 65535, 0, 1."""
    w = FrameWriter("checked", 1)
    buf = w.buffer
    values = [0.0, 12.5, 50.0, 100.0, 3.75]
    pack = struct.pack
    crc = binascii.crc_hqx
    seen = []
    for k in range(65538):
        d = values[k % 5]
        air = k % 3 == 0
        w.fill((d,), air)
        body = pack("<BBHff", 1, 1, k & 0xFFFF, d, 1.0 if air else 0.0)
        expected = b"\xa5\x5a" + body + pack("<H", crc(body, 0xFFFF))
        if buf != expected:
            pytest.fail(f"fill #{k}: {bytes(buf).hex()} != {expected.hex()}")
        if k in (0, 1, 2, 255, 256, 257, 65535, 65536, 65537):
            seen.append(buf[4] | buf[5] << 8)
            assert bytes(buf) == pack_checked_frame((d,), air, k)
    assert seen == [0, 1, 2, 255, 256, 257, 65535, 0, 1]


def test_checked_writer_eight_valves_consecutive():
    w = FrameWriter("checked", 8)
    rng = random.Random(8)
    for seq in range(600):
        duties = [f32(rng.uniform(0.0, 100.0)) for _ in range(8)]
        air = rng.random() < 0.5
        w.fill(duties + [1.0 if air else 0.0], air)
        assert bytes(w.buffer) == checked_by_hand(duties, air, seq)
        assert bytes(w.buffer) == pack_checked_frame(duties, air, seq)


@pytest.mark.parametrize("n", [0, 256, -1])
def test_checked_writer_valve_count_bounds(n):
    with pytest.raises(ValueError, match=rf"\bn\b.*got {n}\b"):
        FrameWriter("checked", n)


# ----------------------------------------------------------------------------------
# CheckedReader


def make_checked_stream(count: int, seed: int, n: int = 8, seq0: int = 0):
    rng = random.Random(seed)
    levels = [0.0, 12.5, 50.0, 100.0, 25.0, 87.5]
    frames, expected = [], []
    for k in range(count):
        duties = [rng.choice(levels) if rng.random() < 0.7 else f32(rng.uniform(0, 100))
                  for _ in range(n)]
        air = rng.random() < 0.8
        seq = (seq0 + k) & 0xFFFF
        frames.append(checked_by_hand(duties, air, seq))
        expected.append(ValveFrame(tuple(duties), air, seq))
    return frames, expected


def test_checked_reader_decodes_good_frames():
    frames, expected = make_checked_stream(40, seed=1, seq0=65530)   # across the wrap
    r = CheckedReader(8)
    out = r.feed(b"".join(frames))
    assert out == expected
    assert [f.seq for f in out[:8]] == [65530, 65531, 65532, 65533, 65534, 65535, 0, 1]
    assert (r.frames, r.bad_frames, r.skipped_bytes) == (40, 0, 0)


def test_checked_reader_byte_at_a_time_equals_whole():
    frames, expected = make_checked_stream(25, seed=2)
    data = b"".join(frames)
    r = CheckedReader(8)
    out = []
    for b in data:
        out += r.feed(bytes([b]))
    assert out == expected
    assert r.feed(b"") == []


def test_checked_reader_other_valve_count():
    frames, expected = make_checked_stream(5, seed=3, n=3)
    assert CheckedReader(3).feed(b"".join(frames)) == expected
    r8 = CheckedReader(8)
    assert r8.feed(b"".join(frames)) == []      # n = 3 frames are not n = 8 frames


@pytest.mark.parametrize("position", range(44))
def test_checked_reader_resynchronises_after_a_lost_byte(position):
    """A byte lost at any offset of frame k: frame k is lost, every other frame is
    decoded (the documented bound is 'found again at the latest one frame later';
    the brief's is at most 2 frames lost, every frame from k + 2 decoded). The
    damaged frame's 43 remaining bytes are exactly what is skipped."""
    frames, expected = make_checked_stream(60, seed=100 + position)
    k = 30
    data = b"".join(frames)
    off = k * 44 + position
    damaged = data[:off] + data[off + 1:]
    r = CheckedReader(8)
    out = r.feed(damaged)
    assert all(f in expected for f in out)                       # nothing invented
    assert out[:k] == expected[:k]
    assert out[-(60 - k - 2):] == expected[k + 2:]              # everything after k+1
    assert len(expected) - len(out) <= 2
    # what this reader actually achieves: only the damaged frame is lost
    assert out == expected[:k] + expected[k + 1:]
    assert r.skipped_bytes == 43
    assert r.skipped_bytes > 0 and r.bad_frames == (0 if position < 2 else 1)
    # one byte at a time: the same
    r2 = CheckedReader(8)
    out2 = []
    for b in damaged:
        out2 += r2.feed(bytes([b]))
    assert out2 == out


def test_checked_reader_several_lost_bytes_in_a_long_stream():
    frames, expected = make_checked_stream(300, seed=5)
    data = bytearray(b"".join(frames))
    rng = random.Random(6)
    damaged_frames = sorted(rng.sample(range(5, 295, 3), 40))   # never adjacent
    for k in sorted(damaged_frames, reverse=True):
        del data[k * 44 + rng.randrange(44)]
    r = CheckedReader(8)
    out = r.feed(bytes(data))
    assert out == [e for i, e in enumerate(expected) if i not in damaged_frames]
    assert r.skipped_bytes == 43 * len(damaged_frames)


def test_checked_reader_skips_injected_garbage():
    frames, expected = make_checked_stream(30, seed=7)
    rng = random.Random(8)
    stream = bytearray()
    garbage_total = 0
    kinds = []
    for i, f in enumerate(frames):
        kind = i % 6
        if kind == 0:
            g = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
        elif kind == 1:
            g = b"\xa5\x5a"                                      # a bare sync
        elif kind == 2:
            g = frames[(i + 3) % 30][:rng.randrange(1, 44)]       # a partial frame
        elif kind == 3:
            g = b"\xa5\x5a\x01\x08" + bytes(rng.randrange(256) for _ in range(50))
        elif kind == 4:
            bad = bytearray(frames[(i + 1) % 30])                 # a corrupted frame
            bad[rng.randrange(2, 44)] ^= 1 << rng.randrange(8)
            g = bytes(bad)
        else:
            g = b"\xa5" * 3 + b"\x5a\xa5"
        kinds.append(kind)
        stream += g
        garbage_total += len(g)
        stream += f
    r = CheckedReader(8)
    out = r.feed(bytes(stream))
    assert out == expected
    assert r.skipped_bytes == garbage_total
    assert r.bad_frames > 0
    r2 = CheckedReader(8)
    out2 = []
    for b in stream:
        out2 += r2.feed(bytes([b]))
    assert out2 == expected and r2.skipped_bytes == garbage_total


def test_checked_reader_never_keeps_more_than_a_frame_of_garbage():
    r = CheckedReader(8)
    assert r.feed(bytes(range(256)) * 4) == []
    assert len(r._buf) <= 44
    assert r.skipped_bytes >= 1024 - 44


def _false_candidate(stream: bytes, good_starts: set, n: int) -> bool:
    """True if a window of ``stream`` that is not a good frame would pass the checks."""
    size = 12 + 4 * n
    i = stream.find(b"\xa5\x5a")
    while 0 <= i <= len(stream) - size:
        if i not in good_starts and stream[i + 2] == 1 and stream[i + 3] == n:
            w = stream[i:i + size]
            if crc_ccitt_false(w[2:-2]) == int.from_bytes(w[-2:], "little"):
                return True
        i = stream.find(b"\xa5\x5a", i + 1)
    return False


garbage_piece = st.one_of(
    st.binary(min_size=1, max_size=60),
    st.just(b"\xa5\x5a"),
    st.just(b"\xa5"),
    st.just(b"\x5a"),
    st.builds(lambda tail: b"\xa5\x5a\x01\x08" + tail, st.binary(max_size=50)),
    st.tuples(st.integers(0, 10**6), st.integers(1, 43)).map(
        lambda t: checked_by_hand([t[0] % 101] * 8, bool(t[0] & 1), t[0])[:t[1]]),
    st.tuples(st.integers(0, 10**6), st.integers(2, 43), st.integers(0, 7)).map(
        lambda t: bytes(b ^ (1 << t[2]) if j == t[1] else b
                        for j, b in enumerate(checked_by_hand([1.0] * 8, True, t[0])))),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pieces=st.lists(st.tuples(st.lists(garbage_piece, max_size=3),
                                 st.lists(st.floats(0, 100, width=32), min_size=8,
                                          max_size=8),
                                 st.booleans()),
                       max_size=12),
       trailing=st.lists(garbage_piece, max_size=2),
       cuts=st.lists(st.integers(0, 2000), max_size=8))
def test_checked_reader_garbage_interleaved_hypothesis(pieces, trailing, cuts):
    stream = bytearray()
    expected = []
    starts = set()
    garbage_between = 0
    for seq, (garbage, duties, air) in enumerate(pieces):
        for g in garbage:
            stream += g
            garbage_between += len(g)
        starts.add(len(stream))
        stream += checked_by_hand(duties, air, seq)
        expected.append(ValveFrame(tuple(duties), air, seq))
    for g in trailing:
        stream += g
    stream = bytes(stream)
    # frames are emitted only when their CRC matches: exclude the (1 in 65536) chance
    # that garbage, alone or with the start of a good frame, makes a valid frame
    assume(not _false_candidate(stream, starts, 8))
    r = CheckedReader(8)
    out = []
    last = 0
    for c in sorted(set(min(c, len(stream)) for c in cuts)) + [len(stream)]:
        out += r.feed(stream[last:c])
        last = c
    assert out == expected
    assert garbage_between <= r.skipped_bytes <= len(stream) - 44 * len(expected)
    assert r.frames == len(expected)
    for f in out:   # every frame emitted is, byte for byte, a CRC-valid frame of the stream
        assert pack_checked_frame(f.duties, f.air_bearing, f.seq) in stream


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_checked_reader_never_raises_on_noise(data):
    r = CheckedReader(8)
    out = r.feed(data)
    for f in out:
        assert pack_checked_frame(f.duties, f.air_bearing, f.seq) in data


# ----------------------------------------------------------------------------------
# SpotReader


REALISTIC = [0.0, 12.5, 50.0, 100.0]


def make_spot_stream(count: int, seed: int, levels=REALISTIC):
    rng = random.Random(seed)
    frames, expected = [], []
    for _ in range(count):
        duties = [rng.choice(levels) for _ in range(8)]
        air = rng.random() < 0.8
        frames.append(spot_by_hand(duties, air))
        expected.append(ValveFrame(tuple(duties), air, None))
    return frames, expected


def test_spot_reader_decodes_frames():
    frames, expected = make_spot_stream(40, seed=1)
    r = SpotReader()
    assert r.feed(b"".join(frames)) == expected
    assert (r.frames, r.bad_frames, r.skipped_bytes) == (40, 0, 0)
    r2 = SpotReader()
    out = []
    for b in b"".join(frames):
        out += r2.feed(bytes([b]))
    assert out == expected


def test_spot_reader_rejects_implausible_values():
    good = spot_by_hand([10.0] * 8, True)
    for bad in (spot_by_hand([10.0] * 7 + [100.5], True),
                spot_by_hand([-1.0] + [10.0] * 7, True),
                spot_by_hand([float("nan")] + [10.0] * 7, True),
                spot_by_hand([float("inf")] + [10.0] * 7, True),
                b"\xaa" + struct.pack("<9f", *([10.0] * 8), 0.5)):
        r = SpotReader()
        assert r.feed(bad + good) == [ValveFrame((10.0,) * 8, True, None)]
        assert r.bad_frames >= 1 and r.skipped_bytes == 37


@pytest.mark.parametrize("seed", range(6))
def test_spot_reader_lost_byte_loss_bound(seed):
    """Every offset of a lost byte, streams of realistic duties (0, 12.5, 50, 100).

    Observed, and asserted: at most 2 frames are lost, never an invented frame, and
    every frame after the damaged one is decoded. Why 2: a byte lost inside frame k
    shifts its last float, whose top byte becomes the next frame's 0xAA, a negative
    number, so frame k is always rejected; the next 0xAA in such a stream is frame
    k+1's sync (0, 12.5, 50, 100, 1.0 contain no 0xAA byte), so the reader is back in
    step at once. The second loss happens only when the lost byte is frame k's own
    0xAA: frame k-1 is then followed by a non-0xAA byte and the look-ahead check
    rejects it too (when the stream is fed whole; fed byte by byte, frame k-1 is
    accepted before the look-ahead byte arrives)."""
    frames, expected = make_spot_stream(30, seed=seed)
    k = 15
    data = b"".join(frames)
    worst = 0
    for position in range(37):
        off = k * 37 + position
        damaged = data[:off] + data[off + 1:]
        r = SpotReader()
        out = r.feed(damaged)
        lost = len(expected) - len(out)
        worst = max(worst, lost)
        assert all(f in expected for f in out)
        assert out[-(30 - k - 1):] == expected[k + 1:]
        assert r.skipped_bytes > 0 and r.bad_frames > 0
        if position == 0:
            assert out == expected[:k - 1] + expected[k + 1:]
        else:
            assert out == expected[:k] + expected[k + 1:]
        r2 = SpotReader()
        out2 = []
        for b in damaged:
            out2 += r2.feed(bytes([b]))
        assert out2 == expected[:k] + expected[k + 1:]
    assert worst == 2


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_spot_reader_never_raises_and_only_emits_plausible_frames(data):
    r = SpotReader()
    for f in r.feed(data):
        assert all(math.isfinite(d) and 0.0 <= d <= 100.0 for d in f.duties)
        assert f.seq is None
        assert spot_by_hand(f.duties, f.air_bearing) in data


# ----------------------------------------------------------------------------------
# Live telemetry frame v1


def test_live_frame_layout_and_sequence_carries():
    frame = LiveFrame(8, token=0xDEADBEEF)
    count = len(LIVE_FIELDS) + 8
    assert frame.size == len(frame.buffer) == 25 + 4 * count < 256
    assert len(frame.values) == count
    values = [float(i) * 1.25 - 3.0 for i in range(count)]
    for i, v in enumerate(values):
        frame.values[i] = v
    checkpoints = {1, 2, 3, 254, 255, 256, 257, 65535, 65536, 65537}
    for q in range(1, 65538):
        frame.stamp()
        if frame.buffer[7:11] != q.to_bytes(4, "big"):
            pytest.fail(f"stamp #{q}: {bytes(frame.buffer[7:11]).hex()}")
        if q in checkpoints:
            data = bytes(frame.buffer)
            m = msgpack.unpackb(data, raw=False)
            assert list(m) == ["v", "q", "r", "n", "d"]
            assert m["v"] == 1 and m["q"] == q and m["n"] == 8 and m["r"] == 0xDEADBEEF
            assert isinstance(m["d"], bytes) and len(m["d"]) == 4 * count
            assert list(struct.unpack(f"<{count}f", m["d"])) == [f32(v) for v in values]
            d = decode_live(data)
            assert d["v"] == 1 and d["q"] == q and d["n"] == 8 and d["r"] == 0xDEADBEEF
            for name, v in zip(LIVE_FIELDS, values):
                assert d[name] == f32(v)
            assert d["valves"] == [f32(v) for v in values[len(LIVE_FIELDS):]]


def test_live_frame_bytes_written_out_by_hand():
    frame = LiveFrame(8)
    count = len(LIVE_FIELDS) + 8
    for i in range(count):
        frame.values[i] = i
    frame.stamp()
    frame.stamp()
    expected = (b"\x85" + b"\xa1v\x01" + b"\xa1q\xce" + (2).to_bytes(4, "big")
                + b"\xa1r\xce" + (0).to_bytes(4, "big")
                + b"\xa1n\x08" + b"\xa1d\xc4" + bytes([4 * count])
                + struct.pack(f"<{count}f", *range(count)))
    assert bytes(frame.buffer) == expected
    frame.reset()
    frame.stamp()
    assert msgpack.unpackb(bytes(frame.buffer))["q"] == 1


def test_live_frame_upper_carries():
    """The carry into the top bytes (2^24) and the u32 wrap, from a preset counter
    (stamping 16 million times would take too long)."""
    frame = LiveFrame(8)
    frame._seq = [0x00, 0xFF, 0xFF, 0xFF]
    frame.stamp()
    assert msgpack.unpackb(bytes(frame.buffer))["q"] == 2**24
    frame._seq = [0xFF, 0xFF, 0xFF, 0xFF]
    frame.stamp()
    assert msgpack.unpackb(bytes(frame.buffer))["q"] == 0


def test_live_frame_valve_bounds():
    assert LiveFrame(1).size == 25 + 4 * (len(LIVE_FIELDS) + 1)
    assert LiveFrame(34).size <= 256
    with pytest.raises(ValueError, match=r"^LiveFrame: n_valves: expected 0 to 34, got 35$"):
        LiveFrame(35)
    with pytest.raises(ValueError, match=r"^LiveFrame: n_valves: expected 0 to 34, got -1$"):
        LiveFrame(-1)
    with pytest.raises(ValueError, match="token"):
        LiveFrame(8, token=2 ** 32)


def _live_payload(n: int, count: int | None = None) -> bytes:
    c = len(LIVE_FIELDS) + n if count is None else count
    return struct.pack(f"<{c}f", *([1.0] * c))


def test_decode_live_rejects_bad_frames():
    frame = LiveFrame(8)
    frame.stamp()
    good = bytes(frame.buffer)
    assert decode_live(good) is not None
    bad = [
        b"", b"\x00", b"\xc1", good[:-1], good + b"\x00", good[1:],
        good[:3] + b"\x02" + good[4:],                                  # version 2
        msgpack.packb({"v": 2, "q": 1, "r": 0, "n": 8, "d": _live_payload(8)}),
        msgpack.packb({"v": 0, "q": 1, "r": 0, "n": 8, "d": _live_payload(8)}),
        msgpack.packb({"q": 1, "r": 0, "n": 8, "d": _live_payload(8)}),
        msgpack.packb({"v": 1, "q": 1, "n": 8, "d": _live_payload(8)}),         # no token
        msgpack.packb({"v": 1, "q": 1, "r": -1, "n": 8, "d": _live_payload(8)}),
        msgpack.packb({"v": 1, "q": 1, "r": 0, "n": 8, "d": _live_payload(8, 30)}),   # short
        msgpack.packb({"v": 1, "q": 1, "r": 0, "n": 8, "d": _live_payload(8, 32)}),   # long
        msgpack.packb({"v": 1, "q": 1, "r": 0, "n": 7, "d": _live_payload(8)}),
        msgpack.packb({"v": 1, "q": 1, "r": 0, "n": 8, "d": "not bytes"}),
        msgpack.packb({"v": 1, "q": "1", "r": 0, "n": 8, "d": _live_payload(8)}),
        msgpack.packb({"v": 1, "q": 1, "r": 0, "n": 8.0, "d": _live_payload(8)}),
        msgpack.packb({"v": 1, "q": 1, "r": 0, "n": None, "d": _live_payload(8)}),
        msgpack.packb([1, 1, 8, _live_payload(8)]),
        msgpack.packb(1),
        pack_pose(1, 1, 0.0, 0.0, 0.0, 0.0),
        pack_checked_frame([0.0] * 8, False, 0),
    ]
    for b in bad:
        assert decode_live(bytes(b)) is None, b


@pytest.mark.parametrize("header", [
    {"v": 1, "q": 1, "r": 0, "n": -1},
    {"v": 1, "q": 1, "r": 0, "n": -23},
    {"v": True, "q": 1, "r": 0, "n": 8},
    {"v": 1, "q": -1, "r": 0, "n": 8},
])
def test_decode_live_rejects_out_of_range_header(header):
    n = header["n"]
    data = msgpack.packb({**header, "d": _live_payload(n if n > -24 else 0)})
    assert decode_live(data) is None


def _live_frame(n: int = 8, values=None) -> bytes:
    """A frame written out by hand: fixmap 5, v 1, q u32 7, r u32 0, n, d bin8."""
    count = len(LIVE_FIELDS) + n
    vals = [1.0] * count if values is None else values
    return (b"\x85\xa1v\x01\xa1q\xce" + (7).to_bytes(4, "big") + b"\xa1r\xce" + bytes(4)
            + b"\xa1n" + bytes([n]) + b"\xa1d\xc4" + bytes([4 * count])
            + struct.pack(f"<{count}f", *vals))


def test_decode_live_accepts_exactly_the_documented_frame():
    d = decode_live(_live_frame(8))
    assert d is not None and set(d) == {"v", "q", "r", "n", "valves", *LIVE_FIELDS}
    assert (d["q"], d["n"], d["valves"]) == (7, 8, [1.0] * 8)
    assert decode_live(_live_frame(0))["valves"] == []
    assert len(_live_frame(34)) == 253 and decode_live(_live_frame(34))["n"] == 34
    # another msgpack encoder's widths for the same five keys: still the frame
    m = {"v": 1, "q": 7, "r": 0, "n": 8, "d": _live_payload(8)}
    assert decode_live(msgpack.packb(m)) == d
    assert decode_live(bytearray(_live_frame(8))) == d


def test_decode_live_refuses_extra_missing_and_repeated_keys():
    good = {"v": 1, "q": 1, "r": 0, "n": 8, "d": _live_payload(8)}
    assert decode_live(msgpack.packb(good)) is not None
    assert decode_live(msgpack.packb({**good, "x": 0})) is None
    assert decode_live(msgpack.packb({**good, "valves": []})) is None
    assert decode_live(msgpack.packb({**good, 1: 2})) is None
    for k in good:
        assert decode_live(msgpack.packb({x: y for x, y in good.items() if x != k})) is None, k
    # six entries, "v" twice: a dict would keep five keys, the frame is still not one
    body = b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in good.items())
    assert decode_live(b"\x86" + msgpack.packb("v") + b"\x01" + body) is None
    # the five keys as a map 16 (0xde): not the documented fixmap
    assert decode_live(b"\xde\x00\x05" + body) is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_decode_live_refuses_non_finite_values_anywhere(bad):
    count = len(LIVE_FIELDS) + 8
    for i in range(count):
        vals = [1.0] * count
        vals[i] = bad
        assert decode_live(_live_frame(8, vals)) is None, i
    vals = [3.4028234663852886e38] * count        # the largest float32 is a value
    assert decode_live(_live_frame(8, vals))["x"] == 3.4028234663852886e38


def test_decode_live_bounds_the_valve_count():
    """n = 35 would make a 257-byte frame, beyond what LiveFrame sends: not a frame even
    when d has the matching length."""
    assert wire.LIVE_MAX_VALVES == 34
    m = {"v": 1, "q": 1, "r": 0, "n": 35, "d": _live_payload(35)}
    assert decode_live(msgpack.packb(m)) is None
    m = {"v": 1, "q": 1, "r": 0, "n": 255, "d": _live_payload(255)}
    assert decode_live(msgpack.packb(m)) is None


def test_end_record_layout():
    """Onboard log end record: b"END1", u32 blocks, u64 records, u64 dropped, u32 CRC."""
    assert wire.END_MAGIC == b"END1" and wire.END_RECORD.size == 28
    raw = wire.END_RECORD.pack(b"END1", 3, 2 ** 40 + 1, 5, 0xDEADBEEF)
    assert raw == (b"END1" + bytes([3, 0, 0, 0]) + bytes([1, 0, 0, 0, 0, 1, 0, 0])
                   + bytes([5, 0, 0, 0, 0, 0, 0, 0]) + bytes([0xEF, 0xBE, 0xAD, 0xDE]))
    assert wire.BLOCK_HEADER.pack(b"BLK1", 2, 250, 1) == (b"BLK1" + bytes([2, 0, 0, 0])
                                                         + bytes([250, 0, 0, 0]) + bytes([1, 0, 0, 0]))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
@example(b"\x84\xa1v\x01")
@example(b"\xdf\xff\xff\xff\xff")
@example(b"\xc6\xff\xff\xff\xff")
@example(b"\x91" * 200)
def test_decode_live_never_raises_on_bytes(data):
    d = decode_live(data)
    assert d is None or all(math.isfinite(d[f]) for f in LIVE_FIELDS)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "q", "r", "n", "d", "x"]),
                       st.one_of(st.integers(-2**40, 2**40), st.binary(max_size=200),
                                 st.floats(), st.text(max_size=3), st.none(),
                                 st.lists(st.integers(-2**63, 2**64 - 1), max_size=3))))
def test_decode_live_never_raises_on_maps(m):
    d = decode_live(msgpack.packb(m))
    assert d is None or (set(m) == {"v", "q", "r", "n", "d"}
                         and all(math.isfinite(x) for x in d["valves"]))
