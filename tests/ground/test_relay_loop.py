"""The relay's per-frame path (ground.relay.relay.Relay) with frames made here: the
exact packets on real UDP sockets (bytes, seq, flags, tag), the capture time by
relay.time and the clock file, UNTRACKED for a lost or untracked body, unknown bodies
counted by name, send errors counted, the latency recorded; the NatNet decoder's
bounded reads."""

from __future__ import annotations

import json
import math
import socket
import struct
import time

import pytest

from flightsw.wire import pack_pose, pose_key, pose_tag, sign_pose
from ground.config import load_ground_config
from ground.relay import Body, Frame
from ground.relay.relay import LATENCY_RING, MAX_UNKNOWN_NAMES, Relay
from ground.relay.status import read_status, write_status

KEY = bytes(range(32))


@pytest.fixture
def rig(tmp_path):
    socks = {}
    for n in ("red", "black"):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
        socks[n] = s
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def make(relay_extra="", black_addr="127.0.0.1", clock=None):
        clock_file = tmp_path / "clock.json"
        if clock is not None:
            clock_file.write_text(json.dumps(clock))
        text = (f'[ground]\nclock_file = "{clock_file}"\n'
                f'[[platform]]\nname = "red"\naddress = "10.9.9.9"\nport = 7700\nkey_file = ""\n'
                f'config = ""\npose_address = "127.0.0.1"\npose_port = {socks["red"].getsockname()[1]}\n'
                f'body_id = 7\nrigid_body = "RB1"\n'
                f'[[platform]]\nname = "black"\naddress = "{black_addr}"\nport = 7700\n'
                f'key_file = ""\nconfig = ""\npose_port = {socks["black"].getsockname()[1]}\n'
                f'[relay]\n{relay_extra}\n')
        (tmp_path / "g.toml").write_text(text)
        cfg = load_ground_config(tmp_path / "g.toml")
        return cfg

    yield make, socks, out
    for s in (*socks.values(), out):
        s.close()


def frame(bodies, t=1000.0, src=float("nan"), number=-1):
    return Frame(t, time.perf_counter_ns(), src, number, bodies, None)


def body(name, pos=(0.0, 0.0, 0.0), quat=(0.0, 0.0, 0.0, 1.0), tracked=True, planar=None,
         quality=1.0):
    return Body(name, tracked, pos, quat, planar, quality)


def test_exact_packets_signed_and_unsigned(rig):
    make, socks, out = rig
    cfg = make()
    relay = Relay(cfg, {"red": KEY, "black": None}, out)
    yaw = 0.7
    q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    relay.handle(frame([body("RB1", (1.25, -0.5, 0.3), q, quality=0.75),
                        body("black", planar=(0.1, 0.2, 0.3))]))
    red = socks["red"].recv(256)
    counter = int.from_bytes(red[56:64], "little")
    expect = sign_pose(pack_pose(7, 1, 1000.0, 1.25, -0.5, yaw, 0.75, True), pose_key(KEY),
                       counter)
    # theta from the quaternion goes through atan2: compare it by value, the rest by bytes
    th = struct.unpack_from("<d", red, 40)[0]
    assert abs(th - yaw) < 1e-12
    assert red[:40] == expect[:40] and red[48:56] == expect[48:56]
    assert red[64:] == pose_tag(pose_key(KEY), red[:64])
    assert abs(counter - time.time_ns() // 1000) < 10_000_000      # microseconds of now
    black = socks["black"].recv(256)
    assert black == pack_pose(1, 1, 1000.0, 0.1, 0.2, 0.3, 1.0, True)     # unsigned, as given
    # seq per platform, counter increasing even within one microsecond
    relay.handle(frame([body("RB1", planar=(1.0, 2.0, 3.0)), body("black", planar=(0, 0, 0))]))
    relay.handle(frame([body("RB1", planar=(1.0, 2.0, 3.0)), body("black", planar=(0, 0, 0))]))
    r2, r3 = socks["red"].recv(256), socks["red"].recv(256)
    c2, c3 = (int.from_bytes(r[56:64], "little") for r in (r2, r3))
    assert struct.unpack_from("<I", r2, 8)[0] == 2 and struct.unpack_from("<I", r3, 8)[0] == 3
    assert counter < c2 < c3
    assert r3 == sign_pose(pack_pose(7, 3, 1000.0, 1.0, 2.0, 3.0), pose_key(KEY), c3)
    assert [struct.unpack_from("<I", socks["black"].recv(256), 8)[0] for _ in range(2)] == [2, 3]
    assert relay.outs[0].counters() == {"poses_out": 3, "untracked_out": 0, "lost": 0,
                                        "send_errors": 0}


def test_lost_untracked_unknown_and_latency(rig):
    make, socks, out = rig
    relay = Relay(make(), {"red": None, "black": None}, out)
    untracked = pack_pose(7, 1, 1000.0, 0.0, 0.0, 0.0, 0.0, False)
    # red lost (absent), black untracked (its pose must not be sent), two unknown bodies
    relay.handle(frame([body("black", planar=(5.0, 5.0, 1.0), tracked=False),
                        body("ghost"), body("ghost2")]))
    assert socks["red"].recv(256) == untracked
    assert socks["black"].recv(256) == pack_pose(1, 1, 1000.0, 0.0, 0.0, 0.0, 0.0, False)
    # non-finite from the source: untracked too, never NaN on the wire
    relay.handle(frame([body("RB1", planar=(math.nan, 0.0, 0.0)), body("ghost")]))
    assert socks["red"].recv(256) == pack_pose(7, 2, 1000.0, 0, 0, 0, 0.0, False)
    st = relay.status("running", None, "test", now=1000.0)
    assert st["source"]["unknown_bodies"] == 3 and st["source"]["unknown_names"] == ["ghost", "ghost2"]
    assert {k: st["platforms"]["red"][k] for k in ("poses_out", "untracked_out", "lost")} == \
        {"poses_out": 0, "untracked_out": 2, "lost": 1}
    assert {k: st["platforms"]["black"][k] for k in ("poses_out", "untracked_out", "lost")} == \
        {"poses_out": 0, "untracked_out": 2, "lost": 1}
    assert st["platforms"]["red"]["last_tracked_age_s"] is None
    lat = st["latency_us"]
    assert lat["n"] == 2 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    # the names kept are bounded, the count is not
    relay.handle(frame([body(f"n{i}") for i in range(100)]))
    assert len(relay.unknown_names) == MAX_UNKNOWN_NAMES and relay.unknown_bodies == 103
    # the ring is bounded: n counts every frame, the percentiles the last LATENCY_RING
    for _ in range(LATENCY_RING + 5):
        relay.handle(frame([]))
    assert relay.latency()["n"] == 3 + LATENCY_RING + 5


def test_capture_time_clock_file_and_source_time(rig, tmp_path):
    make, socks, out = rig
    now = time.time()
    clock = {"version": 1, "written_at": now, "platforms": {
        "red": {"offset_s": 37.5, "measured_at": now - 10.0, "drift_ppm": 100.0, "warning": None},
        "black": {"offset_s": -2.0, "measured_at": now - 600, "drift_ppm": None, "warning": None}}}
    relay = Relay(make(clock=clock), {"red": None, "black": None}, out)
    relay.refresh_clock(now=now)
    relay.handle(frame([body("RB1", planar=(1, 2, 3)), body("black", planar=(1, 2, 3))], t=now))
    red_t = struct.unpack_from("<d", socks["red"].recv(256), 16)[0]
    black_t = struct.unpack_from("<d", socks["black"].recv(256), 16)[0]
    assert red_t == now + 37.5 + 100.0e-6 * (now - (now - 10.0))
    assert black_t == now - 2.0
    st = relay.status("running", None, "test", now=now)
    assert st["platforms"]["red"]["clock_offset_s"] == 37.5
    assert st["platforms"]["red"]["clock_warning"] is None
    assert st["platforms"]["black"]["clock_warning"] == "clock offset stale (600 s)"
    # no clock file: the ground's time, and a warning each
    (tmp_path / "clock.json").unlink()
    relay.refresh_clock()
    relay.handle(frame([body("RB1", planar=(1, 2, 3))], t=1000.0))
    assert struct.unpack_from("<d", socks["red"].recv(256), 16)[0] == 1000.0
    st = relay.status("running", None, "test")
    assert st["platforms"]["red"]["clock_warning"] == "clock offset unknown"
    assert any(w.startswith("clock offset unknown: no ") for w in st["warnings"])
    # time = "source": the frame's own time, whatever the clock file says
    src = Relay(make('time = "source"', clock=clock), {"red": None, "black": None}, out)
    src.refresh_clock()
    src.handle(frame([body("RB1", planar=(1, 2, 3))], t=1000.0, src=12.25))
    assert struct.unpack_from("<d", socks["red"].recv(256), 16)[0] == 12.25
    assert src.status("running", None, "t")["platforms"]["red"]["clock_warning"] is None


def test_send_errors_counted_not_raised(rig):
    make, socks, out = rig
    # broadcast without SO_BROADCAST: sendto fails (EACCES) every time
    relay = Relay(make(black_addr="255.255.255.255"), {"red": None, "black": None}, out)
    relay.handle(frame([body("RB1", planar=(1, 2, 3)), body("black", planar=(1, 2, 3))]))
    assert relay.outs[1].counters() == {"poses_out": 0, "untracked_out": 0, "lost": 0,
                                        "send_errors": 1}
    assert relay.outs[0].poses_out == 1 and socks["red"].recv(256)


def test_status_file_atomic_and_read(tmp_path):
    p = tmp_path / "relay.json"
    assert read_status(p) is None
    write_status(p, {"version": 1, "state": "running", "written_at": time.time() - 3})
    st = read_status(p)
    assert st["state"] == "running" and 2.5 < st["age_s"] < 60
    assert [x.name for x in tmp_path.iterdir()] == ["relay.json"]     # no temporary left
    p.write_text('{"version": 99}')
    assert read_status(p) is None
    p.write_text("{half")
    assert read_status(p) is None


def test_natnet_decoder_bounded_on_bad_counts():
    pytest.importorskip("natnet")
    from ground.relay.natnet_source import NatNetDecoder

    counters = {}
    dec = NatNetDecoder(counters, version=(3, 1, 0, 0), names={1: "red"})
    # a model definition of one device whose channel count is 2**32 - 1: the library
    # would read four billion empty strings; a frame whose rigid-body count is 2**32 - 1
    mdef = struct.pack("<I", 1) + struct.pack("<I", 4) + struct.pack("<I", 1) + b"d\0s\0" \
        + struct.pack("<III", 0, 0, 0xFFFFFFFF)
    frame_ = struct.pack("<IIII", 5, 0, 0, 0xFFFFFFFF)
    for mid, payload in ((5, mdef), (7, frame_), (7, b""), (9, b"x")):
        t0 = time.perf_counter()
        assert dec.feed(struct.pack("<HH", mid, len(payload)) + payload, 0.0, 0) is None
        assert time.perf_counter() - t0 < 5     # a safety net: it did not loop for ever
    assert dec.feed(b"\x07", 0.0, 0) is None
    assert dec.feed(b"\x07\x00\x09\x00abc", 0.0, 0) is None      # size field wrong
    assert counters["decode_errors"] == 5 and counters["other_messages"] == 1
    assert dec.names == {1: "red"} and counters["frames"] == 0


def test_natnet_frame_number_gaps_and_jumps():
    """A gap of k frame numbers is k drops; a jump of RESTART_FRAMES or more (a corrupt
    number, a restarted Motive) one frame_jump, not billions of drops; an older frame
    (within RESTART_FRAMES) out_of_order and not passed on."""
    pytest.importorskip("natnet")
    from ground.relay.natnet_source import RESTART_FRAMES, NatNetDecoder
    from hil.wire.natnet import RigidBody, pack_frame, pack_modeldef, pack_server_info

    bodies = [RigidBody("RB1", 1, (0.1, 0.2, 0.3))]
    counters: dict[str, int] = {}
    dec = NatNetDecoder(counters)
    dec.feed(pack_server_info(), 0.0, 0)
    dec.feed(pack_modeldef(bodies), 0.0, 0)
    numbers = [10, 11, 14, 13, 15 + RESTART_FRAMES, 2**32 - 1, 2**32 - 1 - 5, 2**32 - 2]
    passed = [n for n in numbers if dec.feed(pack_frame(n, 0.0, bodies), 0.0, 0) is not None]
    assert passed == [10, 11, 14, 15 + RESTART_FRAMES, 2**32 - 1]
    assert counters["drops"] == 2            # 12 and 13 (the late 13 is not a frame)
    assert counters["frame_jumps"] == 2 and counters["out_of_order"] == 3
    assert counters["frames"] == 5 and counters["decode_errors"] == 0


def test_status_carries_the_recording(rig, tmp_path):
    """relay.record: its counters in the status, and why it stopped among the warnings
    (a recorder that cannot write says so in the status, not only on stderr)."""
    import io

    from ground.relay.record import Recorder

    make, socks, out = rig
    relay = Relay(make(), {}, out)
    assert "record" not in relay.status("running", None, "natnet")
    (tmp_path / "not-a-recording").write_bytes(b"something else")
    relay.recorder = Recorder(str(tmp_path / "not-a-recording"), out=io.StringIO())
    doc = relay.status("running", None, "natnet")
    assert doc["record"]["records"] == 0
    assert any(w.startswith("relay.record: ") and "something else" in w for w in doc["warnings"])
    relay.recorder.close()


def test_status_write_short_writes_and_a_full_disk(tmp_path, monkeypatch):
    """os.write may write less than asked (a filesystem nearly full): the rest is
    written; when it fails (ENOSPC) the old status stays whole and no temporary file
    is left behind."""
    import errno
    import os

    path = tmp_path / "relay.json"
    write_status(path, {"version": 1, "state": "old", "written_at": 1.0})
    real = os.write
    monkeypatch.setattr(os, "write", lambda fd, b: real(fd, bytes(b[:7])))
    doc = {"version": 1, "state": "running", "written_at": 2.0, "pad": "x" * 1000}
    write_status(path, doc)
    assert json.loads(path.read_text()) == doc

    def full(fd, b):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "write", full)
    with pytest.raises(OSError):
        write_status(path, {"version": 1, "state": "new", "written_at": 3.0})
    assert json.loads(path.read_text()) == doc
    assert sorted(p.name for p in tmp_path.iterdir()) == ["relay.json"]
