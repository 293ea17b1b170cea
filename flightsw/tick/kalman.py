"""A Kalman filter per axis (x, y, theta) of a constant-velocity model, for pose
estimation that motion-capture noise and latency do not disturb.

``estimator.kind = "kalman"`` (the shipped default) flies it; its keys are the
[estimator] section's (flightsw.config.EstimatorConfig; README, "Estimator").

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
state. So a pose that arrives 10 ms after its capture
is applied where it belongs, and the estimate at the tick is 10 ms ahead of it.

**The attitude on the circle.** The innovation is taken in [-pi, pi]
(``math.remainder``, one step, never a loop), so a pose crossing +-pi is a small
innovation; the state is the continuous (unwrapped) attitude the controllers use.

**Innovation gating.** A pose whose innovation nu has nu^2 > g^2 S (S = P00 + r, g
``gate_sigma``) is refused and moves no state: an outlier or a glitch, counted apart
from faults (``pose_gated``). The three axes are judged before any moves: a pose is
one measurement, refused whole. A refused axis's covariance is then doubled, and
from the second refusal in a row grown until that innovation would pass with room
(:data:`INFLATE`): a lone outlier (or a noise sample past the gate) costs one pose
taken with a gain a little larger, and a platform that really moved (bumped by
hand) is taken again at the third pose at the latest, so it is followed, not
refused for ever. A dropout, or a stream refused on and on,
grows a standard deviation past ``estimator.max_position_sd_m`` /
``max_attitude_sd_rad``: ``est_lost``, and the safety monitor ends the run in SAFE
(fault "estimator"), as after a pose timeout. Short dropouts are bridged by
prediction.

**The first pose** starts the filter at rest (velocity variance :data:`P0_VEL`, a
centimetre per second), so a bad first pose is no velocity; the first pose of a new
stream (``pose_fresh`` = 2) restarts the position and holds the velocity.

**Allocation-free and fast.** The three axes share the measurement time, the step and
its powers; the state is float attributes and the step one straight run of float
arithmetic (no call per axis, no array indexing: the estimate stage costs about
3.5 us more than the differentiator's here, three filter objects cost 9.5 us
more), under the hot-path rules of :mod:`flightsw.tick`.

Requirements (tests/flightsw/tick/test_kalman.py): KF-1 the filter equals the
matrix equations of its model tick for tick (1e-12) and its covariance converges to
the discrete Riccati solution; KF-2 a pose is applied at its capture time (stamp -
``latency_s``) and the state predicted to the tick: constant velocity is exact at any
latency; KF-3 the attitude's innovation is on the circle, its state continuous;
KF-4 a pose beyond the gate moves nothing and is counted ``pose_gated``, a real step
is followed after a few refusals, and a standard deviation past its bound sets
``est_lost`` (SAFE); KF-5 a step allocates nothing.
"""

from __future__ import annotations

import math

from flightsw.tick.estimator import (EST_OMEGA, EST_POSE_ACCEPTED, EST_THETA, EST_VX,
                                     EST_VY, EST_X, EST_Y, Estimator)
from flightsw.tick.record import offsets

__all__ = ["KalmanEstimator", "make_estimator", "riccati_steady_state", "INFLATE",
           "AXES"]

_PI = math.pi
_TWO_PI = 2.0 * math.pi
# A refused axis's covariance is multiplied by INFLATE; from the second refusal in a
# row on, so that its prediction's variance becomes INFLATE times what the refused
# innovation needed to pass (nu^2 / g^2). So a lone outlier (or a noise sample past
# the gate: a mocap noisier than configured) costs one pose taken with a gain a
# little larger, and a platform that really moved is taken again at the third pose
# at the latest (a 1 m/s bump at a 100 Hz mocap included). Never past the bound that
# loses the estimate.
INFLATE = 2.0
# the axes, in the order of state()
AXES = ("x", "y", "theta")
# The velocity's variance at the first pose of a run ((m/s)^2, (rad/s)^2): the
# platform is at rest when a run starts, within a centimetre per second (a larger
# prior lets the second pose's noise, or a bad first pose, through as a velocity:
# 1 (m/s)^2 made a 1 cm error of the first pose 4.9 m/s). A platform that was moving
# after all is followed as a bump is.
P0_VEL = 1e-4

(EST_POSE_GATED, EST_VAR_X, EST_VAR_Y, EST_VAR_THETA, EST_VAR_VX, EST_VAR_VY,
 EST_VAR_OMEGA, EST_NU_X, EST_NU_Y, EST_NU_THETA, EST_LOST) = offsets(
    "est", "pose_gated", "est_var_x", "est_var_y", "est_var_theta", "est_var_vx",
    "est_var_vy", "est_var_omega", "est_nu_x", "est_nu_y", "est_nu_theta", "est_lost")


def _growth(nu: float, g2: float, a00: float, p00: float, var_max: float,
            again: bool) -> float:
    """The factor a refused axis's covariance grows by (see INFLATE): doubled, or from
    the second refusal in a row enough that the innovation ``nu`` would pass the gate
    ``g2`` (sigma^2) with room over the prediction's variance ``a00``; never past
    ``var_max`` for the posterior ``p00`` (a factor <= 1: leave it). Off the common
    path: only a refused pose calls it."""
    f = INFLATE * nu * nu / (g2 * a00) if again else INFLATE
    c = var_max / p00
    return c if f > c else f


def riccati_steady_state(q: float, r: float, dt: float, iterations: int = 1000000,
                         tol: float = 1e-20) -> tuple[float, float, float]:
    """The steady-state posterior covariance (P00, P01, P11) of one axis's model with
    a measurement every ``dt`` s, by iterating the discrete Riccati recursion to its
    fixed point (off the hot path: tests, and tuning: what a choice of q and r gives
    in steady state). Raises ArithmeticError if it does not converge."""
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
    continuity, the counts), with the estimate of a Kalman filter per axis (x, y,
    theta) instead of the filtered difference. ``cfg``: the [estimator] section
    (:class:`flightsw.config.EstimatorConfig`): the noises, ``gate_sigma``,
    ``latency_s`` (how long before its stamp a pose was captured: applied then,
    predicted to the tick), the standard deviations past which the estimate is lost.

    The estimate at a tick at time t is the filters' state predicted to the last
    pose's stamp plus the tick time since it was taken: the stamp's time base (the
    relay's clock, or the simulator's) need not be the tick's.

    Writes, beyond the base's: ``pose_gated``, the variances ``est_var_*`` predicted
    to the tick, the innovations ``est_nu_*`` of the last pose judged, ``est_lost``.
    """

    def __init__(self, cfg, pose_in, est_out, limits=None):
        self._qp = cfg.position_process_noise          # m^2/s^3
        self._rp = cfg.position_noise_m ** 2           # m^2
        self._qa = cfg.attitude_process_noise          # rad^2/s^3
        self._ra = cfg.attitude_noise_rad ** 2         # rad^2
        # no gate: an infinite one (nu^2 <= inf * S holds for every finite nu)
        self._g2 = cfg.gate_sigma ** 2 if cfg.gate_sigma > 0.0 else math.inf
        self._latency = cfg.latency_s
        self._var_p_max = cfg.max_position_sd_m ** 2
        self._var_a_max = cfg.max_attitude_sd_rad ** 2
        super().__init__(cfg, pose_in, est_out, limits)

    def reset(self) -> None:
        super().reset()
        self._init(0.0, 0.0, 0.0, 0.0)

    def _init(self, tm, x, y, th) -> None:
        """The filters at the first pose of a run: the pose at ``tm`` (s), velocity 0,
        variances r and P0_VEL."""
        self._kvx = 0.0         # velocity m/s
        self._kx11 = P0_VEL     # covariance: m^2, m^2/s, m^2/s^2
        self._kvy = 0.0
        self._ky11 = P0_VEL
        self._kvt = 0.0         # rate rad/s
        self._kt11 = P0_VEL
        self._restart(tm, x, y, th)

    def _restart(self, tm, x, y, th) -> None:
        """The position from the pose at ``tm`` (variance r), the velocity and its
        variance as they are (a new stream: the platform has not stopped)."""
        self._tm = tm           # the time the state is at (the last pose's capture)
        self._refusals = 0.0    # poses refused in a row since the last taken
        self._kx = x            # position m
        self._kx00 = self._rp
        self._kx01 = 0.0
        self._ky = y
        self._ky00 = self._rp
        self._ky01 = 0.0
        self._kt = th           # attitude rad, unwrapped
        self._kt00 = self._ra
        self._kt01 = 0.0

    def state(self, axis: str) -> tuple[float, float, float, float, float]:
        """One axis's filter ("x", "y" or "theta"): position, velocity, P00, P01, P11
        at the last pose's capture time (off the hot path: tests, diagnostics)."""
        k = {"x": "x", "y": "y", "theta": "t"}[axis]
        g = self.__dict__
        return (g[f"_k{k}"], g[f"_kv{k}"], g[f"_k{k}00"], g[f"_k{k}01"], g[f"_k{k}11"])

    def _anchored(self, t, tc, x, y, th):
        # the first pose of a run: the filters start from it at rest; the first of a
        # new stream (a relay restarted, a clock stepped: pose_fresh = 2): the
        # position from it, the velocity held, as the differentiator holds it
        if self._out[EST_POSE_ACCEPTED] > 1.0:
            self._restart(tc - self._latency, x, y, th)
        else:
            self._init(tc - self._latency, x, y, th)
        o = self._out
        o[EST_NU_X] = 0.0
        o[EST_NU_Y] = 0.0
        o[EST_NU_THETA] = 0.0
        self._out_at(tc)

    def _take(self, t, tc, dt, x, y, dth):
        tm = tc - self._latency
        h = tm - self._tm       # > 0: capture times increase (the base's checks)
        h2 = h * h
        o = self._out
        # the prediction to tm of each axis and its innovation, judged before any
        # moves. F = [[1, h], [0, 1]], Q = q [[h^3/3, h^2/2], [h^2/2, h]], H = [1, 0].
        q = self._qp
        qh3 = q * h2 * h / 3.0
        r = self._rp
        g2 = self._g2
        x01 = self._kx01
        x11 = self._kx11
        ax00 = self._kx00 + 2.0 * h * x01 + h2 * x11 + qh3
        nux = x - (self._kx + h * self._kvx)
        sx = ax00 + r
        y01 = self._ky01
        y11 = self._ky11
        ay00 = self._ky00 + 2.0 * h * y01 + h2 * y11 + qh3
        nuy = y - (self._ky + h * self._kvy)
        sy = ay00 + r
        qa = self._qa
        t01 = self._kt01
        t11 = self._kt11
        at00 = self._kt00 + 2.0 * h * t01 + h2 * t11 + qa * h2 * h / 3.0
        # on the circle: the unwrapped pose against the unwrapped state, in [-pi, pi]
        # (nearly always small already: the call only when it is not)
        nut = self._th + dth - (self._kt + h * self._kvt)
        if not -_PI <= nut <= _PI:
            nut = self._remainder(nut, _TWO_PI)
        st = at00 + self._ra
        o[EST_NU_X] = nux
        o[EST_NU_Y] = nuy
        o[EST_NU_THETA] = nut
        okx = nux * nux <= g2 * sx
        oky = nuy * nuy <= g2 * sy
        okt = nut * nut <= g2 * st
        if okx and oky and okt:
            qh2 = q * h2 / 2.0
            qh = q * h
            ax01 = x01 + h * x11 + qh2
            k0 = ax00 / sx
            k1 = ax01 / sx
            self._kx = self._kx + h * self._kvx + k0 * nux
            self._kvx = self._kvx + k1 * nux
            self._kx00 = ax00 - k0 * ax00
            self._kx01 = ax01 - k0 * ax01
            self._kx11 = x11 + qh - k1 * ax01
            ay01 = y01 + h * y11 + qh2
            k0 = ay00 / sy
            k1 = ay01 / sy
            self._ky = self._ky + h * self._kvy + k0 * nuy
            self._kvy = self._kvy + k1 * nuy
            self._ky00 = ay00 - k0 * ay00
            self._ky01 = ay01 - k0 * ay01
            self._ky11 = y11 + qh - k1 * ay01
            at01 = t01 + h * t11 + qa * h2 / 2.0
            k0 = at00 / st
            k1 = at01 / st
            self._kt = self._kt + h * self._kvt + k0 * nut
            self._kvt = self._kvt + k1 * nut
            self._kt00 = at00 - k0 * at00
            self._kt01 = at01 - k0 * at01
            self._kt11 = t11 + qa * h - k1 * at01
            self._tm = tm
            self._refusals = 0.0
            return True
        # refused: an outlier, or the platform really moved (its model is then what is
        # wrong): a refused axis's covariance grows until this innovation would pass
        # with room (INFLATE), the state at its own time. Not past the bound that
        # loses the estimate (est_lost, SAFE): a stream refused for ever cannot grow
        # the covariance to infinity (and the gain to NaN).
        again = self._refusals > 0.0     # refused the pose before too: a step?
        self._refusals = self._refusals + 1.0
        if not okx:
            f = _growth(nux, g2, ax00, self._kx00, self._var_p_max, again)
            if f > 1.0:
                self._kx00 = self._kx00 * f
                self._kx01 = x01 * f
                self._kx11 = x11 * f
        if not oky:
            f = _growth(nuy, g2, ay00, self._ky00, self._var_p_max, again)
            if f > 1.0:
                self._ky00 = self._ky00 * f
                self._ky01 = y01 * f
                self._ky11 = y11 * f
        if not okt:
            f = _growth(nut, g2, at00, self._kt00, self._var_a_max, again)
            if f > 1.0:
                self._kt00 = self._kt00 * f
                self._kt01 = t01 * f
                self._kt11 = t11 * f
        o[EST_POSE_GATED] = o[EST_POSE_GATED] + 1.0
        return False

    def _taken(self, t, x, y, th):
        self._out_at(self._tc)

    def _extrapolate(self, t):
        if not self.ready:
            return
        self._out_at(self._tc + (t - self._t_acc))

    def _out_at(self, te: float) -> None:
        """The estimate at ``te`` (the stamps' time base, s) into the est group: each
        axis's state and variances predicted from the state's time; the state itself
        does not move."""
        h = te - self._tm
        o = self._out
        if h <= 0.0:
            # at the state's own time (a pose just taken, no latency): the state and
            # its covariance as they are (the posterior variance is below r, which
            # the bounds exceed: flightsw.config's check)
            o[EST_X] = self._kx
            o[EST_VX] = self._kvx
            o[EST_VAR_X] = self._kx00
            o[EST_VAR_VX] = self._kx11
            o[EST_Y] = self._ky
            o[EST_VY] = self._kvy
            o[EST_VAR_Y] = self._ky00
            o[EST_VAR_VY] = self._ky11
            o[EST_THETA] = self._kt
            o[EST_OMEGA] = self._kvt
            o[EST_VAR_THETA] = self._kt00
            o[EST_VAR_OMEGA] = self._kt11
            return
        q = self._qp
        qh = q * h
        qh3 = qh * h / 3.0
        o[EST_X] = self._kx + h * self._kvx
        o[EST_VX] = self._kvx
        vx = self._kx00 + h * (2.0 * self._kx01 + h * self._kx11) + h * qh3
        o[EST_VAR_X] = vx
        o[EST_VAR_VX] = self._kx11 + qh
        o[EST_Y] = self._ky + h * self._kvy
        o[EST_VY] = self._kvy
        vy = self._ky00 + h * (2.0 * self._ky01 + h * self._ky11) + h * qh3
        o[EST_VAR_Y] = vy
        o[EST_VAR_VY] = self._ky11 + qh
        qa = self._qa * h
        o[EST_THETA] = self._kt + h * self._kvt
        o[EST_OMEGA] = self._kvt
        vt = self._kt00 + h * (2.0 * self._kt01 + h * self._kt11) + h * qa * h / 3.0
        o[EST_VAR_THETA] = vt
        o[EST_VAR_OMEGA] = self._kt11 + qa
        # (the checks before keep the state finite; were it not, the monitor's own
        # check of the estimate ends the run)
        if vx > self._var_p_max or vy > self._var_p_max or vt > self._var_a_max:
            o[EST_LOST] = 1.0


def make_estimator(cfg, pose_in, est_out, limits=None) -> Estimator:
    """The estimator ``cfg.kind`` names ("kalman" or "difference"), on the record's
    "pose" and "est" groups."""
    if cfg.kind == "kalman":
        return KalmanEstimator(cfg, pose_in, est_out, limits)
    if cfg.kind == "difference":
        return Estimator(cfg, pose_in, est_out, limits)
    raise ValueError(f"make_estimator: estimator.kind: expected 'kalman' or 'difference', "
                     f"got {cfg.kind!r}")
