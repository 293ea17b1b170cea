"""The relay against a hostile or changing source (issue 11 review): a Motive that
restarts with other rigid-body ids, model definitions that change mid-run, two bodies
of one name in a frame: each must never put one body's pose on another platform as
tracked; clock files with values no clock has, or that are not files (a FIFO, 2 MiB). Real NatNet bytes over loopback (hil's Motive emulator, the relay's NatNet
source), real UDP for the pose packets."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
import types

import pytest

pytest.importorskip("natnet")

from flightsw.wire import pack_pose  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from ground.relay import Body, Frame  # noqa: E402
from ground.relay.natnet_source import NatNetSource  # noqa: E402
from ground.relay.clockfile import read_offsets  # noqa: E402
from ground.relay.relay import Relay  # noqa: E402
from ground.relay.status import read_status  # noqa: E402
from hil.wire.natnet import NatNetServer, RigidBody, pack_modeldef  # noqa: E402

RED_X, BLUE_X = 1.0, 2.0
NOW = 1.8e9


def _section(port):
    return types.SimpleNamespace(server="127.0.0.1", local="127.0.0.1", command_port=port,
                                 data_port=0, multicast=False, multicast_group="239.255.42.99")


def _frames(server, source, n, t0=0.0):
    """``n`` frames streamed one by one, each read back: [(name, x) of its tracked
    bodies]."""
    got = []
    for i in range(n):
        server.send_frame(t0 + 0.01 * i)
        f = source.next_frame(1.0)
        if f is not None:
            got.append([(b.name, b.position[0]) for b in f.bodies if b.tracked])
    return got


def _wrong(frames):
    """Tracked bodies named red or blue at the other's position."""
    return [b for f in frames for b in f
            if (b[0] == "red" and b[1] != RED_X) or (b[0] == "blue" and b[1] != BLUE_X)]


def test_motive_restarted_with_other_ids_never_swaps_bodies():
    first = NatNetServer("127.0.0.1", 0, [RigidBody("red", 1, (RED_X, 0, 0)),
                                          RigidBody("blue", 2, (BLUE_X, 0, 0))])
    port = first.address[1]
    src = NatNetSource(_section(port))
    second = None
    try:
        src.open()
        assert src.decoder.names == {1: "red", 2: "blue"}
        before = _frames(first, src, 5)
        assert len(before) == 5 and not _wrong(before)
        first.close()
        # Motive back on the same port, its bodies created in the other order
        second = NatNetServer("127.0.0.1", port, [RigidBody("blue", 1, (BLUE_X, 0, 0)),
                                                  RigidBody("red", 2, (RED_X, 0, 0))])
        deadline = time.monotonic() + 10.0
        while not second.clients and time.monotonic() < deadline:
            src.next_frame(0.1)          # the relay's silence -> NAT_CONNECT again
        assert second.clients, "the source never reconnected"
        after = _frames(second, src, 30)
        assert _wrong(after) == []
        # every frame of the new stream read (numbers from 1 again: not "out of order")
        assert len(after) == 30 and src.counters["out_of_order"] == 0
        # ... and the names are back once the new definitions came
        assert ("red", RED_X) in after[-1] and ("blue", BLUE_X) in after[-1]
        assert src.counters["modeldefs"] == 2
    finally:
        src.close()
        first.close()
        if second is not None:
            second.close()


def test_model_definitions_changed_mid_run_never_swap_bodies():
    bodies = [RigidBody("red", 1, (RED_X, 0, 0)), RigidBody("blue", 2, (BLUE_X, 0, 0))]
    server = NatNetServer("127.0.0.1", 0, bodies)
    src = NatNetSource(_section(server.address[1]))
    try:
        src.open()
        assert not _wrong(_frames(server, src, 3))
        # the ids reassigned in Motive: the frame that says so already carries them
        server.bodies[:] = [RigidBody("blue", 1, (BLUE_X, 0, 0)),
                            RigidBody("red", 2, (RED_X, 0, 0))]
        server._modeldef = pack_modeldef(server.bodies)
        server.send_frame(1.0, models_changed=True)
        changed = src.next_frame(1.0)
        # under the old names, so untracked until the new definitions come
        assert [(b.name, b.tracked, b.quality) for b in changed.bodies] == \
            [("red", False, 0.0), ("blue", False, 0.0)]
        after = _frames(server, src, 20, t0=1.01)
        assert len(after) == 20 and _wrong(after) == []
        assert ("red", RED_X) in after[-1] and src.counters["modeldefs"] == 2
    finally:
        src.close()
        server.close()


def test_two_bodies_of_one_name_send_untracked(tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        (tmp_path / "g.toml").write_text(
            f'[ground]\nclock_file = "{tmp_path / "clock.json"}"\n'
            f'[[platform]]\nname = "red"\naddress = "127.0.0.1"\nport = 7700\nkey_file = ""\n'
            f'config = ""\npose_port = {rx.getsockname()[1]}\n[relay]\ntime = "source"\n')
        relay = Relay(load_ground_config(tmp_path / "g.toml"), {"red": None}, out)
        q = (0.0, 0.0, 0.0, 1.0)
        relay.handle(Frame(5.0, time.perf_counter_ns(), 5.0, 1,
                           [Body("red", True, (RED_X, 0.0, 0.0), q, None),
                            Body("red", True, (9.0, 9.0, 0.0), q, None)], None))
        assert rx.recv(256) == pack_pose(1, 1, 5.0, 0.0, 0.0, 0.0, 0.0, False)
        relay.handle(Frame(5.01, time.perf_counter_ns(), 5.01, 2,
                           [Body("red", True, (RED_X, 0.0, 0.0), q, None)], None))
        pkt = rx.recv(256)
        assert struct.unpack_from("<d", pkt, 24)[0] == RED_X and pkt[5] & 1
        st = relay.status("running", None, "natnet", now=6.0)
        assert st["source"]["duplicate_names"] == 1
        assert st["platforms"]["red"]["untracked_out"] == 1
        assert st["platforms"]["red"]["poses_out"] == 1
        assert any("shared a name" in w for w in st["warnings"])
    finally:
        rx.close()
        out.close()


# -- the clock file: values no clock has, files that are not one -----------------------

def _clock(tmp_path, entry, name="clock.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"version": 1, "written_at": 0.0, "platforms": {"red": entry}}))
    return path


@pytest.mark.parametrize("entry, stamp_s, warning", [
    # no measured_at: its drift was extrapolated from 1970 (20 ppm: 11 hours off)
    ({"offset_s": 37.5, "drift_ppm": 20.0}, None, "clock offset unknown"),
    ({"offset_s": 1e300, "measured_at": NOW - 1.0}, None, "clock offset unknown"),
    # measured "in the future" (the ground's clock stepped back): drift not applied
    ({"offset_s": 37.5, "measured_at": NOW + 1000.0, "drift_ppm": 50.0}, 37.5, "future"),
    ({"offset_s": 37.5, "measured_at": NOW - 1.0, "drift_ppm": 1e300}, 37.5, "ignored"),
    ({"offset_s": 37.5, "measured_at": NOW - 10.0, "drift_ppm": 20.0}, 37.5 + 20e-6 * 10.0,
     None),
])
def test_clock_file_values_no_clock_has_are_not_applied(tmp_path, entry, stamp_s, warning):
    offsets, warnings, _ = read_offsets(_clock(tmp_path, entry), ["red"], NOW)
    off = offsets["red"]
    if stamp_s is None:
        assert off is None
    else:
        assert abs(off.to_platform(NOW) - NOW - stamp_s) < 1e-6
    if warning is None:
        assert warnings["red"] is None
    else:
        assert warning in warnings["red"]


def test_clock_and_status_files_that_are_not_files_never_block_or_fill_memory(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    huge = tmp_path / "huge.json"          # valid JSON, 2 MiB: bounded, not read whole
    huge.write_text(json.dumps({"version": 1, "platforms": {"red": {
        "offset_s": 1.0, "measured_at": NOW}}, "pad": "x" * (2 << 20)}))
    results = {}

    def read():
        results["fifo"] = read_offsets(fifo, ["red"], NOW)
        results["status"] = read_status(fifo)

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(5.0)
    blocked = t.is_alive()
    if blocked:                             # let the old reader go: a writer comes
        fd = os.open(fifo, os.O_WRONLY)
        os.close(fd)
        t.join(5.0)
    assert not blocked, "reading a FIFO as the clock/status file blocked its reader"
    assert results["fifo"][0] == {"red": None} and "not a regular file" in results["fifo"][2][0]
    assert results["status"] is None
    offsets, _, file_warnings = read_offsets(huge, ["red"], NOW)
    assert offsets == {"red": None} and "larger than" in file_warnings[0]
    assert read_status(huge) is None


# -- calibrate: a mirrored points file ---------------------------------------------------

@pytest.mark.parametrize("mirror", ["swap_xy", "negate_y"])
def test_calibrate_refuses_mirrored_table_points(tmp_path, mirror):
    """Table points listed mirrored against the mocap's (x and y swapped, or y negated:
    a left-handed table frame), all on the table's plane: before, a perfect fit (rms 0)
    by a rotation that turns the table over, printed with exit 0 and a warning about
    --up; the relay with that matrix reversed the sign of every heading."""
    table = [[0.0, 0.0], [3.0, 0.0], [3.0, 2.0], [0.0, 2.0], [1.2, 0.7]]
    mocap = [[x * 1000.0, y * 1000.0, 0.0] for x, y in table]    # mm, z up: the identity
    listed = ([[y, x] for x, y in table] if mirror == "swap_xy"
              else [[x, -y] for x, y in table])
    f = tmp_path / "points.toml"
    f.write_text('units = "mm"\nup = "z"\n' + "".join(
        f"[[point]]\nmocap = {m!r}\ntable = {t!r}\n" for m, t in zip(mocap, listed)))
    r = subprocess.run([sys.executable, "-m", "ground", "relay", "calibrate", str(f)],
                       capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert r.returncode == 2 and r.stdout == "", r.stdout
    assert len(r.stderr.splitlines()) == 1 and "mirror image" in r.stderr
    # the unmirrored listing of the same points still solves, exactly
    f.write_text('units = "mm"\nup = "z"\n' + "".join(
        f"[[point]]\nmocap = {m!r}\ntable = {t!r}\n" for m, t in zip(mocap, table)))
    r = subprocess.run([sys.executable, "-m", "ground", "relay", "calibrate", str(f),
                        "--json"], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert r.returncode == 0 and json.loads(r.stdout)["tilt_deg"] == pytest.approx(0.0, abs=1e-9)


def test_datagrams_from_another_host_than_motive_are_counted_and_dropped():
    """A frame from another host (127.0.0.2 here; Motive is 127.0.0.1) at the relay's
    socket, with a newer frame number and another pose: counted ``foreign``, never a
    frame; Motive's own go on."""
    from hil.wire.natnet import pack_frame

    server = NatNetServer("127.0.0.1", 0, [RigidBody("red", 1, (RED_X, 0, 0))])
    src = NatNetSource(_section(server.address[1]))
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        stray.bind(("127.0.0.2", 0))
        src.open()
        assert _frames(server, src, 2) == [[("red", RED_X)], [("red", RED_X)]]
        forged = pack_frame(10_000, 5.0, [RigidBody("red", 1, (BLUE_X, 0, 0))])
        for client in server.clients:
            for _ in range(3):
                stray.sendto(forged, client)
        assert src.next_frame(0.3) is None
        assert src.counters["foreign"] == 3
        assert _frames(server, src, 2, t0=1.0) == [[("red", RED_X)], [("red", RED_X)]]
        assert src.counters["drops"] == 0
    finally:
        stray.close()
        src.close()
        server.close()
