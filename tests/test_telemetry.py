"""TEL-1..4: the onboard log and the live stream (flightsw.telemetry)."""

from __future__ import annotations

import socket
import struct
import time
import tracemalloc

import msgpack
import numpy as np
import pytest

import flightsw.telemetry as tel
from flightsw.record import RecordLayout
from flightsw.telemetry import LiveStream, LogFormatError, LogWriter, read_log
from flightsw.wire import BLOCK_HEADER, LIVE_FIELDS, LOG_MAGIC, decode_live

LAYOUT = RecordLayout(8)


def records(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, LAYOUT.size))


def write_log(path, data, block=50):
    w = LogWriter(path, LAYOUT, {"run": "test-run", "config": "x = 1\n"}, block_records=block)
    rec = LAYOUT.new_buffer()
    view = LAYOUT.as_numpy(rec)
    for k, row in enumerate(data):
        view[:] = row                 # the pipeline overwrites one record in place
        w.append(rec)
        # at 500 Hz a block takes 0.1 s to fill; here they come at once, so let the
        # writer keep up (a test of its own shows what happens when it does not)
        while w.blocks_written < (k + 1) // block - 4:
            time.sleep(0.001)
    w.close()
    return w


def test_every_record_bit_for_bit(tmp_path):
    data = records(1234)
    w = write_log(tmp_path / "a.fswlog", data)
    log = read_log(tmp_path / "a.fswlog")
    assert log.complete and log.trailing_bytes == 0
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

    def gated(i):
        waiting.set()
        gate.wait()
        real(i)

    w._write_block = gated
    t = tel.Telemetry(live, w)
    rec = LAYOUT.new_buffer()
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
    assert read_log(tmp_path / "a.fswlog").records.shape[0] == 600 + 100 + 2000
