"""ground.relay.mocaplib_source over libmotioncapture's real Python package, its "mock"
system (cfg rigid_bodies = "name(x,y,z,qw,qx,qy,qz);...", frequency in Hz: the
bodies it yields are those, every frame): bodies, positions and quaternions as the
library gives them, the raw frame packed and decoded again, one-line errors."""

from __future__ import annotations

import math
import sys

import pytest

pytest.importorskip("motioncapture")

from ground.config import MotionCaptureSection, load_ground_config  # noqa: E402
from ground.relay.frames import SourceError  # noqa: E402
from ground.relay.mocaplib_source import (MotionCaptureDecoder, MotionCaptureSource,  # noqa: E402
                                          pack_bodies)
from ground.relay.sources import make_source  # noqa: E402

S = math.sqrt(0.5)
BODIES = f"red(1.5,-2.25,0.125,{S},0,0,{S});black(-0.5,0.75,3,1,0,0,0)"


def collect(src, n):
    out = []
    for _ in range(200):
        f = src.next_frame(0.1)
        if f is not None:
            out.append(f)
        if len(out) == n:
            break
    return out


def test_mock_bodies_through_the_library():
    sec = MotionCaptureSection(type="mock", options=(("rigid_bodies", BODIES),
                                                     ("frequency", "200")))
    src = MotionCaptureSource(sec)
    src.open()
    try:
        frames = collect(src, 3)
    finally:
        src.close()
    assert len(frames) == 3 and src.counters["frames"] >= 3
    for f in frames:
        assert math.isnan(f.source_time) and f.number == -1
        by = {b.name: b for b in f.bodies}
        assert sorted(by) == ["black", "red"]
        red, black = by["red"], by["black"]
        # float32 in the library: exact for these, S to float32's precision
        assert red.position == (1.5, -2.25, 0.125) and black.position == (-0.5, 0.75, 3.0)
        # the mock's order is qw, qx, qy, qz; ours (qx, qy, qz, qw)
        assert red.quaternion[:2] == (0.0, 0.0)
        assert red.quaternion[2] == pytest.approx(S, abs=1e-7) == red.quaternion[3]
        assert black.quaternion == (0.0, 0.0, 0.0, 1.0)
        assert red.tracked and black.tracked and red.planar is None
        # the raw frame decodes to the same bodies (a recording's replay)
        c = {}
        again = MotionCaptureDecoder(c).feed(f.raw, 1.0, 2)
        assert [(b.name, b.position, b.quaternion) for b in again.bodies] == \
            [(b.name, b.position, b.quaternion) for b in f.bodies]
        assert c == {"frames": 1, "decode_errors": 0}


def test_next_frame_within_its_timeout_on_a_slow_system():
    # 1 Hz: the first frame is a second away; a 50 ms wait returns None
    sec = MotionCaptureSection(type="mock", options=(("rigid_bodies", BODIES),
                                                     ("frequency", "1")))
    src = MotionCaptureSource(sec)
    src.open()
    try:
        assert src.next_frame(0.05) is None
    finally:
        src.close()


def test_unknown_type_one_line():
    src = MotionCaptureSource(MotionCaptureSection(type="bogus", hostname="10.1.2.3"))
    with pytest.raises(SourceError) as e:
        src.open()
    assert str(e.value) == "motioncapture: 'bogus' at 10.1.2.3: Unknown motion capture type!"
    with pytest.raises(SourceError, match="not open"):
        src.next_frame(0.01)


def test_missing_package_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "motioncapture", None)
    with pytest.raises(SourceError) as e:
        MotionCaptureSource(MotionCaptureSection(type="mock"))
    assert "pip install 'flightsw[relay]'" in str(e.value) and "\n" not in str(e.value)


def test_from_the_ground_config(tmp_path):
    (tmp_path / "g.toml").write_text(
        '[ground]\n[relay]\nsource = "motioncapture"\n[relay.motioncapture]\ntype = "mock"\n'
        f'[relay.motioncapture.options]\nrigid_bodies = "{BODIES}"\nfrequency = 500\n')
    src = make_source(load_ground_config(tmp_path / "g.toml"))
    assert isinstance(src, MotionCaptureSource)
    assert src.config() == {"rigid_bodies": BODIES, "frequency": "500"}
    src.open()
    try:
        f = collect(src, 1)[0]
    finally:
        src.close()
    assert sorted(b.name for b in f.bodies) == ["black", "red"]


def test_decoder_refuses_bad_bytes():
    good = pack_bodies([("a", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),
                        ("bé", (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))])
    c = {}
    d = MotionCaptureDecoder(c)
    f = d.feed(good, 0.0, 0)
    assert [(b.name, b.tracked) for b in f.bodies] == [("a", True), ("bé", False)]
    for bad in (b"", good[:-1], good + b"\0", b"\x05\x00", b"\x01\x00\xff"):
        assert d.feed(bad, 0.0, 0) is None
    assert c == {"frames": 1, "decode_errors": 5}
