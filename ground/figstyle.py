"""The one look of every figure: hil's simulations and ``ground report``'s flown runs.

What it holds: the matplotlib settings (:data:`RC`: font sizes, line widths, grid,
colour cycle), the controllers' colours (:data:`CONTROLLER`: PD and SAC look the same
in every figure), the sizes for a paper (:data:`ONE_COLUMN_IN`, :data:`TWO_COLUMNS_IN`),
the PNG resolution (:data:`PNG_DPI`), the formats (:data:`FORMATS`, :func:`parse_formats`),
the two panels both tools draw (:func:`tracking_figure`: trajectory against the desired
circle, tracking error against time with the steady-state window marked;
:func:`error_figure`: the error alone) and :func:`save`, which writes a figure in each
format asked for.

Why it lives here: figures are made on the station side, never on the platform.
``ground`` may not import ``hil`` (import-linter, "ground-no-sim"), so the style
cannot live in hil; ``hil`` may import ``ground`` (hil.bench already does), so hil
uses it from here. In ``flightsw`` it would be flight code, which draws nothing. The
module imports no other ground module (it sits outside ground's layers, as
report.py does) and imports matplotlib only inside its functions: importing it costs
nothing where the ``figures`` extra is not installed, and :func:`available` says
whether it is.

The steady-state start is not a constant here: each caller passes the one its
metrics use (hil.model.metrics.STEADY_START_S, ground.report.STEADY_START_S), so the
mark on a figure is where the numbers beside it begin.

Positions are plotted relative to the target (at (0, 0)), as in the thesis, with the
table's x pointing down and y to the right.

Requirements (tests/hil/test_figure_style.py):
FIG-1 ``--format png|pdf|svg`` (repeatable, or a comma list) on ``hil run``, ``hil
thesis`` and ``ground report``: a file of that type for each; anything else is one
line and exit status 2. PDF and SVG carry no date: the same figure, the same bytes.
FIG-2 every error-against-time panel marks the steady-state window where the metrics
start it, with a legend entry.
FIG-3 the desired circle is drawn over the tracks (a higher zorder), dashed, and is
in the legend.
FIG-4 hil's figures and ground report's share the style: sizes, fonts, the PD and SAC
colours, the desired circle, the steady-state mark.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightsw.config import ConfigError

__all__ = ["FORMATS", "PNG_DPI", "ONE_COLUMN_IN", "TWO_COLUMNS_IN", "CONTROLLER", "RC",
           "DESIRED_ZORDER", "TRACK_ZORDER", "STEADY_GID", "STEADY_START_GID", "Track",
           "available", "missing_message", "parse_formats", "styled", "controller_style",
           "tracking_figure", "error_figure", "save"]

FORMATS = ("png", "pdf", "svg")
PNG_DPI = 200                 # a raster for slides and notes; PDF and SVG for a paper

# Widths of a two-column paper page (IEEE, AIAA): one column, and the full text width.
ONE_COLUMN_IN = 3.5
TWO_COLUMNS_IN = 7.16

# Okabe-Ito colours: told apart with every common colour-vision deficiency, and in
# grey print (PD dark blue, SAC vermillion, of different lightness).
OKABE_ITO = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442")
CONTROLLER = {"pd": {"color": OKABE_ITO[0], "label": "PD"},
              "sac": {"color": OKABE_ITO[1], "label": "SAC"}}

# Drawing order: the shaded steady-state window behind everything, the grid, the
# tracks, the desired circle over the tracks (dashed: a track that follows it to the
# millimetre would hide it otherwise), the target on top.
WINDOW_ZORDER = 0.5
TRACK_ZORDER = 2.0
DESIRED_ZORDER = 3.0
TARGET_ZORDER = 4.0

# The gids of the steady-state marks (found again by tests and by anyone post-editing
# an SVG: matplotlib writes a gid as the element's id).
STEADY_GID = "steady-state"
STEADY_START_GID = "steady-state-start"

RC = {
    "font.size": 8.0,
    "axes.titlesize": 8.0,
    "axes.labelsize": 8.0,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "legend.fontsize": 7.0,
    "figure.titlesize": 9.0,
    "lines.linewidth": 1.0,
    "axes.linewidth": 0.6,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "xtick.major.size": 3.0,
    "ytick.major.size": 3.0,
    "axes.grid": True,
    "grid.linewidth": 0.4,
    "grid.alpha": 0.35,
    "grid.color": "#9a9a9a",
    "axes.axisbelow": True,
    "legend.framealpha": 0.9,
    "legend.edgecolor": "#cccccc",
    "legend.handlelength": 2.2,
    "figure.dpi": 100.0,
    "savefig.dpi": PNG_DPI,
    # Fonts embedded as TrueType (42), not Type 3: what journals' checkers ask for.
    "pdf.fonttype": 42,
    "ps.fonttype": 42,
    # SVG element ids from a fixed salt (a random one by default): the same figure,
    # the same bytes.
    "svg.hashsalt": "flightsw",
}


@dataclass
class Track:
    """One run as a figure draws it (N samples): ``t`` (N,) s; ``x``, ``y`` (N,) m in
    the table frame; ``error_m`` (N,) the tracking error, eq. (4.4), m. Anything with
    these attributes will do (hil's Trace is one)."""

    controller: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    error_m: np.ndarray


def available() -> bool:
    """Whether matplotlib (the ``figures`` extra) is installed."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def missing_message() -> str:
    return "matplotlib is not installed: no figures (pip install 'flightsw[figures]')"


def parse_formats(values) -> tuple[str, ...]:
    """``--format`` values (each one format or a comma list; None: the default, PNG)
    as a tuple of distinct formats in the order given. ConfigError for any other."""
    if not values:
        return ("png",)
    out: list[str] = []
    for value in values:
        for part in str(value).split(","):
            fmt = part.strip().lower()
            if fmt not in FORMATS:
                raise ConfigError(f"--format: expected {', '.join(FORMATS)} "
                                  f"(one, or a comma list), got {part.strip()!r}")
            if fmt not in out:
                out.append(fmt)
    return tuple(out)


def _rc() -> dict:
    from cycler import cycler

    return dict(RC, **{"axes.prop_cycle": cycler(color=list(OKABE_ITO))})


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")         # files only: never a window, never a display needed
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def styled():
    """The style in force for what is drawn (and saved) inside: matplotlib reads its
    settings when an artist is made and some (ticks, fonts) only when it draws, so
    figures are built and saved inside, and nothing outside is changed."""
    plt = _pyplot()
    with plt.rc_context(_rc()):
        yield plt


def controller_style(controller: str, index: int = 0) -> dict:
    """Colour and legend label of a controller's line; unknown ones take the cycle."""
    st = CONTROLLER.get(controller)
    if st is not None:
        return dict(st)
    return {"color": OKABE_ITO[(2 + index) % len(OKABE_ITO)], "label": controller}


def _desired(ax, radius: float) -> None:
    phi = np.linspace(0.0, 2.0 * np.pi, 721)
    # Thinner than a track and dashed with gaps as long as the dashes: over a track
    # that follows it, the circle shows in black and the track in its colour between.
    ax.plot(radius * np.sin(phi), radius * np.cos(phi), color="black", lw=0.8,
            ls=(0, (3.0, 3.0)), label="desired", zorder=DESIRED_ZORDER, gid="desired")


def draw_desired(ax, radius: float) -> None:
    """The desired circle (``radius`` m) about the target at the origin, in this
    style: hil's campaign figures draw it too."""
    _desired(ax, radius)


def _trajectory_panel(ax, tracks, center, radius: float) -> None:
    cx, cy = center
    for i, tr in enumerate(tracks):
        # Table frame: x down, y right; y on the horizontal axis, x downwards.
        ax.plot(np.asarray(tr.y) - cy, np.asarray(tr.x) - cx, lw=1.1, zorder=TRACK_ZORDER,
                **controller_style(tr.controller, i))
    if radius > 0.0:
        _desired(ax, radius)
    ax.plot([0.0], [0.0], "ks", ms=4, label="target", zorder=TARGET_ZORDER)
    ax.set_xlabel("y relative to target [m]")
    ax.set_ylabel("x relative to target [m]")
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="center", bbox_to_anchor=(0.5, 0.3))
    ax.set_title("(a) trajectory")


def _mark_steady(ax, steady_start_s: float, t_end: float) -> None:
    """The steady-state window [steady_start_s, t_end] shaded, its start a line."""
    ax.axvspan(steady_start_s, max(t_end, steady_start_s), color="#bdbdbd", alpha=0.35,
               lw=0, zorder=WINDOW_ZORDER, gid=STEADY_GID,
               label=f"steady state (t ≥ {steady_start_s:g} s)")
    ax.axvline(steady_start_s, color="#555555", lw=0.8, ls=":", zorder=WINDOW_ZORDER,
               gid=STEADY_START_GID)


def _error_panel(ax, tracks, start_s: float, end_s: float | None, steady_start_s: float,
                 log_y: bool = False) -> None:
    t_end = 0.0
    for i, tr in enumerate(tracks):
        t, e = np.asarray(tr.t), np.asarray(tr.error_m) * 1000.0
        keep = (t >= start_s) & (t <= (end_s if end_s is not None else np.inf))
        if not keep.any():        # a run shorter than the panel's start: all of it
            keep = np.ones_like(t, dtype=bool)
        ax.plot(t[keep], e[keep], lw=0.9, zorder=TRACK_ZORDER, **controller_style(tr.controller, i))
        if t.size:
            t_end = max(t_end, float(t[keep][-1]))
    _mark_steady(ax, steady_start_s, t_end if end_s is None else end_s)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tracking error $R_e$ [mm]")
    if log_y:
        ax.set_yscale("log")
    else:
        ax.set_ylim(0.0, None)
    ax.legend(loc="best")


def tracking_figure(title: str, tracks, center, radius: float, *, panel_start_s: float,
                    steady_start_s: float):
    """A figure (returned, not saved) of two panels across the page: (a) each track
    and the desired circle (``center`` (2,) m, ``radius`` m; none drawn if 0),
    relative to the target; (b) each track's tracking error in mm from
    ``panel_start_s`` (s; all of a run shorter than that), the steady-state window
    from ``steady_start_s`` (s) shaded."""
    with styled() as plt:
        fig, (a, b) = plt.subplots(1, 2, figsize=(TWO_COLUMNS_IN, 3.1), layout="constrained",
                                   gridspec_kw={"width_ratios": [1.0, 1.35]})
        _trajectory_panel(a, tracks, center, radius)
        _error_panel(b, tracks, panel_start_s, None, steady_start_s)
        b.set_title(f"(b) tracking error, t ≥ {panel_start_s:g} s")
        fig.suptitle(title)
    return fig


def error_figure(title: str, tracks, *, end_s: float, steady_start_s: float,
                 log_y: bool = False):
    """A figure (returned, not saved) one column wide: the tracking error (mm) of each
    track from 0 to ``end_s`` (s), the steady-state window from ``steady_start_s`` (s)
    shaded; ``log_y`` for a logarithmic error axis."""
    with styled() as plt:
        fig, ax = plt.subplots(figsize=(ONE_COLUMN_IN, 2.5), layout="constrained")
        _error_panel(ax, tracks, 0.0, end_s, steady_start_s, log_y)
        ax.set_xlim(0.0, end_s)
        ax.set_title(title)
    return fig


_NO_DATE = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}


def save(fig, stem: Path, formats=("png",)) -> list[Path]:
    """Write ``fig`` as ``stem.<format>`` for each of ``formats`` (PNG at
    :data:`PNG_DPI`), close it, and return the paths written."""
    stem = Path(stem)
    paths = []
    with styled() as plt:
        try:
            for fmt in formats:
                if fmt not in FORMATS:
                    raise ValueError(f"save: format: expected one of {FORMATS}, got {fmt!r}")
                path = stem.parent / f"{stem.name}.{fmt}"
                # No creation date in a PDF or SVG: the same run, the same bytes.
                fig.savefig(path, format=fmt, dpi=PNG_DPI, metadata=_NO_DATE.get(fmt))
                paths.append(path)
        finally:
            plt.close(fig)
    return paths
