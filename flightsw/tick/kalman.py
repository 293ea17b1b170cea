"""A Kalman filter per axis (x, y, theta) of a constant-velocity model, for pose
estimation that motion-capture noise and latency do not disturb (issue 12).

STATUS: the filter of one axis, with latency compensation and innovation gating, and
its tests (tests/flightsw/tick/test_kalman.py). Not yet wired into the pipeline
(``estimator.kind``), the record or the configuration: the differentiator of
:mod:`.estimator` is what flies.

**The model**, per axis, state (position p, velocity v), in SI units (m, m/s; rad,
rad/s for the attitude), driven by white acceleration noise of spectral density ``q``
(m^2/s^3, rad^2/s^3): over a step ``dt``

    F = [[1, dt], [0, 1]],   Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]

and measured in position with variance ``r`` (m^2, rad^2): H = [1, 0]. How to choose
them: ``r`` is the square of the mocap's position (attitude) noise, its datasheet's
or the standard deviation of a recorded static pose; ``q`` is what the model does not
know, the platform's unmodelled acceleration: with thrust a ~ F/m (0.2 m/s^2 for
4 N on 17 kg) changing over a time T, q ~ a^2 T; larger q follows faster, smaller
q smooths more.

**Latency compensation.** The filter's state lives at the capture time of the last
pose it took (``t_m``): a pose captured at ``t_c`` (> t_m: the pose input keeps them
in order) is predicted to from ``t_m`` and then applied, and the estimate a tick
needs is the state predicted from ``t_m`` to the tick's time, without changing the
state (:meth:`AxisKalman.estimate`). So a pose that arrives 10 ms after its capture
is applied where it belongs, and the estimate at the tick is 10 ms ahead of it.

**The attitude on the circle.** With ``wrap`` the innovation is taken in (-pi, pi]
(``math.remainder``, one step, never a loop), so a pose crossing +-pi is a small
innovation; the state is the continuous (unwrapped) attitude the controllers use.

**Innovation gating.** A pose whose innovation nu has nu^2 > g^2 S (S = P00 + r, g
``gate_sigma``) is refused (:meth:`AxisKalman.update` returns False) and changes
nothing: an outlier or a glitch, counted by the caller apart from faults. A run of
refusals longer than the caller allows, or a position variance P00 grown past its
bound in a dropout, is the caller's fault to raise (a pose timeout's SAFE).

**Allocation-free.** The state and covariance live in an ``array('d')`` made once;
every step is float arithmetic on it (the hot-path rules of :mod:`flightsw.tick`).
"""

from __future__ import annotations

import array
import math

from flightsw.tick.estimator import (EST_OMEGA, EST_THETA, EST_VX, EST_VY, EST_X, EST_Y,
                                     Estimator)

__all__ = ["AxisKalman", "KalmanEstimator", "riccati_steady_state"]

_TWO_PI = 2.0 * math.pi
# offsets in the state array
_P, _V, _P00, _P01, _P11, _TM, _INIT = 0, 1, 2, 3, 4, 5, 6


class AxisKalman:
    """One axis: ``q`` process noise (units^2/s^3), ``r`` measurement variance
    (units^2), ``gate_sigma`` (refuse beyond this many standard deviations of the
    innovation; 0: no gate), ``wrap``: the axis is an angle (innovation on the
    circle). ``p0_vel``: the velocity variance at the first pose (units^2/s^2)."""

    def __init__(self, q: float, r: float, gate_sigma: float = 0.0, wrap: bool = False,
                 p0_vel: float = 1.0):
        if not (q > 0.0 and r > 0.0 and gate_sigma >= 0.0 and p0_vel > 0.0):
            raise ValueError(f"AxisKalman: expected q > 0, r > 0, gate_sigma >= 0, "
                             f"p0_vel > 0, got q={q!r} r={r!r} gate_sigma={gate_sigma!r} "
                             f"p0_vel={p0_vel!r}")
        self.q = q
        self.r = r
        self.gate2 = gate_sigma * gate_sigma
        self.wrap = wrap
        self.p0_vel = p0_vel
        self.s = array.array("d", bytes(8 * 7))   # p, v, P00, P01, P11, t_m, initialised
        self.nu = 0.0           # the last innovation (units) ...
        self.S = 0.0            # ... and its variance (units^2)
        self._remainder = math.remainder

    def reset(self) -> None:
        s = self.s
        i = 0
        while i < 7:
            s[i] = 0.0
            i += 1

    @property
    def initialised(self) -> bool:
        return self.s[_INIT] != 0.0

    def _predict(self, dt: float) -> None:
        """The state and covariance moved on by ``dt`` (s, >= 0)."""
        s = self.s
        q = self.q
        p00 = s[_P00]
        p01 = s[_P01]
        p11 = s[_P11]
        dt2 = dt * dt
        s[_P] = s[_P] + dt * s[_V]
        s[_P00] = p00 + 2.0 * dt * p01 + dt2 * p11 + q * dt2 * dt / 3.0
        s[_P01] = p01 + dt * p11 + q * dt2 / 2.0
        s[_P11] = p11 + q * dt

    def update(self, t_c: float, z: float) -> bool:
        """Apply the measurement ``z`` (units) captured at ``t_c`` (s). The first one
        initialises (position z, velocity 0, variances r and p0_vel). Returns False,
        changing nothing, when the innovation is beyond the gate or ``t_c`` is not
        after the last measurement's time."""
        s = self.s
        if s[_INIT] == 0.0:
            s[_P] = z
            s[_V] = 0.0
            s[_P00] = self.r
            s[_P01] = 0.0
            s[_P11] = self.p0_vel
            s[_TM] = t_c
            s[_INIT] = 1.0
            self.nu = 0.0
            self.S = self.r
            return True
        dt = t_c - s[_TM]
        if not dt > 0.0:
            return False
        # the prediction to t_c, computed before it is committed (a refused pose
        # changes nothing)
        q = self.q
        p00 = s[_P00]
        p01 = s[_P01]
        p11 = s[_P11]
        dt2 = dt * dt
        xp = s[_P] + dt * s[_V]
        a00 = p00 + 2.0 * dt * p01 + dt2 * p11 + q * dt2 * dt / 3.0
        a01 = p01 + dt * p11 + q * dt2 / 2.0
        a11 = p11 + q * dt
        nu = z - xp
        if self.wrap:
            nu = self._remainder(nu, _TWO_PI)
        S = a00 + self.r
        self.nu = nu
        self.S = S
        if self.gate2 > 0.0 and nu * nu > self.gate2 * S:
            return False
        k0 = a00 / S
        k1 = a01 / S
        s[_P] = xp + k0 * nu
        s[_V] = s[_V] + k1 * nu
        s[_P00] = a00 - k0 * a00
        s[_P01] = a01 - k0 * a01
        s[_P11] = a11 - k1 * a01
        s[_TM] = t_c
        return True

    def would_take(self, t_c: float, z: float) -> bool:
        """Whether :meth:`update` would take ``z`` at ``t_c`` (the gate alone; nothing
        changes), so that three axes can be judged before any is moved."""
        s = self.s
        if s[_INIT] == 0.0:
            return True
        dt = t_c - s[_TM]
        if not dt > 0.0:
            return False
        if self.gate2 == 0.0:
            return True
        nu = z - (s[_P] + dt * s[_V])
        if self.wrap:
            nu = self._remainder(nu, _TWO_PI)
        S = (s[_P00] + 2.0 * dt * s[_P01] + dt * dt * s[_P11]
             + self.q * dt * dt * dt / 3.0 + self.r)
        return not nu * nu > self.gate2 * S

    def estimate(self, t: float, out, i: int) -> None:
        """The state predicted to time ``t`` (s; at or after the last measurement):
        ``out[i]`` position, ``out[i + 1]`` velocity, ``out[i + 2]`` the position's
        variance. The filter itself does not move."""
        s = self.s
        dt = t - s[_TM]
        if dt < 0.0:
            dt = 0.0
        out[i] = s[_P] + dt * s[_V]
        out[i + 1] = s[_V]
        out[i + 2] = (s[_P00] + 2.0 * dt * s[_P01] + dt * dt * s[_P11]
                      + self.q * dt * dt * dt / 3.0)


def riccati_steady_state(q: float, r: float, dt: float, iterations: int = 1000000,
                         tol: float = 1e-20) -> tuple[float, float, float]:
    """The steady-state posterior covariance (P00, P01, P11) of the model with a
    measurement every ``dt`` s, by iterating the discrete Riccati recursion to its
    fixed point (off the hot path: tests, tuning). Raises ArithmeticError if it does
    not converge."""
    p00, p01, p11 = r, 0.0, 1.0
    dt2 = dt * dt
    for _ in range(iterations):
        a00 = p00 + 2 * dt * p01 + dt2 * p11 + q * dt2 * dt / 3
        a01 = p01 + dt * p11 + q * dt2 / 2
        a11 = p11 + q * dt
        S = a00 + r
        k0, k1 = a00 / S, a01 / S
        n00, n01, n11 = a00 - k0 * a00, a01 - k0 * a01, a11 - k1 * a01
        if abs(n00 - p00) + abs(n01 - p01) + abs(n11 - p11) < tol:
            return n00, n01, n11
        p00, p01, p11 = n00, n01, n11
    raise ArithmeticError("riccati_steady_state: no convergence")


class KalmanEstimator(Estimator):
    """:class:`flightsw.tick.estimator.Estimator`'s checks (plausibility, order,
    continuity, the counts), with the estimate of three :class:`AxisKalman` (x, y,
    theta) instead of the filtered difference. ``q_m``, ``r_m``: the position's
    process noise (m^2/s^3) and measurement variance (m^2); ``q_rad``, ``r_rad`` the
    attitude's (rad^2/s^3, rad^2); ``gate_sigma`` (0: none); ``latency_s``: how long
    before its stamp a pose was captured (applied then, predicted to the tick).

    The estimate at a tick at time t is the filters' state predicted to the last
    pose's stamp plus the tick time since it was taken: the stamp's time base (the
    relay's clock, or the simulator's) need not be the tick's.

    NOT YET WIRED (issue 12): the pipeline builds :class:`Estimator`; a gated pose is
    counted as ``pose_invalid``.
    """

    def __init__(self, cfg, pose_in, est_out, limits=None, *, q_m: float = 0.04,
                 r_m: float = 4e-8, q_rad: float = 0.04, r_rad: float = 2.5e-7,
                 gate_sigma: float = 0.0, latency_s: float = 0.0):
        self._fx = AxisKalman(q_m, r_m, gate_sigma)
        self._fy = AxisKalman(q_m, r_m, gate_sigma)
        self._fth = AxisKalman(q_rad, r_rad, gate_sigma, wrap=True)
        self._latency = latency_s
        self._est = array.array("d", bytes(8 * 9))
        super().__init__(cfg, pose_in, est_out, limits)

    def reset(self) -> None:
        super().reset()
        self._fx.reset()
        self._fy.reset()
        self._fth.reset()

    def _anchored(self, t, tc, x, y, th):
        # a new anchor: the filters start again from it (nothing carried across)
        self._fx.reset()
        self._fy.reset()
        self._fth.reset()
        tm = tc - self._latency
        self._fx.update(tm, x)
        self._fy.update(tm, y)
        self._fth.update(tm, th)
        self._out_at(tc)

    def _take(self, t, tc, dt, x, y, dth):
        tm = tc - self._latency
        th = self._th + dth             # unwrapped: the innovation is on the circle anyway
        if not (self._fx.would_take(tm, x) and self._fy.would_take(tm, y)
                and self._fth.would_take(tm, th)):
            return False
        self._fx.update(tm, x)
        self._fy.update(tm, y)
        self._fth.update(tm, th)
        return True

    def _taken(self, t, x, y, th):
        self._out_at(self._tc)

    def _extrapolate(self, t):
        if not self.ready:
            return
        self._out_at(self._tc + (t - self._t_acc))

    def _out_at(self, te: float) -> None:
        """The estimate at ``te`` (the stamps' time base, s) into the est group."""
        e = self._est
        self._fx.estimate(te, e, 0)
        self._fy.estimate(te, e, 3)
        self._fth.estimate(te, e, 6)
        o = self._out
        o[EST_X] = e[0]
        o[EST_VX] = e[1]
        o[EST_Y] = e[3]
        o[EST_VY] = e[4]
        o[EST_THETA] = e[6]
        o[EST_OMEGA] = e[7]
