"""The motion capture's noise, measured from an onboard log: what to put in
``estimator.position_noise_m`` and ``estimator.attitude_noise_rad``.

The poses of a log (``pose_x``, ``pose_y``, ``pose_theta`` of each record whose pose
was new) are the platform's smooth motion plus the mocap's noise. For poses at equal
capture-time steps h, the second difference ``z[k+1] - 2 z[k] + z[k-1]`` removes the
motion to within its acceleration times h^2 (1e-3 m/s^2 at 2 ms: 4 nm, far below any
mocap's noise) and leaves, for white noise of standard deviation sigma, a value of
standard deviation sqrt(6) sigma. So any log serves, the platform at rest or flying.

The spread is taken robustly (1.4826 times the median absolute deviation: a glitch
or an outlier pose moves it little) and also as a plain RMS; an RMS well above the
robust figure says the stream has outliers, which the filter's gate is for.

What it cannot see: noise correlated from pose to pose (a mocap that smooths its
output) looks smaller than it is, and a constant offset (a calibration error) not at
all. Off the hot path: numpy on a log read back (flightsw.io.telemetry.read_log).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PoseNoiseEstimate", "pose_noise"]

_MAD_TO_SIGMA = 1.482602218505602    # 1 / Phi^-1(3/4): the MAD of a Gaussian is 0.674 sigma
_SQRT6 = math.sqrt(6.0)


@dataclass(frozen=True)
class PoseNoiseEstimate:
    """Standard deviations (m, m, rad) of the pose noise per axis, robust (``x_m``,
    ``y_m``, ``theta_rad``) and as a plain RMS (``*_rms``), from ``triples`` runs of
    three consecutive poses at a step of ``step_s`` (the median capture-time step)."""

    poses: int
    triples: int
    step_s: float
    x_m: float
    y_m: float
    theta_rad: float
    x_rms_m: float
    y_rms_m: float
    theta_rms_rad: float

    @property
    def position_m(self) -> float:
        """What ``estimator.position_noise_m`` takes: the larger of x and y."""
        return max(self.x_m, self.y_m)


def pose_noise(fresh, seq, time_s, x, y, theta, step_tolerance: float = 0.05
               ) -> PoseNoiseEstimate:
    """The noise of the poses in a log's columns (one value per record, (N,) each):
    ``fresh`` (pose_fresh: only records with a new pose count), ``seq``, ``time_s``
    (capture time, s), ``x``, ``y`` (m), ``theta`` (rad, as sent: wrapped). Triples
    count when their sequence numbers are consecutive and both steps are within
    ``step_tolerance`` of the median step; a record with a non-finite value is left
    out (its neighbours then form no triple across it). Raises ValueError when fewer
    than 100 triples are found (too short a log, or poses too irregular)."""
    fresh = np.asarray(fresh, dtype=float)
    take = fresh != 0.0
    # a non-finite or absurd value (another source than the UDP one, which refuses
    # them at the door) is no pose: left out, its triples with it
    with np.errstate(all="ignore"):
        for c in (seq, time_s, x, y, theta):
            c = np.asarray(c, dtype=float)
            take &= np.isfinite(c) & (np.abs(c) < 1e12)
    seq = np.asarray(seq, dtype=float)[take]
    t = np.asarray(time_s, dtype=float)[take]
    cols = [np.asarray(c, dtype=float)[take] for c in (x, y, theta)]
    # each pose once (a record repeats the last pose's fields until a new one comes)
    if seq.size:
        new = np.concatenate(([True], np.diff(seq) != 0))
        seq, t, cols = seq[new], t[new], [c[new] for c in cols]
    n = int(seq.size)
    if n < 3:
        raise ValueError(f"pose noise: expected at least 102 new poses in the log, got {n}")
    dt = np.diff(t)
    step = float(np.median(dt))
    if not step > 0.0:
        raise ValueError(f"pose noise: expected capture times that increase, got a "
                         f"median step of {step!r} s")
    even = np.abs(dt - step) <= step_tolerance * step
    consecutive = np.diff(seq) == 1.0
    ok = even & consecutive                 # step k: pose k -> k+1
    triple = ok[:-1] & ok[1:]               # poses k, k+1, k+2
    m = int(triple.sum())
    if m < 100:
        raise ValueError(f"pose noise: expected at least 100 runs of three consecutive "
                         f"poses at an even step ({step:g} s), got {m}")
    robust, rms = [], []
    for i, c in enumerate(cols):
        if i == 2:                           # the attitude: its steps on the circle
            steps = np.remainder(np.diff(c) + math.pi, 2.0 * math.pi) - math.pi
            d2 = np.diff(steps)
        else:
            d2 = c[2:] - 2.0 * c[1:-1] + c[:-2]
        d2 = d2[triple]
        mad = float(np.median(np.abs(d2 - np.median(d2))))
        robust.append(_MAD_TO_SIGMA * mad / _SQRT6)
        rms.append(float(np.sqrt(np.mean(d2 * d2))) / _SQRT6)
    return PoseNoiseEstimate(poses=n, triples=m, step_s=step, x_m=robust[0], y_m=robust[1],
                             theta_rad=robust[2], x_rms_m=rms[0], y_rms_m=rms[1],
                             theta_rms_rad=rms[2])
