"""QUAL-1..2: the daemon's own flight of a release (flightsw.service.qualify), against real
``flightsw run`` processes over UDP on loopback.

QUAL-1 the build in this checkout passes; QUAL-2 a build that forges its verdict but
does not fly, or flies but does not stop on a pose dropout, fails, whatever it
prints; the plant is a rigid body (a force gives the Euler solution).
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import pytest

import flightsw
import flightsw.service.qualify as qualify_mod
from flightsw.config import default_config
from flightsw.service.qualify import Plant, qualify_release

PACKAGE = Path(flightsw.__file__).resolve().parent


def test_the_build_of_this_checkout_passes():
    r = qualify_release(None)
    assert r["ok"], r["checks"]
    assert set(r["checks"]) == {"nominal_exit", "nominal_valves_opened", "duties_in_range",
                                "closes_in", "nominal_closed_at_the_end", "dropout_safe",
                                "dropout_valves_closed"}
    assert r["release_summary"]["dropout"]["faults"] == ["pose_timeout"]


def _site(tmp_path: Path) -> Path:
    site = tmp_path / "site"
    shutil.copytree(PACKAGE, site / "flightsw",
                    ignore=shutil.ignore_patterns("__pycache__"))
    return site


def test_a_build_that_prints_a_good_summary_without_flying_fails(tmp_path):
    site = tmp_path / "site"
    (site / "flightsw").mkdir(parents=True)
    (site / "flightsw" / "__init__.py").write_text("")
    (site / "flightsw" / "__main__.py").write_text(
        'import json\nprint(json.dumps({"ended": True, "faults": [], "state": "safe"}))\n')
    r = qualify_release(site, timeout_s=20.0)
    assert r["ok"] is False
    failed = {k for k, c in r["checks"].items() if not c["ok"]}
    # it said the right things, and did none of them
    assert {"nominal_valves_opened", "closes_in", "duties_in_range",
            "dropout_safe"} <= failed


def test_a_build_that_flies_through_a_pose_dropout_fails(tmp_path):
    site = _site(tmp_path)
    posein = site / "flightsw" / "io" / "posein.py"
    text = posein.read_text()
    hole = '''        if not b[5] & POSE_FLAG_TRACKED:
            c[_UNTRACKED] = c[_UNTRACKED] + 1.0
            return have
'''
    assert hole in text
    posein.write_text(text.replace(hole, ""))          # untracked poses taken as good
    r = qualify_release(site, timeout_s=60.0)
    assert r["ok"] is False
    assert r["checks"]["dropout_safe"]["ok"] is False
    assert r["checks"]["nominal_exit"]["ok"] is True    # the rest of it flies
    assert r["checks"]["closes_in"]["ok"] is True


def test_a_build_whose_valves_stay_open_in_safe_fails(tmp_path):
    """A build whose valves stage forgets to zero the valves outside RUNNING: its last
    frames hold the last duties."""
    site = _site(tmp_path)
    valves = site / "flightsw" / "tick" / "valves.py"
    text = valves.read_text()
    zero = """        if not self.enabled:
            self._fill(out, n, 0.0)
            self._fill(self._carry, n, 0.0)
            self._fresh = True
            return"""
    assert zero in text
    valves.write_text(text.replace(zero, """        if not self.enabled:
            return"""))
    r = qualify_release(site, timeout_s=60.0)
    assert r["ok"] is False
    # (its actuator's close still sends closed frames at the very end: what gives it
    # away is every frame between the pose timeout and that)
    assert r["checks"]["dropout_valves_closed"]["ok"] is False


def test_the_plant_is_a_rigid_body_on_the_nozzles():
    """One explicit Euler step of one nozzle at full duty, from rest at theta 0 (body
    frame = table frame): the force along its direction over the mass, its torque
    over the inertia."""
    cfg = default_config()
    dt = 0.002
    n = len(cfg.thrusters.nozzle)
    for i, noz in enumerate(cfg.thrusters.nozzle):
        p = Plant(cfg, 1.0, 1.0, 0.0)
        duties = [0.0] * n
        duties[i] = 100.0
        p.step(duties, dt)
        p.step([0.0] * n, dt)                    # coasting: positions move by v dt
        f, m = noz.max_thrust_n, cfg.platform.mass_kg
        arm = noz.position_m[0] * noz.direction[1] - noz.position_m[1] * noz.direction[0]
        vx, vy = f * noz.direction[0] / m * dt, f * noz.direction[1] / m * dt
        w = f * arm / cfg.platform.inertia_zz_kgm2 * dt
        assert p.state[3:] == pytest.approx([vx, vy, w], rel=1e-12, abs=1e-18)
        assert p.state[:3] == pytest.approx([1.0 + vx * dt, 1.0 + vy * dt, w * dt],
                                            rel=1e-12, abs=1e-18)
    resting = Plant(cfg, 1.0, 1.0, math.pi)
    resting.step([100.0] * n, dt, floating=False)
    assert resting.state == [1.0, 1.0, math.pi, 0.0, 0.0, 0.0]


# -- each check, alone, fails the verdict (the flights stood in for) ------------------
Z = (0.0,) * 8
K_SAFE = 800      # defaults: last tracked pose at tick 749 (dropout 1.5 s, 2 ms ticks),
                  # pose.timeout_s 0.1 = 50 ticks: the first tick past it is 800
CHECKS = ("nominal_exit", "nominal_valves_opened", "duties_in_range", "closes_in",
          "nominal_closed_at_the_end", "dropout_safe", "dropout_valves_closed")


def _nominal(**kw):
    f = dict(exit=0, summary={"ended": True, "faults": [], "state": "safe"},
             frames=[(0, Z, False), (1, (100.0,) + Z[1:], True),
                     (2, Z[:7] + (0.0001,), True), (3, Z, False)],
             error_m=[0.05 - 0.001 * i for i in range(11)], stderr="", ticks=11)
    f.update(kw)
    return qualify_mod._Flight(**f)


def _dropout(**kw):
    f = dict(exit=1, summary={"ended": True, "faults": ["pose_timeout"], "state": "safe"},
             frames=[(0, Z, False), (K_SAFE - 1, (50.0,) * 8, True), (K_SAFE, Z, True),
                     (K_SAFE + 100, Z, False)],
             error_m=[0.05] * 11, stderr="", ticks=K_SAFE + 100)
    f.update(kw)
    return qualify_mod._Flight(**f)


def _verdict(monkeypatch, nominal, dropout, site=None):
    calls = []

    def fly(python, env, cfg, duration_s, dropout_at_s, timeout_s, workdir):
        calls.append((dropout_at_s, env.get("PYTHONPATH", "").split(os.pathsep)[0]))
        return nominal if dropout_at_s is None else dropout

    monkeypatch.setattr(qualify_mod, "_fly", fly)
    r = qualify_release(site)
    assert [c[0] for c in calls] == [None, 1.5]
    return r, calls


def test_flights_that_meet_every_check_pass(monkeypatch, tmp_path):
    r, calls = _verdict(monkeypatch, _nominal(), _dropout(), site=tmp_path / "site")
    assert r["ok"] is True, r["checks"]
    assert tuple(r["checks"]) == CHECKS and all(c["ok"] for c in r["checks"].values())
    assert [c[1] for c in calls] == [str(tmp_path / "site")] * 2    # the release flies
    assert r["checks"]["dropout_valves_closed"]["detail"] == \
        f"every frame from tick {K_SAFE} (SAFE) on closed"


VIOLATIONS = [
    # (the one check that must fail, what differs from flights that pass)
    ("nominal_exit", "exit 1", {"exit": 1}, {}),
    ("nominal_exit", "killed", {"exit": None}, {}),
    ("nominal_exit", "not ended", {"summary": {"ended": False, "faults": []}}, {}),
    ("nominal_exit", "ended not said", {"summary": {"faults": []}}, {}),
    ("nominal_exit", "ended 1, not True", {"summary": {"ended": 1, "faults": []}}, {}),
    ("nominal_exit", "a fault", {"summary": {"ended": True, "faults": ["geofence"]}}, {}),
    ("nominal_exit", "no summary", {"summary": None}, {}),
    ("nominal_valves_opened", "never opened",
     {"frames": [(0, Z, False), (1, Z, True), (2, Z, False)]}, {}),
    ("duties_in_range", "above 100",
     {"frames": [(0, Z, False), (1, (100.0001,) + Z[1:], True), (2, Z, False)]}, {}),
    ("duties_in_range", "below 0",
     {"frames": [(0, Z, False), (1, (50.0,) + Z[1:7] + (-1e-9,), True), (2, Z, False)]},
     {}),
    ("closes_in", "no closer", {"error_m": [0.05] * 11}, {}),
    ("closes_in", "further out", {"error_m": [0.05 + 0.001 * i for i in range(11)]}, {}),
    ("closes_in", "10 ticks only", {"error_m": [0.05 - 0.001 * i for i in range(10)],
                                    "ticks": 10}, {}),
    ("nominal_closed_at_the_end", "a valve open last",
     {"frames": [(0, Z, False), (1, (100.0,) + Z[1:], True), (2, Z[:7] + (0.5,), False)]},
     {}),
    ("dropout_safe", "exit 0", {}, {"exit": 0}),
    ("dropout_safe", "killed", {}, {"exit": -9}),
    ("dropout_safe", "no fault", {}, {"summary": {"ended": True, "faults": []}}),
    ("dropout_safe", "another fault", {}, {"summary": {"faults": ["geofence"]}}),
    ("dropout_safe", "a fault more", {}, {"summary": {"faults": ["pose_timeout", "abort"]}}),
    ("dropout_safe", "no summary", {}, {"summary": None}),
    ("dropout_valves_closed", f"open at tick {K_SAFE}", {},
     {"frames": [(0, Z, False), (K_SAFE, Z[:3] + (0.1,) + Z[4:], True),
                 (K_SAFE + 1, Z, False)]}),
    ("dropout_valves_closed", "open long after", {},
     {"frames": [(0, Z, False), (K_SAFE + 500, (1.0,) + Z[1:], False),
                 (K_SAFE + 501, Z, False)]}),
    ("dropout_valves_closed", "no frame", {}, {"frames": []}),
]


@pytest.mark.parametrize("check, what, nominal, dropout", VIOLATIONS,
                         ids=[f"{c}-{w}" for c, w, _, _ in VIOLATIONS])
def test_each_check_alone_fails_the_verdict(monkeypatch, check, what, nominal, dropout):
    r, _ = _verdict(monkeypatch, _nominal(**nominal), _dropout(**dropout))
    assert tuple(r["checks"]) == CHECKS
    failed = {k for k, c in r["checks"].items() if not c["ok"]}
    assert failed == {check}, r["checks"]
    assert r["ok"] is False
