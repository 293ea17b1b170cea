"""Fuzz: flightsw.wire.decode_live on ``fuzz_n`` inputs (``--fuzz N``).

Inputs: real frames from LiveFrame (0 to 34 valves, any token and sequence number,
values finite or any float32 bit pattern), mutated by seeded byte flips, truncations,
insertions, deletions and entries replaced by msgpack values of every type; random
msgpack maps over the frame's keys and others; random bytes. Every input is made by
``random.Random(SEED * 1_000_003 + i)``, so input i reproduces alone.

Asserted: decode_live never raises; what it returns has exactly the documented keys,
integers in range, n valves, finite values only, and is what the bytes hold (checked
here with msgpack and struct); a valid frame (exactly the five keys, the documented
types and ranges, every value finite) is never refused.
"""

from __future__ import annotations

import math
import random
import struct

import msgpack

from flightsw.wire import LIVE_FIELDS, LIVE_MAX_VALVES, LiveFrame, decode_live

SEED = 20240612
KEYS = ("v", "q", "r", "n", "d")
RESULT_KEYS = {"v", "q", "r", "n", "valves", *LIVE_FIELDS}
_INTS = [0, 1, -1, 2, 8, 23, 34, 35, 127, 128, 255, 256, -32, -33, 65535, 65536,
         2 ** 31, 2 ** 32 - 1, 2 ** 32, 2 ** 63 - 1, -2 ** 63, 2 ** 64 - 1]
_SPECIAL_F32 = [b"\x00\x00\xc0\x7f", b"\x00\x00\x80\x7f", b"\x00\x00\x80\xff",
                b"\x01\x00\x80\x7f", b"\xff\xff\x7f\x7f", b"\x01\x00\x00\x00"]


def f32_bytes(rng: random.Random, count: int, finite: float) -> bytes:
    """``count`` float32: finite ones with probability ``finite``, else NaN, inf or any
    bit pattern."""
    out = bytearray()
    for _ in range(count):
        r = rng.random()
        if r < finite:
            out += struct.pack("<f", rng.uniform(-1e6, 1e6) if rng.random() < 0.9
                               else rng.choice([0.0, -0.0, 3.4028234663852886e38, 1e-45]))
        elif r < finite + (1 - finite) / 2:
            out += rng.choice(_SPECIAL_F32)
        else:
            out += rng.randbytes(4)
    return bytes(out)


def value(rng: random.Random, depth: int = 0):
    """A random msgpack value of any type."""
    k = rng.randrange(11 if depth < 2 else 8)
    if k == 0:
        return None
    if k == 1:
        return rng.random() < 0.5
    if k == 2:
        return rng.choice(_INTS)
    if k == 3:
        return rng.choice([0.0, 1.0, 8.0, math.nan, math.inf, -math.inf, rng.random()])
    if k == 4:
        return rng.choice(["", "v", "d", "1", "\u00e9"])
    if k == 5:
        return f32_bytes(rng, rng.randrange(60), 0.8)
    if k == 6:
        return msgpack.ExtType(rng.randrange(128), rng.randbytes(rng.randrange(6)))
    if k == 7:
        return msgpack.Timestamp(rng.randrange(2 ** 32), 0)
    if k == 8:
        return [value(rng, depth + 1) for _ in range(rng.randrange(4))]
    if k == 9:
        return {rng.choice(KEYS + ("x",)): value(rng, depth + 1) for _ in range(rng.randrange(3))}
    return rng.randint(-2 ** 63, 2 ** 64 - 1)


def real_frame(rng: random.Random) -> tuple[bytes, bool]:
    """A frame from LiveFrame; True if every value in it is finite."""
    n = rng.randint(0, LIVE_MAX_VALVES)
    frame = LiveFrame(n, rng.randrange(2 ** 32))
    frame._seq = [rng.randrange(256) for _ in range(4)]
    frame.stamp()
    count = len(LIVE_FIELDS) + n
    payload = f32_bytes(rng, count, 1.0 if rng.random() < 0.7 else 0.97)
    frame.values.cast("B")[:] = payload
    finite = all(math.isfinite(x) for x in struct.unpack(f"<{count}f", payload))
    return bytes(frame.buffer), finite


def mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        k = rng.randrange(5)
        p = rng.randrange(len(b) + 1)
        if k == 0 and b:
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b))] ^= rng.randint(1, 255)
        elif k == 1:
            del b[p:]
        elif k == 2:
            b[p:p] = rng.randbytes(rng.randint(1, 8))
        elif k == 3:
            del b[p:p + rng.randint(1, 8)]
        else:           # an entry's value replaced, an entry added or removed
            try:
                m = msgpack.unpackb(bytes(b), raw=False)
            except Exception:
                continue
            if type(m) is not dict:
                continue
            j = rng.randrange(3)
            key = rng.choice(KEYS + ("x", "valves", "t"))
            if j == 0:
                m[key] = value(rng)
            elif j == 1:
                m.pop(key, None)
            else:
                m[key] = m.get(key)
            b = bytearray(msgpack.packb(m, use_bin_type=True))
    return bytes(b)


def random_map(rng: random.Random) -> tuple[bytes, bool]:
    """A msgpack map over the frame's keys and others; True if it is a valid frame by
    the documented rules (exactly the five keys, types, ranges, finite values)."""
    n = rng.choice([0, 1, 8, 34, 35, 255, rng.randrange(-40, 300)])
    good = {"v": 1, "q": rng.randrange(2 ** 32), "r": rng.randrange(2 ** 32), "n": n,
            "d": f32_bytes(rng, max(0, len(LIVE_FIELDS) + n), 0.999)}
    m = {}
    for key in KEYS:               # each entry: there or not, as documented or anything
        if rng.random() < 0.93:
            m[key] = good[key] if rng.random() >= 0.08 else value(rng)
    if rng.random() < 0.1:
        m[rng.choice(["x", "valves", "V", "", "dd"])] = value(rng)
    ok = (set(m) == set(KEYS) and type(m["v"]) is int and m["v"] == 1
          and all(type(m[k]) is int and 0 <= m[k] < 2 ** 32 for k in "qr")
          and type(m["n"]) is int and 0 <= m["n"] <= LIVE_MAX_VALVES
          and type(m["d"]) is bytes and len(m["d"]) == 4 * (len(LIVE_FIELDS) + m["n"])
          and all(math.isfinite(x) for x in struct.unpack(f"<{len(m['d']) // 4}f", m["d"])))
    return msgpack.packb(m, use_bin_type=True), ok


def check(d, data: bytes) -> None:
    """A returned frame is valid and is what ``data`` holds."""
    assert type(d) is dict and set(d) == RESULT_KEYS
    m = msgpack.unpackb(data, raw=False)
    assert type(m) is dict and list(sorted(m)) == sorted(KEYS) and data[0] == 0x85
    assert d["v"] == 1 and type(d["v"]) is int
    for k in ("q", "r", "n"):
        assert type(d[k]) is int and d[k] == m[k]
    assert 0 <= d["q"] < 2 ** 32 and 0 <= d["r"] < 2 ** 32 and 0 <= d["n"] <= LIVE_MAX_VALVES
    count = len(LIVE_FIELDS) + d["n"]
    vals = struct.unpack(f"<{count}f", m["d"])
    assert [d[f] for f in LIVE_FIELDS] + d["valves"] == list(vals)
    assert len(d["valves"]) == d["n"]
    assert all(type(x) is float and math.isfinite(x) for x in vals)


def test_decode_live_never_raises_and_returns_only_valid_frames(fuzz_n):
    accepted = refused = 0
    failures = []
    for i in range(fuzz_n):
        rng = random.Random(SEED * 1_000_003 + i)
        k = rng.random()
        must = None           # True: a valid frame, it must decode; False: must not
        if k < 0.25:
            how = "frame"
            data, finite = real_frame(rng)
            must = finite
        elif k < 0.65:
            how = "mutated frame"
            data = mutate(rng, real_frame(rng)[0])
        elif k < 0.9:
            how = "map"
            data, must = random_map(rng)
        else:
            how = "bytes"
            data = rng.randbytes(rng.randrange(300))
        try:
            d = decode_live(data)
            if d is None:
                refused += 1
                assert must is not True, "a valid frame was refused"
            else:
                accepted += 1
                assert must is not False, "an invalid frame was accepted"
                check(d, data)
        except Exception as exc:     # a raise from decode_live, or a failed check
            if len(failures) < 5:
                failures.append(f"input {i} ({how}, {data[:40].hex()}...): "
                                f"{type(exc).__name__}: {str(exc)[:200]}")
            else:
                failures.append(None)
    assert not failures, (f"{len(failures)} of {fuzz_n} inputs failed (accepted {accepted}, "
                          f"refused {refused}); first: " + "; ".join(f for f in failures if f))
    assert accepted and refused
