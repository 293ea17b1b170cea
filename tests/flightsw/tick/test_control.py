"""Position PD (PD-1), attitude PD (ATT-1) and SAC (SAC-1, sigma-modification), each
against a plain allocating numpy twin written here from the thesis' equations."""

from __future__ import annotations

import array
import dataclasses
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightsw.config import default_config
from flightsw.tick.control import SAC, AttitudePD, PositionPD
from flightsw.tick.record import GROUPS

CFG = default_config()
UNIT = CFG.control.gain_length_unit_m
DT = 0.002
HYP = settings(max_examples=300, deadline=None, database=None)


def buf(n: int) -> memoryview:
    return memoryview(array.array("d", bytes(8 * n)))


def fill(mv: memoryview, values) -> None:
    for i, v in enumerate(values):
        mv[i] = float(v)


def test_default_gains():
    assert UNIT == 0.001
    assert CFG.control.pd.kp == 0.023 and CFG.control.pd.kd == 0.065
    assert CFG.control.attitude.kp == 0.33 and CFG.control.attitude.kd == 0.56


# ----------------------------------------------------------------------------------
# PD-1


def twin_pd(kp, kd, unit, est, des):
    est = np.asarray(est, float)
    des = np.asarray(des, float)
    return kp / unit * (des[:2] - est[:2]) + kd / unit * (des[3:5] - est[3:5])


class PDRig:
    def __init__(self, pd_cfg=CFG.control.pd, unit=UNIT):
        self.est, self.des, self.out = buf(6), buf(6), buf(2)
        self.cfg, self.unit = pd_cfg, unit
        self.pd = PositionPD(pd_cfg, unit, self.est, self.des, self.out)
        self.pd.start(0.0, 0.0, 0.0)

    def run(self, est, des):
        fill(self.est, est)
        fill(self.des, des)
        self.pd.update(0.0)
        return np.array(self.out.tolist())


def test_pd1_random_against_twin():
    rng = np.random.default_rng(41)
    rig = PDRig()
    for _ in range(2000):
        est = np.concatenate([rng.uniform(0, 3.7, 1), rng.uniform(0, 2.4, 1),
                              rng.uniform(-10, 10, 1), rng.normal(0, 0.05, 3)])
        des = est + rng.normal(0, 1, 6) * rng.choice([1e-4, 1e-2, 1.0])
        got = rig.run(est, des)
        want = twin_pd(0.023, 0.065, 0.001, est, des)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@HYP
@given(st.lists(st.floats(-10, 10), min_size=12, max_size=12),
       st.floats(0, 1), st.floats(0, 1), st.sampled_from([1e-3, 1e-2, 1.0]))
def test_pd1_hypothesis_gains(v, kp, kd, unit):
    rig = PDRig(dataclasses.replace(CFG.control.pd, kp=kp, kd=kd), unit)
    got = rig.run(v[:6], v[6:])
    want = twin_pd(kp, kd, unit, v[:6], v[6:])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_pd1_known_value_and_units():
    rig = PDRig()
    # 1 mm of position error along x: kp = 0.023 N/mm -> 0.023 N. 1 mm/s along y: 0.065 N.
    got = rig.run([1.0, 1.0, 0.0, 0.0, 0.0, 0.0], [1.001, 1.0, 5.0, 0.0, 0.001, 3.0])
    np.testing.assert_allclose(got, [0.023, 0.065], rtol=1e-9)
    # theta and omega play no part.
    got2 = rig.run([1.0, 1.0, 7.0, 0.0, 0.0, -2.0], [1.001, 1.0, -1.0, 0.0, 0.001, 0.0])
    assert got2.tolist() == got.tolist()


def test_pd_reset_and_no_state():
    rig = PDRig()
    a = rig.run([0.1] * 6, [0.2] * 6)
    assert (a != 0).all()
    rig.pd.reset()
    assert rig.out.tolist() == [0.0, 0.0]
    assert rig.run([0.1] * 6, [0.2] * 6).tolist() == a.tolist()


def test_pd_construction_checks():
    with pytest.raises(ValueError, match="^" + re.escape(
            "PositionPD: est: expected 6 values, got 5") + "$"):
        PositionPD(CFG.control.pd, UNIT, buf(5), buf(6), buf(2))
    with pytest.raises(ValueError, match=re.escape(
            "PositionPD: force_out: expected 2 values, got 1")):
        PositionPD(CFG.control.pd, UNIT, buf(6), buf(6), buf(1))
    with pytest.raises(ValueError, match=re.escape("PositionPD: des: expected 6 values, got 0")):
        PositionPD(CFG.control.pd, UNIT, buf(6), buf(0), buf(2))


# ----------------------------------------------------------------------------------
# ATT-1


def twin_wrap(a: float) -> float:
    """Into (-pi, pi]."""
    return float(math.pi - np.mod(math.pi - a, 2 * math.pi))


def twin_att(kp, kd, est, des):
    return kp * twin_wrap(des[2] - est[2]) + kd * (des[5] - est[5])


class AttRig:
    def __init__(self, cfg=CFG.control.attitude):
        self.est, self.des, self.out = buf(6), buf(6), buf(1)
        self.att = AttitudePD(cfg, self.est, self.des, self.out)

    def run(self, theta, omega, theta_des, omega_des):
        fill(self.est, [1.0, 2.0, theta, 0.1, 0.2, omega])
        fill(self.des, [1.5, 2.5, theta_des, 0.3, 0.4, omega_des])
        self.att.update(0.0)
        return self.out[0]


def test_twin_wrap_itself():
    assert twin_wrap(math.pi) == math.pi
    assert twin_wrap(-math.pi) == math.pi
    assert twin_wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert twin_wrap(0.0) == 0.0


def test_att1_random_against_twin():
    rng = np.random.default_rng(42)
    rig = AttRig()
    for _ in range(2000):
        theta = float(rng.uniform(-50, 50))
        err = float(rng.uniform(-math.pi + 1e-6, math.pi - 1e-6))
        k = int(rng.integers(-5, 6))
        theta_des = theta + 2 * math.pi * k + err
        omega, omega_des = (float(v) for v in rng.normal(0, 0.5, 2))
        got = rig.run(theta, omega, theta_des, omega_des)
        want = twin_att(0.33, 0.56, [0, 0, theta, 0, 0, omega], [0, 0, theta_des, 0, 0, omega_des])
        assert got == pytest.approx(want, rel=0, abs=1e-9)
        # And the wrapped error is the small one, whatever k.
        assert got == pytest.approx(0.33 * err + 0.56 * (omega_des - omega), abs=1e-9)


@pytest.mark.parametrize("err,wrapped", [
    (math.pi - 1e-6, math.pi - 1e-6),
    (-math.pi + 1e-6, -math.pi + 1e-6),
    (math.pi + 1e-6, -math.pi + 1e-6),
    (-math.pi - 1e-6, math.pi - 1e-6),
    (math.pi, math.pi),                 # (-pi, pi]: +pi stays
    (-math.pi, math.pi),                # -pi becomes +pi
    (3 * math.pi, math.pi),
    (-3 * math.pi, math.pi),
    (2 * math.pi, 0.0),
    (-2 * math.pi, 0.0),
    (2 * math.pi + 0.1, 0.1),
    (-4 * math.pi - 0.1, -0.1),
    (1000 * 2 * math.pi + 0.25, 0.25),
    (-1000 * 2 * math.pi - 0.25, -0.25),
    (0.0, 0.0),
    (1.0, 1.0),
])
def test_att1_wrap_near_pi_and_turns(err, wrapped):
    rig = AttRig(dataclasses.replace(CFG.control.attitude, kp=1.0, kd=0.0))
    got = rig.run(0.0, 0.0, err, 0.0)
    assert got == pytest.approx(wrapped, rel=0, abs=1e-9)
    assert -math.pi < got <= math.pi
    assert got == pytest.approx(twin_wrap(err), abs=1e-9)


@HYP
@given(st.floats(-1e3, 1e3), st.integers(-100, 100), st.floats(-3.0, 3.0),
       st.floats(-2, 2), st.floats(-2, 2))
def test_att1_hypothesis_turns_apart(theta, k, small, omega, omega_des):
    rig = AttRig()
    theta_des = theta + 2 * math.pi * k + small
    got = rig.run(theta, omega, theta_des, omega_des)
    assert got == pytest.approx(0.33 * small + 0.56 * (omega_des - omega), rel=0, abs=1e-9)
    assert got == pytest.approx(
        twin_att(0.33, 0.56, [0, 0, theta, 0, 0, omega], [0, 0, theta_des, 0, 0, omega_des]),
        rel=0, abs=1e-9)


@HYP
@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_att1_wrapped_error_in_range(theta, theta_des):
    rig = AttRig(dataclasses.replace(CFG.control.attitude, kp=1.0, kd=0.0))
    got = rig.run(theta, 0.0, theta_des, 0.0)
    assert -math.pi - 1e-12 < got <= math.pi + 1e-12
    # Congruent to the raw error modulo 2 pi.
    turns = (theta_des - theta - got) / (2 * math.pi)
    assert turns == pytest.approx(round(turns), abs=1e-9)


def test_att_reset_and_check():
    rig = AttRig()
    assert rig.run(0.0, 0.0, 0.5, 0.0) == pytest.approx(0.165)
    rig.att.reset()
    assert rig.out[0] == 0.0
    with pytest.raises(ValueError, match="^" + re.escape(
            "AttitudePD: torque_out: expected 1 value, got 2") + "$"):
        AttitudePD(CFG.control.attitude, buf(6), buf(6), buf(2))


# ----------------------------------------------------------------------------------
# SAC-1: the numpy twin, planar form of the thesis' equations (module docstring).


class SACTwin:
    def __init__(self, cfg, unit):
        self.unit = unit
        self.am = cfg.alpha_m
        wn = 4.0 / (cfg.settling_time_s * cfg.damping_ratio)
        zeta = cfg.damping_ratio
        I2, Z2 = np.eye(2), np.zeros((2, 2))
        self.Am = np.block([[Z2, I2], [-wn ** 2 * I2, -2 * zeta * wn * I2]])
        self.Bm = np.vstack([Z2, wn ** 2 * I2])
        self.GP = np.diag([cfg.gamma_p_e] * 2 + [cfg.gamma_p_x] * 4 + [cfg.gamma_p_u] * 2)
        self.GI = np.diag([cfg.gamma_i_e] * 2 + [cfg.gamma_i_x] * 4 + [cfg.gamma_i_u] * 2)
        self.sigma = np.array([cfg.sigma_e] * 2 + [cfg.sigma_x] * 4 + [cfg.sigma_u] * 2)
        self.KI = np.zeros((2, 8))
        self.xm = np.zeros(4)
        self.t = 0.0

    def start(self, t0, x0, y0):
        self.xm = np.array([x0, y0, 0.0, 0.0]) / self.unit
        self.KI = np.zeros((2, 8))
        self.t = t0

    def update(self, t, est, des):
        dt = t - self.t
        self.t = t
        est = np.asarray(est, float)
        des = np.asarray(des, float)
        y = (est[:2] + est[3:5]) / self.unit
        um = des[:2] / self.unit
        xm = self.xm
        ym = self.am * xm[:2] + xm[2:]
        ey = ym - y
        rvec = np.concatenate([ey, xm, um])
        KP = np.outer(ey, rvec) @ self.GP
        K = KP + self.KI
        u = K @ rvec
        tel = {
            "xm": xm * self.unit, "ym": ym * self.unit, "ey": ey * self.unit,
            "K": K.copy(), "KI": self.KI.copy(), "KP_r": KP @ rvec, "KI_r": self.KI @ rvec,
        }
        self.KI = self.KI + dt * (np.outer(ey, rvec) @ self.GI - self.KI * self.sigma[None, :])
        self.xm = xm + dt * (self.Am @ xm + self.Bm @ um)
        tel["KI_next"] = self.KI.copy()
        return u, tel


class SACRig:
    def __init__(self, cfg, unit=UNIT):
        self.est, self.des, self.force = buf(6), buf(6), buf(2)
        self.out = buf(len(GROUPS["sac"]))
        self.sac = SAC(cfg, unit, self.est, self.des, self.force, self.out)

    def run(self, t, est, des):
        fill(self.est, est)
        fill(self.des, des)
        self.sac.update(t)
        return np.array(self.force.tolist()), np.array(self.out.tolist())


def scaled_sac(factor: float, **extra):
    c = CFG.control.sac
    kw = {k: getattr(c, k) * factor for k in
          ("gamma_p_e", "gamma_p_x", "gamma_p_u", "gamma_i_e", "gamma_i_x", "gamma_i_u")}
    kw.update(extra)
    return dataclasses.replace(c, **kw)


def test_sac_out_layout():
    names = [f.name for f in GROUPS["sac"]]
    assert len(names) == 25
    assert names[:8] == ["sac_xm_x", "sac_xm_y", "sac_xm_vx", "sac_xm_vy", "sac_ym_x",
                         "sac_ym_y", "sac_ey_x", "sac_ey_y"]
    assert names[8] == "sac_ke_xx" and names[14] == "sac_ku_xx"
    assert names[16] == "sac_ke_yx" and names[23] == "sac_ku_yy"
    assert names[24] == "sac_kie_trace"


def smooth_trajectory(rng, n, t0):
    """A smooth random plant trajectory (est) and guidance (des), table frame, SI."""
    t = t0 + DT * np.arange(1, n + 1)
    c = np.array([1.75, 1.2])
    amp = rng.uniform(0.05, 0.3, (3, 2))
    w = rng.uniform(0.05, 0.6, (3, 2))
    ph = rng.uniform(0, 2 * math.pi, (3, 2))
    pos = c + 0.1 * rng.standard_normal(2) + (amp[None] * np.sin(w[None] * t[:, None, None]
                                                                   + ph[None])).sum(1)
    vel = (amp[None] * w[None] * np.cos(w[None] * t[:, None, None] + ph[None])).sum(1)
    theta = 0.3 * np.sin(0.2 * t)
    omega = 0.06 * np.cos(0.2 * t)
    est = np.column_stack([pos[:, 0], pos[:, 1], theta, vel[:, 0], vel[:, 1], omega])
    phi = 2 * math.pi * t / 180.0
    des = np.column_stack([c[0] + 0.8 * np.cos(phi), c[1] + 0.8 * np.sin(phi), phi + math.pi,
                           -0.8 * 2 * math.pi / 180 * np.sin(phi),
                           0.8 * 2 * math.pi / 180 * np.cos(phi),
                           np.full_like(t, 2 * math.pi / 180)])
    return t, est, des


def run_side_by_side(cfg, seed, n=500, t0=3.0):
    rng = np.random.default_rng(seed)
    t, est, des = smooth_trajectory(rng, n, t0)
    rig = SACRig(cfg)
    twin = SACTwin(cfg, UNIT)
    x0, y0 = est[0, 0] + 0.02, est[0, 1] - 0.01
    rig.sac.start(t0, x0, y0)
    twin.start(t0, x0, y0)
    np.testing.assert_allclose(rig.sac.xm, [x0 / UNIT, y0 / UNIT, 0.0, 0.0], rtol=1e-15)
    rows = []
    for k in range(n):
        f, out = rig.run(float(t[k]), est[k], des[k])
        u, tel = twin.update(float(t[k]), est[k], des[k])
        rows.append((f, out, u, tel, np.array(rig.sac.ki).reshape(2, 8)))
    return rows


def _close(a, b, rtol):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(float(np.max(np.abs(b))), 1e-300)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale)


@pytest.mark.parametrize("factor", [1.0, 1e3])
def test_sac1_side_by_side(factor):
    # Scaled gains, and (for the scaled run) a different sigma per block of r.
    cfg = scaled_sac(factor) if factor == 1.0 else scaled_sac(factor, sigma_x=0.1, sigma_u=0.7)
    rows = run_side_by_side(cfg, seed=int(factor) + 17)
    for f, out, u, tel, ki_after in rows:
        _close(f, u, 1e-9)
        _close(out[0:4], tel["xm"], 1e-12)
        _close(out[4:6], tel["ym"], 1e-12)
        _close(out[6:8], tel["ey"], 1e-9)
        _close(out[8:24].reshape(2, 8), tel["K"], 1e-9)      # K(t) = K_P(t) + K_I(t)
        _close(ki_after, tel["KI_next"], 1e-9)               # the Euler step of K_I
    # The comparison is meaningful: with scaled gains the integral gains carry a
    # sizable part of the force by the end; the force is far from zero throughout.
    f_last, _, u_last, tel_last, _ = rows[-1]
    ki_share = max(abs(r[3]["KI_r"]).max() / abs(r[2]).max() for r in rows[-100:])
    if factor > 1:
        assert ki_share > 0.05
        assert np.abs(tel_last["KI"]).max() > 1e-6
    assert np.abs([r[0] for r in rows]).max() > 1e-3


def test_sac1_kie_trace_is_that_of_the_tick():
    rows = run_side_by_side(scaled_sac(1e3), seed=5, n=200)
    for f, out, u, tel, _ in rows:
        KI = tel["KI"]
        _close(out[24], KI[0, 0] + KI[1, 1], 1e-9)


def test_sac1_kie_trace_is_a_ki_diagonal_sum():
    """The trace is K_I[x, e_x] + K_I[y, e_y] of the integral part (not of K = K_P + K_I);
    which tick's K_I it is, is pinned by test_sac1_kie_trace_is_that_of_the_tick."""
    rows = run_side_by_side(scaled_sac(1e3), seed=6, n=200)
    for f, out, u, tel, _ in rows:
        candidates = [tel[k][0, 0] + tel[k][1, 1] for k in ("KI", "KI_next")]
        assert any(c == pytest.approx(out[24], rel=1e-9, abs=1e-300) for c in candidates)
        if tel["KI"][0, 0] != 0.0:
            assert out[24] != pytest.approx(tel["K"][0, 0] + tel["K"][1, 1], rel=1e-6)
    assert abs(rows[-1][1][24]) > 0


def test_sac1_first_tick_by_hand():
    """Tick one from start(): x_m = first pose, K_I = 0, u = K_P r only."""
    cfg = scaled_sac(1e3)
    rig = SACRig(cfg)
    rig.sac.start(10.0, 1.0, 2.0)
    est = [1.001, 2.0, 0.0, 0.0, 0.002, 0.0]   # 1 mm off in x, 2 mm/s in y
    des = [1.0, 2.0, 0.0, 0.0, 0.0, 0.0]
    f, out = rig.run(10.002, est, des)
    ey = np.array([-1.0, -2.0])                  # mm
    rvec = np.concatenate([ey, [1000.0, 2000.0, 0.0, 0.0], [1000.0, 2000.0]])
    gp = np.array([1e-2] * 2 + [8e-6] * 4 + [8e-6] * 2)
    q = float(rvec @ (gp * rvec))
    np.testing.assert_allclose(f, ey * q, rtol=1e-12)
    np.testing.assert_allclose(out[6:8], ey * UNIT, rtol=1e-12)
    np.testing.assert_allclose(out[0:4], [1.0, 2.0, 0.0, 0.0], rtol=1e-15)
    # x_m at rest at u_m: the model does not move.
    assert rig.sac.xm == [1000.0, 2000.0, 0.0, 0.0]


def test_sac_reset_and_restart():
    cfg = scaled_sac(1e3)
    rows_a = run_side_by_side(cfg, seed=9, n=50)
    rng = np.random.default_rng(9)
    t, est, des = smooth_trajectory(rng, 50, 3.0)
    rig = SACRig(cfg)
    # Run something else first, then start(): the run must be the same as fresh.
    rig.sac.start(0.0, 1.0, 1.0)
    for k in range(30):
        rig.run(DT * (k + 1), [1.1, 0.9, 0, 0.01, 0.0, 0], [1.0, 1.0, 0, 0, 0, 0])
    assert any(v != 0 for v in rig.sac.ki)
    rig.sac.start(3.0, est[0, 0] + 0.02, est[0, 1] - 0.01)
    assert rig.sac.ki == [0.0] * 16
    assert rig.out.tolist() == [0.0] * 25 and rig.force.tolist() == [0.0, 0.0]
    for k in range(50):
        f, out = rig.run(float(t[k]), est[k], des[k])
        assert f.tolist() == rows_a[k][0].tolist()
        assert out.tolist() == rows_a[k][1].tolist()


def test_sac_omega_n():
    rig = SACRig(CFG.control.sac)
    assert rig.sac.omega_n == pytest.approx(4.0 / (12.0 * 0.9))


# ----------------------------------------------------------------------------------
# Sigma-modification on a constant e_y: the Euler recursion of K_I
#   K_I[n+1] = (1 - dt sigma) K_I[n] + dt gamma_i e_y r
# gives K_I[n] = n dt gamma_i e_y r without sigma and
#   K_I[n] = (gamma_i e_y r / sigma) (1 - (1 - dt sigma)^n)  ->  gamma_i e_y r / sigma.


def constant_ey_run(cfg, n):
    rig = SACRig(cfg)
    x0, y0 = 1.2, 0.8
    # x_m starts at rest at u_m = r_des: it stays there exactly, so r is constant.
    rig.sac.start(0.0, x0, y0)
    est = [x0 - 0.003, y0 + 0.001, 0.0, 0.0005, 0.0, 0.0]   # y = r + v is fixed
    des = [x0, y0, 0.0, 0.0, 0.0, 0.0]
    kis, forces = [], []
    for k in range(1, n + 1):
        f, out = rig.run(k * DT, est, des)
        kis.append(np.array(rig.sac.ki).reshape(2, 8))
        forces.append(f)
    assert rig.sac.xm == [x0 / UNIT, y0 / UNIT, 0.0, 0.0]
    ey = np.array([3.0 - 0.5, -1.0])        # mm: y_m - y = x_m - (r + v)
    rvec = np.concatenate([ey, [x0 / UNIT, y0 / UNIT, 0, 0], [x0 / UNIT, y0 / UNIT]])
    np.testing.assert_allclose(out[6:8], ey * UNIT, rtol=1e-9)
    return np.array(kis), ey, rvec


def _gamma_i(cfg):
    return np.array([cfg.gamma_i_e] * 2 + [cfg.gamma_i_x] * 4 + [cfg.gamma_i_u] * 2)


def test_sac_sigma_zero_grows_linearly():
    cfg = scaled_sac(1e3, sigma_e=0.0, sigma_x=0.0, sigma_u=0.0)
    n = 3000
    kis, ey, rvec = constant_ey_run(cfg, n)
    slope = DT * np.outer(ey, rvec) * _gamma_i(cfg)[None, :]
    for k in (1, 10, 1000, n):
        _close(kis[k - 1], k * slope, 1e-9)
    # No bound: still growing at the end, by the same amount each tick.
    _close(kis[-1] - kis[-2], slope, 1e-6)


@pytest.mark.parametrize("sigma", [0.4, 4.0])
def test_sac_sigma_converges_to_limit(sigma):
    cfg = scaled_sac(1e3, sigma_e=sigma, sigma_x=sigma, sigma_u=sigma)
    n = 5000
    kis, ey, rvec = constant_ey_run(cfg, n)
    limit = np.outer(ey, rvec) * _gamma_i(cfg)[None, :] / sigma
    for k in (1, 100, 1000, n):
        expected = limit * (1.0 - (1.0 - DT * sigma) ** k)
        _close(kis[k - 1], expected, 1e-9)
    if sigma == 4.0:
        # (1 - 0.008)^5000 ~ 4e-18: at the limit.
        _close(kis[-1], limit, 1e-12)
    # Bounded by the limit all along, and monotone towards it.
    assert (np.abs(kis) <= np.abs(limit)[None] * (1 + 1e-12)).all()


def test_sac_sigma_per_block():
    """sigma acts per block of r: with sigma_e only, K_Ie settles, K_Ix and K_Iu grow."""
    cfg = scaled_sac(1e3, sigma_e=4.0, sigma_x=0.0, sigma_u=0.0)
    n = 4000
    kis, ey, rvec = constant_ey_run(cfg, n)
    g = _gamma_i(cfg)
    _close(kis[-1][:, :2], np.outer(ey, rvec[:2]) * g[:2] / 4.0, 1e-9)
    _close(kis[-1][:, 2:], n * DT * np.outer(ey, rvec[2:]) * g[None, 2:], 1e-9)


# ----------------------------------------------------------------------------------
# Construction checks


def test_sac_construction_checks():
    c = CFG.control.sac
    with pytest.raises(ValueError, match="^" + re.escape(
            "SAC: sac_out: expected 25 values, got 24") + "$"):
        SAC(c, UNIT, buf(6), buf(6), buf(2), buf(24))
    with pytest.raises(ValueError, match="^" + re.escape(
            "SAC: force_out: expected 2 values, got 3") + "$"):
        SAC(c, UNIT, buf(6), buf(6), buf(3), buf(25))


@pytest.mark.parametrize("which", ["est", "des"])
def test_sac_construction_checks_inputs(which):
    args = {"est": buf(6), "des": buf(6)}
    args[which] = buf(5)
    with pytest.raises(ValueError, match=re.escape(f"SAC: {which}: expected 6 values, got 5")):
        SAC(CFG.control.sac, UNIT, args["est"], args["des"], buf(2), buf(25))
