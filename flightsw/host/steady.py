"""The steady state's words: where it starts and what a summary says when a run never
reached it. One home for ``flightsw run``'s summary and every hil command's (hil
imports them from :mod:`flightsw.host`; flightsw imports nothing of hil).

The safety monitor keeps its steady-state figures from the same 30 s of running on
(flightsw.tick.safety: ``err_steady_*``; tests/flightsw/host/test_flight_summary.py
checks the two agree).
"""

from __future__ import annotations

__all__ = ["STEADY_START_S", "STEADY_NA", "mm_text"]

STEADY_START_S = 30.0    # s of running (eq. 4.4's steady state: from 30 s to the end)

# What every command prints in place of a steady-state figure a run too short has none
# of (the summaries' JSON has null there).
STEADY_NA = f"n/a (steady state starts at {STEADY_START_S:g} s; run >= {STEADY_START_S:g} s)"


def mm_text(value_mm: float | None, nd: int = 2, na: str = STEADY_NA) -> str:
    """``value_mm`` (mm) as text, ``"4.42 mm"``; ``na`` where there is no figure (None
    or NaN: the window the figure is taken over was never reached)."""
    if value_mm is None or value_mm != value_mm:
        return na
    return f"{value_mm:.{nd}f} mm"
