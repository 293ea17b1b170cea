"""Thruster allocation kernel (flightsw.tick.allocation).

ALLOC-1 exact when unsaturated; ALLOC-2 thrusts in [0, cap], duties in [0, 100] %,
B f equals the achieved wrench; ALLOC-3 saturated commands keep their direction,
torque first, as large as fits; ALLOC-4 agrees with a plain numpy twin written here;
ALLOC-5 layouts that cannot push everywhere are found (unreachable_direction) and
rejected.
"""

from __future__ import annotations

import array
import itertools
import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightsw.tick.allocation import (
    LayoutError,
    ThrusterAllocator,
    ThrusterLayout,
    nnls,
    unreachable_direction,
)
from flightsw.config import default_config

# Offsets in the "alloc" group (flightsw/tick/record.py GROUPS["alloc"]).
ACH_FX, ACH_FY, ACH_TAU, FORCE_SCALE, TORQUE_SCALE, SAT_FORCE, SAT_TORQUE = range(7)

HYP = settings(max_examples=300, deadline=None, database=None,
               suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------------
# Helpers


def buf(n: int) -> memoryview:
    return memoryview(array.array("d", bytes(8 * n)))


class Rig:
    """An allocator with its own caller-owned buffers."""

    def __init__(self, layout: ThrusterLayout):
        self.layout = layout
        n = layout.n
        self.win = buf(3)
        self.ach = buf(7)
        self.thrust = buf(n)
        self.duty = buf(n)
        self.alloc = ThrusterAllocator(layout, self.win, self.ach, self.thrust, self.duty)

    def run(self, fx: float, fy: float, tau: float):
        """Allocate through the record path (wrench_in then update)."""
        self.win[0] = fx
        self.win[1] = fy
        self.win[2] = tau
        self.alloc.update(0.0)
        return self.out()

    def out(self):
        return (np.array(self.thrust.tolist()), np.array(self.duty.tolist()),
                np.array(self.ach.tolist()))


def default_layout() -> ThrusterLayout:
    return ThrusterLayout.from_config(default_config().thrusters)


LAYOUT = default_layout()


def hexagon_layout(radius: float = 0.2, fmax: float = 0.3, duty_max: float = 0.8):
    """Six nozzles on a hexagon, each pushing tangentially: the three at 0, 120, 240 deg
    counter-clockwise, the three at 60, 180, 300 deg clockwise. No opposed pairs."""
    names, pos, d = [], [], []
    for k in range(6):
        phi = k * math.pi / 3
        sgn = 1.0 if k % 2 == 0 else -1.0
        names.append(f"n{k}")
        pos.append((radius * math.cos(phi), radius * math.sin(phi)))
        d.append((-sgn * math.sin(phi), sgn * math.cos(phi)))
    fmax_a = np.full(6, fmax)
    return ThrusterLayout.from_arrays(tuple(names), np.array(pos), np.array(d),
                                      fmax_a, fmax_a * duty_max)


def mixed_layout():
    """The default eight (four opposed pairs) plus a ninth nozzle at the centre pushing
    diagonally, without a partner."""
    base = LAYOUT
    names = base.names + ("diag",)
    pos = np.vstack([base.positions, [0.0, 0.0]])
    d = np.vstack([base.directions, [math.sqrt(0.5), math.sqrt(0.5)]])
    fmax = np.append(base.max_thrust, 0.2)
    cap = np.append(base.cap, 0.2)
    return ThrusterLayout.from_arrays(names, pos, d, fmax, cap)


HEX = hexagon_layout()


# ----------------------------------------------------------------------------------
# The numpy twin (ALLOC-4), written from the module docstring.


def twin_balance(layout: ThrusterLayout, f: np.ndarray) -> np.ndarray:
    f = np.array(f, dtype=float)
    for i, j in layout.pairs:
        m = min(f[i], f[j])
        f[i] -= m
        f[j] -= m
    if layout.unpaired:
        un = list(layout.unpaired)
        lam = max(0.0, float(np.max(-f[un] / layout.null[un])))
        f = f + lam * layout.null
    return f


def twin_allocate(layout: ThrusterLayout, fx: float, fy: float, tau: float):
    """Returns (thrust, duty, achieved (fx, fy, tau), beta, tscale)."""
    from flightsw.tick.allocation import WRENCH_BOUND

    m = max(abs(fx), abs(fy))              # the wrench taken as given is bounded first
    if m > WRENCH_BOUND:
        fx, fy = fx * (WRENCH_BOUND / m), fy * (WRENCH_BOUND / m)
    tau = min(max(tau, -WRENCH_BOUND), WRENCH_BOUND)
    cap = layout.cap
    f_tau = twin_balance(layout, layout.P @ np.array([0.0, 0.0, tau]))
    worst = float(np.max(f_tau / cap))
    tscale = 1.0
    if worst > 1.0:
        tscale = 1.0 / worst
        f_tau = f_tau * tscale
    f_force = twin_balance(layout, layout.P @ np.array([fx, fy, 0.0]))

    # The largest beta in [0, 1] for which the balanced sum fits: a pair fires the side
    # of its signed value a + beta b, an unpaired nozzle gives f_tau + beta f_force.
    pi = np.array([i for i, _ in layout.pairs], dtype=int)
    pj = np.array([j for _, j in layout.pairs], dtype=int)
    un = np.array(layout.unpaired, dtype=int)
    a = f_tau[pi] - f_tau[pj]
    b = f_force[pi] - f_force[pj]
    limits = [1.0]
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        limits += list(np.where(b > 0, (cap[pi] - a) / b, np.inf))
        limits += list(np.where(b < 0, (cap[pj] + a) / -b, np.inf))
        limits += list(np.where(f_force[un] > 0, (cap[un] - f_tau[un]) / f_force[un], np.inf))
    beta = float(max(0.0, min(limits)))
    f = twin_balance(layout, f_tau + beta * f_force)
    f = np.clip(f, 0.0, cap)
    duty = 100.0 * f / layout.max_thrust
    return f, duty, np.array([beta * fx, beta * fy, tau * tscale]), beta, tscale


def check_against_twin(rig: Rig, fx: float, fy: float, tau: float) -> None:
    thrust, duty, ach = rig.run(fx, fy, tau)
    f, d, a, beta, tscale = twin_allocate(rig.layout, fx, fy, tau)
    np.testing.assert_allclose(thrust, f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(duty, d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ach[:3], a, rtol=1e-12, atol=1e-12)
    assert ach[FORCE_SCALE] == pytest.approx(beta, rel=0, abs=1e-12)
    assert ach[TORQUE_SCALE] == pytest.approx(tscale, rel=0, abs=1e-12)


# Wrench strategies: a broad spread of magnitudes, signs and special values.
special = st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 1e-12, -1e-12, 1e6, -1e6, 1e12,
                           1e300, -1.7e308])
mag = st.one_of(special,
                st.floats(-1.0, 1.0, allow_nan=False),
                st.floats(-1e6, 1e6, allow_nan=False))
wrench = st.tuples(mag, mag, mag)


# ----------------------------------------------------------------------------------
# Layout


def test_default_layout_geometry():
    L = LAYOUT
    assert L.n == 8
    assert L.pairs == ((0, 2), (1, 3), (4, 6), (5, 7))
    assert L.unpaired == ()
    np.testing.assert_array_equal(L.cap, np.full(8, 0.25))
    # B columns: (d_x, d_y, p_x d_y - p_y d_x).
    np.testing.assert_allclose(L.B[:, 0], [1.0, 0.0, -0.075], atol=1e-15)
    np.testing.assert_allclose(L.B[:, 4], [0.0, 1.0, 0.075], atol=1e-15)
    np.testing.assert_allclose(L.B @ L.P, np.eye(3), atol=1e-13)
    for i, j in L.pairs:
        np.testing.assert_allclose(L.B[:, i], -L.B[:, j], atol=1e-15)


# ----------------------------------------------------------------------------------
# ALLOC-4: the twin


@HYP
@given(wrench)
def test_alloc4_twin_hypothesis(w):
    check_against_twin(Rig(LAYOUT), *w)


def test_alloc4_twin_seeded_sample():
    rng = np.random.default_rng(20180401)
    rig = Rig(LAYOUT)
    n = 2000
    # Mix of unsaturated, near-saturation and far-saturated wrenches, and pure axes.
    scales = rng.choice([0.05, 0.3, 1.0, 10.0, 1e4], size=n)
    w = rng.standard_normal((n, 3)) * scales[:, None] * np.array([1.0, 1.0, 0.1])
    w[rng.random(n) < 0.1, 0] = 0.0
    w[rng.random(n) < 0.1, 1] = 0.0
    w[rng.random(n) < 0.1, 2] = 0.0
    n_force_sat = n_torque_sat = 0
    for fx, fy, tau in w:
        check_against_twin(rig, float(fx), float(fy), float(tau))
        n_force_sat += rig.ach[FORCE_SCALE] < 1.0
        n_torque_sat += rig.ach[TORQUE_SCALE] < 1.0
    # The sample exercises both saturation branches and the unsaturated one.
    assert 100 < n_force_sat < n - 100
    assert 50 < n_torque_sat < n - 100
    assert rig.ach[SAT_FORCE] == n_force_sat
    assert rig.ach[SAT_TORQUE] == n_torque_sat


def test_alloc4_twin_hexagon_layout():
    """No pairs: every nozzle is lifted along the null vector; saturated or not."""
    rig = Rig(HEX)
    rng = np.random.default_rng(7)
    n_sat = 0
    for _ in range(400):
        fx, fy, tau = rng.standard_normal(3) * rng.choice([0.01, 0.2, 5.0]) * [1, 1, 0.2]
        check_against_twin(rig, float(fx), float(fy), float(tau))
        n_sat += rig.ach[FORCE_SCALE] < 1.0 or rig.ach[TORQUE_SCALE] < 1.0
    assert 50 < n_sat < 350


def test_alloc4_twin_mixed_layout():
    """Pairs and an unpaired nozzle, unsaturated and saturated."""
    layout = mixed_layout()
    rig = Rig(layout)
    rng = np.random.default_rng(8)
    n_sat = 0
    for _ in range(400):
        fx, fy, tau = rng.uniform(-1, 1, 3) * rng.choice([0.05, 0.5, 5.0]) * [1, 1, 0.04]
        check_against_twin(rig, float(fx), float(fy), float(tau))
        n_sat += rig.ach[FORCE_SCALE] < 1.0
    assert 50 < n_sat < 350


# ----------------------------------------------------------------------------------
# ALLOC-1: exact when unsaturated


@HYP
@given(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-0.01, 0.01))
def test_alloc1_unsaturated_exact(fx, fy, tau):
    rig = Rig(LAYOUT)
    thrust, duty, ach = rig.run(fx, fy, tau)
    assert ach[FORCE_SCALE] == 1.0
    assert ach[TORQUE_SCALE] == 1.0
    assert ach[SAT_FORCE] == 0.0 and ach[SAT_TORQUE] == 0.0
    np.testing.assert_allclose(LAYOUT.B @ thrust, [fx, fy, tau], rtol=0, atol=1e-12)
    # The achieved wrench written is the command itself.
    assert (ach[ACH_FX], ach[ACH_FY], ach[ACH_TAU]) == (fx, fy, tau)
    assert (thrust >= 0.0).all() and (thrust < LAYOUT.cap).all()


def test_alloc1_allocate_method_matches_update():
    a = Rig(LAYOUT)
    b = Rig(LAYOUT)
    a.run(0.1, -0.05, 0.003)
    b.alloc.allocate(0.1, -0.05, 0.003)
    assert a.thrust.tolist() == b.thrust.tolist()
    assert a.ach.tolist() == b.ach.tolist()


@pytest.mark.parametrize("make", [hexagon_layout, mixed_layout], ids=["hexagon", "mixed"])
def test_alloc1_unpaired_layout_exact(make):
    layout = make()
    assert layout.unpaired  # lifted along the null vector
    assert (layout.null > 0).all()
    np.testing.assert_allclose(layout.B @ layout.null, 0.0, atol=1e-12)
    rig = Rig(layout)
    rng = np.random.default_rng(11)
    for _ in range(500):
        fx, fy, tau = rng.uniform(-1, 1, 3) * [0.05, 0.05, 0.002]
        thrust, duty, ach = rig.run(float(fx), float(fy), float(tau))
        assert ach[FORCE_SCALE] == 1.0 and ach[TORQUE_SCALE] == 1.0
        np.testing.assert_allclose(layout.B @ thrust, [fx, fy, tau], rtol=0, atol=1e-12)
        np.testing.assert_allclose(ach[:3], [fx, fy, tau], rtol=0, atol=0)
        assert (thrust >= 0.0).all()
        assert (thrust <= layout.cap).all()
    assert rig.ach[SAT_FORCE] == 0.0 and rig.ach[SAT_TORQUE] == 0.0


def test_hexagon_layout_shape():
    layout = hexagon_layout()
    assert layout.pairs == ()
    assert layout.unpaired == tuple(range(6))
    # The symmetric hexagon balances with equal thrust on every nozzle.
    np.testing.assert_allclose(layout.null, np.ones(6), atol=1e-12)
    assert unreachable_direction(layout.B) is None


# ----------------------------------------------------------------------------------
# ALLOC-2: bounds, and B f is the achieved wrench


def check_bounds(rig: Rig, fx, fy, tau):
    layout = rig.layout
    thrust, duty, ach = rig.run(fx, fy, tau)
    assert np.isfinite(thrust).all() and np.isfinite(duty).all() and np.isfinite(ach).all()
    assert (thrust >= 0.0).all(), thrust
    assert (thrust <= layout.cap).all(), thrust
    duty_max = 100.0 * layout.cap / layout.max_thrust
    assert (duty >= 0.0).all() and (duty <= 100.0).all() and (duty <= duty_max).all()
    np.testing.assert_allclose(duty, 100.0 * thrust / layout.max_thrust, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(layout.B @ thrust, ach[:3], rtol=1e-12, atol=1e-12)
    assert 0.0 <= ach[FORCE_SCALE] <= 1.0
    assert 0.0 < ach[TORQUE_SCALE] <= 1.0
    # Opposed nozzles never both fire (thrust that cancels is dropped).
    for i, j in layout.pairs:
        assert min(thrust[i], thrust[j]) == 0.0


@HYP
@given(wrench)
def test_alloc2_bounds_default(w):
    check_bounds(Rig(LAYOUT), *w)


@HYP
@given(wrench)
def test_alloc2_bounds_hexagon(w):
    check_bounds(Rig(HEX), *w)


@pytest.mark.parametrize("w", [
    (0.0, 0.0, 0.0), (-0.0, -0.0, -0.0), (1e-300, -1e-300, 1e-300),
    (1e6, 0.0, 0.0), (-1e6, -1e6, -1e6), (1e6, 1e6, 1e6), (0.0, 0.0, -1e6),
    (1e300, -1e300, 1e300), (-1e300, 0.0, 0.0), (5e-324, 5e-324, 5e-324),
])
def test_alloc2_bounds_extremes(w):
    rig = Rig(LAYOUT)
    check_bounds(rig, *w)
    check_against_twin(Rig(LAYOUT), *w)


def test_alloc2_zero_wrench_zero_thrust():
    thrust, duty, ach = Rig(LAYOUT).run(0.0, 0.0, 0.0)
    assert thrust.tolist() == [0.0] * 8
    assert duty.tolist() == [0.0] * 8
    assert ach.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0]


# ----------------------------------------------------------------------------------
# ALLOC-3: saturation keeps the direction, the torque first, as much as fits


def check_direction(rig: Rig, fx, fy, tau):
    thrust, duty, ach = rig.run(fx, fy, tau)
    ax, ay = ach[ACH_FX], ach[ACH_FY]
    norm_c = math.hypot(fx, fy)
    norm_a = math.hypot(ax, ay)
    assert norm_a <= norm_c * (1 + 1e-15)
    assert ax * fx + ay * fy >= 0.0
    if norm_c > 0:
        # Cross product of the unit vectors.
        assert abs(ax * fy - ay * fx) <= 1e-12 * norm_c * max(norm_a, 1e-300)
    # The torque keeps its sign and never grows.
    assert abs(ach[ACH_TAU]) <= abs(tau)
    assert ach[ACH_TAU] * tau >= 0.0
    # The produced wrench (B f) is the one reported: the direction holds for the
    # nozzles themselves.
    w = rig.layout.B @ thrust
    np.testing.assert_allclose(w, ach[:3], rtol=1e-12, atol=1e-12)
    return thrust, ach


@HYP
@given(wrench)
def test_alloc3_direction_kept(w):
    check_direction(Rig(LAYOUT), *w)


@HYP
@given(st.floats(0.0, 2 * math.pi), st.floats(0.75, 1e6), st.floats(-0.02, 0.02))
def test_alloc3_torque_first_force_scaled(phi, fmag, tau):
    """A modest torque with a force that does not fit: the torque is kept in full, the
    force is scaled to the largest factor that fits (some nozzle at its cap)."""
    rig = Rig(LAYOUT)
    fx, fy = fmag * math.cos(phi), fmag * math.sin(phi)
    thrust, ach = check_direction(rig, fx, fy, tau)
    assert ach[ACH_TAU] == tau
    assert ach[TORQUE_SCALE] == 1.0
    assert 0.0 < ach[FORCE_SCALE] < 1.0
    assert ach[SAT_FORCE] == 1.0
    assert ach[SAT_TORQUE] == 0.0
    assert thrust.max() == pytest.approx(0.25, rel=0, abs=1e-12)
    np.testing.assert_allclose(LAYOUT.B @ thrust,
                               [ach[FORCE_SCALE] * fx, ach[FORCE_SCALE] * fy, tau],
                               rtol=1e-12, atol=1e-12)


def test_alloc3_enormous_force_modest_torque_counts():
    rig = Rig(LAYOUT)
    for k in range(1, 6):
        thrust, duty, ach = rig.run(1e6, -3e5, 0.01)
        assert ach[ACH_TAU] == 0.01
        assert ach[TORQUE_SCALE] == 1.0
        assert ach[FORCE_SCALE] < 1.0
        assert ach[SAT_FORCE] == k      # exactly one per saturated call
        assert ach[SAT_TORQUE] == 0.0
        # An unsaturated call in between does not count.
        rig.run(0.01, 0.0, 0.0)
        assert rig.ach[SAT_FORCE] == k
        assert rig.ach[FORCE_SCALE] == 1.0


def test_alloc3_pure_force_saturates_at_full_capacity():
    # +x comes from two 0.25 N nozzles: at most 0.5 N. Along the diagonal, 0.5 N on
    # each axis (the x and y nozzles are independent).
    _, _, ach = Rig(LAYOUT).run(1e6, 0.0, 0.0)
    assert ach[ACH_FX] == pytest.approx(0.5, abs=1e-12)
    assert ach[ACH_FY] == 0.0 and ach[ACH_TAU] == 0.0
    assert ach[FORCE_SCALE] == pytest.approx(0.5e-6, rel=1e-12)
    _, _, ach = Rig(LAYOUT).run(-2.0, -2.0, 0.0)
    assert ach[ACH_FX] == pytest.approx(-0.5, abs=1e-12)
    assert ach[ACH_FY] == pytest.approx(-0.5, abs=1e-12)
    assert ach[FORCE_SCALE] == pytest.approx(0.25, abs=1e-12)


@pytest.mark.parametrize("tau", [1e3, -1e3, 0.08, -1e6])
def test_alloc3_enormous_torque_alone_scaled(tau):
    rig = Rig(LAYOUT)
    thrust, duty, ach = rig.run(0.0, 0.0, tau)
    # Positive torque comes from four nozzles at 0.075 m: at most 4 * 0.25 * 0.075.
    assert ach[ACH_TAU] == pytest.approx(math.copysign(0.075, tau), abs=1e-12)
    assert ach[TORQUE_SCALE] == pytest.approx(0.075 / abs(tau), rel=1e-12)
    assert ach[FORCE_SCALE] == 1.0
    assert ach[SAT_TORQUE] == 1.0
    assert ach[SAT_FORCE] == 0.0
    np.testing.assert_allclose(sorted(thrust), [0.0] * 4 + [0.25] * 4, atol=1e-12)
    np.testing.assert_allclose(LAYOUT.B @ thrust, [0.0, 0.0, ach[ACH_TAU]], atol=1e-12)


def test_alloc3_torque_and_force_both_saturate():
    rig = Rig(LAYOUT)
    thrust, duty, ach = rig.run(10.0, 0.0, 5.0)
    # The torque takes every positive-torque nozzle to its cap; the +x force must use
    # nozzle 0 (+x@+y, negative torque) or nozzle 1 (+x@-y, at its cap): none fits.
    assert ach[ACH_TAU] == pytest.approx(0.075, abs=1e-12)
    assert ach[FORCE_SCALE] == pytest.approx(0.0, abs=1e-12)
    assert ach[SAT_FORCE] == 1.0 and ach[SAT_TORQUE] == 1.0
    check_bounds(rig, 10.0, 0.0, 5.0)
    assert rig.ach[SAT_FORCE] == 2.0 and rig.ach[SAT_TORQUE] == 2.0


@HYP
@given(wrench)
def test_alloc3_saturated_some_nozzle_at_cap(w):
    rig = Rig(LAYOUT)
    thrust, duty, ach = rig.run(*w)
    if ach[FORCE_SCALE] < 1.0 or ach[TORQUE_SCALE] < 1.0:
        assert thrust.max() == pytest.approx(0.25, rel=0, abs=1e-12)


@pytest.mark.parametrize("layout_name", ["default", "mixed"])
def test_alloc3_force_scale_is_largest_that_fits(layout_name):
    """Beta is maximal for the torque split: a slightly larger factor overflows a
    nozzle once balanced (checked with the twin's torque part and force part)."""
    L = LAYOUT if layout_name == "default" else mixed_layout()
    rng = np.random.default_rng(3)
    rig = Rig(L)
    seen = 0
    for _ in range(300):
        fx, fy = rng.standard_normal(2) * 3.0
        tau = float(rng.uniform(-0.03, 0.03))
        _, _, ach = rig.run(float(fx), float(fy), tau)
        beta = ach[FORCE_SCALE]
        if beta >= 1.0:
            continue
        seen += 1
        f_tau = twin_balance(L, L.P @ [0.0, 0.0, tau])
        f_force = twin_balance(L, L.P @ [fx, fy, 0.0])
        assert (twin_balance(L, f_tau + beta * f_force) <= L.cap + 1e-12).all()
        assert not (twin_balance(L, f_tau + beta * (1 + 1e-9) * f_force) <= L.cap).all()
    assert seen > 100


MIXED = mixed_layout()
def test_mixed_layout_minus_x_force_is_feasible():
    """-0.45 N along body x fits the mixed layout: -x@+y and -x@-y at 0.225 N each."""
    f = np.zeros(MIXED.n)
    f[2] = f[3] = 0.225
    assert (f <= MIXED.cap).all()
    np.testing.assert_allclose(MIXED.B @ f, [-0.45, 0.0, 0.0], atol=1e-15)


def test_alloc3_mixed_layout_feasible_force_not_scaled():
    rig = Rig(MIXED)
    thrust, duty, ach = rig.run(-0.45, 0.0, 0.0)
    assert (thrust >= 0).all() and (thrust <= MIXED.cap).all()
    assert ach[FORCE_SCALE] == 1.0          # kernel: 0.879
    assert ach[SAT_FORCE] == 0.0            # kernel: 1
    np.testing.assert_allclose(MIXED.B @ thrust, [-0.45, 0.0, 0.0], atol=1e-12)


def test_alloc3_mixed_layout_saturated_some_nozzle_at_cap():
    rig = Rig(MIXED)
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(500):
        w = rng.standard_normal(3) * rng.choice([0.3, 1.0, 10.0]) * [1, 1, 0.05]
        thrust, _, ach = rig.run(*map(float, w))
        if ach[FORCE_SCALE] < 1.0 or ach[TORQUE_SCALE] < 1.0:
            gaps.append(float(np.min(MIXED.cap - thrust)))
    assert len(gaps) > 50
    assert max(gaps) <= 1e-12            # kernel: up to ~0.08 N below every cap


# ----------------------------------------------------------------------------------
# Counters and reset


def test_counters_and_reset():
    rig = Rig(LAYOUT)
    k = 7
    for i in range(k):
        rig.run(3.0 * (-1) ** i, 1.0, 0.5)      # force and torque both saturate
    assert rig.ach[SAT_FORCE] == k
    assert rig.ach[SAT_TORQUE] == k
    rig.alloc.reset()
    assert rig.ach.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0]
    assert rig.thrust.tolist() == [0.0] * 8
    assert rig.duty.tolist() == [0.0] * 8
    rig.run(0.0, 0.0, 1.0)                       # torque only
    assert rig.ach[SAT_TORQUE] == 1.0 and rig.ach[SAT_FORCE] == 0.0


def test_counters_only_torque():
    rig = Rig(LAYOUT)
    for i in range(1, 4):
        rig.run(0.0, 0.0, -0.5)
        assert rig.ach[SAT_TORQUE] == i
        assert rig.ach[SAT_FORCE] == 0.0


# ----------------------------------------------------------------------------------
# Fuel: only the nozzles that push the right way fire


def test_fuel_pure_x_force():
    thrust, duty, ach = Rig(LAYOUT).run(0.1, 0.0, 0.0)
    pushes_plus_x = LAYOUT.directions[:, 0] > 0.5
    assert pushes_plus_x.tolist() == [True, True] + [False] * 6
    np.testing.assert_allclose(thrust[pushes_plus_x], [0.05, 0.05], rtol=0, atol=1e-15)
    for i in np.flatnonzero(~pushes_plus_x):
        assert thrust[i] == 0.0
        assert duty[i] == 0.0
    np.testing.assert_allclose(duty[pushes_plus_x], [20.0, 20.0], atol=1e-12)


@pytest.mark.parametrize("axis,sign,expected", [
    (0, -1.0, [2, 3]), (1, 1.0, [4, 5]), (1, -1.0, [6, 7])])
def test_fuel_pure_axis_forces(axis, sign, expected):
    w = [0.0, 0.0, 0.0]
    w[axis] = sign * 0.1
    thrust, _, _ = Rig(LAYOUT).run(*w)
    assert sorted(np.flatnonzero(thrust).tolist()) == expected
    np.testing.assert_allclose(thrust[expected], [0.05, 0.05], atol=1e-15)


def test_fuel_pure_torque_uses_four_nozzles():
    thrust, _, _ = Rig(LAYOUT).run(0.0, 0.0, 0.01)
    # Positive torque: +x@-y, -x@+y, +y@+x, -y@-x.
    assert np.flatnonzero(thrust).tolist() == [1, 2, 4, 7]
    np.testing.assert_allclose(thrust[[1, 2, 4, 7]], 0.01 / 0.3, rtol=1e-13)


# ----------------------------------------------------------------------------------
# ALLOC-5: unreachable directions and layouts rejected


def test_unreachable_default_none():
    assert unreachable_direction(LAYOUT.B) is None


def _check_blocked(B):
    u = unreachable_direction(B)
    assert u is not None
    assert np.linalg.norm(u) == pytest.approx(1.0, abs=1e-12)
    assert (u @ B <= 1e-9).all(), u @ B
    return u


def test_unreachable_no_plus_x_nozzles():
    B = LAYOUT.B[:, 2:]                      # drop the two +x nozzles
    u = _check_blocked(B)
    # Nothing pushes +x any more: (1, 0, 0) is such a direction; the one found is
    # at least in the same half-space.
    assert u[0] > 0


def test_unreachable_all_through_centre():
    # Four nozzles, all lines of action through the centre of mass: no torque.
    d = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], float)
    pos = d * 0.15
    B = np.vstack([d.T, pos[:, 0] * d[:, 1] - pos[:, 1] * d[:, 0]])
    u = _check_blocked(B)
    np.testing.assert_allclose(np.abs(u), [0, 0, 1], atol=1e-12)
    with pytest.raises(LayoutError, match=r"cannot push along \(fx, fy, tau\) = \(0, 0, -?1\)"):
        ThrusterLayout.from_arrays(("a", "b", "c", "d"), pos, d, np.ones(4), np.ones(4))


def test_unreachable_too_few_nozzles():
    _check_blocked(LAYOUT.B[:, :2])
    _check_blocked(np.array([[1.0, 0, -1], [0, 1, 0], [0, 0, 0.1]]))


def test_layout_rejected_when_one_side_missing():
    keep = [0, 1, 4, 5, 6, 7]                # no -x nozzle
    L = LAYOUT
    with pytest.raises(LayoutError, match="every direction"):
        ThrusterLayout.from_arrays(tuple(L.names[i] for i in keep), L.positions[keep],
                                   L.directions[keep], L.max_thrust[keep], L.cap[keep])


def _positively_spans(B):
    """Brute force: every +-e_k is a non-negative combination of the columns."""
    for k in range(3):
        for s in (1.0, -1.0):
            e = np.zeros(3)
            e[k] = s
            _, res = nnls(B, e)
            if res > 1e-8:
                return False
    return True


def test_unreachable_random_layouts_agree_with_cone_membership():
    rng = np.random.default_rng(5)
    counts = {True: 0, False: 0}
    for _ in range(300):
        n = int(rng.integers(3, 8))
        B = rng.standard_normal((3, n))
        spans = _positively_spans(B)
        counts[spans] += 1
        u = unreachable_direction(B)
        if spans:
            assert u is None
        else:
            assert u is not None
            assert (u @ B <= 1e-9).all()
            assert np.linalg.norm(u) == pytest.approx(1.0, abs=1e-9)
    assert counts[True] > 20 and counts[False] > 20


# ----------------------------------------------------------------------------------
# nnls against brute force


def _brute_nnls(a, b):
    """Exact NNLS by enumerating supports: the optimum is the least-squares solution on
    some support with every coefficient positive."""
    m, n = a.shape
    best = float(np.linalg.norm(b))       # x = 0
    for k in range(1, n + 1):
        for s in itertools.combinations(range(n), k):
            z = np.linalg.lstsq(a[:, s], b, rcond=None)[0]
            if (z >= 0).all():
                best = min(best, float(np.linalg.norm(a[:, s] @ z - b)))
    return best


def test_nnls_brute_force():
    rng = np.random.default_rng(1974)
    for _ in range(300):
        m = int(rng.integers(1, 5))
        n = int(rng.integers(1, 6))
        a = rng.standard_normal((m, n))
        b = rng.standard_normal(m) * rng.choice([0.1, 1.0, 10.0])
        x, res = nnls(a, b)
        assert x.shape == (n,)
        assert (x >= 0).all()
        assert res == pytest.approx(float(np.linalg.norm(a @ x - b)), rel=1e-12, abs=1e-14)
        best = _brute_nnls(a, b)
        assert res <= best + 1e-9 * (1 + np.linalg.norm(b))
        # No feasible point tried does better.
        for _ in range(20):
            y = np.abs(rng.standard_normal(n)) * rng.choice([0.01, 1.0, 10.0])
            assert res <= np.linalg.norm(a @ y - b) + 1e-12
        # KKT: the gradient does not point into the feasible set.
        g = a.T @ (b - a @ x)
        assert (g <= 1e-9 * (1 + np.abs(a).sum() * np.linalg.norm(b))).all()


def test_nnls_known_solutions():
    a = np.eye(3)
    x, res = nnls(a, np.array([1.0, -2.0, 3.0]))
    np.testing.assert_allclose(x, [1.0, 0.0, 3.0], atol=1e-15)
    assert res == pytest.approx(2.0)
    x, res = nnls(a, np.zeros(3))
    assert x.tolist() == [0.0, 0.0, 0.0] and res == 0.0


# ----------------------------------------------------------------------------------
# Constructor checks


@pytest.mark.parametrize("which,size,expected", [
    ("wrench_in", 2, 3), ("achieved_out", 6, 7), ("achieved_out", 8, 7),
    ("thrust_out", 7, 8), ("duty_out", 9, 8)])
def test_constructor_rejects_wrong_sizes(which, size, expected):
    args = {"wrench_in": buf(3), "achieved_out": buf(7), "thrust_out": buf(8),
            "duty_out": buf(8)}
    args[which] = buf(size)
    msg = f"ThrusterAllocator: {which}: expected {expected} values, got {size}"
    with pytest.raises(ValueError, match=f"^{re.escape(msg)}$"):
        ThrusterAllocator(LAYOUT, **args)


def test_constructor_sizes_follow_layout():
    rig = Rig(HEX)                       # six nozzles
    assert len(rig.thrust) == 6
    with pytest.raises(ValueError, match=re.escape(
            "ThrusterAllocator: duty_out: expected 6 values, got 8")):
        ThrusterAllocator(HEX, buf(3), buf(7), buf(6), buf(8))


def test_kernel_writes_into_caller_buffers():
    """The outputs land in the caller's bytes (slices of one record-like buffer)."""
    rec = array.array("d", bytes(8 * (3 + 7 + 8 + 8)))
    mv = memoryview(rec)
    alloc = ThrusterAllocator(LAYOUT, mv[0:3], mv[3:10], mv[10:18], mv[18:26])
    rec[0], rec[1], rec[2] = 0.1, 0.0, 0.0
    alloc.update(0.0)
    assert rec[3:6].tolist() == [0.1, 0.0, 0.0]
    assert rec[10:12].tolist() == pytest.approx([0.05, 0.05], abs=1e-15)
    assert rec[18:20].tolist() == pytest.approx([20.0, 20.0], abs=1e-12)


# ----------------------------------------------------------------------------------
# Huge and non-finite wrenches


@pytest.mark.parametrize("w", [
    (1e30, 0.0, 0.0), (-1e30, 1e30, 0.0), (0.0, 0.0, 1e30), (1e30, 1e30, 1e30),
    (1e30, -1e30, -1e30), (-1e30, -1e30, 1e30), (1e30, 0.0, 0.01),
])
def test_huge_wrench_clamped_to_the_nozzles_capacity(w):
    """1e30 N (a diverged gain): every thrust in [0, cap], the most loaded nozzle at
    its cap (0.25 N, 100 %), and what is reported is what the nozzles give."""
    rig = Rig(LAYOUT)
    thrust, duty, ach = rig.run(*w)
    assert all(0.0 <= f <= 0.25 for f in thrust), thrust
    assert all(0.0 <= d <= 100.0 for d in duty), duty
    assert thrust.max() == pytest.approx(0.25, rel=0, abs=1e-15)
    np.testing.assert_allclose(LAYOUT.B @ thrust, ach[:3], rtol=0, atol=1e-15)
    assert np.isfinite(ach).all()


def test_huge_wrench_thrust_rounding_past_the_cap_is_clamped():
    """On the hexagon, 3e8 N along x with a small torque sums to one nozzle at
    0.24000000000000002 N before the final clamp: it is written as the cap exactly,
    0.24 N (80 % of 0.3 N), never above."""
    rig = Rig(HEX)
    thrust, duty, ach = rig.run(3e8, 0.0, 0.003)
    assert max(rig.alloc._f) > 0.24                     # what the clamp is for
    assert thrust.max() == 0.24 and (thrust <= 0.24).all() and (thrust >= 0.0).all()
    assert duty.max() == 80.0 and (duty <= 80.0).all()
    assert ach[ACH_TAU] == 0.003 and ach[TORQUE_SCALE] == 1.0


@pytest.mark.parametrize("w", [
    (math.nan, 0.0, 0.0), (0.0, math.nan, 0.0), (0.0, 0.0, math.nan),
    (math.nan, math.nan, math.nan), (math.inf, 0.0, 0.0), (0.0, -math.inf, 0.0),
    (0.0, 0.0, math.inf), (math.nan, 0.1, 0.01), (0.1, 0.0, -math.inf),
])
def test_non_finite_wrench_allocates_nothing(w):
    """A NaN or infinite component: every thrust and duty 0, the achieved wrench 0 with
    both scales 1 (nothing asked, nothing scaled), the saturation counts unchanged;
    the outputs of the tick before (a saturated one) are overwritten."""
    rig = Rig(LAYOUT)
    thrust, duty, ach = rig.run(1e6, -3e5, 0.01)
    assert thrust.max() == pytest.approx(0.25, abs=1e-12) and ach[SAT_FORCE] == 1.0
    thrust, duty, ach = rig.run(*w)
    assert thrust.tolist() == [0.0] * 8
    assert duty.tolist() == [0.0] * 8
    assert ach.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    # and the next finite wrench is allocated as usual
    thrust, duty, ach = rig.run(0.1, 0.0, 0.0)
    np.testing.assert_allclose(thrust, [0.05, 0.05] + [0.0] * 6, rtol=0, atol=1e-15)


@pytest.mark.parametrize("w", [
    (1.7e308, 0.0, 1.7e308), (1.7e308, -1.7e308, -1.7e308), (-1.7e308, 1.7e308, 1.7e308),
])
def test_overflowing_wrench_gives_no_nan_or_negative_thrust(w):
    """Near the largest float the split would overflow (inf - inf: NaN thrusts, and a
    NaN scale that passes every check, so the achieved wrench claimed 1.7e308 N). The
    force is first scaled, direction kept, and the torque clamped, to WRENCH_BOUND:
    nothing inside is NaN, the
    thrusts are within [0, cap] and are exactly those of the bounded wrench, and the
    achieved wrench reported is what they push."""
    from flightsw.tick.allocation import WRENCH_BOUND

    rig = Rig(LAYOUT)
    thrust, duty, ach = rig.run(*w)
    assert all(f >= 0.0 for f in rig.alloc._f), rig.alloc._f
    assert all(0.0 <= f <= 0.25 for f in thrust), thrust
    assert all(0.0 <= d <= 100.0 for d in duty), duty
    assert all(math.isfinite(v) for v in ach), ach
    s = WRENCH_BOUND / 1.7e308
    ref = Rig(LAYOUT)
    thrust2, duty2, ach2 = ref.run(w[0] * s, w[1] * s, math.copysign(WRENCH_BOUND, w[2]))
    assert thrust.tolist() == thrust2.tolist() and ach.tolist() == ach2.tolist()
    assert abs(ach[ACH_FX]) < 10.0 and abs(ach[ACH_TAU]) < 10.0   # not 1.7e308 N
