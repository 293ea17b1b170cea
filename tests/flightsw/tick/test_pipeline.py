"""PIPE-1..2: the tick, its stages and its record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import LockstepPoses
from flightsw.tick.record import FIELDS, GROUPS, RecordLayout


def circle_poses(n, dt=0.002, r=0.805):
    """A chaser 5 mm outside the guidance circle, moving with it."""
    out = []
    for k in range(n):
        t = k * dt
        phi = -math.pi / 2 + 2 * math.pi * t / 180.0
        out.append((k + 1, t, 1.752 + r * math.cos(phi), 1.206 + r * math.sin(phi),
                    math.remainder(phi + math.pi, 2 * math.pi)))
    return out


def test_duties_stay_zero_until_the_first_valid_pose(cfg):
    poses = LockstepPoses()
    p = Pipeline(cfg, poses)
    for k in range(5):                       # nothing arrives
        p.tick(k * 0.002)
    poses.put(1, 0.0, float("nan"), 0.0, 0.0)   # garbage arrives
    p.tick(0.010)
    assert not p.started
    first, last = p.layout.index["duty_0"], p.layout.index["valve_7"]
    assert np.all(p.values[first:last + 1] == 0.0)
    i = p.layout.index
    assert p.values[i["pose_missing"]] == 5 and p.values[i["pose_invalid"]] == 1
    poses.put(2, 0.012, 1.752, 0.756, math.pi / 2)
    p.tick(0.012)
    assert p.started
    assert p.guidance.t0 == 0.012
    assert p.values[i["des_y"]] == pytest.approx(1.206 - 0.8)
    assert np.any(p.values[i["duty_0"]:] > 0.0)


@pytest.mark.parametrize("controller", ["pd", "sac"])
def test_stages_in_order_are_the_tick(cfg, controller):
    """The benchmark times Pipeline.stages; they must be exactly the tick."""
    seq = circle_poses(600)
    a_src, b_src = LockstepPoses(), LockstepPoses()
    a, b = Pipeline(cfg, a_src, controller=controller), Pipeline(cfg, b_src, controller=controller)
    for k, pose in enumerate(seq):
        t = pose[1]
        a_src.put(*pose)
        a.tick(t)
        b_src.put(*pose)
        if not b.started:
            b.tick(t)
            continue
        for _, fn in b.stages:
            fn(t)
        assert np.array_equal(a.values, b.values), k
    assert [n for n, _ in a.stages] == ["clock", "pose", "estimate", "guidance", "position",
                                        "attitude", "frame", "allocate", "monitor", "valves",
                                 "actuate", "telemetry"]


def test_controller_choice_and_record_of_sac(cfg):
    poses = LockstepPoses()
    pd = Pipeline(cfg, poses, controller="pd")
    assert pd.controller == "pd"
    sac = Pipeline(cfg, LockstepPoses())
    assert sac.controller == cfg.control.position == "sac"
    with pytest.raises(ValueError, match=r"^Pipeline: controller: expected 'pd' or 'sac', got 'lqr'$"):
        Pipeline(cfg, poses, controller="lqr")
    src = LockstepPoses()
    p = Pipeline(cfg, src, controller="sac")
    for pose in circle_poses(50):
        src.put(*pose)
        p.tick(pose[1])
    i = p.layout.index
    # the ideal model started at the first pose (x_m(0) = first position, zero velocity)
    assert p.values[i["sac_xm_x"]] == pytest.approx(circle_poses(1)[0][2], abs=1e-4)
    assert p.values[i["sac_kie_trace"]] > 0.0
    assert p.values[i["sac_ke_xx"]] > 0.0


def test_body_frame_rotation(cfg):
    """A table-frame force is rotated by the estimated attitude before allocation."""
    from flightsw.config import with_overrides

    slow = with_overrides(cfg, **{"guidance.period_s": 1e6})   # desired velocity ~ 0
    src = LockstepPoses()
    p = Pipeline(slow, src, controller="pd")
    th = math.pi / 2 + 0.05
    # 5 mm short of the start point along -y, 2 mm off in x: a force of ~0.12 N that
    # the nozzles can give, pointing away from body x
    src.put(1, 0.0, 1.752 + 0.002, 0.406 - 0.005, th)
    p.tick(0.0)
    p.tick(0.002)
    i = p.layout.index
    fx, fy = p.values[i["cmd_fx"]], p.values[i["cmd_fy"]]
    bx, by = p.values[i["body_fx"]], p.values[i["body_fy"]]
    assert bx == pytest.approx(math.cos(th) * fx + math.sin(th) * fy, abs=1e-15)
    assert by == pytest.approx(-math.sin(th) * fx + math.cos(th) * fy, abs=1e-15)
    assert p.values[i["alloc_force_scale"]] == 1.0 and p.values[i["alloc_torque_scale"]] == 1.0
    # and the nozzles produce that body force (unsaturated here)
    B = p.thruster_layout.B
    thrust = p.values[i["thrust_0"]:i["thrust_0"] + 8]
    np.testing.assert_allclose(B @ thrust, [bx, by, p.values[i["cmd_tau"]]], atol=1e-12)
    np.testing.assert_allclose(p.values[i["duty_0"]:i["duty_0"] + 8], thrust / 0.25 * 100,
                               rtol=1e-12)


def test_record_layout_is_documented_and_contiguous():
    lay = RecordLayout(8)
    assert lay.size == len(FIELDS) + 3 * 8 + 1
    assert lay.names[0] == "t" and lay.names[-1] == "air_bearing"
    assert len(set(lay.names)) == lay.size
    for f in lay.fields:
        assert f.unit and f.doc, f.name
    start = 0
    for name, group in GROUPS.items():
        assert lay.index[group[0].name] == start, name
        start += len(group)
    assert lay.dtype().names == lay.names
    buf = lay.new_buffer()
    v = lay.as_numpy(buf)
    buf[3] = 2.5
    assert v[3] == 2.5                 # a view, not a copy


def test_interface_document_lists_every_record_field_in_order():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[3] / "docs" / "interfaces.md").read_text()
    section = doc.split("## Tick record")[1].split("\n## ")[0]
    rows = [line.split("|") for line in section.splitlines()
            if line.startswith("| ") and "`" in line]
    documented = [r[2].strip().strip("`") for r in rows if r[1].strip().isdigit()]
    assert documented == [f.name for f in FIELDS]
    offsets = [int(r[1]) for r in rows if r[1].strip().isdigit()]
    assert offsets == list(range(len(FIELDS)))


def test_offsets_are_named_from_the_record_and_checked():
    from flightsw.tick.record import offsets

    assert offsets("est", "est_x", "pose_invalid") == (1, 10)
    # within a slice that starts inside its group (the controllers' est, from est_x)
    assert offsets("est", "est_x", "est_theta", "est_omega", start="est_x") == (0, 2, 5)
    with pytest.raises(KeyError, match="est_z: not in the record's 'est' group"):
        offsets("est", "est_x", "est_z")
    with pytest.raises(KeyError, match="des_x: not in the record's 'est' group"):
        offsets("est", "est_x", start="des_x")
    with pytest.raises(KeyError, match="est_valid: before 'est_x'"):
        offsets("est", "est_valid", start="est_x")


def test_a_group_of_the_pipeline_is_a_view_of_its_record(cfg):
    from flightsw.tick.record import offsets

    p = Pipeline(cfg, LockstepPoses(), controller="pd")
    loop = p.group("loop")
    i = p.layout.index
    assert len(loop) == len(GROUPS["loop"])
    (slips,) = offsets("loop", "slips")
    loop[slips] = 7.0
    assert p.values[i["slips"]] == 7.0
    p.tick(0.25)
    assert p.group("time")[0] == 0.25 == p.values[i["t"]]
    assert len(p.group("valve")) == p.thruster_layout.n
