"""``ground relay calibrate``: a known transform (Y-up, a yaw and a small tilt, an
offset, millimetres) recovered from its points, exact and noisy, through the real CLI
(a process); the printed section is a configuration the relay reads back; degenerate
and malformed points files refused in one line, exit 2."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from ground.config import load_ground_config
from ground.relay.calibrate import solve
from ground.relay.transform import Transform, rotation_of, rz

A_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# the truth: Y-up, yaw 37.3 deg, and the mocap's floor tilted by 0.25 deg (a calibrated
# matrix is more than a yaw), origin 1.2 m, -0.8 m, 4 cm off the table's
TILT = rotation_of((math.sin(math.radians(0.125)), 0.0, 0.0, math.cos(math.radians(0.125))))
R_TRUE = TILT @ rz(math.radians(37.3)) @ A_Y
O_TRUE = np.array([1.2, -0.8, 0.04])
# 8 points on a 3.5 m x 2.5 m table, two of them on a 0.3 m stand
TABLE = np.array([[0.0, 0.0, 0.0], [3.5, 0.0, 0.0], [3.5, 2.5, 0.0], [0.0, 2.5, 0.0],
                  [1.75, 1.25, 0.0], [0.9, 2.0, 0.3], [2.6, 0.4, 0.3], [1.1, 0.7, 0.0]])


def mocap_mm(table, noise_mm=0.0, seed=1):
    p = (table - O_TRUE) @ R_TRUE / 0.001       # R.T @ (t - o) / s, row by row
    return p + np.random.default_rng(seed).normal(0.0, noise_mm, p.shape)


def write_points(path, mocap, table, header='units = "mm"\nup = "y"\n'):
    lines = [header]
    for i, (m, t) in enumerate(zip(mocap, table)):
        tb = list(t) if t[2] != 0.0 else list(t[:2])      # z left out: 0
        lines.append(f'[[point]]\nname = "P{i}"\nmocap = [{", ".join(repr(float(v)) for v in m)}]\n'
                     f'table = [{", ".join(repr(float(v)) for v in tb)}]\n')
    path.write_text("\n".join(lines))
    return path


def ground(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "ground", *map(str, argv)],
                          capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": os.getcwd()})


def angle_deg(r_est, r_true):
    """The angle (deg) of the rotation between two rotations: |R1 - R2|_F = 2 sqrt(2)
    sin(angle / 2) (well conditioned near 0, where acos of the trace is not)."""
    f = float(np.linalg.norm(r_est - r_true)) / (2.0 * math.sqrt(2.0))
    return math.degrees(2.0 * math.asin(min(1.0, f)))


@pytest.mark.parametrize("noise_mm", [0.0, 0.05])
def test_recovers_known_transform_cli(tmp_path, noise_mm):
    pts = write_points(tmp_path / "points.toml", mocap_mm(TABLE, noise_mm), TABLE)
    r = ground("relay", "calibrate", pts, "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    m = np.array(out["transform"]["matrix"])
    o = np.array(out["transform"]["offset_m"])
    err_deg = angle_deg(m, R_TRUE)
    err_mm = float(np.linalg.norm(o - O_TRUE) * 1e3)
    print(f"noise {noise_mm} mm: angle error {err_deg:.2e} deg, offset error {err_mm:.2e} mm, "
          f"rms {out['residuals_mm']['rms']:.4f} mm")
    assert err_deg < 0.01 and err_mm < 0.1
    if noise_mm == 0.0:
        assert err_deg < 1e-6 and err_mm < 1e-6 and out["residuals_mm"]["max"] < 1e-6
    else:       # residuals of the order of the noise, not of a wrong fit
        assert 0.01 < out["residuals_mm"]["rms"] < 0.15
    assert out["transform"]["up"] == "y" and out["transform"]["units"] == "mm"
    assert out["tilt_deg"] == pytest.approx(0.25, abs=0.01)
    assert out["yaw_deg"] == pytest.approx(37.3, abs=0.01)
    assert out["fit_scale"] == pytest.approx(1.0, abs=1e-4) and out["warnings"] == []
    assert sorted(out["residuals_mm"]["points"]) == [f"P{i}" for i in range(8)]


def test_printed_section_is_a_config_the_relay_reads(tmp_path):
    pts = write_points(tmp_path / "points.toml", mocap_mm(TABLE, 0.05), TABLE)
    r = ground("relay", "calibrate", pts)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("[relay.transform]\n")
    assert "residual rms" in r.stdout and "#   P7: " in r.stdout
    (tmp_path / "g.toml").write_text("[ground]\n" + r.stdout)
    cfg = load_ground_config(tmp_path / "g.toml")        # the matrix passes its checks
    t = Transform.from_section(cfg.relay.transform)
    # a body at a known table pose, as the true mocap frame reports it: within 0.1 mm
    for x, y, th in [(0.3, 0.4, 0.5), (3.2, 2.1, -2.9), (1.7, 1.3, math.pi)]:
        truth = Transform(up="y", units="mm", matrix=R_TRUE.tolist(), offset_m=tuple(O_TRUE))
        p, q = truth.to_mocap(x, y, th)
        xe, ye, the = t.planar(p, q)
        assert math.hypot(xe - x, ye - y) < 1e-4
        assert abs(math.remainder(the - th, 2 * math.pi)) < math.radians(0.01)


def test_units_flag_and_scale_check(tmp_path):
    # the file says nothing of units: --units mm is needed; without it the scale warns
    pts = write_points(tmp_path / "p.toml", mocap_mm(TABLE), TABLE, header='up = "y"\n')
    ok = json.loads(ground("relay", "calibrate", pts, "--units", "mm", "--json").stdout)
    assert angle_deg(np.array(ok["transform"]["matrix"]), R_TRUE) < 1e-6
    bad = ground("relay", "calibrate", pts, "--json")
    assert bad.returncode == 0
    out = json.loads(bad.stdout)
    assert out["fit_scale"] == pytest.approx(0.001, rel=1e-6)
    assert any("--units" in w for w in out["warnings"])


def test_wrong_up_warns(tmp_path):
    pts = write_points(tmp_path / "p.toml", mocap_mm(TABLE), TABLE, header='units = "mm"\n')
    out = json.loads(ground("relay", "calibrate", pts, "--json").stdout)   # up = z: wrong
    assert out["tilt_deg"] == pytest.approx(90.0, abs=0.5)
    assert any("--up" in w for w in out["warnings"])


@pytest.mark.parametrize("case,expect", [
    ("two", "point: expected at least 3 points, got 2"),
    ("collinear", "expected points not all on one line"),
    ("coincident", "expected points not all on one line"),
    ("short", "point[1].mocap: expected a list of 3 finite numbers, got [1.0, 2.0]"),
    ("table4", "point[0].table: expected a list of 2 or 3 finite numbers"),
    ("units", "units: expected one of 'm', 'mm', got 'cm'"),
    ("unknown", "point[0].colour: expected one of name, mocap, table"),
    ("syntax", "expected TOML, got a syntax error"),
    ("missing", "expected a readable file"),
])
def test_bad_points_one_line_exit_2(tmp_path, case, expect):
    f = tmp_path / "p.toml"
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3.0, 0, 1e-5]])
    if case == "two":
        write_points(f, mocap_mm(TABLE[:2]), TABLE[:2])
    elif case == "collinear":
        write_points(f, line * 1000, line)
    elif case == "coincident":
        write_points(f, np.zeros((4, 3)), TABLE[:4])
    elif case == "short":
        f.write_text('[[point]]\nmocap = [1, 2, 3]\ntable = [0, 0]\n'
                     '[[point]]\nmocap = [1.0, 2.0]\ntable = [0, 0]\n')
    elif case == "table4":
        f.write_text('[[point]]\nmocap = [1, 2, 3]\ntable = [0, 0, 0, 0]\n')
    elif case == "units":
        f.write_text('units = "cm"\n')
    elif case == "unknown":
        f.write_text('[[point]]\nmocap = [1, 2, 3]\ntable = [0, 0]\ncolour = "red"\n')
    elif case == "syntax":
        f.write_text('[[point]\n')
    r = ground("relay", "calibrate", f)
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.splitlines()) == 1 and "Traceback" not in r.stderr
    assert expect in r.stderr, r.stderr
    rj = ground("relay", "calibrate", f, "--json")
    assert rj.returncode == 2
    doc = json.loads(rj.stdout)
    assert doc["ok"] is False and expect in doc["error"]


def test_solve_many_random_frames():
    # the solver itself over random rotations (every axis, not only near a yaw)
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.normal(size=4)
        r_true = rotation_of(q)
        o = rng.uniform(-3, 3, 3)
        t = rng.uniform(-2, 2, (5, 3))
        c = solve((t - o) @ r_true, t, units="m")
        assert angle_deg(c.rotation, r_true) < 1e-6
        assert np.allclose(c.offset_m, o, atol=1e-9)
        assert np.linalg.det(c.rotation) == pytest.approx(1.0, abs=1e-12)
