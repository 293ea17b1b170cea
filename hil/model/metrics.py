"""Tracking-error metrics of chapter 4.

Eq. (4.4): ``R_e(t) = | R_t - || r(t) - r_t || |``, the distance of the chaser from
the circle, whatever guidance wanted at that instant (so PD, which tracks the
set-point, and SAC, which tracks its lagging ideal model, are compared fairly).

The thesis calls the first ~15 s the transient (the chaser starts 0.35 m inside the
circle) and reads the steady state off its figures; the issue fixes the windows:
transient [0, 15) s, steady state [30 s, end].
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# The steady state's start and the words for a run without one have one home, the
# flight's summary (flightsw run says the same as every hil command).
from flightsw.host import STEADY_NA, STEADY_START_S, mm_text

__all__ = ["tracking_error", "WindowStats", "TrackingMetrics", "tracking_metrics",
           "TRANSIENT_END_S", "STEADY_START_S", "STEADY_NA", "mm_text"]

TRANSIENT_END_S = 15.0


def tracking_error(x: np.ndarray, y: np.ndarray, center, radius: float) -> np.ndarray:
    """R_e(t) in m, shape of ``x``: distance of (x, y) (m) from the circle."""
    return np.abs(radius - np.hypot(np.asarray(x) - center[0], np.asarray(y) - center[1]))


@dataclass(frozen=True)
class WindowStats:
    """Max, RMS and mean of R_e over a time window, in mm; samples counted."""

    max_mm: float
    rms_mm: float
    mean_mm: float
    samples: int

    @classmethod
    def of(cls, err_m: np.ndarray) -> "WindowStats":
        if err_m.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, 0)
        e = err_m * 1000.0
        return cls(float(e.max()), float(np.sqrt(np.mean(e * e))), float(e.mean()), int(e.size))


@dataclass(frozen=True)
class TrackingMetrics:
    transient: WindowStats
    steady: WindowStats

    def as_dict(self) -> dict:
        return {"transient": asdict(self.transient), "steady": asdict(self.steady)}


def tracking_metrics(t: np.ndarray, err_m: np.ndarray, transient_end_s: float = TRANSIENT_END_S,
                     steady_start_s: float = STEADY_START_S) -> TrackingMetrics:
    """Transient (t < transient_end_s) and steady-state (t >= steady_start_s) stats."""
    t = np.asarray(t)
    # A small tolerance so that 30 s on a 0.002 s grid counts as 30 s.
    eps = 1e-9
    return TrackingMetrics(
        transient=WindowStats.of(err_m[t < transient_end_s - eps]),
        steady=WindowStats.of(err_m[t >= steady_start_s - eps]),
    )
