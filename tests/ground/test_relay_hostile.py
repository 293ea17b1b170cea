"""The relay against a hostile or changing source (issue 11 review): a Motive that
restarts with other rigid-body ids, model definitions that change mid-run, two bodies
of one name in a frame. Each must never put one body's pose on another platform as
tracked. Real NatNet bytes over loopback (hil's Motive emulator, the relay's NatNet
source), real UDP for the pose packets."""

from __future__ import annotations

import socket
import struct
import time
import types

import pytest

pytest.importorskip("natnet")

from flightsw.wire import pack_pose  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from ground.relay import Body, Frame  # noqa: E402
from ground.relay.natnet_source import NatNetSource  # noqa: E402
from ground.relay.relay import Relay  # noqa: E402
from hil.wire.natnet import NatNetServer, RigidBody, pack_modeldef  # noqa: E402

RED_X, BLUE_X = 1.0, 2.0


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
