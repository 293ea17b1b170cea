"""relay.record and relay.source = "replay": the recording's bytes as flightsw.wire
lays them out, replays of SPOT, NatNet and motioncapture recordings decoded again by
their sources' decoders, the pace, truncated and corrupt files ending cleanly, and a
recorder that never raises (a full disk, a full buffer, a file of something else)."""

from __future__ import annotations

import json
import math
import struct
from types import SimpleNamespace

import pytest

from flightsw.wire import RECORDING_MAGIC, pack_spot_mocap
from ground.config import ReplaySection
from ground.relay.frames import SourceError
from ground.relay.record import Recorder
from ground.relay.replay_source import ReplaySource
from ground.relay.spot_source import SpotDecoder


class FakeSource:
    def __init__(self, kind, desc):
        self.kind, self.desc = kind, desc

    def describe(self):
        return self.desc


def spot_frames(n, t0=50.0, dt=0.002, arrival0=1000.0, gap=None):
    d = SpotDecoder({}, {0: "red", 1: "black"})
    out = []
    for k in range(n):
        raw = pack_spot_mocap([t0 + k * dt, 0.1 * k, 0.2, 0.3, -0.1 * k, 0.5, 0.6] + [0.0] * 6)
        arrival = arrival0 + (gap if gap else dt) * k
        out.append(d.feed(raw, arrival, 0))
    return out, d


def record(path, kind, desc, frames, **kw):
    rec = Recorder(str(path), **kw)
    rec.begin(FakeSource(kind, desc))
    for f in frames:
        rec.add(f)
    rec.close()
    return rec


def replay_all(path, speed=0.0):
    src = ReplaySource(ReplaySection(file=str(path), speed=speed))
    src.open()
    out = []
    for _ in range(100000):
        f = src.next_frame(1.0)
        if f is None and src.finished:
            break
        if f is not None:
            out.append(f)
    src.close()
    return out, src


def test_layout_bytes(tmp_path):
    frames, d = spot_frames(3)
    p = tmp_path / "r.rec"
    rec = record(p, "spot", d.describe(), frames)
    data = p.read_bytes()
    assert data[:8] == RECORDING_MAGIC == b"FSWREC1\n"
    (n,) = struct.unpack_from("<I", data, 8)
    doc = json.loads(data[12:12 + n])
    assert doc["version"] == 1 and doc["kind"] == "spot"
    assert doc["describe"] == {"names": {"0": "red", "1": "black"}, "lost_after": 2}
    off = 12 + n
    for f in frames:
        length, arrival = struct.unpack_from("<Id", data, off)
        assert (length, arrival) == (104, f.arrival)
        assert data[off + 12:off + 12 + 104] == f.raw
        off += 12 + 104
    assert off == len(data)
    assert rec.counters == {"records": 3, "bytes": len(data), "dropped": 0,
                            "not_recorded": 0, "write_errors": 0, "headers": 1}


def test_spot_replay_fast_and_source_time(tmp_path):
    frames, d = spot_frames(500)
    p = tmp_path / "r.rec"
    record(p, "spot", d.describe(), frames)
    got, src = replay_all(p)
    assert len(got) == 500 and src.counters["frames"] == 500 and src.counters["records"] == 500
    assert src.record_kind == "spot" and src.finished
    for a, b in zip(frames, got):
        assert b.source_time == a.source_time and b.raw == a.raw
        assert [(x.name, x.planar) for x in b.bodies] == [(x.name, x.planar) for x in a.bodies]
    assert src.counters["truncated"] == 0 and src.counters["corrupt"] == 0


def test_replay_pace(tmp_path):
    # two frames recorded 1 s apart: at speed 1 the second is not due at once; at
    # speed 1000 it comes within a 2 s wait
    frames, d = spot_frames(2, gap=1.0)
    p = tmp_path / "r.rec"
    record(p, "spot", d.describe(), frames)
    src = ReplaySource(ReplaySection(file=str(p), speed=1.0))
    src.open()
    assert src.next_frame(0.0) is not None
    assert src.next_frame(0.0) is None and not src.finished
    src.close()
    src = ReplaySource(ReplaySection(file=str(p), speed=1000.0))
    src.open()
    assert src.next_frame(2.0) is not None and src.next_frame(2.0) is not None
    assert src.next_frame(2.0) is None and src.finished
    src.close()


def test_a_long_pause_or_a_clock_step_back_never_stalls_a_replay(tmp_path):
    """Recorded arrivals 1e6 s apart (a relay left recording over a weekend with its
    source away) or going backwards (its clock stepped): at speed 1 the replay does not
    wait them out, it starts its pace again (pace_resets); a gap of 0.002 s is kept."""
    frames, d = spot_frames(4)
    frames[2].arrival += 1e6            # 1e6 s after the second frame
    frames[3].arrival = frames[2].arrival - 50.0     # then 50 s back
    p = tmp_path / "r.rec"
    record(p, "spot", d.describe(), frames)
    src = ReplaySource(ReplaySection(file=str(p), speed=1.0))
    src.open()
    got = []
    for _ in range(4):
        f = src.next_frame(2.0)         # each due within 2 s (the first gap: 2 ms)
        assert f is not None
        got.append(f.source_time)
    assert got == [50.0, 50.002, 50.004, 50.006]
    assert src.counters["pace_resets"] == 2
    assert src.next_frame(2.0) is None and src.finished
    src.close()


def test_truncated_and_corrupt_end_cleanly(tmp_path):
    frames, d = spot_frames(10)
    p = tmp_path / "r.rec"
    record(p, "spot", d.describe(), frames)
    whole = p.read_bytes()
    cut = tmp_path / "cut.rec"
    cut.write_bytes(whole[:-50])                      # mid-record: a killed relay
    got, src = replay_all(cut)
    assert len(got) == 9 and src.counters["truncated"] == 1 and src.counters["corrupt"] == 0
    n = struct.unpack_from("<I", whole, 8)[0]
    bad = bytearray(whole)
    struct.pack_into("<I", bad, 12 + n + 3 * 116, 0x00FFFFFF)     # the 4th record's length
    (tmp_path / "bad.rec").write_bytes(bad)
    got, src = replay_all(tmp_path / "bad.rec")
    assert len(got) == 3 and src.counters["corrupt"] == 1
    bad2 = bytearray(whole)
    struct.pack_into("<I", bad2, 12 + n + 116, 103)   # the 2nd record says 103 bytes
    (tmp_path / "bad2.rec").write_bytes(bad2)
    got, src = replay_all(tmp_path / "bad2.rec")
    # a 103-byte answer is a decode error; the next "record" starts one byte early: corrupt
    assert len(got) == 1 and src.counters["decode_errors"] == 1 and src.finished


def test_not_a_recording(tmp_path):
    p = tmp_path / "x.rec"
    p.write_bytes(b"hello world\n")
    src = ReplaySource(ReplaySection(file=str(p)))
    with pytest.raises(SourceError) as e:
        src.open()
    assert str(e.value).startswith(f"replay: {p}: expected a relay recording") and \
        "\n" not in str(e.value)
    with pytest.raises(SourceError, match="No such file"):
        ReplaySource(ReplaySection(file=str(tmp_path / "none"))).open()
    # the recorder does not append to it either: a warning, the file untouched
    out = []
    rec = Recorder(str(p), out=SimpleNamespace(write=out.append, flush=lambda: None))
    frames, d = spot_frames(2)
    rec.begin(FakeSource("spot", d.describe()))
    for f in frames:
        rec.add(f)
    rec.close()
    assert p.read_bytes() == b"hello world\n" and rec.counters["not_recorded"] == 2
    assert "expected a recording" in "".join(out)


def test_full_disk_never_raises(tmp_path):
    out = []
    rec = Recorder("/dev/full", out=SimpleNamespace(write=out.append, flush=lambda: None),
                   flush_s=0.01)
    frames, d = spot_frames(100)
    rec.begin(FakeSource("spot", d.describe()))
    for f in frames:
        rec.add(f)
    rec.close()
    assert rec.counters["write_errors"] == 1 and rec.counters["bytes"] == 0
    assert rec.warnings() == ["relay.record: /dev/full: No space left on device"]
    assert "".join(out).count("not recording from now on") == 1
    rec.add(frames[0])                          # after the stop: counted, no raise
    assert rec.counters["not_recorded"] >= 1


def test_bounded_buffer_drops(tmp_path):
    frames, d = spot_frames(100)
    # a writer that waits 1 h and a buffer of 1 KiB: 8 records of 116 B fit with the header
    rec = Recorder(str(tmp_path / "r.rec"), flush_s=3600.0, max_buffer=1024)
    rec.begin(FakeSource("spot", d.describe()))
    for f in frames:
        rec.add(f)
    assert rec.counters["dropped"] + rec.counters["records"] == 100
    assert rec.counters["dropped"] > 80
    rec.close()
    got, _ = replay_all(tmp_path / "r.rec")
    assert len(got) == rec.counters["records"]


def test_second_header_and_natnet_replay(tmp_path):
    from ground.relay.natnet_source import NatNetDecoder
    from hil.wire.natnet import RigidBody, pack_frame, pack_modeldef, pack_server_info

    bodies = [RigidBody("RB1", 1, (100.0, 200.0, 300.0), (0.0, 0.5, 0.0, math.sqrt(0.75))),
              RigidBody("RB2", 2, (-1.0, 2.0, -3.0), tracked=False)]
    c = {}
    dec = NatNetDecoder(c)
    dec.feed(pack_server_info(), 0, 0)
    dec.feed(pack_modeldef(bodies), 0, 0)
    live = [dec.feed(pack_frame(10 + k, 0.01 * k, bodies), 2000.0 + 0.01 * k, 0) for k in range(20)]
    assert all(f is not None for f in live)
    p = tmp_path / "nn.rec"
    rec = Recorder(str(p))
    rec.begin(FakeSource("natnet", dec.describe()))
    for f in live[:10]:
        rec.add(f)
    # the source opened again, its names changed: a second header, then the rest
    rec.begin(FakeSource("natnet", {**dec.describe(), "names": {"1": "chaser", "2": "RB2"}}))
    for f in live[10:]:
        rec.add(f)
    rec.close()
    got, src = replay_all(p, speed=0)
    assert src.counters["headers"] == 2 and len(got) == 20
    assert [b.name for b in got[0].bodies] == ["RB1", "RB2"]
    assert [b.name for b in got[15].bodies] == ["chaser", "RB2"]
    for a, b in zip(live, got):
        assert b.number == a.number and b.source_time == a.source_time
        assert [(x.tracked, x.position, x.quaternion) for x in b.bodies] == \
            [(x.tracked, x.position, x.quaternion) for x in a.bodies]
