"""TEL-1..4: the onboard log and the live stream (flightsw.io.telemetry); TEL-5 a log
that cannot be written (full disk, I/O error) loses only what did not fit, and never
the run; TEL-6 a file that is not a log is refused with LogFormatError and nothing
else; TEL-7 live frames carry finite values only."""

from __future__ import annotations

import binascii
import errno
import json
import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
import tracemalloc

import msgpack
import numpy as np
import pytest

import flightsw.io.telemetry as tel
from flightsw.tick.record import RecordLayout
from flightsw.cli import main as flightsw_main
from flightsw.io.telemetry import (LiveStream, LogError, LogFormatError, LogWriter, read_log,
                                read_log_bytes)
from flightsw.wire import BLOCK_HEADER, F32_MAX, LIVE_FIELDS, LOG_MAGIC, decode_live

LAYOUT = RecordLayout(8)


def records(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, LAYOUT.size))


def wait_for(cond, what: str, limit_s: float = 30.0) -> None:
    """Wait until ``cond()`` (the writer thread's progress), at most ``limit_s``."""
    deadline = time.monotonic() + limit_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"expected {what} within {limit_s} s, it did not happen")
        time.sleep(0.001)


def write_log(path, data, block=50):
    w = LogWriter(path, LAYOUT, {"run": "test-run", "config": "x = 1\n"}, block_records=block)
    rec = LAYOUT.new_buffer()
    view = LAYOUT.as_numpy(rec)
    for k, row in enumerate(data):
        view[:] = row                 # the pipeline overwrites one record in place
        w.append(rec)
        # at 500 Hz a block takes 0.1 s to fill; here they come at once, so let the
        # writer keep up (a test of its own shows what happens when it does not)
        wait_for(lambda: w.blocks_written >= (k + 1) // block - 4 or w.error is not None,
                 f"block {(k + 1) // block - 4} written")
    w.close()
    return w


def test_every_record_bit_for_bit(tmp_path):
    data = records(1234)
    w = write_log(tmp_path / "a.fswlog", data)
    log = read_log(tmp_path / "a.fswlog")
    assert log.complete and log.trailing_bytes == 0 and log.dropped_records == 0
    assert w.error is None and w.errors == []
    assert log.blocks == 25                   # 24 full blocks of 50 and one of 34
    assert np.array_equal(log.records, data)
    assert log.fields == LAYOUT.names
    assert log.header["run"] == "test-run" and log.header["config"] == "x = 1\n"
    assert log.header["record_bytes"] == 8 * LAYOUT.size
    assert w.records_written == 1234 and w.dropped_records == 0
    s = log.as_structured()
    assert np.array_equal(s["est_x"], data[:, LAYOUT.index["est_x"]])
    assert np.array_equal(log.column("t"), data[:, 0])


def test_never_overwrites(tmp_path):
    write_log(tmp_path / "a.fswlog", records(3))
    with pytest.raises(FileExistsError):
        LogWriter(tmp_path / "a.fswlog", LAYOUT, {})


@pytest.mark.parametrize("cut", [1, 7, 16, 100, 8 * 50 * LAYOUT.size // 3, -1])
def test_a_cut_file_reads_up_to_its_last_whole_block(tmp_path, cut):
    data = records(300)
    write_log(tmp_path / "a.fswlog", data)
    raw = (tmp_path / "a.fswlog").read_bytes()
    head = len(LOG_MAGIC) + 4 + struct.unpack_from("<I", raw, len(LOG_MAGIC))[0]
    block = BLOCK_HEADER.size + 50 * 8 * LAYOUT.size
    end = len(raw) + cut if cut < 0 else head + cut + block
    (tmp_path / "b.fswlog").write_bytes(raw[:end])   # as if the power went here
    log = read_log(tmp_path / "b.fswlog")
    whole = (end - head) // block
    assert log.blocks == whole and not log.complete
    assert np.array_equal(log.records, data[:50 * whole])


def test_a_damaged_block_ends_the_reading(tmp_path):
    data = records(200)
    write_log(tmp_path / "a.fswlog", data)
    raw = bytearray((tmp_path / "a.fswlog").read_bytes())
    raw[-100] ^= 0xFF                                   # inside the last block
    (tmp_path / "a.fswlog").write_bytes(bytes(raw))
    log = read_log(tmp_path / "a.fswlog")
    assert log.blocks == 3 and not log.complete
    assert np.array_equal(log.records, data[:150])


def test_not_a_log(tmp_path):
    (tmp_path / "x").write_bytes(b"hello world, this is not a log")
    with pytest.raises(LogFormatError, match=r"expected an onboard log"):
        read_log(tmp_path / "x")


def test_the_loop_never_waits_for_the_disk(tmp_path, monkeypatch):
    """A disk that stalls: appends return at once and drop records, counted."""
    real_write = tel.os.write
    stall = [True]

    def slow(fd, data):
        while stall[0]:
            time.sleep(0.01)
        return real_write(fd, data)

    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=10, ring=3)
    monkeypatch.setattr(tel.os, "write", slow)      # the disk stalls from now on
    rec = LAYOUT.new_buffer()
    for k in range(100):        # 10 blocks' worth, 3 blocks of room
        rec[0] = float(k)
        w.append(rec)
    assert w.dropped_records == 100 - 30
    stall[0] = False
    w.close()
    log = read_log(tmp_path / "a.fswlog")
    assert log.records.shape[0] == 30 and log.records[-1, 0] == 29.0
    assert log.complete and log.dropped_records == 70 and w.error is None


def test_live_frames_decode_to_the_record():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    live = LiveStream(LAYOUT, "127.0.0.1", rx.getsockname()[1], rate_hz=50.0,
                      loop_rate_hz=500.0)
    rec = LAYOUT.new_buffer()
    i = LAYOUT.index
    for k in range(30):
        rec[i["t"]] = k * 0.002
        rec[i["est_x"]] = 1.5 + k
        rec[i["late"]] = 25e-6
        rec[i["rx_bad_size"]] = 2.0
        rec[i["rx_not_allowed"]] = 3.0
        rec[i["valve_3"]] = 42.5
        live.write(rec)
    frames = [rx.recv(1024) for _ in range(3)]     # ticks 0, 10, 20
    assert live.sent == 3
    for q, raw in enumerate(frames, start=1):
        assert len(raw) < 256
        m = msgpack.unpackb(raw)
        assert (m["v"], m["q"], m["r"], m["n"]) == (1, q, 0, 8)
        d = decode_live(raw)
        k = 10 * (q - 1)
        assert d["t"] == pytest.approx(k * 0.002)
        assert d["x"] == pytest.approx(1.5 + k)
        assert d["late_us"] == pytest.approx(25.0)
        assert d["rx_rejected"] == 5.0
        assert d["valves"][3] == 42.5
        assert len(d) == len(LIVE_FIELDS) + 5
    live.close()
    rx.close()


def test_no_allocation_per_tick(tmp_path):
    """The loop's side of telemetry (live frame, log append) allocates nothing. The
    writer thread is held at a gate meanwhile: tracemalloc sees every thread, and the
    writer's allocations (once per block, off the loop) are not the loop's."""
    import threading

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    live = LiveStream(LAYOUT, "127.0.0.1", rx.getsockname()[1], 50.0, 500.0)
    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=250, ring=16)
    gate, waiting = threading.Event(), threading.Event()
    real = w._write_block

    def gated(i, fd):
        waiting.set()
        gate.wait(60.0)           # (bounded: a failed test must not hang the suite)
        real(i, fd)

    w._write_block = gated
    t = tel.Telemetry(live, w)
    rec = LAYOUT.new_buffer()
    i = LAYOUT.index
    # the live frame's clamps (NaN, beyond float32) run too, and allocate nothing either
    rec[i["est_x"]] = math.nan
    rec[i["est_y"]] = 1e39
    rec[i["cmd_fx"]] = -math.inf
    for _ in range(600):            # two blocks full: the writer now waits at the gate
        t.write(rec)
    assert waiting.wait(5.0)        # (entering the gate allocates: before measuring)
    time.sleep(0.05)

    def empty(r):
        pass

    def peak(fn, n=2000):
        worst = 0
        tracemalloc.start()
        try:
            for _ in range(100):
                fn(rec)
            for _ in range(n):
                tracemalloc.reset_peak()
                before = tracemalloc.get_traced_memory()[0]
                fn(rec)
                worst = max(worst, tracemalloc.get_traced_memory()[1] - before)
                try:
                    rx.recv(1024)
                except BlockingIOError:
                    pass
        finally:
            tracemalloc.stop()
        return worst

    assert peak(t.write) <= peak(empty)
    assert live.sent >= 210
    gate.set()
    t.close()
    rx.close()
    assert t.errors == []
    assert read_log(tmp_path / "a.fswlog").records.shape[0] == 600 + 100 + 2000


# ----------------------------------------------------------------------------------
# The end record: what "complete" promises


def _head_len(raw: bytes) -> int:
    return len(LOG_MAGIC) + 4 + struct.unpack_from("<I", raw, len(LOG_MAGIC))[0]


def end_by_hand(blocks: int, records: int, dropped: int) -> bytes:
    """End record: b"END1", u32 blocks, u64 records, u64 dropped, u32 CRC-32 of the 24
    bytes before it (flightsw/wire.py)."""
    body = b"END1" + struct.pack("<I", blocks) + struct.pack("<Q", records) \
        + struct.pack("<Q", dropped)
    return body + struct.pack("<I", binascii.crc32(body))


def test_the_end_record_byte_by_byte(tmp_path):
    data = records(23)
    write_log(tmp_path / "a.fswlog", data, block=10)
    raw = (tmp_path / "a.fswlog").read_bytes()
    block = BLOCK_HEADER.size + 10 * 8 * LAYOUT.size
    assert len(raw) == _head_len(raw) + 2 * block + (BLOCK_HEADER.size + 3 * 8 * LAYOUT.size) + 28
    assert raw[-28:] == end_by_hand(3, 23, 0)
    log = read_log(tmp_path / "a.fswlog")
    assert (log.blocks, log.complete, log.trailing_bytes, log.dropped_records) == (3, True, 0, 0)
    assert np.array_equal(log.records, data)


def test_an_empty_log_is_complete(tmp_path):
    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=10)
    w.close()
    w.close()                                   # a second close does nothing
    raw = (tmp_path / "a.fswlog").read_bytes()
    assert len(raw) == _head_len(raw) + 28 and raw[-28:] == end_by_hand(0, 0, 0)
    log = read_log(tmp_path / "a.fswlog")
    assert log.complete and log.records.shape == (0, LAYOUT.size) and log.dropped_records == 0


_KILLED_WRITER = r"""
import os, signal, sys, time
from flightsw.tick.record import RecordLayout
from flightsw.io.telemetry import LogWriter
layout = RecordLayout(8)
w = LogWriter(sys.argv[1], layout, {"run": "killed"}, block_records=10)
rec = layout.new_buffer()
for k in range(35):
    rec[0] = float(k)
    w.append(rec)
deadline = time.monotonic() + 30.0
while w.blocks_written < 3 and time.monotonic() < deadline:
    time.sleep(0.01)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_log_of_a_killed_process_is_not_complete(tmp_path):
    """kill -9 (no close, no end record): readable up to its last whole block, and
    incomplete."""
    path = tmp_path / "k.fswlog"
    p = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(path)], timeout=120,
                       capture_output=True, text=True)
    assert p.returncode == -signal.SIGKILL, p.stderr
    log = read_log(path)
    assert (log.blocks, log.complete, log.dropped_records, log.trailing_bytes) == (3, False, None, 0)
    assert list(log.column("t")) == [float(k) for k in range(30)]


def test_a_log_written_before_the_end_record_reads_incomplete(tmp_path):
    data = records(30)
    write_log(tmp_path / "a.fswlog", data, block=10)
    raw = (tmp_path / "a.fswlog").read_bytes()
    log = read_log_bytes(raw[:-28], "old.fswlog")          # as an older writer left it
    assert (log.blocks, log.complete, log.dropped_records, log.trailing_bytes) == (3, False, None, 0)
    assert np.array_equal(log.records, data)


@pytest.mark.parametrize("end, complete, dropped, trailing", [
    (end_by_hand(3, 30, 4), True, 4, 0),                  # what a writer that dropped 4 leaves
    (end_by_hand(2, 30, 0), False, None, 28),             # counts not those of the file
    (end_by_hand(3, 29, 0), False, None, 28),
    (end_by_hand(3, 30, 0)[:-1] + b"\x00", False, None, 28),      # CRC
    (end_by_hand(3, 30, 0)[:27], False, None, 27),                # cut inside
    (b"END", False, None, 3),
    (end_by_hand(3, 30, 0) + b"\x00", False, 0, 1),      # something after it
    (end_by_hand(3, 30, 0) * 2, False, 0, 28),
])
def test_only_a_valid_final_end_record_makes_a_log_complete(tmp_path, end, complete, dropped,
                                                             trailing):
    data = records(30)
    write_log(tmp_path / "a.fswlog", data, block=10)
    raw = (tmp_path / "a.fswlog").read_bytes()[:-28]
    log = read_log_bytes(raw + end)
    assert (log.blocks, log.complete, log.dropped_records, log.trailing_bytes) == \
        (3, complete, dropped, trailing)
    assert np.array_equal(log.records, data)


# ----------------------------------------------------------------------------------
# The reader refuses what is not a log, with LogFormatError only


def _log_bytes(header: dict, body: bytes = b"") -> bytes:
    head = msgpack.packb(header, use_bin_type=True)
    return LOG_MAGIC + struct.pack("<I", len(head)) + head + body


GOOD = {"v": 1, "fields": ["t", "x"], "units": ["s", "m"], "record_bytes": 16,
        "n_nozzles": 0, "block_records": 4}


def _with(**kw):
    h = dict(GOOD)
    for k, v in kw.items():
        if v is KeyError:
            h.pop(k)
        else:
            h[k] = v
    return h


@pytest.mark.parametrize("header, message", [
    ([1, 2], r"header: expected a map, got a list$"),
    (_with(v=KeyError), r"header: 'v': expected log version 1, got none$"),
    (_with(v=True), r"header: 'v': expected log version 1, got True$"),
    (_with(v=2), r"header: 'v': expected log version 1, got 2$"),
    (_with(v="1"), r"header: 'v': expected log version 1, got '1'$"),
    (_with(fields=KeyError), r"'fields': expected a non-empty list of names, got None$"),
    (_with(fields=[]), r"'fields': expected a non-empty list of names, got \[\]$"),
    (_with(fields="tx"), r"'fields': expected a non-empty list of names, got 'tx'$"),
    (_with(fields=["t", 1]), r"'fields': expected non-empty strings, got 1$"),
    (_with(fields=["t", ""]), r"'fields': expected non-empty strings, got ''$"),
    (_with(fields=["t", "t"]), r"'fields': expected distinct names, got 't' twice$"),
    (_with(units=["s"]), r"'units': expected a list of 2 strings \(one per field\), got \['s'\]$"),
    (_with(units=["s", None]), r"'units': expected a list of 2 strings"),
    (_with(units="sm"), r"'units': expected a list of 2 strings"),
    (_with(record_bytes=24), r"'record_bytes': expected 16 \(8 x 2 fields\), got 24$"),
    (_with(record_bytes=16.0), r"'record_bytes': expected 16 \(8 x 2 fields\), got 16.0$"),
    (_with(record_bytes=KeyError), r"'record_bytes': expected 16 \(8 x 2 fields\), got none$"),
    (_with(n_nozzles=-1), r"'n_nozzles': expected an integer in \[0, 255\], got -1$"),
    (_with(n_nozzles=True), r"'n_nozzles': expected an integer in \[0, 255\], got True$"),
    (_with(block_records=0), r"'block_records': expected an integer in \[1, 65536\], got 0$"),
    (_with(block_records=2 ** 40), r"'block_records': expected an integer in \[1, 65536\]"),
    (_with(run=b"\x00"), r"header: expected JSON-like values, got a bytes$"),
    (_with(run=msgpack.ExtType(5, b"x")), r"header: expected JSON-like values, got a ExtType$"),
    (_with(run={"a": {1: 2}}), None),       # an int key: msgpack refuses it (strict keys)
    (_with(run=[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]), r"nested at most 16 deep, got deeper$"),
])
def test_a_bad_header_is_refused_naming_what_was_expected(header, message):
    data = _log_bytes(header)
    with pytest.raises(LogFormatError) as info:
        read_log_bytes(data, "x.fswlog")
    text = str(info.value)
    assert text.startswith("x.fswlog: header: ") and "\n" not in text
    if message is not None:
        assert re.search(message, text), text


def test_the_good_header_of_those_tests_reads():
    body = BLOCK_HEADER.pack(b"BLK1", 0, 1, binascii.crc32(struct.pack("<2d", 1.0, 2.0))) \
        + struct.pack("<2d", 1.0, 2.0)
    log = read_log_bytes(_log_bytes(GOOD, body))
    assert log.records.tolist() == [[1.0, 2.0]] and log.fields == ("t", "x")


@pytest.mark.parametrize("data, message", [
    (b"", r"^x: expected an onboard log \(magic b'FSWLOG1\\n' and a header length\), got b'' \(0 bytes\)$"),
    (LOG_MAGIC + b"\x01\x00", r"expected an onboard log .* \(10 bytes\)$"),
    (b"FSWLOG2\n" + bytes(8), r"expected an onboard log"),
    (LOG_MAGIC + struct.pack("<I", 0xFFFFFFFF) + b"\x80",
     r"^x: header: expected 4294967295 bytes \(its length field\), got 1 in the file$"),
    (LOG_MAGIC + struct.pack("<I", 0), r"^x: header: expected 0 bytes of msgpack, got ValueError: Unpack failed: incomplete input$"),
    (LOG_MAGIC + struct.pack("<I", 2) + b"\xc1\xc1", r"^x: header: expected 2 bytes of msgpack, got "),
    (LOG_MAGIC + struct.pack("<I", 3) + b"\x81\xa1\xff", r"^x: header: expected 3 bytes of msgpack, got "),
])
def test_what_is_no_log_is_refused(data, message):
    with pytest.raises(LogFormatError) as info:
        read_log_bytes(data, "x")
    assert re.search(message, str(info.value)), str(info.value)


def test_a_file_that_cannot_be_read_is_an_oserror(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_log(tmp_path / "none.fswlog")
    with pytest.raises(IsADirectoryError):
        read_log(tmp_path)


@pytest.mark.parametrize("count", [0, 5, 0xFFFFFFFF])
def test_a_block_count_out_of_range_ends_the_reading(count):
    """A count above block_records (or 0) is a damaged block; nothing is sized by it."""
    payload = bytes(16 * 5)
    good = BLOCK_HEADER.pack(b"BLK1", 0, 4, binascii.crc32(bytes(64))) + bytes(64)
    bad = BLOCK_HEADER.pack(b"BLK1", 1, count, binascii.crc32(payload)) + payload
    log = read_log_bytes(_log_bytes(GOOD, good + bad))
    assert (log.blocks, log.complete, log.trailing_bytes) == (1, False, len(bad))
    assert log.records.shape == (4, 2)


def test_a_log_without_block_records_bounds_counts_by_the_file():
    h = _with(block_records=KeyError)
    big = BLOCK_HEADER.pack(b"BLK1", 0, 0xFFFFFFFF, 0)
    log = read_log_bytes(_log_bytes(h, big))
    assert (log.blocks, log.complete, log.trailing_bytes) == (0, False, 16)


def test_the_writer_refuses_a_header_the_reader_would_refuse(tmp_path):
    with pytest.raises(ValueError, match=r"^LogWriter: header: expected JSON-like values, "
                                         r"got a bytes$"):
        LogWriter(tmp_path / "a.fswlog", LAYOUT, {"run": b"bytes"})
    with pytest.raises(ValueError, match=r"^LogWriter: header: 'v': expected log version 1, got 2$"):
        LogWriter(tmp_path / "a.fswlog", LAYOUT, {"v": 2})
    with pytest.raises(ValueError, match=r"^LogWriter: block_records: expected an integer in "
                                         r"\[1, 65536\], got 0$"):
        LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=0)
    assert not (tmp_path / "a.fswlog").exists()


# ----------------------------------------------------------------------------------
# A full disk, an I/O error


class FakeDisk:
    """Stands in for the ``os`` module inside flightsw.io.telemetry (and only there): a
    disk with room for ``capacity`` bytes of the log file. A write that does not fit is
    short, the next one fails with ENOSPC, as on a real full disk; truncating the file
    gives the room back. ``fail``: {n: errno}, the n-th write call (from 0) fails."""

    def __init__(self, capacity: int = 1 << 40, fail: dict | None = None,
                 fsync_error: int | None = None):
        self.capacity = capacity
        self.fail = fail or {}
        self.fsync_error = fsync_error
        self.calls = 0

    def __getattr__(self, name):
        return getattr(os, name)

    def write(self, fd, data):
        k = self.calls
        self.calls += 1
        if k in self.fail:
            raise OSError(self.fail[k], os.strerror(self.fail[k]))
        room = self.capacity - os.lseek(fd, 0, os.SEEK_CUR)
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return os.write(fd, memoryview(data)[:room])

    def fsync(self, fd):
        if self.fsync_error is not None:
            raise OSError(self.fsync_error, os.strerror(self.fsync_error))
        return os.fsync(fd)


def _header_size(tmp_path) -> int:
    """The size of the header of a log like those below (same header, same layout)."""
    w = LogWriter(tmp_path / "probe.fswlog", LAYOUT, {"started_utc": None}, block_records=10)
    w.close()
    raw = (tmp_path / "probe.fswlog").read_bytes()
    return _head_len(raw)


BLOCK10 = BLOCK_HEADER.size + 10 * 8 * LAYOUT.size       # a full block of 10 records


def _append(w, n):
    rec = LAYOUT.new_buffer()
    for k in range(n):
        rec[0] = float(k)
        w.append(rec)


@pytest.mark.parametrize("spare, complete", [
    (100, True),     # the cut part of block 2 leaves room for the end record
    (10, False),     # ... or not: the file ends after block 1, without an end record
])
def test_a_full_disk_loses_only_what_does_not_fit(tmp_path, monkeypatch, spare, complete):
    head = _header_size(tmp_path)
    disk = FakeDisk(capacity=head + 2 * BLOCK10 + spare)
    monkeypatch.setattr(tel, "os", disk)
    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {"started_utc": None}, block_records=10, ring=4)
    _append(w, 100)
    w.close()                                          # returns: the run goes on
    assert w.records_written == 20 and w.blocks_written == 2
    assert w.dropped_records == 80                      # every other record, counted
    assert w.error == "OSError: [Errno 28] No space left on device"
    _append(w, 5)                                       # (after close: dropped, counted)
    assert w.dropped_records == 85
    monkeypatch.undo()
    log = read_log(tmp_path / "a.fswlog")
    assert log.blocks == 2 and log.trailing_bytes == 0  # cut back to the last whole block
    assert list(log.column("t")) == [float(k) for k in range(20)]
    assert log.complete is complete
    assert log.dropped_records == (80 if complete else None)


def test_an_io_error_stops_the_writing_and_the_end_record_says_so(tmp_path, monkeypatch):
    """EIO on block 1 (the disk recovers): blocks 0 stays, records from block 1 on are
    dropped, the end record and fsync go through."""
    monkeypatch.setattr(tel, "os", FakeDisk(fail={2: errno.EIO}))    # header, block 0, block 1
    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=10, ring=4)
    rec = LAYOUT.new_buffer()
    for k in range(25):
        rec[0] = float(k)
        w.append(rec)
        wait_for(lambda: w.blocks_written >= (k + 1) // 10 or w.error is not None,
                 f"block {(k + 1) // 10 - 1} written or an error")
    _append(w, 7)
    w.close()
    assert (w.records_written, w.dropped_records) == (10, 25 + 7 - 10)
    assert w.error == "OSError: [Errno 5] Input/output error" and len(w.errors) == 1
    monkeypatch.undo()
    log = read_log(tmp_path / "a.fswlog")
    assert (log.blocks, log.complete, log.dropped_records) == (1, True, 22)
    assert list(log.column("t")) == [float(k) for k in range(10)]


def test_a_failing_fsync_is_recorded_not_raised(tmp_path, monkeypatch):
    monkeypatch.setattr(tel, "os", FakeDisk(fsync_error=errno.EIO))
    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=10)
    _append(w, 15)
    w.close()
    assert w.errors == ["OSError: [Errno 5] Input/output error"]
    assert (w.records_written, w.dropped_records) == (15, 0)
    monkeypatch.undo()
    assert read_log(tmp_path / "a.fswlog").complete


def test_dev_full(tmp_path):
    """The kernel's own full disk: /dev/full in place of the log's file descriptor."""
    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=10, ring=4)
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, w._fd)                 # from here every write is ENOSPC
    finally:
        os.close(full)
    _append(w, 25)
    w.close()
    assert (w.records_written, w.dropped_records) == (0, 25)
    assert w.error == "OSError: [Errno 28] No space left on device"
    assert all(e.startswith("OSError: [Errno ") for e in w.errors)   # (ftruncate, fsync too)
    log = read_log(tmp_path / "a.fswlog")    # what reached the file: the header
    assert (log.blocks, log.complete, log.dropped_records, log.trailing_bytes) == (0, False, None, 0)


def test_a_header_that_does_not_fit_raises_log_error_and_leaves_nothing(tmp_path, monkeypatch):
    path = tmp_path / "runs" / "a.fswlog"
    monkeypatch.setattr(tel, "os", FakeDisk(capacity=20))
    with pytest.raises(LogError) as info:
        LogWriter(path, LAYOUT, {})
    monkeypatch.undo()
    e = info.value
    assert isinstance(e, OSError) and e.errno == errno.ENOSPC and e.path == path
    assert str(e) == f"[Errno 28] {path}: cannot write the log's header: No space left on device"
    assert not path.exists()


def test_a_header_on_dev_full_raises_log_error(tmp_path, monkeypatch):
    path = tmp_path / "a.fswlog"

    class DevFull(FakeDisk):
        def open(self, p, flags, mode=0o777):
            assert p == path
            return os.open("/dev/full", os.O_WRONLY)      # the file "made" is /dev/full

    monkeypatch.setattr(tel, "os", DevFull())
    with pytest.raises(LogError, match=r"cannot write the log's header: No space left on device$"):
        LogWriter(path, LAYOUT, {})


@pytest.mark.parametrize("where", ["folder", "file"])
def test_a_log_that_cannot_be_created_raises_log_error(tmp_path, monkeypatch, where):
    if where == "folder":
        (tmp_path / "plain").write_text("a file where the folder should be")
        path = tmp_path / "plain" / "a.fswlog"
        what = "cannot make the log's folder"
    else:
        class ReadOnly(FakeDisk):
            def open(self, p, flags, mode=0o777):
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(p))

        monkeypatch.setattr(tel, "os", ReadOnly())
        path = tmp_path / "a.fswlog"
        what = "cannot create the log"
    with pytest.raises(LogError) as info:
        LogWriter(path, LAYOUT, {})
    assert str(info.value).startswith(f"[Errno ") and f"{path}: {what}: " in str(info.value)
    assert not path.exists()


def test_telemetry_close_closes_both_and_never_raises(tmp_path, monkeypatch):
    class BadLive:
        closed = False

        def write(self, record):
            pass

        def close(self):
            BadLive.closed = True
            raise OSError(errno.EBADF, os.strerror(errno.EBADF))

    monkeypatch.setattr(tel, "os", FakeDisk(fail={1: errno.ENOSPC}))   # block 0 fails
    w = LogWriter(tmp_path / "a.fswlog", LAYOUT, {}, block_records=10)
    t = tel.Telemetry(BadLive(), w)
    rec = LAYOUT.new_buffer()
    for _ in range(12):
        t.write(rec)
    t.close()
    t.close()
    assert BadLive.closed and w._fd == -1
    assert t.errors == ["live: OSError: [Errno 9] Bad file descriptor",
                        "log: OSError: [Errno 28] No space left on device"]
    assert (w.records_written, w.dropped_records) == (0, 12)
    monkeypatch.undo()
    log = read_log(tmp_path / "a.fswlog")
    assert (log.blocks, log.complete, log.dropped_records) == (0, True, 12)


HUNG = ("the disk took no block for 0.25 s: the log ends at its last whole block, "
        "without an end record")


def test_telemetry_close_with_a_writer_hung_on_the_disk_returns_and_says_so(tmp_path,
                                                                            monkeypatch):
    """TEL-5, a disk that hangs inside a write (a dying SD card, a stalled mount):
    close() waits CLOSE_TIMEOUT_S for the writer, then returns, raising nothing, while
    the writer is still inside its write; the log ends at its last whole block without
    an end record, what is appended from then on is dropped and counted, and a second
    close does nothing. (Nothing here measures time: the writer is held until the
    test lets it go.)"""
    import threading

    entered, release = threading.Event(), threading.Event()
    held = []

    class HungDisk(FakeDisk):
        def write(self, fd, data):
            if self.calls == 2:             # the header, block 0, then block 1 hangs
                held.append(fd)
                entered.set()
                release.wait(10.0)          # (bounded: a broken close cannot hang the suite)
            return super().write(fd, data)

    monkeypatch.setattr(tel, "os", HungDisk())
    monkeypatch.setattr(tel, "CLOSE_TIMEOUT_S", 0.25)
    path = tmp_path / "a.fswlog"
    w = LogWriter(path, LAYOUT, {}, block_records=10, ring=4)
    t = tel.Telemetry(None, w)
    rec = LAYOUT.new_buffer()
    try:
        for k in range(25):                 # blocks 0 and 1 full, 5 records in block 2
            rec[0] = float(k)
            t.write(rec)
        assert entered.wait(30.0), "the writer never reached block 1"
        assert w.blocks_written == 1
        t.close()                           # returns, raises nothing
        # it returned while the writer is still held inside the write
        assert w._thread.is_alive() and not release.is_set()
        assert t.errors == [f"log: {HUNG}"]
        assert w.errors == [HUNG] and w.error == HUNG
        assert (w.records_written, w.blocks_written) == (10, 1)
        assert w._fd == -1 and w._stopped is True
        dropped = w.dropped_records
        for _ in range(3):                  # after close: dropped, counted
            t.write(rec)
        assert w.dropped_records == dropped + 3
        t.close()                           # a second close does nothing
        w.close()
        assert t.errors == [f"log: {HUNG}"] and w.errors == [HUNG]
        log = read_log_bytes(path.read_bytes(), str(path))
        assert (log.blocks, log.complete, log.dropped_records, log.trailing_bytes) == (
            1, False, None, 0)
        assert list(log.column("t")) == [float(k) for k in range(10)]
        # Every record not in the file is counted: block 1 (in the hung write) and the
        # 5 of block 2, then the 3 appended after close.
        assert w.dropped_records == 15 + 3
        # Let the hung write end: the writer writes nothing more, reports nothing
        # (the run's errors are already taken) and gives its descriptor back.
        release.set()
        w._thread.join(30.0)
        assert not w._thread.is_alive()
        assert w.errors == [HUNG]
        with pytest.raises(OSError):
            os.fstat(held[0])               # closed by the writer
        held.clear()
    finally:
        release.set()
        w._thread.join(30.0)
        for fd in held:                     # the descriptor the thread was left with
            try:
                os.close(fd)
            except OSError:
                pass


# ----------------------------------------------------------------------------------
# Live frames: finite values only


def test_live_frames_carry_finite_values_only():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    live = LiveStream(LAYOUT, "127.0.0.1", rx.getsockname()[1], rate_hz=500.0,
                      loop_rate_hz=500.0)
    rec = LAYOUT.new_buffer()
    i = LAYOUT.index
    given = {"est_x": math.nan, "est_y": 1e39, "est_theta": -math.inf, "cmd_fx": math.inf,
             "cmd_fy": -1e300, "cmd_tau": 3.4028235e38, "des_x": F32_MAX, "des_y": -F32_MAX,
             "valve_0": math.nan, "rx_bad_size": math.inf, "late": 1e33}
    for name, v in given.items():
        rec[i[name]] = v
    live.write(rec)
    raw = rx.recv(1024)
    d = decode_live(raw)
    assert d is not None
    assert (d["x"], d["y"], d["theta"]) == (0.0, F32_MAX, -F32_MAX)
    assert (d["cmd_fx"], d["cmd_fy"], d["cmd_tau"]) == (F32_MAX, -F32_MAX, F32_MAX)
    assert (d["des_x"], d["des_y"]) == (F32_MAX, -F32_MAX)
    assert d["late_us"] == F32_MAX                     # 1e33 s in us: beyond float32
    assert d["rx_rejected"] == F32_MAX and d["valves"][0] == 0.0
    payload = msgpack.unpackb(raw)["d"]
    assert all(math.isfinite(x) for x in struct.unpack(f"<{len(payload) // 4}f", payload))
    live.close()
    rx.close()


# ----------------------------------------------------------------------------------
# flightsw log show|csv


def _damaged(tmp_path):
    good = tmp_path / "good.fswlog"
    write_log(good, records(30), block=10)
    raw = good.read_bytes()
    files = {
        "garbage": (b"hello world, this is not a log", "expected an onboard log"),
        "empty": (b"", "expected an onboard log"),
        "cut-header": (raw[:40], "header: expected"),
        "bad-fields": (_log_bytes(_with(fields=["t", "t"])), "'fields': expected distinct names"),
        "not-msgpack": (LOG_MAGIC + struct.pack("<I", 1) + b"\xc1", "expected 1 bytes of msgpack"),
    }
    out = {}
    for name, (data, why) in files.items():
        (tmp_path / name).write_bytes(data)
        out[name] = (tmp_path / name, why)
    out["missing"] = (tmp_path / "missing.fswlog", "FileNotFoundError")
    out["folder"] = (tmp_path, "IsADirectoryError")
    return out


@pytest.mark.parametrize("action", ["show", "csv"])
def test_flightsw_log_on_a_damaged_file_says_so_in_one_line(tmp_path, capsys, action):
    for name, (path, why) in _damaged(tmp_path).items():
        assert flightsw_main(["log", action, str(path)]) == 2, name
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and "Traceback" not in err, (name, err)
        assert err.startswith(f"flightsw: {path}: ") and why in err, (name, err)


def test_flightsw_log_show_and_csv(tmp_path, capsys):
    data = records(30)
    write_log(tmp_path / "a.fswlog", data, block=10)
    raw = (tmp_path / "a.fswlog").read_bytes()
    (tmp_path / "cut.fswlog").write_bytes(raw[:-28 - 5])       # block 2 cut
    assert flightsw_main(["log", "show", str(tmp_path / "a.fswlog")]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert (shown["records"], shown["blocks"], shown["complete"], shown["dropped_records"],
            shown["trailing_bytes"], shown["run"]) == (30, 3, True, 0, 0, "test-run")
    assert flightsw_main(["log", "show", str(tmp_path / "cut.fswlog")]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert (shown["records"], shown["complete"], shown["dropped_records"]) == (20, False, None)
    assert flightsw_main(["log", "csv", str(tmp_path / "cut.fswlog"),
                          "--out", str(tmp_path / "a.csv")]) == 0
    rows = np.loadtxt(tmp_path / "a.csv", delimiter=",", skiprows=1)
    assert rows.shape == (20, LAYOUT.size)
    assert np.allclose(rows, data[:20], rtol=1e-9, atol=0)
    assert flightsw_main(["log", "csv", str(tmp_path / "a.fswlog"),
                          "--out", str(tmp_path / "no" / "a.csv")]) == 2
    err = capsys.readouterr().err
    assert err == (f"flightsw: {tmp_path / 'no' / 'a.csv'}: expected a file to write the CSV "
                   f"to, got FileNotFoundError: No such file or directory\n")


def test_flightsw_log_csv_keeps_every_value_to_the_bit(tmp_path):
    """The CSV gives back every float64 of the log exactly: a Unix capture time
    (1.7e9 s, 2 ms apart) too, which %.10g cut to 0.1 s (10 distinct values in 4,536
    rows before)."""
    data = records(600)
    i = LAYOUT.index
    data[:, i["pose_time"]] = 1.7e9 + 0.002 * np.arange(600) + 1e-7
    data[:, i["est_x"]] = np.pi * np.arange(600) / 7.0
    write_log(tmp_path / "a.fswlog", data, block=100)
    assert flightsw_main(["log", "csv", str(tmp_path / "a.fswlog"),
                          "--out", str(tmp_path / "a.csv")]) == 0
    rows = np.loadtxt(tmp_path / "a.csv", delimiter=",", skiprows=1)
    assert rows.shape == data.shape
    assert np.array_equal(rows, data)                      # to the bit
    assert len(np.unique(rows[:, i["pose_time"]])) == 600


def test_flightsw_log_csv_into_a_closed_pipe_ends_quietly(tmp_path):
    """``flightsw log csv FILE | head -1``: when the reader goes away, no
    BrokenPipeError traceback; exit status 1, nothing on stderr."""
    import subprocess
    import sys

    write_log(tmp_path / "a.fswlog", records(3000), block=100)
    proc = subprocess.Popen([sys.executable, "-m", "flightsw", "log", "csv",
                             str(tmp_path / "a.fswlog")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    first = proc.stdout.readline()
    proc.stdout.close()                                    # as head does
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 1
    assert first.startswith(b"t,") and err == b"", err
