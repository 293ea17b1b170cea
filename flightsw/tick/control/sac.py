"""Simple Adaptive Control (SAC), eqs. (3.1)-(3.32) of the thesis, planar form.

All lengths inside are in the gain length unit (``gain_length_unit_m``; the thesis:
mm), in table-frame coordinates: the feed-forward gains act on non-zero-mean
positions, which is what lets SAC cancel the table slope and a perturbation bias.

Ideal model (eqs. 3.1-3.5), state ``x_m = (x, y, dx/dt, dy/dt)`` (shape (4,)), input
``u_m = r_des`` (shape (2,)):

    dx_m/dt = A_m x_m + B_m u_m,   A_m = [[0, I], [-wn^2 I, -2 zeta wn I]],
    B_m = [[0], [wn^2 I]],         y_m = alpha_m x_m[:2] + x_m[2:],   wn = 4 / (ts zeta)

Plant output (eq. 2.52): ``y = r + v`` (C = [I I], so CB is positive symmetric).

Control (eqs. 3.6-3.22, 3.32), ``e_y = y_m - y`` (2,), ``r = (e_y, x_m, u_m)`` (8,),
``K = [K_e K_x K_u]`` (2, 8):

    K_P = e_y r^T Gamma_P
    dK_I/dt = e_y r^T Gamma_I - sigma K_I          (sigma-modification, per block)
    u = (K_P + K_I) r                              N, table frame

Discretisation, per tick of length dt (the time since the previous tick): u uses
K_I(t); then K_I and x_m take one explicit Euler step, as the thesis' 0.002 s Euler
simulation does. The ideal model starts at the plant's first output: x_m(0) = first
pose, zero velocity (starting it at zero would put 1.7 m of error into the first tick).

``K_P r = e_y (r^T Gamma_P r)`` because ``Gamma_P`` is diagonal, so the proportional
part costs one weighted sum of squares.

Outputs (the ``sac_*`` fields of the tick record, SI except gains): x_m (m, m/s),
y_m (m), e_y (m), K_e (2x2), K_x (2x4), K_u (2x2) row-major in N per gain length unit,
and the trace of K_Ie.

Requirements (tests/flightsw/tick/test_control.py): SAC-1 one step equals the numpy twin;
SAC-2 with sigma > 0 and noisy poses K_I stays bounded, with sigma = 0 it grows
(tests/hil/test_sigma.py).
"""

from __future__ import annotations

from flightsw.tick.record import GROUPS

__all__ = ["SAC"]

# Offsets in the "sac" group of the record.
_K = 8                     # K, row-major (2, 8): row x at 8..15, row y at 16..23
_KIE_TRACE = 24
_N_OUT = len(GROUPS["sac"])


class SAC:
    """Reads ``est`` and ``des`` (6 values each), writes ``force_out`` (fx, fy; N, table
    frame) and ``sac_out`` (the record's "sac" group, 25 values)."""

    name = "sac"

    def __init__(self, cfg, gain_length_unit_m: float, est, des, force_out, sac_out):
        if len(sac_out) != _N_OUT:
            raise ValueError(f"SAC: sac_out: expected {_N_OUT} values, "
                             f"got {len(sac_out)}")
        for name, buf in (("est", est), ("des", des)):
            if len(buf) != 6:
                raise ValueError(f"SAC: {name}: expected 6 values, got {len(buf)}")
        if len(force_out) != 2:
            raise ValueError(f"SAC: force_out: expected 2 values, got {len(force_out)}")
        self._unit = gain_length_unit_m
        self._s = 1.0 / gain_length_unit_m
        wn = 4.0 / (cfg.settling_time_s * cfg.damping_ratio)
        self.omega_n = wn
        self._wn2 = wn * wn
        self._2zwn = 2.0 * cfg.damping_ratio * wn
        self._am = cfg.alpha_m
        # Diagonals of Gamma_P, Gamma_I and the forgetting factor, per element of r.
        self._gp = [cfg.gamma_p_e] * 2 + [cfg.gamma_p_x] * 4 + [cfg.gamma_p_u] * 2
        self._gi = [cfg.gamma_i_e] * 2 + [cfg.gamma_i_x] * 4 + [cfg.gamma_i_u] * 2
        self._sig = [cfg.sigma_e] * 2 + [cfg.sigma_x] * 4 + [cfg.sigma_u] * 2
        self._decay = [1.0] * 8     # 1 - dt sigma_j, per tick
        self._est = est
        self._des = des
        self._force = force_out
        self._out = sac_out
        self._r = [0.0] * 8
        self._ki = [0.0] * 16       # K_I, row-major (2, 8)
        self._xm = [0.0] * 4
        self._t_prev = 0.0

    def reset(self) -> None:
        i = 0
        while i < 16:
            self._ki[i] = 0.0
            i += 1
        i = 0
        while i < 25:
            self._out[i] = 0.0
            i += 1
        self._force[0] = 0.0
        self._force[1] = 0.0

    def start(self, t0: float, x0: float, y0: float) -> None:
        """Begin at tick time ``t0`` with the plant at (x0, y0) m: x_m(0) = (x0, y0, 0, 0)."""
        self.reset()
        s = self._s
        xm = self._xm
        xm[0] = x0 * s
        xm[1] = y0 * s
        xm[2] = 0.0
        xm[3] = 0.0
        self._t_prev = t0

    @property
    def ki(self) -> list:
        """K_I(t), row-major (2, 8), in N per gain length unit (read-only copy)."""
        return list(self._ki)

    @property
    def xm(self) -> list:
        """x_m(t), (4,), in gain length units (read-only copy)."""
        return list(self._xm)

    def update(self, t: float) -> None:
        dt = t - self._t_prev
        self._t_prev = t
        s = self._s
        e = self._est
        d = self._des
        xm = self._xm
        r = self._r
        gp = self._gp
        gi = self._gi
        ki = self._ki
        decay = self._decay
        out = self._out
        am = self._am

        # Output error e_y = y_m - y, y = r + v (eq. 2.52), in gain units.
        x1 = xm[0]
        x2 = xm[1]
        x3 = xm[2]
        x4 = xm[3]
        u1 = d[0] * s
        u2 = d[1] * s
        ey1 = am * x1 + x3 - (e[0] + e[3]) * s
        ey2 = am * x2 + x4 - (e[1] + e[4]) * s
        r[0] = ey1
        r[1] = ey2
        r[2] = x1
        r[3] = x2
        r[4] = x3
        r[5] = x4
        r[6] = u1
        r[7] = u2

        # K_P r = e_y (r^T Gamma_P r).
        q = (gp[0] * (ey1 * ey1 + ey2 * ey2)
             + gp[2] * (x1 * x1 + x2 * x2) + gp[4] * (x3 * x3 + x4 * x4)
             + gp[6] * (u1 * u1 + u2 * u2))
        f1 = ey1 * q
        f2 = ey2 * q

        # K_I r, telemetry of K(t) = K_P + K_I, and the Euler step of K_I.
        out[_KIE_TRACE] = ki[0] + ki[9]     # trace of K_Ie(t), before the step
        sig = self._sig
        j = 0
        while j < 8:
            decay[j] = 1.0 - dt * sig[j]
            j += 1
        j = 0
        while j < 8:
            rj = r[j]
            kij = ki[j]
            kyj = ki[8 + j]
            f1 = f1 + kij * rj
            f2 = f2 + kyj * rj
            gpr = gp[j] * rj
            out[_K + j] = ey1 * gpr + kij          # row x of K
            out[_K + 8 + j] = ey2 * gpr + kyj      # row y of K
            gir = dt * gi[j] * rj
            dj = decay[j]
            ki[j] = kij * dj + ey1 * gir
            ki[8 + j] = kyj * dj + ey2 * gir
            j += 1

        # Ideal model, one Euler step (eq. 3.1).
        wn2 = self._wn2
        c = self._2zwn
        xm[0] = x1 + dt * x3
        xm[1] = x2 + dt * x4
        xm[2] = x3 + dt * (wn2 * (u1 - x1) - c * x3)
        xm[3] = x4 + dt * (wn2 * (u2 - x2) - c * x4)

        unit = self._unit
        self._force[0] = f1
        self._force[1] = f2
        out[0] = x1 * unit
        out[1] = x2 * unit
        out[2] = x3 * unit
        out[3] = x4 * unit
        out[4] = (am * x1 + x3) * unit
        out[5] = (am * x2 + x4) * unit
        out[6] = ey1 * unit
        out[7] = ey2 * unit
