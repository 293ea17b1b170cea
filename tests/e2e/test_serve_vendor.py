"""`hil serve --mocap natnet|spot` as a real process (hil.cli, hil.wire.serve,
hil.wire.vendor): the test plays the ground relay and the flight in one, a real NatNet
client library (or SPOT requests) on one side, the flight's valve frames to the board
on the other, in lockstep: one frame a tick, each answered by a valve frame.

What comes out is checked against the shim's own log (the true state each tick):
frame k carries the simulated time k * period and the state the plant had before
tick k's step (the record of tick k - 1), through the emulator's mocap frame."""

from __future__ import annotations

import json
import math
import re
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from daemon_kit import free_udp_port  # tests/e2e

from flightsw.io import read_log
from flightsw.wire import pack_checked_frame
from hil.bench.station import readline_within

natnet = pytest.importorskip("natnet")
from natnet_client_kit import Client  # noqa: E402  (tests/)

N = 8
DT = 0.002
TICKS = 26          # --duration 0.05
PUSH = [60.0, 0, 0, 0, 0, 0, 0, 0]     # one valve open: the plant moves and turns


def serve(tmp_path, *extra):
    board = free_udp_port()
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "serve", "--transport", "udp", "--udp-port",
         str(board), "--timing", "lockstep", "--duration", "0.05", "--json",
         "--start-timeout", "60", "--log", str(tmp_path / "shim.fswlog"),
         "--mocap-port", "0", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = readline_within(p, 60.0)
    # "...; NatNet 3.1 (Motive) on 127.0.0.1:PORT; ..." / "SPOT mocap on 127.0.0.1:PORT"
    where = re.search(r"(?:\(Motive\)|SPOT mocap) on 127\.0\.0\.1:(\d+);", first)
    assert where, first
    return p, board, int(where.group(1))


def valve(sock, board, seq, air=True, duties=PUSH):
    sock.sendto(pack_checked_frame(duties, air, seq), ("127.0.0.1", board))


def finish(p):
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, (out, err)
    return json.loads(out[out.index("{"):])


def quat_yaw_yup(q):
    """theta of a quaternion in a Y-up, metre mocap frame with no yaw (spec section 3)."""
    x, y, z, w = q
    m = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)])
    mt = np.array([m[0], -m[2], m[1]])        # A @ m
    return math.atan2(mt[1], mt[0])


def test_natnet_lockstep_one_frame_a_tick(tmp_path):
    p, board, port = serve(tmp_path, "--mocap", "natnet", "--mocap-frame", "up=y,units=m",
                           "--rigid-body", "red", "--extra-body", "ghost")
    vs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client = None
    try:
        valve(vs, board, 0, air=False, duties=[0.0] * N)   # the flight's actuator is up
        client = Client(port, timeout=30.0)
        client.c.request_modeldef()
        seen, seq = 0, 1
        deadline = time.monotonic() + 60
        while seen < TICKS and time.monotonic() < deadline and p.poll() is None:
            # answer each new time once, as the flight's lockstep clock does (the first
            # frame may come again until answered: the same time in a frame of a new
            # number, which a relay forwards)
            times = {f.suffix.timestamp for f in list(client.frames)}
            if len(times) > seen:
                seen = len(times)
                valve(vs, board, seq)
                seq += 1
                continue
            time.sleep(0.0005)
        res = finish(p)
    finally:
        vs.close()
        if client is not None:
            client.close()
        if p.poll() is None:
            p.kill()
    assert (res["ended"], res["ticks"]) == ("duration", TICKS)
    assert [(b.name, b.id_num) for b in client.descs[0].rigid_bodies] == [("red", 1),
                                                                          ("ghost", 2)]
    numbers = [f.prefix.frame_number for f in client.frames]
    assert numbers == list(range(1, len(numbers) + 1))     # every frame a new number
    frames = {}
    for f in client.frames:                  # by tick: the first frame of each time
        frames.setdefault(round(f.suffix.timestamp / DT) + 1, f)
    assert sorted(frames) == list(range(1, TICKS + 1))
    repeats = [f for f in client.frames if f.suffix.timestamp == 0.0][1:]
    assert all(f.rigid_bodies == frames[1].rigid_bodies for f in repeats)   # the same pose
    log = read_log(tmp_path / "shim.fswlog")
    x, y, th = log.column("true_x"), log.column("true_y"), log.column("true_theta")
    assert np.ptp(x) > 0 and np.ptp(th) > 0        # it moved: the check below means something
    for k in range(1, TICKS):
        f = frames[k + 1]
        assert f.suffix.timestamp == pytest.approx(k * DT, abs=1e-12)
        red = {b.id_num: b for b in f.rigid_bodies}[1]
        assert red.tracking_valid and 2 in {b.id_num for b in f.rigid_bodies}
        # Y-up metres: x_m = x, z_m = -y, y_m = 0 (the table's height)
        assert red.pos == (np.float32(x[k - 1]), np.float32(0.0), np.float32(-y[k - 1]))
        assert quat_yaw_yup(red.rot) == pytest.approx(math.remainder(th[k - 1], 2 * math.pi),
                                                      abs=1e-6)


def test_spot_lockstep_a_request_gets_the_ticks_frame(tmp_path):
    p, board, port = serve(tmp_path, "--mocap", "spot", "--rigid-body", "black")
    vs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rq = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rq.settimeout(0.05)
    answers = []
    try:
        valve(vs, board, 0, air=False, duties=[0.0] * N)
        seq = 1
        deadline = time.monotonic() + 60
        while len(answers) < TICKS and time.monotonic() < deadline and p.poll() is None:
            rq.sendto(b"\x00", ("127.0.0.1", port))
            try:
                data = rq.recv(2048)
            except socket.timeout:
                continue
            assert len(data) == 104
            v = struct.unpack("<13d", data)
            if not answers or v[0] > answers[-1][0]:     # a new time: the relay forwards it
                answers.append(v)
                valve(vs, board, seq)
                seq += 1
        res = finish(p)
    finally:
        vs.close()
        rq.close()
        if p.poll() is None:
            p.kill()
    assert (res["ended"], res["ticks"]) == ("duration", TICKS)
    log = read_log(tmp_path / "shim.fswlog")
    x, y, th = log.column("true_x"), log.column("true_y"), log.column("true_theta")
    assert [a[0] for a in answers] == [k * DT for k in range(TICKS)]
    for k in range(1, TICKS):
        a = answers[k]
        assert a[1:4] == (0.0, 0.0, 0.0) and a[7:] == (0.0,) * 6     # red still, arm zeros
        assert a[4:7] == (x[k - 1], y[k - 1], math.remainder(th[k - 1], 2 * math.pi))


@pytest.mark.parametrize("argv, message", [
    (["--mocap", "natnet", "--platform", "127.0.0.1:1"], "--platform: expected with --mocap pose"),
    (["--mocap", "spot", "--extra-body", "x"], "--extra-body: expected with --mocap natnet"),
    (["--mocap", "natnet", "--mocap-frame", "up=x"], "--mocap-frame: up: expected 'y' or 'z'"),
    (["--mocap", "spot", "--rigid-body", "blue"], "--rigid-body: expected 'red'"),
    (["--mocap", "natnet", "--sign-key", "k"], "--sign-key: expected with --mocap pose"),
    (["--lose-at", "3", "--platform", "127.0.0.1:1"], "--lose-at: expected with --mocap natnet"),
    ([], "--platform: expected HOST:PORT with --mocap pose"),
])
def test_bad_options_one_line_exit_2(argv, message):
    p = subprocess.run([sys.executable, "-m", "hil", "serve", *argv], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.count("\n") == 1 and message in p.stderr, p.stderr


def test_sign_key_signs_the_pose_packets(tmp_path):
    """--mocap pose --sign-key FILE: 72-byte packets, the tag of the key derived from
    the link key file (flightsw.wire.pose_key), counters increasing."""
    from flightsw.keyfile import new_key
    from flightsw.wire import POSE_FLAG_SIGNED, pose_key, pose_tag, unpack_pose

    link = new_key()
    kf = tmp_path / "red.key"
    kf.write_text(link.hex() + "\n")
    kf.chmod(0o600)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.05)
    board = free_udp_port()
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "serve", "--transport", "udp", "--udp-port", str(board),
         "--timing", "lockstep", "--duration", "0.01", "--json", "--start-timeout", "60",
         "--platform", f"127.0.0.1:{rx.getsockname()[1]}", "--sign-key", str(kf)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    vs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got = []
    try:
        assert "signed poses to 127.0.0.1:" in readline_within(p, 60.0)
        valve(vs, board, 0, air=False, duties=[0.0] * N)
        seq, times = 1, set()
        deadline = time.monotonic() + 60
        while len(times) < 6 and time.monotonic() < deadline and p.poll() is None:
            try:
                data = rx.recv(256)
            except socket.timeout:
                continue
            got.append(data)
            t = unpack_pose(data).time
            if t not in times:
                times.add(t)
                valve(vs, board, seq)
                seq += 1
        res = finish(p)
    finally:
        vs.close()
        rx.close()
        if p.poll() is None:
            p.kill()
    assert (res["ended"], res["ticks"]) == ("duration", 6)
    key = pose_key(link)
    counters = []
    for data in got:
        assert len(data) == 72 and data[5] & POSE_FLAG_SIGNED
        assert pose_tag(key, data[:64]) == data[64:]
        counters.append(int.from_bytes(data[56:64], "little"))
    # strictly increasing, but for the first pose's repeats (the same bytes again)
    assert sorted(set(counters)) == [c for i, c in enumerate(counters)
                                      if i == 0 or c != counters[i - 1]]


def test_sign_key_refused_one_line(tmp_path):
    kf = tmp_path / "open.key"
    kf.write_text("00" * 32 + "\n")
    kf.chmod(0o644)
    p = subprocess.run([sys.executable, "-m", "hil", "serve", "--platform", "127.0.0.1:9",
                        "--sign-key", str(kf)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == "" and p.stderr.count("\n") == 1
    assert "--sign-key: " in p.stderr and "expected mode 0600" in p.stderr, p.stderr


def test_natnet_real_time(tmp_path):
    """--timing realtime: the clock starts at the flight's first frame with the air
    bearing on, a frame a tick goes to the connected client stamped with the tick's
    simulated time and carrying the state the log records for that time; the serving
    ends when the frames stop (the board's watchdog + 0.5 s)."""
    board = free_udp_port()
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "serve", "--transport", "udp", "--udp-port", str(board),
         "--timing", "realtime", "--json", "--start-timeout", "60", "--mocap", "natnet",
         "--mocap-port", "0", "--log", str(tmp_path / "shim.fswlog")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    vs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client = None
    try:
        first = readline_within(p, 60.0)
        port = int(re.search(r"\(Motive\) on 127\.0\.0\.1:(\d+);", first).group(1))
        client = Client(port, timeout=30.0)
        for seq in range(200):                     # a flight's frames, about 0.4 s of them
            valve(vs, board, seq)
            time.sleep(DT)
        client.wait(client.frames, 20)
        res = finish(p)                            # ends 2.5 s after the last frame
    finally:
        vs.close()
        if client is not None:
            client.close()
        if p.poll() is None:
            p.kill()
    assert res["ended"] == "flight ended"
    log = read_log(tmp_path / "shim.fswlog")
    t = list(log.column("t"))
    x, th = log.column("true_x"), log.column("true_theta")
    frames = list(client.frames)
    assert [f.prefix.frame_number for f in frames] == list(range(frames[0].prefix.frame_number,
                                                                 frames[0].prefix.frame_number
                                                                 + len(frames)))
    assert np.all(np.diff([f.suffix.timestamp for f in frames]) > 0)
    for f in frames:
        k = t.index(f.suffix.timestamp)            # the tick of that simulated time
        (body,) = f.rigid_bodies
        assert body.tracking_valid and body.pos[0] == np.float32(x[k])
        # up = z (the default frame): theta is the quaternion's angle about z
        qx, qy, qz, qw = body.rot
        assert 2 * math.atan2(qz, qw) == pytest.approx(math.remainder(th[k], 2 * math.pi),
                                                       abs=1e-6)
