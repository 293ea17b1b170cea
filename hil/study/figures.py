"""Figures in the style of chapter 4: the trajectory against the desired circle and the
tracking error against time, PD and SAC together. Needs matplotlib (the ``figures``
extra); :func:`available` says whether it is installed.

Positions are plotted relative to the target, as in the thesis (target at (0, 0)),
with table x pointing down and y to the right.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["available", "scenario_figure", "transient_figure", "Trace"]


def available() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


class Trace:
    """What a figure needs of one run, decimated: t (s), x, y (m), error (m)."""

    def __init__(self, controller: str, t, x, y, error_m):
        self.controller = controller
        self.t = np.asarray(t)
        self.x = np.asarray(x)
        self.y = np.asarray(y)
        self.error_m = np.asarray(error_m)

    @classmethod
    def of(cls, res, every: int = 5) -> "Trace":
        return cls(res.controller, res.t[::every], res.true[::every, 0], res.true[::every, 1],
                   res.error_m[::every])


_STYLE = {"pd": dict(color="tab:blue", label="PD"), "sac": dict(color="tab:red", label="SAC")}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def scenario_figure(path: Path, title: str, traces: list[Trace], center, radius: float,
                    steady_start_s: float = 15.0) -> Path:
    """(a) trajectory and desired circle, relative to the target; (b) tracking error
    from ``steady_start_s`` on, in mm."""
    plt = _plt()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.4]})
    phi = np.linspace(0, 2 * np.pi, 721)
    # Table frame: x down, y right. Plot y on the horizontal axis, x downwards.
    ax0.plot(radius * np.sin(phi), radius * np.cos(phi), "k--", lw=1, label="desired")
    for tr in traces:
        st = _STYLE.get(tr.controller, dict(label=tr.controller))
        ax0.plot(tr.y - center[1], tr.x - center[0], lw=1.2, **st)
    ax0.plot([0], [0], "ks", ms=6, label="target")
    ax0.set_xlabel("y relative to target [m]")
    ax0.set_ylabel("x relative to target [m]")
    ax0.invert_yaxis()
    ax0.set_aspect("equal")
    ax0.grid(alpha=0.3)
    ax0.legend(loc="center", bbox_to_anchor=(0.5, 0.32), fontsize=8)
    ax0.set_title("(a) trajectory")
    for tr in traces:
        st = _STYLE.get(tr.controller, dict(label=tr.controller))
        keep = tr.t >= steady_start_s
        ax1.plot(tr.t[keep], tr.error_m[keep] * 1000.0, lw=0.9, **st)
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("tracking error $R_e$ [mm]")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    ax1.set_title(f"(b) tracking error, t >= {steady_start_s:g} s")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def transient_figure(path: Path, title: str, traces: list[Trace], end_s: float = 15.0) -> Path:
    """Tracking error during the transient (Fig. 4.4a)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for tr in traces:
        st = _STYLE.get(tr.controller, dict(label=tr.controller))
        keep = tr.t <= end_s
        ax.plot(tr.t[keep], tr.error_m[keep] * 1000.0, lw=1.2, **st)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tracking error $R_e$ [mm]")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
