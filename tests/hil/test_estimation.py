"""The estimator against the motion capture's imperfections, in process (180 s runs of
the thesis' scenarios, hil.lockstep.runner): with the shipped Kalman filter the
tracking error hardly depends on pose noise, a known latency costs nothing, an
outlier is refused and a bump is followed; the noise-free figures stay those of the
first wave's differentiator (``estimator.kind = "difference"``) within 2 %.

Figures are steady-state maxima of the true tracking error (t >= 30 s, mm), the
noise seeded (seed 1), the attitude's noise 2.5 times the position's (the issue's
convention)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from flightsw.config import default_config, with_overrides
from hil.lockstep.runner import run_scenario
from hil.model.scenario import PoseNoise, builtin_scenarios

pytestmark = pytest.mark.timeout(600)


@functools.lru_cache(maxsize=None)
def _run(scenario, controller, sigma=0.0, kind="kalman", latency=0.0, compensate=0.0,
         offsets=(), impulses=()):
    over = {"estimator.kind": kind, "estimator.latency_s": compensate}
    cfg = with_overrides(default_config(), **over)
    noise = (PoseNoise(position_m=(sigma, sigma), attitude_rad=2.5 * sigma, seed=1)
             if sigma else None)
    return run_scenario(cfg, builtin_scenarios()[scenario], controller, pose_noise=noise,
                        latency_s=latency, pose_offsets=offsets, impulses=impulses)


def steady(*args, **kw) -> float:
    r = _run(*args, **kw)
    assert r.info["faults"] == [], r.info
    return r.metrics.steady.max_mm


@pytest.mark.parametrize("controller", ["pd", "sac"])
def test_off_nominal_tracking_hardly_depends_on_pose_noise(controller):
    clean = steady("off-nominal", controller)
    assert steady("off-nominal", controller, 2e-4) == pytest.approx(clean, rel=0.05)
    assert steady("off-nominal", controller, 5e-4) == pytest.approx(clean, rel=0.10)
    # what the filter removed: the differentiator's figure at 0.2 mm is 48 % (PD) or
    # 33 % (SAC) above its own noise-free one
    assert steady("off-nominal", controller, 2e-4, kind="difference") > 1.3 * clean


def test_nominal_pd_at_0_2_mm_of_noise():
    assert steady("nominal", "pd", 2e-4) <= 1.6
    assert steady("nominal", "pd", 2e-4, kind="difference") > 2.0       # 2.18 mm


@pytest.mark.parametrize("scenario", ["nominal", "unknown-mass", "perturbation",
                                      "off-nominal"])
@pytest.mark.parametrize("controller", ["pd", "sac"])
def test_noise_free_figures_are_the_differentiators_within_2_percent(scenario, controller):
    """``hil thesis``'s table: the shipped default against the first wave's."""
    assert steady(scenario, controller) == pytest.approx(
        steady(scenario, controller, kind="difference"), rel=0.02)


@pytest.mark.parametrize("controller", ["pd", "sac"])
def test_a_known_latency_costs_nothing_when_compensated(controller):
    """10 ms of pose latency (each pose the plant's of 10 ms before, stamped when
    delivered, as hil's wire relay sends it), 0.2 mm of noise."""
    base = steady("off-nominal", controller, 2e-4)
    comp = steady("off-nominal", controller, 2e-4, latency=0.01, compensate=0.01)
    assert comp == pytest.approx(base, rel=0.05)
    raw = steady("off-nominal", controller, 2e-4, latency=0.01)
    assert raw == pytest.approx(base, rel=0.05)     # the loop is slow: 10 ms costs little
    # ... but the uncompensated estimate is 10 ms old (0.29 mm RMS from the truth, the
    # circle's 28 mm/s), the compensated one as good as without latency (0.09 against
    # 0.08 mm: the noise, filtered)
    def lag_mm(r):
        s = r.t >= 30.0
        d = np.hypot(r.column("est_x")[s] - r.true[s, 0], r.column("est_y")[s] - r.true[s, 1])
        return float(np.sqrt(np.mean(d * d))) * 1e3
    on = lag_mm(_run("off-nominal", controller, 2e-4, latency=0.01, compensate=0.01))
    off = lag_mm(_run("off-nominal", controller, 2e-4, latency=0.01))
    none = lag_mm(_run("off-nominal", controller, 2e-4))
    assert off > 0.25 and on < 1.25 * none and off > 3.0 * on, (on, off, none)


def _error_gap_mm(a, b) -> float:
    steady_ = a.t >= 30.0
    return float(np.max(np.abs(a.error_m[steady_] - b.error_m[steady_]))) * 1e3


@pytest.mark.parametrize("offset_m", [0.5, 0.03])
def test_a_single_outlier_is_refused_and_costs_nothing(offset_m):
    """One pose 0.5 m off at t = 60 s is refused by the speed bound (pose_invalid);
    3 cm off, inside that bound, by the gate (pose_gated). Either way the tracking
    error stays within 0.1 mm of the clean run at every tick."""
    clean = _run("off-nominal", "sac")
    hit = _run("off-nominal", "sac", offsets=((60.0, offset_m, 0.0, 0.0),))
    assert hit.info["faults"] == []
    refused = "pose_invalid" if offset_m > 0.054 else "pose_gated"
    other = "pose_gated" if refused == "pose_invalid" else "pose_invalid"
    assert hit.last(refused) == clean.last(refused) + 1
    assert hit.last(other) == clean.last(other) == 0
    assert _error_gap_mm(hit, clean) <= 0.1
    assert abs(hit.metrics.steady.max_mm - clean.metrics.steady.max_mm) <= 0.1


def test_the_differentiator_takes_the_3_cm_outlier():
    """What the gate is for: the same 3 cm pose passes the differentiator's bounds and
    kicks the platform (0.36 mm here, three times the bound the filter holds)."""
    clean = _run("off-nominal", "sac", kind="difference")
    hit = _run("off-nominal", "sac", kind="difference", offsets=((60.0, 0.03, 0.0, 0.0),))
    assert _error_gap_mm(hit, clean) > 0.25


def test_a_bump_is_followed_not_refused_for_ever():
    """The platform pushed by hand at t = 60 s (10 cm/s along x, 0.1 rad/s: a plant
    impulse): a few poses refused, then followed; the run goes on."""
    r = _run("off-nominal", "sac", impulses=((60.0, 0.1, 0.0, 0.1),))
    assert r.info["faults"] == [] and r.info["state"] != "safe"
    assert 1 <= r.last("pose_gated") <= 50
    after = r.t >= 60.5
    gap_x = np.abs(r.column("est_x")[after] - r.true[after, 0])
    gap_th = np.abs(r.column("est_theta")[after] - np.unwrap(r.true[:, 2])[after])
    assert gap_x.max() < 1e-3 and gap_th.max() < 5e-3
    assert r.column("est_lost").max() == 0.0
    # and the controller brings it back: the last minute within 1 mm of the clean run's
    clean = _run("off-nominal", "sac")
    late = r.t >= 120.0
    assert r.error_m[late].max() <= clean.error_m[late].max() + 1e-3
