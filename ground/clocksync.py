"""Clock offsets between the ground and each platform: the arithmetic of the command
link's four-timestamp exchange (the platform daemon's ``clock`` command,
docs/interfaces.md), the choice among samples, the drift, and the warnings.

One **sample** is NTP's exchange: ``t0`` the ground sends (ground clock), ``t1`` the
platform receives, ``t2`` it answers (platform capture clock), ``t3`` the ground
receives (ground clock), all seconds (Unix time)::

    offset = ((t1 - t0) + (t2 - t3)) / 2      platform clock - ground clock, s
    rtt    = (t3 - t0) - (t2 - t1)            the round trip on the wire, s

Whatever the two one-way delays are, the true offset lies within ``offset +- rtt / 2``
(a delay cannot be negative): ``rtt / 2`` is the sample's uncertainty. A
**measurement** takes several samples (8) in a row and keeps the one of the shortest
round trip (the one least delayed by queues and busy event loops: its bound is the
tightest), stamped at its own midpoint ``(t0 + t3) / 2`` on the ground clock.

A :class:`ClockTrack` keeps a platform's recent measurements (up to ``HISTORY`` of
them, since the last step): the **drift** is the slope of offset against time by
least squares weighted by each measurement's uncertainty (ppm, once there are at
least ``DRIFT_MIN_N`` spanning ``DRIFT_MIN_SPAN_S``); a **step** is a change between
two measurements larger than both uncertainties plus what the fastest clock
discipline could have slewed meanwhile (``SLEW_MAX_PPM``, Linux's adjtime limit); it
restarts the history. Its warning, at a time ``now`` (the first that applies):

    "unknown"    no measurement yet
    "stale"      the last one is older than ``STALE_S``
    "stepped"    the last measurement jumped (until one more agrees with it)
    "drifting"   |drift| > ``DRIFT_WARN_PPM``
    None         none of these

Pure: no sockets, no clocks read here (every time is an argument), so that it is
tested with numbers (tests/ground/test_clocksync.py); ground.link measures and
ground.daemon reports and writes the clock file (:func:`clock_file_json`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Sample", "Measurement", "ClockTrack", "offset_rtt", "best", "measurement",
           "drift_ppm", "clock_file_json", "write_clock_file", "SAMPLES", "STALE_S",
           "DRIFT_WARN_PPM", "SLEW_MAX_PPM", "HISTORY", "DRIFT_MIN_N", "DRIFT_MIN_SPAN_S",
           "WARNINGS"]

SAMPLES = 8                 # samples a measurement takes
STALE_S = 60.0              # a measurement older than this is stale, s
DRIFT_WARN_PPM = 50.0       # a drift above this is worth a warning (a Pi's crystal:
                            # +-20 ppm or so; beyond 50 something disciplines the clock)
SLEW_MAX_PPM = 500.0        # the fastest a disciplined clock is slewed (Linux adjtime,
                            # ntpd, chrony by default): a change faster than this is a step
HISTORY = 60                # measurements kept for the drift (10 min at one per 10 s)
DRIFT_MIN_N = 3             # ... and how many, over how long, it needs at least
DRIFT_MIN_SPAN_S = 20.0
WARNINGS = ("unknown", "stale", "stepped", "drifting")


def offset_rtt(t0: float, t1: float, t2: float, t3: float) -> tuple[float, float]:
    """(offset, round trip) of one exchange, s: offset = platform - ground."""
    return ((t1 - t0) + (t2 - t3)) / 2.0, (t3 - t0) - (t2 - t1)


@dataclass(frozen=True, slots=True)
class Sample:
    """One exchange's four timestamps, s (t0, t3 ground clock; t1, t2 platform)."""
    t0: float
    t1: float
    t2: float
    t3: float

    @property
    def offset(self) -> float:
        return offset_rtt(self.t0, self.t1, self.t2, self.t3)[0]

    @property
    def rtt(self) -> float:
        return offset_rtt(self.t0, self.t1, self.t2, self.t3)[1]

    def plausible(self) -> bool:
        """Finite, in order on each clock, and a round trip >= 0 (a sample that is
        not, a platform's bad answer or a clock stepped mid-exchange, is left out)."""
        ts = (self.t0, self.t1, self.t2, self.t3)
        return (all(math.isfinite(t) for t in ts) and self.t3 >= self.t0
                and self.t2 >= self.t1 and self.rtt >= 0.0)


def best(samples: Iterable[Sample]) -> Sample:
    """The plausible sample of the shortest round trip (the first of equals);
    ValueError if there is none."""
    good = [s for s in samples if s.plausible()]
    if not good:
        raise ValueError("no plausible clock sample")
    return min(good, key=lambda s: s.rtt)


@dataclass(frozen=True, slots=True)
class Measurement:
    """A platform's clock against the ground's, from its best sample.

    offset_s: platform - ground, s; rtt_s: the best sample's round trip, s (the
    offset's uncertainty is rtt_s / 2); measured_at: the best sample's midpoint on the
    ground clock (Unix s), the time the offset holds at; samples: how many were taken
    (plausible ones)."""
    offset_s: float
    rtt_s: float
    measured_at: float
    samples: int

    @property
    def uncertainty_s(self) -> float:
        return self.rtt_s / 2.0


def measurement(samples: Sequence[Sample]) -> Measurement:
    """The measurement of ``samples`` (ValueError if none is plausible)."""
    b = best(samples)
    return Measurement(b.offset, b.rtt, (b.t0 + b.t3) / 2.0,
                       sum(1 for s in samples if s.plausible()))


def drift_ppm(history: Sequence[Measurement]) -> float | None:
    """The slope of offset against time, ppm (1e-6 s/s), by least squares weighted by
    1 / uncertainty^2 (a floor of 1 us: a loopback round trip is near 0); None with
    fewer than DRIFT_MIN_N measurements or a span under DRIFT_MIN_SPAN_S."""
    if len(history) < DRIFT_MIN_N:
        return None
    ts = [m.measured_at for m in history]
    if max(ts) - min(ts) < DRIFT_MIN_SPAN_S:
        return None
    ws = [1.0 / max(m.uncertainty_s, 1e-6) ** 2 for m in history]
    sw = sum(ws)
    # centred on the weighted means: offsets of 1e9 s and times of 1.8e9 s keep their
    # microseconds
    tm = sum(w * t for w, t in zip(ws, ts)) / sw
    om = sum(w * m.offset_s for w, m in zip(ws, history)) / sw
    stt = sum(w * (t - tm) ** 2 for w, t in zip(ws, ts))
    sto = sum(w * (t - tm) * (m.offset_s - om) for w, t, m in zip(ws, ts, history))
    if stt <= 0.0:
        return None
    return sto / stt * 1e6


def is_step(prev: Measurement, new: Measurement) -> bool:
    """Whether ``new`` differs from ``prev`` by more than their uncertainties and the
    fastest slew (SLEW_MAX_PPM) over the time between them allow."""
    dt = abs(new.measured_at - prev.measured_at)
    allowed = prev.uncertainty_s + new.uncertainty_s + SLEW_MAX_PPM * 1e-6 * dt
    return abs(new.offset_s - prev.offset_s) > allowed


class ClockTrack:
    """One platform's measurements, its drift and its warning."""

    def __init__(self, history: int = HISTORY):
        self._max = history
        self.history: list[Measurement] = []     # since the last step, oldest first
        self.last: Measurement | None = None
        self.steps = 0                           # steps seen since the daemon started
        self.stepped = False                     # the last measurement was a step

    def add(self, m: Measurement) -> None:
        if self.last is not None and is_step(self.last, m):
            self.steps += 1
            self.stepped = True
            self.history = []
        elif self.stepped and self.history:
            self.stepped = False                 # a second one agrees with the step
        self.history.append(m)
        del self.history[:-self._max]
        self.last = m

    @property
    def drift_ppm(self) -> float | None:
        return drift_ppm(self.history)

    def warning(self, now: float) -> str | None:
        m = self.last
        if m is None:
            return "unknown"
        if now - m.measured_at > STALE_S:
            return "stale"
        if self.stepped:
            return "stepped"
        d = self.drift_ppm
        if d is not None and abs(d) > DRIFT_WARN_PPM:
            return "drifting"
        return None

    def entry(self, now: float) -> dict:
        """What the clock file, ``ground status`` and ``ground platforms`` say of it:
        offset_s, rtt_s, measured_at, samples (None until measured), drift_ppm,
        warning, age_s (now - measured_at), steps."""
        m = self.last
        return {"offset_s": m.offset_s if m else None, "rtt_s": m.rtt_s if m else None,
                "measured_at": m.measured_at if m else None,
                "samples": m.samples if m else 0, "drift_ppm": self.drift_ppm,
                "warning": self.warning(now),
                "age_s": now - m.measured_at if m else None, "steps": self.steps}


_FILE_KEYS = ("offset_s", "rtt_s", "measured_at", "samples", "drift_ppm", "warning")


def clock_file_json(tracks: Mapping[str, ClockTrack], now: float) -> dict:
    """The clock file's content (docs/interfaces.md, "Clock offsets"): version 1,
    written_at (ground Unix s), and an entry for each platform measured at least once
    (a platform with none has no entry: its offset is unknown)."""
    platforms = {}
    for name, track in tracks.items():
        if track.last is None:
            continue
        e = track.entry(now)
        platforms[name] = {k: e[k] for k in _FILE_KEYS}
    return {"version": 1, "written_at": now, "platforms": platforms}


def write_clock_file(path: str | Path, content: dict) -> None:
    """``content`` as JSON at ``path``, atomically (a temporary file in the same
    folder, renamed over it): a reader sees the old file or the new one, never a
    part. The folder is made if missing. Not fsynced: the file is rewritten every few
    seconds (it lives in /run by default), and an fsync would hold the daemon's event
    loop for the disk."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    data = (json.dumps(content, indent=1) + "\n").encode()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)
    os.replace(tmp, path)
