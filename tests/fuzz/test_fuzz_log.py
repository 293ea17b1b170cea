"""Fuzz: flightsw.io.telemetry.read_log_bytes on ``fuzz_n`` inputs (``--fuzz N``).

Inputs: real logs written by LogWriter (a few blocks, a complete one, one without
its end record, an empty one), mutated by seeded byte flips, truncations,
insertions, deletions, header fields replaced by msgpack values of every type,
block and end-record fields overwritten; and random bytes. Every input is made by
``random.Random(SEED * 1_000_003 + i)``, so input i reproduces alone.

Asserted: read_log_bytes raises nothing but LogFormatError; whatever it returns is a
valid log (header checked, records shaped by the fields, counts consistent); where
only the blocks or the end record were touched, exactly the blocks before the first
changed byte are read, bit for bit, and the log is complete only if nothing changed;
where only a harmless header entry was replaced, the log reads as before.
"""

from __future__ import annotations

import array
import binascii
import json
import math
import random
import struct
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

from flightsw.tick.record import Field, RecordLayout
from flightsw.io.telemetry import LogData, LogFormatError, LogWriter, read_log_bytes
from flightsw.wire import BLOCK_HEADER, END_RECORD, LOG_MAGIC, LOG_MAX_BLOCK_RECORDS

SEED = 20240611
STRUCTURAL = ("v", "fields", "units", "record_bytes", "n_nozzles", "block_records")


class TinyLayout:
    """Three fields: small logs, so that mutations often hit headers and counts."""

    def __init__(self):
        self.fields = (Field("t", "s", ""), Field("x", "m", ""), Field("valve_0", "%", ""))
        self.names = tuple(f.name for f in self.fields)
        self.size = len(self.fields)
        self.n_nozzles = 1

    def new_buffer(self) -> array.array:
        return array.array("d", bytes(8 * self.size))


@dataclass
class Seed:
    """A log as written, and where its parts are."""

    data: bytes
    records: np.ndarray          # (N, W) float64
    header_end: int              # offset of the first block
    block_ends: list[int]        # offset after each block
    block_counts: list[int]
    end_at: int | None           # offset of the end record, None if it has none
    complete: bool


def _write(path, layout, n, block, rng) -> np.ndarray:
    w = LogWriter(path, layout, {"run": "fuzz", "started_utc": None, "config": "a = 1\n"},
                  block_records=block, ring=max(2, n // block + 2))   # room for all: no drops
    rec = layout.new_buffer()
    rows = []
    for _ in range(n):
        for j in range(layout.size):
            # any float64 bit pattern: NaN, inf, subnormals are valid payload
            rec[j] = struct.unpack("<d", rng.randbytes(8))[0] if rng.random() < 0.2 \
                else rng.uniform(-1e3, 1e3)
        rows.append(rec.tolist())
        w.append(rec)
    w.close()
    assert w.error is None and w.dropped_records == 0
    return np.array(rows, dtype=np.float64).reshape(n, layout.size)


def _seed(data: bytes, records: np.ndarray, complete: bool) -> Seed:
    hlen = struct.unpack_from("<I", data, len(LOG_MAGIC))[0]
    off = len(LOG_MAGIC) + 4 + hlen
    header_end = off
    ends, counts = [], []
    while off < len(data) and data[off:off + 4] == b"BLK1":
        count = BLOCK_HEADER.unpack_from(data, off)[2]
        off += BLOCK_HEADER.size + count * records.shape[1] * 8
        ends.append(off)
        counts.append(count)
    end_at = off if data[off:off + 4] == b"END1" else None
    return Seed(data, records, header_end, ends, counts, end_at, complete)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> list[Seed]:
    rng = random.Random(SEED)
    d = tmp_path_factory.mktemp("seeds")
    out = []
    for name, layout, n, block in (("tiny", TinyLayout(), 10, 4), ("flight", RecordLayout(1), 7, 3),
                                   ("empty", TinyLayout(), 0, 4)):
        recs = _write(d / f"{name}.fswlog", layout, n, block, rng)
        out.append(_seed((d / f"{name}.fswlog").read_bytes(), recs, True))
    s = out[0]
    out.append(_seed(s.data[:s.end_at], s.records, False))      # as written before END1
    return out


# -- random msgpack values of every type --------------------------------------------

_INTS = [0, 1, -1, 2, 3, 8, 16, 24, 127, 128, -32, -33, 255, 256, 65535, 65536, 65537,
         2 ** 31 - 1, 2 ** 31, 2 ** 32 - 1, 2 ** 32, 2 ** 63 - 1, -2 ** 63, 2 ** 64 - 1]
_FLOATS = [0.0, -0.0, 1.0, 8.0, 16.0, math.nan, math.inf, -math.inf, 1e308, 5e-324]
_STRS = ["", "t", "x", "v", "fields", "FSWLOG1\n", "\u00e9t\u00e9", "\U0001f680", "a" * 300]


def value(rng: random.Random, depth: int = 0):
    """A random msgpack value: nil, bool, int of every width, float, str, bin, array,
    map (str or other keys), ext, timestamp; or nested deeply."""
    k = rng.randrange(13 if depth < 3 else 8)
    if k == 0:
        return None
    if k == 1:
        return rng.random() < 0.5
    if k == 2:
        return rng.choice(_INTS)
    if k == 3:
        return rng.randint(-2 ** 63, 2 ** 64 - 1)
    if k == 4:
        return rng.choice(_FLOATS) if rng.random() < 0.5 else rng.uniform(-1e6, 1e6)
    if k == 5:
        return rng.choice(_STRS)
    if k == 6:
        return rng.randbytes(rng.randrange(20))
    if k == 7:
        return msgpack.ExtType(rng.randrange(128), rng.randbytes(rng.randrange(8))) \
            if rng.random() < 0.5 else msgpack.Timestamp(rng.randrange(2 ** 32), 0)
    if k == 8:
        return [value(rng, depth + 1) for _ in range(rng.randrange(5))]
    if k == 9:
        return {rng.choice(_STRS): value(rng, depth + 1) for _ in range(rng.randrange(4))}
    if k == 10:        # a non-string key: msgpack's strict map keys refuse it on reading
        return {rng.choice([1, None, 2.5, b"k"]): value(rng, depth + 1)}
    if k == 11:        # a list of names, plausible or not
        names = [rng.choice(["t", "x", "valve_0", "y", ""]) for _ in range(rng.randrange(5))]
        return names
    nest = v = []
    for _ in range(rng.randrange(10, 40)):      # deeper than a header may be
        nxt = []
        v.append(nxt)
        v = nxt
    return nest


def json_like(x, depth: int) -> bool:
    """What the reader must accept as a header value: str, int, float, bool, nil, lists
    and str-keyed dicts, containers nested at most ``depth`` deep (the test's own
    statement of flightsw.wire's rule)."""
    if x is None or type(x) in (str, int, float, bool):
        return True
    if type(x) in (list, tuple):
        return depth > 0 and all(json_like(y, depth - 1) for y in x)
    if type(x) is dict:
        return depth > 0 and all(type(k) is str and json_like(y, depth - 1) for k, y in x.items())
    return False


# -- mutations -------------------------------------------------------------------------

def _flip(rng, b: bytearray, lo: int = 0) -> None:
    for _ in range(rng.randint(1, 4)):
        p = rng.randrange(lo, len(b))
        b[p] ^= rng.randint(1, 255)


def mutate(rng: random.Random, s: Seed) -> tuple[str, bytes, dict | None]:
    """One mutated input: (strategy, bytes, header entry replaced {key: value} or None)."""
    data = s.data
    n = len(data)
    k = rng.randrange(12)
    if k == 0:
        b = bytearray(data)
        _flip(rng, b)
        return "flip", bytes(b), None
    if k == 1:
        b = bytearray(data)
        if s.header_end < n:
            _flip(rng, b, s.header_end)
        return "flip-blocks", bytes(b), None
    if k == 2:
        return "truncate", data[:rng.randrange(n + 1)], None
    if k == 3:
        p = rng.randrange(n + 1)
        return "insert", data[:p] + rng.randbytes(rng.randint(1, 32)) + data[p:], None
    if k == 4:
        p = rng.randrange(n)
        return "delete", data[:p] + data[p + rng.randint(1, 64):], None
    if k in (5, 6):
        header = msgpack.unpackb(data[len(LOG_MAGIC) + 4:s.header_end], raw=False)
        key = rng.choice(STRUCTURAL + ("run", "config", "started_utc", "new", "fields"))
        if rng.random() < 0.15:
            header.pop(key, None)
            change = {key: KeyError}
        else:
            header[key] = value(rng)
            change = {key: header[key]}
        head = msgpack.packb(header, use_bin_type=True)
        hlen = len(head)
        if rng.random() < 0.1:
            hlen = max(0, hlen + rng.randint(-3, 3))
            change = None            # no oracle: the length itself is wrong
        return "header-value", (LOG_MAGIC + struct.pack("<I", hlen) + head
                                + data[s.header_end:]), change
    if k == 7:
        b = bytearray(data)
        _flip(rng, b, len(LOG_MAGIC))
        del b[s.header_end:]
        b += data[s.header_end:]
        return "flip-header", bytes(b), None
    if k == 8 and s.block_ends:
        b = bytearray(data)
        i = rng.randrange(len(s.block_ends))
        start = s.header_end if i == 0 else s.block_ends[i - 1]
        field = rng.randrange(4)
        new = rng.choice([0, 1, 2, 3, 4, 5, 2 ** 31, 2 ** 32 - 1, rng.randrange(2 ** 32)])
        if field == 0:          # the magic
            b[start:start + 4] = rng.choice([b"BLK0", b"END1", b"\0\0\0\0"])
        else:                   # number, count or CRC
            struct.pack_into("<I", b, start + 4 * field, new)
        return "block-field", bytes(b), None
    if k == 9 and s.end_at is not None:
        b = bytearray(data)
        _, nb, nr, nd, _ = END_RECORD.unpack_from(data, s.end_at)
        vals = [nb, nr, nd]
        j = rng.randrange(3)
        vals[j] = rng.choice([0, 1, vals[j] + 1, vals[j] - 1 if vals[j] else 7, 2 ** 32 - 1])
        nb, nr, nd = vals
        nb &= 0xFFFFFFFF
        body = END_RECORD.pack(b"END1", nb, nr, nd, 0)[:-4]
        crc = binascii.crc32(body) if rng.random() < 0.7 else rng.randrange(2 ** 32)
        b[s.end_at:s.end_at + END_RECORD.size] = body + struct.pack("<I", crc)
        return "end-field", bytes(b), None
    if k == 10 and len(s.block_ends) >= 2:
        i = rng.randrange(len(s.block_ends) - 1)
        a = s.header_end if i == 0 else s.block_ends[i - 1]
        blk = data[a:s.block_ends[i]]
        if rng.random() < 0.5:      # a block twice
            return "splice", data[:s.block_ends[i]] + blk + data[s.block_ends[i]:], None
        nxt = data[s.block_ends[i]:s.block_ends[i + 1]]     # two blocks swapped
        return "splice", data[:a] + nxt + blk + data[s.block_ends[i + 1]:], None
    # several byte-level ones at once (the seed's offsets no longer hold after one)
    b = bytearray(data)
    for _ in range(rng.randint(2, 4)):
        j = rng.randrange(4)
        p = rng.randrange(len(b) + 1)
        if j == 0 and b:
            _flip(rng, b)
        elif j == 1:
            del b[p:]
        elif j == 2:
            b[p:p] = rng.randbytes(rng.randint(1, 32))
        else:
            del b[p:p + rng.randint(1, 64)]
    return "several", bytes(b), None


def random_input(rng: random.Random) -> tuple[str, bytes]:
    k = rng.randrange(3)
    if k == 0:
        return "random", rng.randbytes(rng.randrange(300))
    if k == 1:
        return "random-after-magic", LOG_MAGIC + rng.randbytes(rng.randrange(300))
    head = msgpack.packb(value(rng), use_bin_type=True)
    return "random-header", LOG_MAGIC + struct.pack("<I", len(head)) + head \
        + rng.randbytes(rng.randrange(64))


# -- what a returned log must be ---------------------------------------------------------

def check_valid(log, data: bytes) -> None:
    assert isinstance(log, LogData)
    h = log.header
    assert type(h) is dict and json_like(h, 16)
    assert type(h["v"]) is int and h["v"] == 1
    f = log.fields
    assert f == tuple(h["fields"]) and len(f) >= 1 and len(set(f)) == len(f)
    assert all(type(x) is str and x for x in f)
    assert type(h["record_bytes"]) is int and h["record_bytes"] == 8 * len(f)
    if "units" in h:
        assert len(h["units"]) == len(f) and all(type(u) is str for u in h["units"])
    most = h.get("block_records", LOG_MAX_BLOCK_RECORDS)
    assert type(most) is int and 1 <= most <= LOG_MAX_BLOCK_RECORDS
    r = log.records
    assert r.dtype == np.float64 and r.ndim == 2 and r.shape[1] == len(f)
    assert log.blocks <= r.shape[0] <= log.blocks * most
    assert 0 <= log.trailing_bytes <= len(data)
    used = len(data) - log.trailing_bytes
    assert used >= len(LOG_MAGIC) + 4 + BLOCK_HEADER.size * log.blocks + r.nbytes
    if log.complete:
        assert log.trailing_bytes == 0 and log.dropped_records is not None
    assert log.dropped_records is None or (type(log.dropped_records) is int
                                           and 0 <= log.dropped_records < 2 ** 64)
    assert log.as_structured().shape == (r.shape[0],)
    json.dumps(h)            # what `flightsw log show` prints


def check_against_seed(log, data: bytes, s: Seed) -> None:
    """Only bytes after the header changed: the blocks before the first changed byte,
    and only those, are read; complete only if nothing changed but, at most, the end
    record's dropped count (with its CRC made to match: that is a valid end record)."""
    m = min(len(data), len(s.data))
    a = np.frombuffer(s.data, np.uint8, m)
    b = np.frombuffer(data, np.uint8, m)
    diff = a != b
    first = int(np.argmax(diff)) if diff.any() else m
    whole = sum(1 for e in s.block_ends if e <= first)
    assert log.blocks == whole, (log.blocks, whole, first)
    assert np.array_equal(log.records, s.records[:sum(s.block_counts[:whole])], equal_nan=True) \
        or np.array_equal(log.records.view(np.uint64),
                          s.records[:sum(s.block_counts[:whole])].view(np.uint64))
    end_ok = False
    if s.complete and len(data) == len(s.data) and first >= s.end_at:
        _, nb, nr, nd, crc = END_RECORD.unpack_from(data, s.end_at)
        end_ok = (crc == binascii.crc32(data[s.end_at:s.end_at + END_RECORD.size - 4])
                  and nb == len(s.block_ends) and nr == s.records.shape[0])
        if end_ok:
            assert log.dropped_records == nd
    assert log.complete == end_ok


def test_read_log_bytes_raises_only_log_format_error(seeds, fuzz_n):
    refused = accepted = 0
    failures = []
    for i in range(fuzz_n):
        rng = random.Random(SEED * 1_000_003 + i)
        s = rng.choice(seeds)
        change = None
        if rng.random() < 0.12:
            how, data = random_input(rng)
        else:
            how, data, change = mutate(rng, s)
        try:
            try:
                log = read_log_bytes(data, f"input {i}")
            except LogFormatError as exc:
                refused += 1
                text = str(exc)
                assert text.startswith(f"input {i}: ") and "expected" in text and "\n" not in text
                if change is not None:
                    (key, v), = change.items()
                    assert key in STRUCTURAL or not json_like(v, 15), text
                continue
            accepted += 1
            check_valid(log, data)
            if how in ("flip-blocks", "truncate", "insert", "delete", "block-field",
                       "end-field", "splice") and len(data) >= s.header_end \
                    and data[:s.header_end] == s.data[:s.header_end]:
                check_against_seed(log, data, s)
            if change is not None:
                (key, v), = change.items()
                if key not in STRUCTURAL:        # a harmless entry: reads as before
                    assert json_like(v, 15) or v is KeyError
                    assert log.blocks == len(s.block_ends) and log.complete == s.complete
                    assert log.records.view(np.uint64).tolist() == \
                        s.records.view(np.uint64).tolist()
        except Exception as exc:      # a wrong exception or a failed check: report, go on
            if len(failures) < 5:
                failures.append(f"input {i} ({how}, {len(data)} bytes): {type(exc).__name__}: "
                                f"{str(exc)[:200]}")
            else:
                failures.append(None)
    assert not failures, (f"{len(failures)} of {fuzz_n} inputs failed (refused {refused}, "
                          f"accepted {accepted}); first: " + "; ".join(f for f in failures if f))
    assert refused and accepted     # both ways were exercised
