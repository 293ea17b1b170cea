"""PLANT-1..3: the simulated rigid body."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.model.plant import Perturbation, Plant
from hil.model.valves import IdealValves

DIRS = [(1, 0), (1, 0), (-1, 0), (-1, 0), (0, 1), (0, 1), (0, -1), (0, -1)]
POS = [(-0.15, 0.075), (-0.15, -0.075), (0.15, 0.075), (0.15, -0.075),
       (0.075, -0.15), (-0.075, -0.15), (0.075, 0.15), (-0.075, 0.15)]


def plant(mass=17.24, inertia=0.3, slope=(0.0, 0.0), pert=None, substeps=1):
    v = IdealValves([0.25] * 8)
    return Plant(mass, inertia, slope, DIRS, POS, v, pert, substeps), v


def test_constant_force_gives_the_euler_double_integrator():
    p, v = plant()
    v.command(0.0, [100, 100, 0, 0, 0, 0, 0, 0])   # 0.5 N along body +x, no torque
    dt, n = 0.002, 1000
    for k in range(n):
        p.step(k * dt, dt)
    a = 0.5 / 17.24
    # explicit Euler: v_n = n a dt, x_n = a dt^2 n (n - 1) / 2
    assert p.state[3] == pytest.approx(n * a * dt, rel=1e-12)
    assert p.state[0] == pytest.approx(a * dt * dt * n * (n - 1) / 2, rel=1e-12)
    assert p.state[1] == p.state[2] == p.state[5] == 0.0


def test_nozzle_force_is_rotated_by_the_true_attitude():
    p, v = plant()
    p.set_state(1.0, 1.0, math.pi / 2)        # body x = table +y
    v.command(0.0, [100, 100, 0, 0, 0, 0, 0, 0])
    p.step(0.0, 0.002)
    p.step(0.002, 0.002)
    assert p.state[3] == pytest.approx(0.0, abs=1e-15)
    assert p.state[4] == pytest.approx(2 * 0.002 * 0.5 / 17.24, rel=1e-12)
    np.testing.assert_allclose(np.frombuffer(p.force), [0.0, 0.5, 0.0], atol=1e-15)


def test_torque_from_one_nozzle():
    p, v = plant()
    v.command(0.0, [100, 0, 0, 0, 0, 0, 0, 0])   # +x at y = +0.075: tau = -0.075 * 0.25
    p.step(0.0, 0.002)
    assert p.state[5] == pytest.approx(0.002 * (-0.075 * 0.25) / 0.3, rel=1e-12)


def test_slope_and_mass():
    p, _ = plant(mass=26.37, slope=(-0.0003, 0.001))
    for k in range(500):
        p.step(k * 0.002, 0.002)
    assert (p.state[3], p.state[4]) == pytest.approx((-0.0003, 0.001), rel=1e-12)   # after 1 s


def test_perturbation_follows_eq_4_3():
    pert = Perturbation(0.125, 0.125, 10.0, 135.0)
    t = np.linspace(0, 180, 9001)
    m = np.array([pert.magnitude(x) for x in t])
    np.testing.assert_allclose(m, 0.125 * np.sin(2 * np.pi / 10 * t) + 0.125, atol=1e-15)
    assert m.min() >= 0.0 and m.max() <= 0.25
    assert (pert.ux, pert.uy) == pytest.approx((-math.sqrt(0.5), math.sqrt(0.5)))
    p, _ = plant(pert=pert)
    p.step(2.5, 0.002)     # sin = 1: 0.25 N towards the top-right corner
    np.testing.assert_allclose(np.frombuffer(p.force)[:2],
                               [-0.25 * math.sqrt(0.5), 0.25 * math.sqrt(0.5)], atol=1e-15)
    delayed = Perturbation(0.125, 0.125, 10.0, 135.0, start_s=15.0)
    assert delayed.magnitude(14.9) == 0.0 and delayed.magnitude(15.0) == pytest.approx(0.125)


def test_substeps_converge_to_the_exact_solution():
    """A constant force: the sub-stepped Euler position error shrinks with the step."""
    exact = 0.5 * (0.5 / 17.24) * 1.0 ** 2
    errs = []
    for sub in (1, 4, 16):
        p, v = plant(substeps=sub)
        v.command(0.0, [100, 100, 0, 0, 0, 0, 0, 0])
        for k in range(500):
            p.step(k * 0.002, 0.002)
        errs.append(abs(p.state[0] - exact))
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] == pytest.approx(errs[0] / 4, rel=1e-6)
    with pytest.raises(ValueError, match=r"^Plant: substeps: expected an integer >= 1, got 0$"):
        plant(substeps=0)
