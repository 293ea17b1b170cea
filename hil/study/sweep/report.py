"""``hil sweep report``: where SAC beats PD, over a sweep's parameters.

Per point, over its trials: the mean and standard deviation of each controller's
steady-state maximum, and SAC's **advantage** = PD's mean steady max / SAC's (above 1:
SAC ahead; below 1: SAC loses). Written as ``points.csv`` (one row per point) and,
for every pair of parameters, a map (``map-<a>--<b>.png``): (a) the advantage at each
(a, b), its worst over the other parameters where there are more than two, the points
where SAC loses marked with a cross; (b) the dispersion, SAC's and PD's 3 sigma of the
steady max over the trials (the larger over the other parameters), as two markers'
sizes. With one parameter, the advantage and both controllers' means with their 3
sigma against it (``map-<a>.png``).

Requirements (tests/hil/test_sweep.py): SWP-7 a point's advantage is PD's mean steady
max over SAC's, over its trials on record; the points where SAC loses are those under 1.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.study.sweep.store import ResultStore

__all__ = ["PointFigures", "point_figures", "write_report"]


@dataclass
class PointFigures:
    index: int
    key: str
    values: dict
    n: dict            # controller -> trials on record
    mean: dict         # controller -> mean steady max, mm
    sd: dict           # controller -> its sample standard deviation (NaN under 2)

    @property
    def advantage(self) -> float:
        pd, sac = self.mean.get("pd", math.nan), self.mean.get("sac", math.nan)
        return pd / sac if sac > 0 else math.nan

    @property
    def sac_loses(self) -> bool:
        return self.advantage < 1.0


def point_figures(folder: Path) -> tuple[dict, list[PointFigures]]:
    """(spec.json, the figures of every point with trials on record), from ``folder``."""
    folder = Path(folder)
    meta = json.loads((folder / "spec.json").read_text())
    rows = ResultStore(folder).table().to_pylist()
    by: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        by.setdefault((r["point"], r["controller"]), []).append(r["steady_max_mm"])
    out = []
    for p in meta["points"]:
        n, mean, sd = {}, {}, {}
        for c in meta["controllers"]:
            xs = np.array([x for x in by.get((p["key"], c), [])
                           if x is not None and x == x], float)     # NaN: no steady state
            n[c] = int(xs.size)
            mean[c] = float(xs.mean()) if xs.size else math.nan
            sd[c] = float(xs.std(ddof=1)) if xs.size > 1 else math.nan
        if any(n.values()):
            out.append(PointFigures(p["index"], p["key"], p["values"], n, mean, sd))
    return meta, out


def _safe(key: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in key)


def write_report(folder: Path, formats=("png",), make_figures: bool = True) -> list[Path]:
    """points.csv and the maps (module docstring) in ``folder``; the files written."""
    folder = Path(folder)
    meta, pts = point_figures(folder)
    params = meta["parameters"]
    ctl = meta["controllers"]
    files = []
    path = folder / "points.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["index", "key", *params,
                    *(f"{c}_{what}" for c in ctl for what in ("trials", "mean_mm", "sd_mm")),
                    "advantage", "sac_loses"])
        for p in pts:
            w.writerow([p.index, p.key, *(p.values[k] for k in params),
                        *(x for c in ctl for x in (p.n[c], p.mean[c], p.sd[c])),
                        p.advantage, int(p.sac_loses)])
    files.append(path)
    if not make_figures or not pts or set(ctl) != {"pd", "sac"}:
        return files
    from ground import figstyle

    pairs = list(itertools.combinations(params, 2)) or [(params[0],)]
    with figstyle.styled() as plt:
        for pair in pairs:
            fig = _map(plt, pts, pair, meta)
            stem = "map-" + "--".join(_safe(k) for k in pair)
            files += figstyle.save(fig, folder / stem, formats)
            plt.close(fig)
    return files


def _map(plt, pts, pair, meta):
    n = meta["trials"]
    title = (f"{meta['name']}: SAC's advantage (PD max / SAC max), {n} trial"
             f"{'' if n == 1 else 's'} per point and controller")
    if len(pair) == 1:
        (a,) = pair
        order = sorted(pts, key=lambda p: p.values[a])
        x = np.array([p.values[a] for p in order])
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
        adv = np.array([p.advantage for p in order])
        ax1.plot(x, adv, "o-")
        ax1.axhline(1.0, color="k", lw=0.8)
        lose = adv < 1
        ax1.plot(x[lose], adv[lose], "x", color="C3", ms=10, label="SAC loses")
        ax1.set_xlabel(a)
        ax1.set_ylabel("PD max / SAC max")
        if lose.any():
            ax1.legend()
        for c in ("pd", "sac"):
            m = np.array([p.mean[c] for p in order])
            s = np.nan_to_num(np.array([p.sd[c] for p in order]))
            ax2.errorbar(x, m, yerr=3 * s, fmt="o-", capsize=3, label=f"{c.upper()} mean ±3σ")
        ax2.set_xlabel(a)
        ax2.set_ylabel("steady-state max [mm]")
        ax2.legend()
        fig.suptitle(title)
        return fig
    a, b = pair
    cells: dict[tuple[float, float], list] = {}
    for p in pts:
        cells.setdefault((p.values[a], p.values[b]), []).append(p)
    xs = np.array([k[0] for k in cells])
    ys = np.array([k[1] for k in cells])
    # the worst over the other parameters, the points not (yet) complete left out
    worst = np.array([np.nanmin([p.advantage for p in v]) if any(
        p.advantage == p.advantage for p in v) else np.nan for v in cells.values()])
    sd_sac = np.array([max(np.nan_to_num(p.sd["sac"]) for p in v) for v in cells.values()])
    sd_pd = np.array([max(np.nan_to_num(p.sd["pd"]) for p in v) for v in cells.values()])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5.2), layout="constrained")
    from matplotlib.colors import TwoSlopeNorm

    lo, hi = np.nanmin(worst), np.nanmax(worst)
    norm = TwoSlopeNorm(vcenter=1.0, vmin=min(lo, 0.99), vmax=max(hi, 1.01))
    sc = ax1.scatter(xs, ys, c=worst, cmap="RdBu", norm=norm, s=160, edgecolors="k")
    lose = worst < 1.0
    ax1.scatter(xs[lose], ys[lose], marker="x", color="k", s=90, label="SAC loses")
    for x, y, v in zip(xs, ys, worst):
        ax1.annotate(f"{v:.2f}", (x, y), textcoords="offset points", xytext=(0, 11),
                     ha="center", fontsize=8)
    fig.colorbar(sc, ax=ax1, label="PD max / SAC max" + (" (worst over the others)"
                                                          if len(meta["parameters"]) > 2 else ""))
    ax1.set_xlabel(a)
    ax1.set_ylabel(b)
    ax1.margins(0.12)
    if lose.any():
        ax1.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    ax1.set_title("(a) SAC's advantage")
    scale = 400.0 / max(1e-9, float(max(sd_sac.max(), sd_pd.max())) * 3)
    ax2.scatter(xs, ys, s=3 * sd_pd * scale + 4, facecolors="none", edgecolors="C0",
                label="PD 3σ")
    ax2.scatter(xs, ys, s=3 * sd_sac * scale + 4, color="C1", alpha=0.6, label="SAC 3σ")
    ax2.set_xlabel(a)
    ax2.set_ylabel(b)
    ax2.set_title("(b) dispersion over the trials (3σ of the steady max)")
    ax2.margins(0.12)
    ax2.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)
    fig.suptitle(title)
    return fig
