"""Fuzz: the valve framings of flightsw.wire on ``fuzz_n`` inputs per decoder (``--fuzz N``).

Inputs (each made by ``random.Random(SEED * 1_000_003 + i)``, so input i reproduces
alone): streams of real frames, built by FrameWriter and pack_checked_frame /
pack_spot_frame (which must agree byte for byte), with random duties (percent, in
range, out of it, subnormal, +-0, +-inf, NaN, any float32 bit pattern) and air
bearings, checked frames with 1 to 255 valves and any sequence number (across the
wrap at 65536); interleaved with junk (random bytes, sync bytes, full-length checked
candidates with a wrong CRC, frames of another valve count or of the other framing,
SPOT candidates with an air bearing of 0.5); frames truncated, with bytes dropped,
inserted or flipped; fed to the stream readers in random chunk sizes (one byte at a
time, all at once, or anything between). And datagrams for decode_checked: real
frames, the same mutated, random bytes with a valid header and CRC made to fit,
random bytes, another valve count.

What the readers must do is written down in wire.py's framing comments and the
readers' docstrings; the test states it as a scan over the whole stream (``model_*``
below) and asserts that the reader, however the stream is chunked, returns exactly
the frames of that scan (bit for bit, in order), counts them (``frames``), the
candidates it rejected (``bad_frames``) and the bytes it dropped (``skipped_bytes``)
exactly, holds back only the bytes of a frame not yet whole, and never raises.

And against what was sent:

- checked framing: every intact frame is returned, exactly as sent (duties bit for
  bit, air bearing, sequence), whatever junk or damaged frame comes before or after
  it: a rejected candidate costs one byte, so the reader is back in step at the
  first intact frame after any junk (the docstring's "at the latest one frame
  later"). The only exception is the CRC-16's own limit: a window of the stream that
  is not a sent frame but whose version, count and CRC happen to be right (about one
  damaged candidate in 65,536; a single flipped byte is always caught) is a frame by
  the protocol; it is returned, it may swallow the start of an intact frame after
  it, and the test counts it (``collisions``). Non-finite and out-of-range duties
  are carried as they are: the checked framing judges bytes, not values.
- SPOT framing (no checksum): an intact frame with plausible values (finite duties in
  [0, 100], air bearing 0 or 1) followed by 0xAA or by the end of the stream is
  returned exactly as sent, unless an accepted window overlaps it; implausible ones
  are never returned. Found and asserted as documented: a frame followed directly by
  junk is lost when the junk's first byte (not 0xAA) has arrived by the time the
  frame is examined, and kept when it has not (fed byte by byte: kept); the first
  intact plausible frame after any junk is found, unless a window of junk starting
  at an 0xAA byte reads as plausible values and swallows it (counted: ``forged``); a
  damaged frame whose values stay plausible is returned as it is (no checksum can
  tell; counted: ``damaged_returned``).
- decode_checked returns None or exactly the frame the bytes hold for any datagram,
  the exact frame for every real one, None for any single flipped byte, any other
  length, another valve count.

Duties beyond float32's range (finite and above 3.4e38) are not fed to the writers:
struct's "f" raises OverflowError on them; the flight never sends them (the valve
clamps to [0, 100] come first).
"""

from __future__ import annotations

import binascii
import math
import random
import struct

import pytest

from flightsw.wire import (CHECKED_SYNC, F32_MAX, SPOT_FRAME_SIZE, CheckedReader, FrameWriter,
                           SpotReader, ValveFrame, checked_frame_size, decode_checked,
                           pack_checked_frame, pack_spot_frame)

SEED = 20240613
_F32 = struct.Struct("<f")
_SPECIAL = [0.0, -0.0, 12.5, 50.0, 100.0, 1.0, 1e-45, -1e-45, 5e-324]
_OUT = [-1e-3, -5.0, 100.0001, 150.0, 1e30, -1e30, F32_MAX, -F32_MAX, 1e-40]
_NONFINITE = [math.nan, math.inf, -math.inf, -math.nan]


def f32(x: float) -> float:
    return _F32.unpack(_F32.pack(x))[0]


def duty(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.55:
        return rng.uniform(0.0, 100.0)
    if r < 0.72:
        return rng.choice(_SPECIAL)
    if r < 0.85:
        return rng.choice(_OUT)
    if r < 0.93:
        return rng.choice(_NONFINITE)
    return _F32.unpack(rng.randbytes(4))[0]        # any float32 bit pattern


def plausible_duties(rng: random.Random, n: int) -> list[float]:
    if rng.random() < 0.5:
        return [rng.choice([0.0, 12.5, 50.0, 100.0]) for _ in range(n)]
    return [rng.uniform(0.0, 100.0) for _ in range(n)]


def same(a: ValveFrame, b: ValveFrame) -> bool:
    """Equal frames, duties compared bit for bit (NaN is NaN, -0.0 is not 0.0)."""
    return (type(a) is ValveFrame and type(a.duties) is tuple and type(a.air_bearing) is bool
            and a.seq == b.seq and type(a.seq) is type(b.seq)
            and a.air_bearing == b.air_bearing and len(a.duties) == len(b.duties)
            and all(type(x) is float for x in a.duties)
            and struct.pack(f"<{len(a.duties)}d", *a.duties)
            == struct.pack(f"<{len(b.duties)}d", *b.duties))


# -- the framings, from wire.py's comments (not from its code) -------------------------

def by_hand_checked(window: bytes, n: int) -> ValveFrame | None:
    """A checked frame of n valves if ``window`` (its size) is one: a5 5a, version 1,
    count n, CRC-16/CCITT-FALSE of bytes 2 .. end-2 little-endian at the end."""
    size = checked_frame_size(n)
    if len(window) != size or window[:2] != b"\xa5\x5a" or window[2] != 1 or window[3] != n:
        return None
    if binascii.crc_hqx(window[2:-2], 0xFFFF) != struct.unpack("<H", window[-2:])[0]:
        return None
    vals = struct.unpack(f"<{n + 1}f", window[6:-2])
    return ValveFrame(tuple(vals[:-1]), vals[-1] >= 0.5, struct.unpack("<H", window[4:6])[0])


def by_hand_spot(window: bytes) -> ValveFrame | None:
    """A SPOT frame if ``window`` (37 bytes) holds plausible values: 0xAA, eight
    finite duties in [0, 100], an air bearing of exactly 0 or 1."""
    if window[0] != 0xAA:
        return None
    vals = struct.unpack("<9f", window[1:])
    if not all(math.isfinite(v) and 0.0 <= v <= 100.0 for v in vals[:8]) \
            or vals[8] not in (0.0, 1.0):
        return None
    return ValveFrame(tuple(vals[:8]), vals[8] >= 0.5, None)


def model_checked(stream: bytes, n: int):
    """The checked reader's documented scan: at each sync, a whole candidate is a frame
    if its version, count and CRC are right (then the scan goes on after it), else it
    costs one byte. Returns (frames as (offset, frame), rejected candidates, bytes a
    reader still holds at the end)."""
    size = checked_frame_size(n)
    out, bad, o = [], 0, 0
    while True:
        i = stream.find(b"\xa5\x5a", o)
        if i < 0:
            pending = 1 if stream[-1:] == b"\xa5" and len(stream) - 1 >= o else 0
            return out, bad, pending
        o = i
        if o + size > len(stream):
            return out, bad, len(stream) - o
        f = by_hand_checked(stream[o:o + size], n)
        if f is None:
            bad += 1
            o += 1
        else:
            out.append((o, f))
            o += size


def model_spot(stream: bytes, cuts: list[int]):
    """The SPOT reader's documented scan, fed in the chunks ending at ``cuts``: at each
    0xAA, a whole candidate is a frame if its values are plausible and the next byte,
    if it has arrived, is 0xAA; else it costs one byte."""
    n = SPOT_FRAME_SIZE
    out, bad, o = [], 0, 0
    for avail in cuts:
        while True:
            i = stream.find(b"\xaa", o, avail)
            if i < 0:
                o = avail
                break
            o = i
            if o + n > avail:
                break
            f = by_hand_spot(stream[o:o + n])
            if f is not None and o + n < avail and stream[o + n] != 0xAA:
                f = None
            if f is None:
                bad += 1
                o += 1
            else:
                out.append((o, f))
                o += n
    return out, bad, len(stream) - o


# -- streams -----------------------------------------------------------------------------

class Stream:
    """Bytes, and where the intact frames sent in them are: offset -> (frame, bytes)."""

    def __init__(self):
        self.data = bytearray()
        self.intact: dict[int, tuple[ValveFrame, bytes]] = {}
        self.damaged = 0
        self.junk = 0
        self.starts: list[tuple[int, str]] = []      # (offset, "frame" | "junk" | "damaged")

    def add(self, b: bytes, frame: ValveFrame | None = None, kind: str = "frame") -> None:
        if frame is not None:
            self.intact[len(self.data)] = (frame, bytes(b))
        self.starts.append((len(self.data), kind))
        self.data += b

    def kind_at(self, offset: int) -> str:
        """What the byte at ``offset`` belongs to."""
        return [k for o, k in self.starts if o <= offset][-1]


def checked_frame(rng: random.Random, n: int, writer: FrameWriter, state: dict):
    """A real checked frame: from the writer (its own sequence) or pack_checked_frame
    (any sequence); the two must agree byte for byte."""
    duties = [duty(rng) for _ in range(n)] if rng.random() < 0.6 else plausible_duties(rng, n)
    air = rng.random() < 0.5
    if rng.random() < 0.5:
        writer.fill(duties, air)
        seq = state["seq"]
        state["seq"] += 1
        data = bytes(writer.buffer)
        assert data == pack_checked_frame(duties, air, seq), "FrameWriter and pack differ"
    else:
        seq = rng.choice([0, 1, 255, 256, 65535, 65536, 65537, rng.randrange(1 << 20)])
        data = pack_checked_frame(duties, air, seq)
    return data, ValveFrame(tuple(f32(d) for d in duties), air, seq & 0xFFFF)


def spot_frame(rng: random.Random, writer: FrameWriter):
    duties = plausible_duties(rng, 8) if rng.random() < 0.7 else [duty(rng) for _ in range(8)]
    air = rng.random() < 0.5
    if rng.random() < 0.5:
        writer.fill(duties, air)
        data = bytes(writer.buffer)
        assert data == pack_spot_frame(duties, air), "FrameWriter and pack differ"
    else:
        data = pack_spot_frame(duties, air)
    return data, ValveFrame(tuple(f32(d) for d in duties), air, None)


def damage(rng: random.Random, data: bytes) -> bytes:
    """A frame no longer intact: cut, bytes dropped, inserted inside, or flipped."""
    b = bytearray(data)
    k = rng.randrange(5)
    if k == 0:
        return bytes(b[:rng.randrange(1, len(b))])
    if k == 1:
        for _ in range(rng.randint(1, 3)):
            del b[rng.randrange(len(b))]
    elif k == 2:
        p = rng.randrange(1, len(b))
        b[p:p] = rng.randbytes(rng.randint(1, 4))
    elif k == 3:
        b[rng.randrange(len(b))] ^= rng.randint(1, 255)
    else:
        for p in rng.sample(range(len(b)), rng.randint(2, 3)):
            b[p] ^= rng.randint(1, 255)
    return bytes(b)


def junk(rng: random.Random, framing: str, n: int) -> bytes:
    k = rng.randrange(6)
    if k == 0:
        return rng.randbytes(rng.randint(1, 50))
    if k == 1:                   # sync bytes among noise
        parts = [rng.randbytes(rng.randrange(6)) for _ in range(3)]
        return (parts[0] + rng.choice([b"\xa5\x5a", b"\xa5", b"\xaa", b"\xaa\xaa"]) + parts[1]
                + rng.choice([b"\xa5\x5a\x01", b"\xaa", b"\xa5"]) + parts[2])
    if k == 2:                   # a whole checked candidate of this count, CRC wrong
        body = bytes([1, n & 0xFF]) + rng.randbytes(2 + 4 * (n + 1))
        crc = binascii.crc_hqx(body, 0xFFFF) ^ rng.randint(1, 0xFFFF)
        return CHECKED_SYNC + body + struct.pack("<H", crc)
    if k == 3:                   # a valid frame of another count, or another framing
        if framing == "checked" or rng.random() < 0.5:
            m = rng.choice([x for x in (n - 1, n + 1, 8, 1) if 1 <= x <= 255 and x != n] or [2])
            return pack_checked_frame(plausible_duties(rng, m), True, rng.randrange(65536))
        return pack_spot_frame(plausible_duties(rng, 8), True)[:rng.randint(1, 36)]
    if k == 4:                   # SPOT candidates: plausible duties, air 0.5; or noise
        if rng.random() < 0.5:
            return b"\xaa" + struct.pack("<9f", *plausible_duties(rng, 8), 0.5)
        return b"\xaa" + rng.randbytes(36)
    return bytes([rng.choice([0xAA, 0xA5, 0x5A, 0x00, 0xFF])]) * rng.randint(1, 8)


def make_stream(rng: random.Random, framing: str, n: int) -> Stream:
    s = Stream()
    writer = FrameWriter(framing, n)
    state = {"seq": 0}
    for _ in range(rng.randint(1, 14)):
        r = rng.random()
        data, frame = checked_frame(rng, n, writer, state) if framing == "checked" \
            else spot_frame(rng, writer)
        if r < 0.5:
            s.add(data, frame)
        elif r < 0.75:
            s.add(junk(rng, framing, n), kind="junk")
            s.junk += 1
        else:
            s.add(damage(rng, data), kind="damaged")
            s.damaged += 1
    return s


def chunks(rng: random.Random, total: int, size: int) -> list[int]:
    """Where each fed chunk ends (the last at ``total``)."""
    k = rng.randrange(4)
    if k == 0:
        return [total]
    if k == 1:
        return list(range(1, total + 1))
    cuts, at = [], 0
    while at < total:
        at = min(total, at + rng.randint(1, 2 * size if k == 2 else 7))
        cuts.append(at)
    return cuts or [0]


def feed(reader, data: bytes, cuts: list[int]) -> list[ValveFrame]:
    out, at = [], 0
    for c in cuts:
        out += reader.feed(data[at:c])
        at = c
    return out


def _fail(failures: list, text: str) -> None:
    failures.append(text if len(failures) < 5 else None)


def _check_counts(reader, got, model, bad, pending, total, size) -> None:
    assert len(got) == len(model), f"{len(got)} frames returned, the scan finds {len(model)}"
    for j, (g, (o, m)) in enumerate(zip(got, model)):
        assert same(g, m), f"frame {j} (offset {o}): returned {g}, the bytes hold {m}"
    assert reader.frames == len(got), (reader.frames, len(got))
    assert reader.bad_frames == bad, (reader.bad_frames, bad)
    assert reader.skipped_bytes + size * reader.frames + pending == total, \
        (reader.skipped_bytes, reader.frames, pending, total)
    assert 0 <= pending < size


def test_checked_reader_returns_every_intact_frame_and_nothing_invented(fuzz_n):
    failures = []
    frames = intact = collisions = swallowed = 0
    for i in range(fuzz_n):
        rng = random.Random(SEED * 1_000_003 + i)
        n = rng.choice([1, 2, 3, 8, 8, 8, 12, rng.randint(1, 40), rng.randint(1, 255)])
        s = Stream()
        try:
            s = make_stream(rng, "checked", n)
            data = bytes(s.data)
            size = checked_frame_size(n)
            cuts = chunks(rng, len(data), size)
            reader = CheckedReader(n)
            got = feed(reader, data, cuts)
            model, bad, pending = model_checked(data, n)
            _check_counts(reader, got, model, bad, pending, len(data), size)
            accepted = {o: f for o, f in model}
            for o, f in accepted.items():
                if o not in s.intact:              # a CRC-16 collision: a frame by the bytes
                    collisions += 1
                    assert decode_checked(data[o:o + size], n) is not None
            for p, (sent, raw) in s.intact.items():
                if p in accepted:
                    assert same(accepted[p], sent), f"offset {p}: got {accepted[p]}, sent {sent}"
                    assert same(decode_checked(raw, n), sent)
                else:          # lost: only under a collision that overlaps it
                    over = [o for o in accepted if o < p < o + size]
                    assert over and all(o not in s.intact for o in over), \
                        f"intact frame at offset {p} not returned ({sent})"
                    swallowed += 1
            frames += len(got)
            intact += len(s.intact)
        except Exception as exc:
            _fail(failures, f"input {i} (n {n}, {len(s.data)} bytes, {s.junk} junk, "
                            f"{s.damaged} damaged): {type(exc).__name__}: {str(exc)[:300]}")
    assert not failures, (f"{len(failures)} of {fuzz_n} streams failed; first: "
                          + "; ".join(f for f in failures if f))
    assert frames and intact
    print(f"\nchecked: {fuzz_n} streams, {intact} intact frames, {frames} returned, "
          f"{collisions} CRC-16 collisions, {swallowed} intact frames swallowed by one")


def test_spot_reader_returns_plausible_frames_and_recovers_as_documented(fuzz_n):
    failures = []
    size = SPOT_FRAME_SIZE
    stats = dict(frames=0, intact=0, forged=0, damaged_returned=0, swallowed=0,
                 junk_after_lost=0, junk_after_kept=0, implausible=0, after_junk=0)
    for i in range(fuzz_n):
        rng = random.Random(SEED * 1_000_003 + i)
        s = Stream()
        try:
            s = make_stream(rng, "spot", 8)
            data = bytes(s.data)
            cuts = chunks(rng, len(data), size)
            reader = SpotReader()
            got = feed(reader, data, cuts)
            model, bad, pending = model_spot(data, cuts)
            _check_counts(reader, got, model, bad, pending, len(data), size)
            accepted = {o: f for o, f in model}
            for o, f in accepted.items():
                assert all(math.isfinite(d) and 0.0 <= d <= 100.0 for d in f.duties)
                if o not in s.intact:      # no checksum: plausible bytes are a frame
                    stats["damaged_returned" if s.kind_at(o) == "damaged" else "forged"] += 1
            ends = sorted(s.intact)
            for p, (sent, raw) in s.intact.items():
                if by_hand_spot(raw) is None:               # implausible: never returned
                    assert p not in accepted
                    stats["implausible"] += 1
                    continue
                follows = data[p + size:p + size + 1]
                if p in accepted:
                    assert same(accepted[p], sent), f"offset {p}: got {accepted[p]}, sent {sent}"
                    if follows not in (b"", b"\xaa"):
                        stats["junk_after_kept"] += 1      # the junk came in a later chunk
                        assert any(p + size == c for c in cuts), \
                            f"offset {p}: kept though junk followed in the same chunk"
                    continue
                over = [o for o in accepted if o < p < o + size]
                if over:
                    stats["swallowed"] += 1
                    continue
                # lost without an overlap: only by the look-ahead, junk right after it
                assert follows not in (b"", b"\xaa"), \
                    f"plausible intact frame at offset {p} lost ({sent})"
                stats["junk_after_lost"] += 1
            # recovery: the first intact plausible frame after each junk is found, but
            # for one swallowed by an accepted window (forged or damaged) over it
            for p in ends:
                raw = s.intact[p][1]
                prev = max((q for q in ends if q < p), default=None)
                after_junk = (prev is None and p > 0) or (prev is not None and prev + size < p)
                if after_junk and by_hand_spot(raw) is not None:
                    stats["after_junk"] += 1
                    follows = data[p + size:p + size + 1]
                    assert p in accepted or follows not in (b"", b"\xaa") or any(
                        o < p < o + size for o in accepted), f"no recovery at offset {p}"
            stats["frames"] += len(got)
            stats["intact"] += len(s.intact)
        except Exception as exc:
            _fail(failures, f"input {i} ({len(s.data)} bytes, {s.junk} junk, {s.damaged} "
                            f"damaged): {type(exc).__name__}: {str(exc)[:300]}")
    assert not failures, (f"{len(failures)} of {fuzz_n} streams failed; first: "
                          + "; ".join(f for f in failures if f))
    assert stats["frames"] and stats["junk_after_lost"] and stats["implausible"]
    print(f"\nspot: {fuzz_n} streams, " + ", ".join(f"{k} {v}" for k, v in stats.items()))


def test_decode_checked_returns_none_or_the_exact_frame(fuzz_n):
    failures = []
    accepted = refused = 0
    for i in range(fuzz_n):
        rng = random.Random(SEED * 1_000_003 + i)
        n = rng.choice([1, 8, 8, 12, rng.randint(1, 255)])
        writer = FrameWriter("checked", n)
        data, sent = checked_frame(rng, n, writer, {"seq": 0})
        k = rng.randrange(8)
        must = None               # "frame": exactly ``sent``; "none": None
        ask = n
        if k == 0:
            how, must = "frame", "frame"
        elif k == 1:                                   # one byte changed: always caught
            b = bytearray(data)
            b[rng.randrange(len(b))] ^= rng.randint(1, 255)
            how, data, must = "one flip", bytes(b), "none"
        elif k == 2:
            how, data = "mutated", damage(rng, data)
            must = "none" if len(data) != len(sent.duties) * 4 + 12 else None
        elif k == 3:                                   # another length
            data = data + rng.randbytes(rng.randint(1, 5)) if rng.random() < 0.5 \
                else data[:rng.randrange(len(data))]
            how, must = "length", "none"
        elif k == 4:                                   # asked for another count
            ask = rng.choice([0, n - 1, n + 1, 256, -1])
            how, must = "count", "none"
        elif k == 5:                                   # random bytes made a valid frame
            body = bytes([1, n]) + rng.randbytes(2 + 4 * (n + 1))
            data = CHECKED_SYNC + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))
            how = "valid random"
        elif k == 6:
            how, data = "random", rng.randbytes(rng.randrange(2 * len(data)))
        else:                                          # several frames in one datagram
            how, data = "two", data + data
            must = "none"
        try:
            got = decode_checked(data, ask)
            want = by_hand_checked(data, ask) if 0 <= ask <= 255 else None
            if got is None:
                refused += 1
                assert want is None and must != "frame", f"refused a valid frame: {want}"
            else:
                accepted += 1
                assert must != "none" and want is not None, "accepted what is not a frame"
                assert same(got, want), f"returned {got}, the bytes hold {want}"
                if must == "frame":
                    assert same(got, sent), f"returned {got}, sent {sent}"
        except Exception as exc:
            _fail(failures, f"input {i} ({how}, n {n}, asked {ask}, {data[:24].hex()}...): "
                            f"{type(exc).__name__}: {str(exc)[:200]}")
    assert not failures, (f"{len(failures)} of {fuzz_n} datagrams failed (accepted "
                          f"{accepted}, refused {refused}); first: "
                          + "; ".join(f for f in failures if f))
    assert accepted and refused


def test_the_models_are_the_documented_framings():
    """The test's own scans, on streams written out by hand: a lost byte in a checked
    stream costs that frame only; SPOT's look-ahead depends on what has arrived."""
    a = pack_checked_frame([1.0, 2.0], True, 7)
    b = pack_checked_frame([3.0, 4.0], False, 8)
    model, bad, pending = model_checked(a[:5] + a[6:] + b + b"\xa5", 2)
    assert [o for o, _ in model] == [len(a) - 1] and pending == 1 and bad >= 1
    assert same(model[0][1], ValveFrame((3.0, 4.0), False, 8))
    s1 = pack_spot_frame([10.0] * 8, True)
    s2 = pack_spot_frame([20.0] * 8, False)
    whole = s1 + b"\x00" + s2
    assert [o for o, _ in model_spot(whole, [len(whole)])[0]] == [38]
    assert [o for o, _ in model_spot(whole, [37, len(whole)])[0]] == [0, 38]
    with pytest.raises(OverflowError):          # why the writers get no duty beyond f32
        pack_checked_frame([1e39], True, 0)
