"""The statistics of N trials and their outputs (thesis eqs. 5.1 and 5.2): the same code
for a simulated campaign (``hil campaign``, hil.study.campaign) and for one flown on
the platform (``ground campaign``, :mod:`ground.campaign.fromlogs`).

A trial is its sampled series (:data:`SERIES`: the tracking error in mm, the position
relative to the target in m, SAC's K_e entries) on a common time base. Over the trials
of a controller, at every sample: the mean (eq. 5.1) and the sample standard
deviation with N - 1 (eq. 5.2); the bands are mean +- 3 sigma. The figures of merit:
the steady-state (t >= 30 s) maximum of the mean, of mean + 3 sigma, and the largest
3 sigma width.

Requirements (tests/hil/test_campaign.py): CAMP-1 the statistics are numpy's (mean,
std with ddof = 1) on the same trials; CAMP-3 the outputs (JSON, CSV, .mat) hold the
same numbers.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ground.report import STEADY_START_S

__all__ = ["Trial", "ControllerStats", "Campaign", "write_outputs", "SERIES", "KE_FIELDS"]

KE_FIELDS = ("sac_ke_xx", "sac_ke_xy", "sac_ke_yx", "sac_ke_yy")
# the sampled series of a trial, in this order
SERIES = ("err_mm", "rel_x_m", "rel_y_m") + KE_FIELDS


def _spec_dict(spec) -> dict:
    """What the trials shared, for summary.json: a dataclass's fields, or a dict."""
    if dataclasses.is_dataclass(spec):
        return dataclasses.asdict(spec)
    return dict(spec or {})


@dataclass
class Trial:
    """One trial's decimated series: ``t`` (T,) s, ``series`` (len(SERIES), T) in the
    order of :data:`SERIES`, and its metrics (mm)."""

    seed: int
    controller: str
    t: np.ndarray
    series: np.ndarray
    steady_max_mm: float | None
    steady_rms_mm: float | None
    transient_max_mm: float | None
    faults: list
    wall_s: float
    # more figures of the run where known (a simulated trial's: impulse_ns, the
    # nozzles' total impulse, N s; force_saturated_s, torque_saturated_s)
    info: dict = field(default_factory=dict)


@dataclass
class ControllerStats:
    """Over the trials of one controller: ``mean`` and ``sd`` (ddof = 1; NaN for one
    trial), each (len(SERIES), T); the figures of merit (mm, steady state t >= 30 s;
    NaN where undefined)."""

    controller: str
    seeds: list[int]
    mean: np.ndarray
    sd: np.ndarray
    steady_max_of_mean_mm: float
    steady_max_of_upper_mm: float
    steady_max_3sd_mm: float
    trials: list[Trial]

    @classmethod
    def of(cls, controller: str, trials: list[Trial]) -> "ControllerStats":
        stack = np.stack([tr.series for tr in trials])        # (N, S, T)
        mean = stack.mean(axis=0)
        # one trial has no spread to speak of: NaN (null in summary.json), not 0
        sd = (stack.std(axis=0, ddof=1) if len(trials) > 1
              else np.full_like(mean, np.nan))
        t = trials[0].t
        steady = t >= STEADY_START_S - 1e-9
        err, err_sd = mean[0], sd[0]
        if steady.any():
            a = float(err[steady].max())
            b = float(np.max((err + 3.0 * err_sd)[steady]))     # NaN for one trial
            c = float(np.max((3.0 * err_sd)[steady]))
        else:
            a = b = c = math.nan
        return cls(controller, [tr.seed for tr in trials], mean, sd, a, b, c, trials)


@dataclass
class Campaign:
    scenario: str
    seed: int
    spec: CampaignSpec
    t: np.ndarray
    stats: dict[str, ControllerStats]
    wall_s: float
    jobs: int

    def summary(self) -> dict:
        """The campaign as one JSON-able object (summary.json)."""
        out = {"scenario": self.scenario, "seed": self.seed, "trials": len(
            next(iter(self.stats.values())).trials), "spec": _spec_dict(self.spec),
            "wall_s": round(self.wall_s, 3), "jobs": self.jobs, "controllers": {}}
        for name, st in self.stats.items():
            out["controllers"][name] = {
                "steady_max_of_mean_mm": _r(st.steady_max_of_mean_mm),
                "steady_max_of_mean_plus_3sd_mm": _r(st.steady_max_of_upper_mm),
                "steady_max_3sd_mm": _r(st.steady_max_3sd_mm),
                "trials": [{"seed": tr.seed, "steady_max_mm": _r(tr.steady_max_mm),
                            "steady_rms_mm": _r(tr.steady_rms_mm),
                            "transient_max_mm": _r(tr.transient_max_mm),
                            "faults": tr.faults} for tr in st.trials]}
        return out


def _r(x):
    return None if x is None or not math.isfinite(x) else round(float(x), 4)


def write_outputs(camp: Campaign, out_dir: Path, mat: bool = False, *, cfg=None,
                  formats: tuple[str, ...] = ("png",), make_figures: bool = True) -> list[Path]:
    """summary.json; per controller ``<c>-stats.csv`` (t, then the mean, sd and the
    +-3 sigma band of each series) and ``<c>-trials.csv`` (one row per trial and
    time); with ``mat``, campaign.mat (scipy: the export extra); with matplotlib, the
    figures (trajectory.*, error.*, and gains.* when SAC flew; the circle of ``cfg``'s
    guidance, none without it) in each of ``formats``."""
    from ground import figstyle
    from ground.campaign import figures

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "summary.json"
    path.write_text(json.dumps(camp.summary(), indent=2) + "\n", encoding="utf-8")
    files = [path]
    for name, st in camp.stats.items():
        cols = ["t_s"]
        data = [camp.t]
        for i, s in enumerate(SERIES):
            cols += [f"{s}_mean", f"{s}_sd", f"{s}_lo3", f"{s}_hi3"]
            data += [st.mean[i], st.sd[i], st.mean[i] - 3 * st.sd[i], st.mean[i] + 3 * st.sd[i]]
        path = out_dir / f"{name}-stats.csv"
        np.savetxt(path, np.column_stack(data), delimiter=",", fmt="%.17g",
                   header=",".join(cols), comments="")
        files.append(path)
        rows = [np.column_stack([np.full(camp.t.size, tr.seed, float), camp.t, tr.series.T])
                for tr in st.trials]
        path = out_dir / f"{name}-trials.csv"
        np.savetxt(path, np.vstack(rows), delimiter=",", fmt="%.17g",
                   header=",".join(("seed", "t_s") + SERIES), comments="")
        files.append(path)
    if mat:
        from scipy.io import savemat

        d = {"t_s": camp.t, "series": np.array(SERIES, dtype=object)}
        for name, st in camp.stats.items():
            d[f"{name}_mean"] = st.mean
            d[f"{name}_sd"] = st.sd
            d[f"{name}_seeds"] = np.asarray(st.seeds, float)
            d[f"{name}_trials"] = np.stack([tr.series for tr in st.trials])
        path = out_dir / "campaign.mat"
        savemat(path, d, do_compression=True)
        files.append(path)
    if make_figures and figstyle.available():
        n = len(next(iter(camp.stats.values())).trials)
        title = f"{camp.scenario}: {n} trials, mean and ±3σ"
        r = cfg.guidance.radius_m if cfg is not None else 0.0
        c = cfg.guidance.center_m if cfg is not None else (0.0, 0.0)
        files += figstyle.save(figures.campaign_trajectory_figure(title, camp.t, camp.stats, c, r),
                              out_dir / "trajectory", formats)
        files += figstyle.save(figures.campaign_error_figure(title, camp.t, camp.stats),
                              out_dir / "error", formats)
        if "sac" in camp.stats:
            files += figstyle.save(figures.campaign_gains_figure(title, camp.t, camp.stats,
                                                                KE_FIELDS),
                                  out_dir / "gains", formats)
    return files
