"""ground.relay.transform: the mocap -> table transform of the spec (docs/interfaces.md,
the relay's transform), its inverse, its checks, and its agreement with the emulator's
copy of the formulas (hil/wire/mocapframe.py) and with the relay's loop."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from flightsw.schema import ConfigError
from ground.config import TransformSection
from ground.relay.transform import Transform, quaternion_of, rotation_of, rz
from hil.wire.mocapframe import MocapFrame


def test_y_up_mm_yaw_offset_by_hand():
    # Y-up: x_t = x_m, y_t = -z_m; then a yaw of 90 deg: (x, y) -> (-y, x); mm -> m
    t = Transform(up="y", units="mm", yaw_deg=90.0, offset_m=(1.0, 2.0, 0.0))
    x, y, th = t.planar((100.0, 555.0, -300.0), (0.0, 0.0, 0.0, 1.0))
    # A @ (0.1, 0.555, -0.3) = (0.1, 0.3, 0.555); Rz(90) -> (-0.3, 0.1)
    assert x == pytest.approx(1.0 - 0.3, abs=1e-12)
    assert y == pytest.approx(2.0 + 0.1, abs=1e-12)
    # the body's x axis is the mocap x = the table x before the yaw: theta = +90 deg
    assert th == pytest.approx(math.pi / 2, abs=1e-12)
    # a body turned by 30 deg about the mocap's up (y) axis, seen from above (table z
    # = mocap y): the right-hand turn about +y maps to a turn about +z_t = +y_m
    q = (0.0, math.sin(math.radians(15)), 0.0, math.cos(math.radians(15)))
    assert t.planar((0.0, 0.0, 0.0), q)[2] == pytest.approx(math.radians(120), abs=1e-12)


def test_z_up_identity_and_theta_range():
    t = Transform()
    for deg in (-179.0, -90.0, 0.0, 45.0, 179.9, 180.0):
        a = math.radians(deg) / 2
        x, y, th = t.planar((0.25, -0.5, 3.0), (0.0, 0.0, math.sin(a), math.cos(a)))
        assert (x, y) == (0.25, -0.5)
        assert -math.pi < th <= math.pi
        assert th == pytest.approx(math.radians(deg) if deg != 180.0 else math.pi, abs=1e-12)
    # 180 deg exactly: (-pi, pi], never -pi
    assert t.planar((0, 0, 0), (0.0, 0.0, 1.0, 0.0))[2] == math.pi
    assert t.planar((0, 0, 0), (0.0, 0.0, -1.0, 0.0))[2] == math.pi
    # an unnormalised quaternion is the same rotation; a zero one is no attitude
    assert t.planar((0, 0, 0), (0.0, 0.0, 2 * math.sin(0.3), 2 * math.cos(0.3)))[2] == \
        pytest.approx(0.6, abs=1e-12)
    assert math.isnan(t.planar((0, 0, 0), (0.0, 0.0, 0.0, 0.0))[2])


@pytest.mark.parametrize("up,units,yaw,offset", [
    ("y", "mm", 30.0, (1.0, 2.0, 0.0)), ("z", "m", -135.0, (-0.5, 0.25, 0.1)),
    ("y", "m", 0.0, (0.0, 0.0, 0.0)), ("z", "mm", 179.5, (3.0, -4.0, 0.0))])
def test_inverse_round_trip_and_emulator_agrees(up, units, yaw, offset):
    t = Transform(up=up, units=units, yaw_deg=yaw, offset_m=offset)
    emu = MocapFrame(up=up, units=units, yaw_deg=yaw, offset_m=offset)
    rng = random.Random(11)
    for _ in range(200):
        x, y, th = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi)
        p, q = t.to_mocap(x, y, th)
        pe, qe = emu.to_mocap(x, y, th)
        assert np.allclose(p, pe, atol=1e-9) and np.allclose(q, qe, atol=1e-12)
        assert q[3] >= 0.0 and math.isclose(sum(v * v for v in q), 1.0, abs_tol=1e-12)
        xb, yb, thb = t.planar(p, q)
        assert (xb, yb) == (pytest.approx(x, abs=1e-9), pytest.approx(y, abs=1e-9))
        assert abs(math.remainder(thb - th, 2 * math.pi)) < 1e-9


def test_matrix_replaces_yaw_and_axes():
    r = rz(math.radians(20)) @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    by_matrix = Transform(up="y", units="mm", yaw_deg=-77.0, matrix=r.tolist(),
                          offset_m=(0.1, 0.2, 0.0))
    by_yaw = Transform(up="y", units="mm", yaw_deg=20.0, offset_m=(0.1, 0.2, 0.0))
    for p, q in [((10.0, 20.0, 30.0), (0.1, 0.2, 0.3, 0.9)), ((-5.0, 0.0, 1e3), (0, 0, 0, 1))]:
        assert by_matrix.planar(p, q) == pytest.approx(by_yaw.planar(p, q), abs=1e-12)


def test_from_section_is_the_config():
    sec = TransformSection(up="y", units="mm", yaw_deg=30.0, offset_m=(1.0, 2.0, 0.0))
    t = Transform.from_section(sec)
    assert (t.up, t.units, t.yaw_deg, t.offset_m, t.matrix) == ("y", "mm", 30.0, (1.0, 2.0, 0.0), ())
    assert t.scale == 0.001


@pytest.mark.parametrize("kw,key,got", [
    ({"up": "x"}, "relay.transform.up", "'x'"),
    ({"units": "cm"}, "relay.transform.units", "'cm'"),
    ({"yaw_deg": math.nan}, "relay.transform.yaw_deg", "nan"),
    ({"offset_m": (1.0, 2.0)}, "relay.transform.offset_m", "(1.0, 2.0)"),
    ({"matrix": [[1, 0, 0], [0, 1, 0]]}, "relay.transform.matrix", "[[1, 0, 0], [0, 1, 0]]"),
    ({"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "relay.transform.matrix", "determinant -1"),
    ({"matrix": [[1, 1e-5, 0], [0, 1, 0], [0, 0, 1]]}, "relay.transform.matrix", "1e-05"),
    ({"matrix": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "relay.transform.matrix", "max |R R^T - I| 3"),
])
def test_bad_values_name_key_expected_got(kw, key, got):
    with pytest.raises(ConfigError) as e:
        Transform(**kw)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(key + ": expected ") and got in msg


def test_matrix_within_tolerance_taken():
    # a calibrated matrix printed to 12 digits is a rotation within 1e-6
    r = np.round(rz(0.3) @ rotation_of((0.01, 0.02, 0.0, 1.0)), 12)
    Transform(matrix=r.tolist())


def test_quaternion_of_is_rotation_of_inverse():
    rng = random.Random(5)
    for _ in range(500):
        q = np.array([rng.gauss(0, 1) for _ in range(4)])
        q /= np.linalg.norm(q)
        if q[3] < 0:
            q = -q
        assert np.allclose(quaternion_of(rotation_of(q)), q, atol=1e-12)
