"""hil's Motive emulator (hil.wire.natnet, hil.wire.vendor.NatNetRelay) read by the REAL
NatNet client library (PyPI natnet, the relay's decoder) over unicast loopback: the
hand-shake, the model definitions, frames whose rigid bodies give back the plant's
pose through the relay's transform (docs/interfaces.md, spec section 3: written here
again from its formulas, not from hil's code), tracking valid clear in a dropout, a
lost body absent, an extra body present; and the command port's answers as bytes."""

from __future__ import annotations

import math
import socket
import struct

import numpy as np
import pytest

natnet = pytest.importorskip("natnet")

from natnet_client_kit import Client  # noqa: E402  (tests/)

from hil.wire.mocapframe import parse_mocap_frame  # noqa: E402
from hil.wire.vendor import NatNetRelay  # noqa: E402

FRAME = "up=y,units=mm,yaw_deg=30,offset_m=1:2:0.5"


def table_pose(pos, quat, up="y", units="mm", yaw_deg=30.0, offset=(1.0, 2.0, 0.5)):
    """The relay's forward transform, from spec section 3: (x, y, z, theta)."""
    a = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float) if up == "y" else np.eye(3)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ a
    p = r @ (np.array(pos) * (0.001 if units == "mm" else 1.0)) + np.array(offset)
    x, y, z, w = quat
    rb = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = r @ rb @ np.array([1.0, 0.0, 0.0])
    return p[0], p[1], p[2], math.atan2(m[1], m[0])


@pytest.fixture
def relay():
    r = NatNetRelay("127.0.0.1", 0, parse_mocap_frame(FRAME), rigid_body="red",
                    extra="ghost", extra_pose=(0.4, -0.3, 1.0), lose_at=0.010)
    r.set_imperfections(dropouts=[(0.004, 0.004)], period_s=0.002)
    yield r
    r.close()


def test_hand_shake_and_model_definitions(relay):
    c = Client(relay.address[1])
    try:
        info = c.c.server_info
        assert info.application_name == "Motive"
        assert info.server_version.components == (2, 2, 0, 0)
        assert info.nat_net_protocol_version.components == (3, 1, 0, 0)
        assert relay.server.counters["connects"] == 1
        assert relay.server.clients == [c.address]
        c.c.request_modeldef()
        (d,) = c.wait(c.descs, 1)
        assert [(b.name, b.id_num) for b in d.rigid_bodies] == [("red", 1), ("ghost", 2)]
        assert [m.name for m in d.marker_sets] == ["red", "ghost"]
        # the markers' offsets in the source's unit (mm here)
        assert [m.pos for m in d.rigid_bodies[0].markers][0] == pytest.approx((100.0, 0, 0))
    finally:
        c.close()


def test_frames_give_back_the_plant_pose(relay):
    c = Client(relay.address[1])
    poses = [(0.002 * k, 1.5 + 0.01 * k, 2.5 - 0.02 * k, -3.0 + 0.9 * k) for k in range(8)]
    try:
        for t, x, y, th in poses:
            relay.send(t, x, y, th)
        frames = c.wait(c.frames, len(poses))
    finally:
        c.close()
    assert [f.prefix.frame_number for f in frames] == list(range(1, 9))
    assert [f.suffix.timestamp for f in frames] == [p[0] for p in poses]
    last_tracked = None
    for f, (t, x, y, th) in zip(frames, poses):
        bodies = {b.id_num: b for b in f.rigid_bodies}
        ghost = bodies[2]                        # the extra body: there, tracked, still
        gx, gy, gz, gth = table_pose(ghost.pos, ghost.rot)
        assert (gx, gy, gz) == pytest.approx((0.4, -0.3, 0.0), abs=1e-6)
        assert gth == pytest.approx(1.0, abs=1e-6) and ghost.tracking_valid
        if t >= 0.010:                           # lost: absent, its marker set empty
            assert 1 not in bodies and f.marker_sets[0].marker_pos_list == ()
            assert f.suffix.tracked_models_changed == (t == 0.010)
            continue
        red = bodies[1]
        if 0.004 <= t < 0.008:                   # dropout: flagged, last pose kept
            assert red.tracking_valid is False
            assert (red.pos, red.rot) == last_tracked
            continue
        assert red.tracking_valid is True
        last_tracked = (red.pos, red.rot)
        want = parse_mocap_frame(FRAME).to_mocap(x, y, th)
        # positions: the float32 of the inverse transform, exactly
        assert red.pos == tuple(np.float32(v) for v in want[0])
        assert red.rot == tuple(np.float32(v) for v in want[1])
        px, py, pz, pth = table_pose(red.pos, red.rot)
        # float32 of millimetres near 1 m: 6e-8 m apart
        assert (px, py, pz) == pytest.approx((x, y, 0.0), abs=1e-6)
        assert abs(math.remainder(pth - th, 2 * math.pi)) < 1e-6
    assert relay.sent == 8 and relay.untracked == 2 + 3     # a lost body counts too


def test_yup_metres_and_z_up(tmp_path):
    """Both axis conventions and units: the body's z_m height comes back too."""
    for spec, up, units in (("up=z,units=m,z_m=0.25", "z", "m"),
                            ("up=y,units=m,yaw_deg=-120,z_m=0.25", "y", "m")):
        f = parse_mocap_frame(spec)
        pos, quat = f.to_mocap(0.7, -1.1, 2.9)
        x, y, z, th = table_pose(pos, quat, up, units, f.yaw_deg, (0, 0, 0))
        assert (x, y, z) == pytest.approx((0.7, -1.1, 0.25), abs=1e-12)
        assert th == pytest.approx(2.9, abs=1e-12) and quat[3] >= 0.0


def _ask(port: int, msg_id: int, payload: bytes = b"", raw: bytes | None = None):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(0.5)
    try:
        s.sendto(raw if raw is not None else struct.pack("<HH", msg_id, len(payload)) + payload,
                 ("127.0.0.1", port))
        try:
            return s.recv(70000)
        except socket.timeout:
            return None
    finally:
        s.close()


def test_commands_answered_as_motive_or_refused(relay):
    port = relay.address[1]
    assert _ask(port, 2, b"FrameRate\0") == struct.pack("<HHf", 3, 4, 500.0)
    assert _ask(port, 2, b"TimelinePlay\0") == struct.pack("<HHi", 3, 4, 0)
    assert _ask(port, 2, b"SetPlaybackCurrentFrame,0\0") == struct.pack("<HHi", 3, 4, 0)
    assert _ask(port, 2, b"Bitstream,4.1\0") == struct.pack("<HHi", 3, 4, 1)
    assert _ask(port, 77) == struct.pack("<HH", 100, 0)           # unrecognized
    assert _ask(port, 10) is None                                  # keep-alive
    assert _ask(port, 6) is None                                   # no frame yet
    info = _ask(port, 0, b"Ping\0")
    assert info[:4] == struct.pack("<HH", 1, 279) and info[4:10] == b"Motive"
    assert info[260:268] == bytes((2, 2, 0, 0, 3, 1, 0, 0))
    # malformed: counted, never answered, the server goes on
    for junk in (b"", b"\x07", struct.pack("<HH", 4, 9) + b"x"):
        assert _ask(port, 0, raw=junk) is None
    assert relay.server.counters["bad_requests"] == 3
    assert _ask(port, 4)[:2] == struct.pack("<H", 5)               # model definitions
    relay.send(0.0, 1.0, 2.0, 0.0)
    assert _ask(port, 6) == relay.server.last_frame                # the last frame again
    assert relay.server.counters["unrecognized"] == 1



def test_the_first_frames_repeat_has_a_new_number(relay):
    """Lockstep's repeat of the first frame (until the flight answers): the same bodies
    and time in a frame of the next number, since a relay drops a number it has seen
    (the same bytes again never reached a flight that was not listening yet)."""
    c = Client(relay.address[1])
    try:
        relay.send(0.0, 1.5, 2.5, 0.7)
        relay.resend_last()
        relay.resend_last()
        a, b, d = c.wait(c.frames, 3)
    finally:
        c.close()
    assert [f.prefix.frame_number for f in (a, b, d)] == [1, 2, 3]
    assert a.suffix.timestamp == b.suffix.timestamp == d.suffix.timestamp == 0.0
    assert a.rigid_bodies == b.rigid_bodies == d.rigid_bodies
