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

``update`` is on the hot path: see :mod:`flightsw.tick`, the hot-path rules.
"""

from __future__ import annotations

from flightsw.tick.kernels import fill
from flightsw.tick.record import GROUPS, offsets

__all__ = ["SAC"]

# Offsets in the slices SAC gets, bound from the record (a field missing from its group
# fails at import): ``est`` is the pipeline's state slice of the "est" group, from est_x
# on (so EST_STATE_X is 0, not est_x's 1); ``des`` the "des" group from des_x (its
# start); ``force_out`` the "cmd" group from cmd_fx (its start); ``sac_out`` the "sac"
# group.
EST_STATE_X, EST_STATE_Y, EST_STATE_VX, EST_STATE_VY = offsets(
    "est", "est_x", "est_y", "est_vx", "est_vy", start="est_x")
DES_X, DES_Y = offsets("des", "des_x", "des_y", start="des_x")
CMD_FX, CMD_FY = offsets("cmd", "cmd_fx", "cmd_fy", start="cmd_fx")
(SAC_XM_X, SAC_XM_Y, SAC_XM_VX, SAC_XM_VY, SAC_YM_X, SAC_YM_Y, SAC_EY_X, SAC_EY_Y,
 SAC_KIE_TRACE) = offsets(
    "sac", "sac_xm_x", "sac_xm_y", "sac_xm_vx", "sac_xm_vy", "sac_ym_x", "sac_ym_y",
    "sac_ey_x", "sac_ey_y", "sac_kie_trace")
# K = [K_e K_x K_u], row-major (2, 8), one row per force component, its columns in the
# order of r = (e_y, x_m, u_m). The loop writes row x from SAC_KE_XX on and row y from
# SAC_KE_YX on, and K_I (``_ki``) is laid out as this block: so the 16 fields must be
# consecutive, in this order.
_K_BLOCK = offsets(
    "sac", "sac_ke_xx", "sac_ke_xy", "sac_kx_x_x", "sac_kx_x_y", "sac_kx_x_vx", "sac_kx_x_vy",
    "sac_ku_xx", "sac_ku_xy",
    "sac_ke_yx", "sac_ke_yy", "sac_kx_y_x", "sac_kx_y_y", "sac_kx_y_vx", "sac_kx_y_vy",
    "sac_ku_yx", "sac_ku_yy")
_N_K = len(_K_BLOCK)                 # 16
SAC_KE_XX = _K_BLOCK[0]              # row x of K
SAC_KE_YX = _K_BLOCK[_N_K // 2]      # row y of K
if _K_BLOCK != tuple(range(SAC_KE_XX, SAC_KE_XX + _N_K)):
    raise ImportError("flightsw.tick.control.sac: the record's K fields (sac_ke_xx .. "
                      "sac_ku_yy) are not 16 consecutive fields in row-major order")
# K_I's entries of the trace of K_Ie (row x column e_x, row y column e_y), K_I being laid
# out as the K block: offsets in the block, from sac_ke_xx.
_KI_E_XX, _KI_E_YY = offsets("sac", "sac_ke_xx", "sac_ke_yy", start="sac_ke_xx")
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
        self._ki = [0.0] * _N_K     # K_I, row-major (2, 8), as the record's K block
        self._xm = [0.0] * 4
        self._t_prev = 0.0

    def reset(self) -> None:
        fill(self._ki, _N_K, 0.0)
        fill(self._out, _N_OUT, 0.0)
        self._force[CMD_FX] = 0.0
        self._force[CMD_FY] = 0.0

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
        u1 = d[DES_X] * s
        u2 = d[DES_Y] * s
        ey1 = am * x1 + x3 - (e[EST_STATE_X] + e[EST_STATE_VX]) * s
        ey2 = am * x2 + x4 - (e[EST_STATE_Y] + e[EST_STATE_VY]) * s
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
        out[SAC_KIE_TRACE] = ki[_KI_E_XX] + ki[_KI_E_YY]   # trace of K_Ie(t), before the step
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
            out[SAC_KE_XX + j] = ey1 * gpr + kij   # row x of K
            out[SAC_KE_YX + j] = ey2 * gpr + kyj   # row y of K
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
        self._force[CMD_FX] = f1
        self._force[CMD_FY] = f2
        out[SAC_XM_X] = x1 * unit
        out[SAC_XM_Y] = x2 * unit
        out[SAC_XM_VX] = x3 * unit
        out[SAC_XM_VY] = x4 * unit
        out[SAC_YM_X] = (am * x1 + x3) * unit
        out[SAC_YM_Y] = (am * x2 + x4) * unit
        out[SAC_EY_X] = ey1 * unit
        out[SAC_EY_Y] = ey2 * unit
