"""N-trial campaigns: chapter 5's statistics (thesis eqs. 5.1 and 5.2).

A campaign flies one scenario N times for one or both controllers. Each trial draws,
from its own seed, what varies between real experiments: the fan's operator and gusts
(hil.model.fan, when the scenario has a fan), the pose noise and a small scatter of
the initial pose. Trial i of a campaign seeded S has the seed S + i, and PD and SAC
fly the same trial seeds: a paired comparison, and any trial re-run alone with its
seed (:func:`run_trial`) gives its series to the bit.

Statistics over the trials, at every sampled time (every ``every``-th tick), and the
outputs: :mod:`ground.campaign.stats`, the code ``ground campaign`` builds its report
from the platform's logs with (the mean, eq. 5.1, and the sample standard deviation
with N - 1, eq. 5.2, of the tracking error, of the position relative to the target
and of SAC's K_e entries; the figures of merit).

Trials are independent: they go to a process pool (``jobs``; 1 runs them here). The
parent holds only the decimated series.

Requirements (tests/hil/test_campaign.py): CAMP-2 a trial re-run alone with its seed
reproduces its series exactly (the statistics' and the outputs' requirements are
ground.campaign.stats').
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Callable

import numpy as np

from flightsw.config import FlightConfig

from ground.campaign.stats import KE_FIELDS, SERIES, Campaign, ControllerStats, Trial, write_outputs
from hil.model import compiled
from hil.lockstep.runner import run_scenario
from hil.model.scenario import PoseNoise, Scenario

__all__ = ["TrialDraws", "CampaignSpec", "Trial", "ControllerStats", "Campaign",
           "trial_draws", "run_trial", "run_campaign", "trial_seed", "KE_FIELDS",
           "SERIES", "write_outputs"]



@dataclass(frozen=True)
class CampaignSpec:
    """What every trial of a campaign shares: pose noise (m, rad, one standard
    deviation), initial-pose scatter (m per axis, deg), the run's length (None: the
    scenario's) and the sampling of the series (every ``every``-th tick)."""

    noise_m: float = 2e-4
    noise_rad: float = 5e-4
    scatter_m: float = 0.005
    scatter_deg: float = 1.0
    duration_s: float | None = None
    every: int = 25


@dataclass(frozen=True)
class TrialDraws:
    """What one trial drew from its seed: the scenario as flown (initial pose
    scattered, the fan's own seed) and its pose noise."""

    seed: int
    scenario: Scenario
    pose_noise: PoseNoise | None


def trial_seed(campaign_seed: int, i: int) -> int:
    """Trial ``i`` (from 0) of a campaign seeded ``campaign_seed``."""
    return int(campaign_seed) + int(i)


def trial_draws(scenario: Scenario, seed: int, spec: CampaignSpec) -> TrialDraws:
    """The trial of ``seed``: three independent streams (fan, pose noise, initial
    scatter) spawned from it, so that changing one spread leaves the others' draws."""
    fan_s, noise_s, scatter_s = (int(c.generate_state(1)[0])
                                 for c in np.random.SeedSequence(seed).spawn(3))
    rng = np.random.default_rng(scatter_s)
    dx, dy = rng.normal(0.0, spec.scatter_m, 2) if spec.scatter_m > 0 else (0.0, 0.0)
    dth = rng.normal(0.0, spec.scatter_deg) if spec.scatter_deg > 0 else 0.0
    x0, y0 = scenario.initial_position_m
    flown = dataclasses.replace(
        scenario, initial_position_m=(x0 + float(dx), y0 + float(dy)),
        initial_attitude_deg=scenario.initial_attitude_deg + float(dth),
        fan=dataclasses.replace(scenario.fan, seed=fan_s) if scenario.fan else None,
        pose_noise=None)
    noise = (PoseNoise(position_m=(spec.noise_m, spec.noise_m), attitude_rad=spec.noise_rad,
                       seed=noise_s) if spec.noise_m > 0 or spec.noise_rad > 0 else None)
    return TrialDraws(seed, flown, noise)


def run_trial(cfg: FlightConfig, scenario: Scenario, controller: str, seed: int,
              spec: CampaignSpec = CampaignSpec()) -> Trial:
    """Fly the trial of ``seed`` (module docstring); its series every ``spec.every``-th
    tick."""
    d = trial_draws(scenario, seed, spec)
    r = run_scenario(cfg, d.scenario, controller, duration_s=spec.duration_s,
                     pose_noise=d.pose_noise)
    k = slice(None, None, spec.every)
    cx, cy = cfg.guidance.center_m
    rows = [r.error_m[k] * 1e3, r.true[k, 0] - cx, r.true[k, 1] - cy]
    rows += [r.column(f)[k] for f in KE_FIELDS]
    m = r.metrics
    info = {"impulse_ns": float(r.info.get("impulse_ns", float("nan"))),
            "force_saturated_s": r.last("sat_force") * r.dt,
            "torque_saturated_s": r.last("sat_torque") * r.dt}
    return Trial(seed, controller, r.t[k].copy(), np.vstack(rows), m.steady.max_mm,
                 m.steady.rms_mm, m.transient.max_mm, list(r.info["faults"]), r.wall_s, info)


def run_campaign(cfg: FlightConfig, scenario: Scenario, controllers=("pd", "sac"), *,
                 trials: int = 5, seed: int = 0, spec: CampaignSpec = CampaignSpec(),
                 jobs: int | None = None,
                 progress: Callable[[str], None] | None = None) -> Campaign:
    """``trials`` trials of ``scenario`` for each of ``controllers``, seeds
    ``seed`` .. ``seed + trials - 1``, on ``jobs`` processes (default: the CPU count;
    1: here). ``progress(line)``: one line per trial done."""
    if trials < 1:
        raise ValueError(f"run_campaign: trials: expected an integer >= 1, got {trials!r}")
    t0 = time.perf_counter()
    keys = [(c, trial_seed(seed, i)) for c in controllers for i in range(trials)]
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(keys)))
    done: dict[tuple[str, int], Trial] = {}
    say = progress or (lambda line: None)

    def got(key, tr):
        done[key] = tr
        steady = "n/a" if tr.steady_max_mm is None else f"{tr.steady_max_mm:.2f} mm"
        say(f"[{len(done)}/{len(keys)}] {scenario.name} {key[0]} seed {key[1]}: "
            f"steady max {steady} ({tr.wall_s:.1f} s)")

    if jobs == 1:
        for key in keys:
            got(key, run_trial(cfg, scenario, key[0], key[1], spec))
    else:
        compiled.usable()     # numba loaded once here: forked workers inherit it
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futs = {pool.submit(run_trial, cfg, scenario, c, s, spec): (c, s) for c, s in keys}
            for f in as_completed(futs):
                got(futs[f], f.result())
    stats = {c: ControllerStats.of(c, [done[(c, trial_seed(seed, i))] for i in range(trials)])
             for c in controllers}
    t = done[keys[0]].t
    return Campaign(scenario.name, seed, spec, t, stats, time.perf_counter() - t0, jobs)


