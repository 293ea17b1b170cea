"""The ground's measured clock offsets (``ground.clock_file``, written by the ground
daemon after each measurement), read by the relay at most once a second, off the
per-frame path.

    {"version": 1, "written_at": unix_s,
     "platforms": {"red": {"offset_s": 37.5, "rtt_s": 0.0001, "measured_at": unix_s,
                           "samples": 8, "drift_ppm": null | float,
                           "warning": null | "unknown" | "stale" | "drifting" | "stepped"}}}

offset_s = platform clock - ground clock. For platform p the relay's capture time is
``arrival + offset_s (+ drift_ppm * 1e-6 * (arrival - measured_at))``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

from ground.relay.status import read_small

__all__ = ["Offset", "read_offsets", "STALE_S"]

# A measurement older than this is used, and warned about: the daemon measures every
# few seconds while a link is up, so this old means the link (or the daemon) is down.
STALE_S = 60.0
# Bounds of what a clock can be (a value beyond is a corrupt or hostile file, never
# applied): an offset beyond 1e10 s (317 years: no Unix clock, not even a Pi's at 1970,
# is that far); a drift beyond 1e5 ppm (chrony slews at most 83333 ppm); a measurement
# "taken" more than FUTURE_S after now (the ground's clock stepped back since): its
# drift would be extrapolated backwards, so it is left out and warned about.
MAX_OFFSET_S = 1e10
MAX_DRIFT_PPM = 1e5
FUTURE_S = 1.0


@dataclass(frozen=True, slots=True)
class Offset:
    """One platform's conversion: ``to_platform(arrival)`` (s, ground clock -> platform
    clock); ``warning``: None or a short text for the status."""

    offset_s: float
    measured_at: float
    drift_ppm: float | None
    warning: str | None

    def to_platform(self, t: float) -> float:
        if self.drift_ppm is None:
            return t + self.offset_s
        return t + self.offset_s + self.drift_ppm * 1e-6 * (t - self.measured_at)


def _number(x) -> float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def read_offsets(path: str | Path, names, now: float | None = None
                 ) -> tuple[dict[str, Offset | None], dict[str, str | None], list[str]]:
    """(offsets, warnings, file warnings) for the platforms ``names``: a platform with
    no usable offset is None in ``offsets`` (its capture time stays the ground's) and
    "clock offset unknown" in ``warnings`` (so is one without measured_at or beyond
    MAX_OFFSET_S); an offset measured more than STALE_S ago is used and warned about
    ("clock offset stale (N s)"), as is the daemon's own warning; a drift beyond
    MAX_DRIFT_PPM, or of a measurement more than FUTURE_S ahead of ``now``, is not
    applied (warned about).
    Never raises: a missing, unreadable or malformed file is one warning."""
    now = time.time() if now is None else now
    offsets: dict[str, Offset | None] = {n: None for n in names}
    warnings: dict[str, str | None] = {n: "clock offset unknown" for n in names}
    file_warnings: list[str] = []
    try:
        obj = json.loads(read_small(path))
    except FileNotFoundError:
        return offsets, warnings, [f"clock offset unknown: no {path} (is the ground daemon "
                                   f"running?)"]
    except (OSError, ValueError) as exc:
        return offsets, warnings, [f"clock offset unknown: {path}: unreadable "
                                   f"({getattr(exc, 'strerror', None) or exc})"]
    platforms = obj.get("platforms") if isinstance(obj, dict) else None
    if not isinstance(platforms, dict):
        return offsets, warnings, [f"clock offset unknown: {path}: expected a clock file "
                                   f"(version 1), got something else"]
    for n in names:
        e = platforms.get(n)
        if not isinstance(e, dict):
            continue
        off = _number(e.get("offset_s"))
        measured = _number(e.get("measured_at"))
        if off is None or measured is None or abs(off) > MAX_OFFSET_S:
            if off is not None:     # a value there, but not one to stamp poses with
                warnings[n] = (f"clock offset unknown (offset_s {off!r}, measured_at "
                               f"{e.get('measured_at')!r} in {path})")
            continue
        drift = _number(e.get("drift_ppm"))
        warn = e.get("warning") if isinstance(e.get("warning"), str) else None
        age = now - measured
        wild = drift is not None and abs(drift) > MAX_DRIFT_PPM
        if age < -FUTURE_S:
            drift, warn = None, (f"clock offset measured {-age:.0f} s in the future (the "
                                 f"ground's clock stepped back?): its drift ignored")
        elif age > STALE_S:
            warn = f"clock offset stale ({age:.0f} s)"
        elif wild:
            warn = f"clock drift {drift!r} ppm ignored (beyond {MAX_DRIFT_PPM:g})"
        elif warn:
            warn = f"clock offset {warn}"
        if wild:
            drift = None
        offsets[n] = Offset(off, measured, drift, warn)
        warnings[n] = warn
    return offsets, warnings, file_warnings
