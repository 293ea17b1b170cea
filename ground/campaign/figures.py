"""Chapter 5's figures of a campaign (mean and 3 sigma of N trials), from
:class:`ground.campaign.stats.ControllerStats`: the same code for ``hil campaign`` (simulated
trials) and ``ground campaign`` (the platform's logs). Needs matplotlib (the
``figures`` extra), in the look of :mod:`ground.figstyle`.

Each ``*_figure`` returns the matplotlib Figure (:func:`ground.figstyle.save` writes
it and closes it).
"""

from __future__ import annotations

import numpy as np

from ground import figstyle
from ground.report import STEADY_START_S

__all__ = ["campaign_trajectory_figure", "campaign_error_figure", "campaign_gains_figure"]


def _band(ax, t, mean, sd, style, label=None):
    ax.fill_between(t, mean - 3.0 * sd, mean + 3.0 * sd, color=style["color"], alpha=0.25,
                    lw=0, zorder=figstyle.TRACK_ZORDER - 0.5,
                    label=f"{style['label']} ±3σ" if label is None else label)
    ax.plot(t, mean, lw=1.0, color=style["color"], zorder=figstyle.TRACK_ZORDER,
            label=f"{style['label']} mean")


def campaign_trajectory_figure(title: str, t, stats, center, radius: float,
                               every_s: float = 0.5):
    """Figs. 5.8, 5.10, 5.12, 5.14: per controller (a panel each, side by side) the mean
    path relative to the target and its 3 sigma dispersion region (an ellipse of
    3 sigma_x by 3 sigma_y every ``every_s`` along it), the desired circle. ``stats``:
    {controller: ControllerStats}; ``t`` (T,) s."""
    from matplotlib.patches import Ellipse

    t = np.asarray(t)
    step = max(1, int(round(every_s / float(t[1] - t[0])))) if t.size > 1 else 1
    with figstyle.styled() as plt:
        fig, axes = plt.subplots(1, len(stats), figsize=(figstyle.TWO_COLUMNS_IN, 3.3),
                                 layout="constrained", squeeze=False)
        for i, (ax, (name, st)) in enumerate(zip(axes[0], stats.items())):
            style = figstyle.controller_style(name, i)
            mx, my = st.mean[1], st.mean[2]          # rel_x, rel_y (m)
            sx, sy = st.sd[1], st.sd[2]
            for k in range(0, t.size, step):
                # table frame: y across, x down (as chapter 4's figures)
                ax.add_patch(Ellipse((my[k], mx[k]), 6.0 * sy[k], 6.0 * sx[k],
                                     color=style["color"], alpha=0.12, lw=0,
                                     zorder=figstyle.TRACK_ZORDER - 0.5))
            ax.plot(my, mx, lw=1.0, color=style["color"], zorder=figstyle.TRACK_ZORDER,
                    label=f"{style['label']} mean")
            ax.fill([], [], color=style["color"], alpha=0.3, label="3σ dispersion")
            if radius > 0:
                figstyle.draw_desired(ax, radius)
            ax.plot([0.0], [0.0], "ks", ms=4, label="target", zorder=figstyle.TARGET_ZORDER)
            ax.set_xlabel("y relative to target [m]")
            ax.set_ylabel("x relative to target [m]")
            ax.invert_yaxis()
            ax.set_aspect("equal", adjustable="datalim")
            ax.legend(loc="center", fontsize="small")
            ax.set_title(f"({'ab'[i] if i < 2 else i}) {style['label']}, "
                         f"{len(st.trials)} trials")
        fig.suptitle(title)
    return fig


def campaign_error_figure(title: str, t, stats):
    """Figs. 5.9, 5.11, 5.13, 5.15: the tracking error's mean and its ±3 sigma band
    against time, (a) the transient from 0 s, (b) the steady state from 30 s, every
    controller in both."""
    t = np.asarray(t)
    with figstyle.styled() as plt:
        fig, (a, b) = plt.subplots(1, 2, figsize=(figstyle.TWO_COLUMNS_IN, 2.9),
                                   layout="constrained")
        early, late = t < STEADY_START_S, t >= STEADY_START_S - 1e-9
        for i, (name, st) in enumerate(stats.items()):
            style = figstyle.controller_style(name, i)
            _band(a, t[early], st.mean[0][early], st.sd[0][early], style)
            if late.any():
                _band(b, t[late], st.mean[0][late], st.sd[0][late], style)
        for ax, what in ((a, "(a) transient"), (b, f"(b) steady state, t ≥ {STEADY_START_S:g} s")):
            ax.set_xlabel("time [s]")
            ax.set_ylabel("tracking error $R_e$ [mm]")
            ax.set_title(what)
            ax.legend(loc="best", fontsize="small")
        fig.suptitle(title)
    return fig


def campaign_gains_figure(title: str, t, stats, names):
    """Fig. 5.16: SAC's K_e entries, mean and ±3 sigma band against time, one panel
    each (``names``: the record's field names, in the order of the series from index
    3 on)."""
    t = np.asarray(t)
    st = stats.get("sac")
    with figstyle.styled() as plt:
        fig, axes = plt.subplots(2, 2, figsize=(figstyle.TWO_COLUMNS_IN, 4.2),
                                 layout="constrained", sharex=True)
        style = figstyle.controller_style("sac")
        for j, (ax, name) in enumerate(zip(axes.flat, names)):
            if st is not None:
                _band(ax, t, st.mean[3 + j], st.sd[3 + j], style)
            ax.set_title(name.replace("sac_ke_", "$K_e$ ").replace("xx", " x,x")
                         .replace("xy", " x,y").replace("yx", " y,x").replace("yy", " y,y"))
            ax.set_ylabel("N/unit")
        for ax in axes[1]:
            ax.set_xlabel("time [s]")
        axes[0][0].legend(loc="best", fontsize="small")
        fig.suptitle(title)
    return fig
