"""Section 3.5: with sigma-modification the integral gains stay bounded under pose
noise; without it they keep growing (600 s runs, same noise, same seed)."""

from __future__ import annotations

import numpy as np
import pytest

from flightsw.config import with_overrides
from hil.lockstep.runner import run_scenario
from hil.model.scenario import PoseNoise, builtin_scenarios

pytestmark = pytest.mark.slow

NOISE = PoseNoise(position_m=(2e-4, 2e-4), attitude_rad=5e-4, seed=11)


def kie_windows(cfg, sigma):
    c = with_overrides(cfg, **{"control.sac.sigma_e": sigma, "control.sac.sigma_x": sigma,
                               "control.sac.sigma_u": sigma})
    r = run_scenario(c, builtin_scenarios()["nominal"], "sac", duration_s=600.0,
                     pose_noise=NOISE)
    k = r.column("sac_kie_trace")
    # the largest value in each 100 s window
    return np.array([k[(r.t >= a) & (r.t < a + 100)].max() for a in range(0, 600, 100)]), r


def test_integral_gains_bounded_with_sigma_and_growing_without(cfg):
    """SAC-2 (flightsw.tick.control.sac)."""
    with_sigma, r = kie_windows(cfg, 0.4)
    without, _ = kie_windows(cfg, 0.0)
    # bounded: after the transient, no window exceeds the second one by more than 20 %
    assert with_sigma[2:].max() <= 1.2 * with_sigma[1]
    assert with_sigma.max() < 0.05
    # growing: every 100 s window higher than the one before, by a steady margin (with
    # the Kalman filter's estimate less noise reaches the adaptation than with the
    # differentiator, and it grows by 0.003 a window, not 0.007: still without end)
    step = np.diff(without)
    assert np.all(step > 0.2 * without[0]) and step.min() > 0.8 * step.mean()
    assert without[-1] > 100 * with_sigma[2:].max()
    # the run itself stayed on the circle
    assert r.metrics.steady.max_mm < 10.0
