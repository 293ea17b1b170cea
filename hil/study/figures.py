"""Figures in the style of chapter 4: the trajectory against the desired circle and the
tracking error against time, PD and SAC together. Needs matplotlib (the ``figures``
extra); :func:`available` says whether it is installed.

The look (fonts, colours, sizes, the steady-state window, the desired circle over
the tracks, the formats) is ``ground report``'s too: both draw through
:mod:`ground.figstyle`. The windows are the metrics' (:mod:`hil.model.metrics`): the
error panel starts where the transient ends and shades the steady state from where
its statistics begin.

Each ``*_figure`` returns the matplotlib Figure; :func:`save` writes it in each
format asked for (``--format png|pdf|svg``) and closes it.
"""

from __future__ import annotations

import numpy as np

from ground import figstyle
from hil.model.metrics import STEADY_START_S, TRANSIENT_END_S

__all__ = ["available", "scenario_figure", "transient_figure", "save", "Trace", "FORMATS",
           "parse_formats", "campaign_trajectory_figure", "campaign_error_figure",
           "campaign_gains_figure"]

# Chapter 5's campaign figures are ground's (ground campaign draws them from the
# platform's logs with the same code)
from ground.campaign.figures import (campaign_error_figure, campaign_gains_figure,  # noqa: E402
                                     campaign_trajectory_figure)

FORMATS = figstyle.FORMATS
available = figstyle.available
parse_formats = figstyle.parse_formats
save = figstyle.save

# How much of the steady state the transient figure shows past the start of its
# window: enough to see the start marked and the error settled.
_TRANSIENT_TAIL_S = 10.0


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


def scenario_figure(title: str, traces: list[Trace], center, radius: float):
    """(a) trajectory and desired circle (``center`` (2,) m, ``radius`` m), relative to
    the target; (b) tracking error in mm from the end of the transient, the steady
    state shaded. Returns the Figure."""
    return figstyle.tracking_figure(title, traces, center, radius,
                                    panel_start_s=TRANSIENT_END_S,
                                    steady_start_s=STEADY_START_S)


def transient_figure(title: str, traces: list[Trace]):
    """Tracking error from the start (Fig. 4.4a), on a logarithmic axis (0.35 m down
    to millimetres), into the steady state, whose start is marked. Returns the Figure."""
    return figstyle.error_figure(title, traces, end_s=STEADY_START_S + _TRANSIENT_TAIL_S,
                                 steady_start_s=STEADY_START_S, log_y=True)


# -- chapter 5: campaigns (hil.study.campaign), the mean and its 3 sigma bands -------
