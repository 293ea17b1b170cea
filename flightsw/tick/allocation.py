"""Thruster allocation: a body-frame force and torque to a thrust per nozzle.

Geometry (:class:`ThrusterLayout`, made once from the configuration): nozzle ``i``
sits at ``p_i`` (m, body frame) and pushes the body along the unit vector ``d_i``
with at most ``cap_i`` newtons (its maximum thrust times ``duty_max_percent``). Unit
thrust of nozzle ``i`` gives the wrench ``b_i = (d_ix, d_iy, p_ix d_iy - p_iy d_ix)``;
``B`` (shape (3, n)) collects them, so a thrust vector ``f`` (shape (n,), N) produces
``w = B f`` = (fx, fy, tau) in (N, N, N m).

Allocation (:class:`ThrusterAllocator`, the per-tick kernel):

1. ``f = P w`` with ``P = W^2 B^T (B W^2 B^T)^-1``, ``W = diag(cap)``: the
   least-squares split in units of each nozzle's capacity, exact for any ``w``.
2. Make it non-negative without changing the wrench ("balance"): for every pair of
   opposed nozzles (``b_j = -b_i``: same line of action, opposite push) subtract
   ``min(f_i, f_j)`` from both, so that only one of the two fires; any nozzle without
   a partner is lifted along a strictly positive null vector ``n`` of ``B``
   (``B n = 0``, ``n > 0``, which exists exactly when the layout can push in every
   direction). For the default layout every nozzle has a partner.
3. Saturation keeps the torque first: attitude is what keeps the nozzles pointing
   where the position loop expects, and the torque needs a small part of the
   capacity. The torque alone is allocated and, if it does not fit, scaled down;
   then the force is added with the largest factor ``beta`` in [0, 1] that keeps
   every nozzle within its capacity after balancing. The direction of the force is kept; only its
   magnitude shrinks. Each scaling is counted.
4. Opposed pairs are balanced once more (removing thrust that cancels), thrusts are
   clamped to [0, cap], and duties are ``100 f_i / max_thrust_i`` percent.

When nothing saturates, the thrusts reproduce the commanded wrench exactly (to
rounding). A thrust is never negative and a duty never outside [0, duty_max_percent].

Requirements (tests/flightsw/tick/test_allocation.py): ALLOC-1 exact when unsaturated; ALLOC-2
never a negative thrust or a duty outside [0, 100] %; ALLOC-3 saturated commands keep
their direction, torque first; ALLOC-4 agrees with a plain numpy twin; ALLOC-5 a
layout that cannot push in every direction is rejected.

:meth:`ThrusterAllocator.update` is on the hot path: see :mod:`flightsw.tick`, the
hot-path rules (:class:`ThrusterLayout` is made once, at configuration time, and may
use numpy freely).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from flightsw.tick.kernels import fill
from flightsw.tick.record import GROUPS, offsets

__all__ = ["LayoutError", "ThrusterLayout", "ThrusterAllocator", "nnls"]


class LayoutError(ValueError):
    """The nozzle layout cannot push the body in every direction."""


def nnls(a: np.ndarray, b: np.ndarray, max_iter: int | None = None) -> tuple[np.ndarray, float]:
    """Non-negative least squares (Lawson and Hanson 1974): ``min |a x - b|, x >= 0``.

    ``a`` has shape (m, n), ``b`` shape (m,). Returns ``(x, residual norm)``. Used at
    configuration time only.
    """
    m, n = a.shape
    x = np.zeros(n)
    passive = np.zeros(n, dtype=bool)
    w = a.T @ (b - a @ x)
    tol = 10 * np.finfo(float).eps * np.linalg.norm(a, 1) * max(m, n)
    max_iter = max_iter or 3 * n
    for _ in range(max_iter):
        if passive.all() or not (w[~passive] > tol).any():
            break
        j = int(np.argmax(np.where(passive, -np.inf, w)))
        passive[j] = True
        while True:
            z = np.zeros(n)
            z[passive] = np.linalg.lstsq(a[:, passive], b, rcond=None)[0]
            if (z[passive] > 0).all():
                x = z
                break
            mask = passive & (z <= 0)
            alpha = np.min(x[mask] / (x[mask] - z[mask]))
            x = x + alpha * (z - x)
            passive &= x > tol
            x[~passive] = 0.0
        w = a.T @ (b - a @ x)
    return x, float(np.linalg.norm(a @ x - b))


@dataclass(frozen=True)
class ThrusterLayout:
    """Nozzle geometry and the matrices allocation needs.

    Attributes (n = number of nozzles):
        names: nozzle names, shape (n,)
        positions: (n, 2) m, body frame
        directions: (n, 2) unit vectors, body frame
        max_thrust: (n,) N, full-duty thrust
        cap: (n,) N, the most allocation plans with (max_thrust * duty_max / 100)
        B: (3, n), unit-thrust wrenches (N, N, N m per N)
        P: (n, 3), the capacity-weighted right inverse of B (B P = I),
            W^2 B^T (B W^2 B^T)^-1 with W = diag(cap)
        pairs: ((i, j), ...) opposed nozzles, b_j = -b_i
        unpaired: indices without a partner
        null: (n,) strictly positive null vector of B, min 1 (zeros if not needed)
    """

    names: tuple[str, ...]
    positions: np.ndarray
    directions: np.ndarray
    max_thrust: np.ndarray
    cap: np.ndarray
    B: np.ndarray
    P: np.ndarray
    pairs: tuple[tuple[int, int], ...]
    unpaired: tuple[int, ...]
    null: np.ndarray

    @classmethod
    def from_config(cls, thrusters) -> "ThrusterLayout":
        """Build from a :class:`flightsw.config.ThrustersConfig`."""
        noz = thrusters.nozzle
        pos = np.array([n.position_m for n in noz], dtype=float)
        d = np.array([n.direction for n in noz], dtype=float)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        fmax = np.array([n.max_thrust_n for n in noz], dtype=float)
        cap = fmax * (thrusters.duty_max_percent / 100.0)
        return cls.from_arrays(tuple(n.name for n in noz), pos, d, fmax, cap)

    @classmethod
    def from_arrays(cls, names, positions, directions, max_thrust, cap) -> "ThrusterLayout":
        positions = np.asarray(positions, dtype=float)
        directions = np.asarray(directions, dtype=float)
        n = len(names)
        B = np.empty((3, n))
        B[0] = directions[:, 0]
        B[1] = directions[:, 1]
        B[2] = positions[:, 0] * directions[:, 1] - positions[:, 1] * directions[:, 0]
        blocked = unreachable_direction(B)
        if blocked is not None:
            u = np.round(blocked / np.abs(blocked).max(), 3) + 0.0
            raise LayoutError(
                "expected a layout that can push the body in every direction (force "
                f"and torque), got one that cannot push along (fx, fy, tau) = "
                f"({u[0]:g}, {u[1]:g}, {u[2]:g})")
        # P is unchanged by scaling all capacities together: normalise, so that neither
        # tiny nor huge thrusts overflow W^2.
        cap = np.asarray(cap, dtype=float)
        W = np.diag(cap / cap.max())
        try:
            P = W @ W @ B.T @ np.linalg.inv(B @ W @ W @ B.T)
        except np.linalg.LinAlgError:
            P = np.full((n, 3), np.nan)
        if not np.all(np.isfinite(P)):
            raise LayoutError("expected nozzle capacities that give a well-conditioned "
                              "allocation, got a singular one (capacities too unequal)")
        pairs, used = [], set()
        scale = np.abs(B).max()
        for i, j in itertools.combinations(range(n), 2):
            if i in used or j in used:
                continue
            if np.abs(B[:, i] + B[:, j]).max() <= 1e-9 * scale:
                pairs.append((i, j))
                used.update((i, j))
        unpaired = tuple(i for i in range(n) if i not in used)
        null = np.zeros(n)
        if unpaired:
            y, res = nnls(B, -B @ np.ones(n))
            null = 1.0 + y
            if res > 1e-9 * max(1.0, np.linalg.norm(B @ np.ones(n))):
                raise LayoutError("expected a layout that can push the body in every "
                                  "direction, got one without a balanced firing set")
        return cls(tuple(names), positions, directions, np.asarray(max_thrust, float),
                   np.asarray(cap, float), B, P, tuple(pairs), unpaired, null)

    @property
    def n(self) -> int:
        return len(self.names)


def unreachable_direction(B: np.ndarray) -> np.ndarray | None:
    """A wrench direction ``u`` (shape (3,)) no nozzle pushes along, or None.

    The columns of ``B`` positively span R^3 exactly when no ``u != 0`` has
    ``u . b_i <= 0`` for every ``i``. If ``B`` has rank 3, the set of such ``u`` is a
    pointed cone whose extreme rays are orthogonal to two independent columns, so it
    suffices to test ``+-(b_i x b_j)`` for every pair.
    """
    n = B.shape[1]
    scale = max(np.abs(B).max(), 1e-300)
    tol = 1e-9 * scale
    if n < 3 or np.linalg.matrix_rank(B, tol=1e-9 * scale) < 3:
        # Something orthogonal to every column: the least singular direction.
        u = np.linalg.svd(B)[0][:, -1]
        return u
    for i, j in itertools.combinations(range(n), 2):
        c = np.cross(B[:, i], B[:, j])
        norm = np.linalg.norm(c)
        if norm <= tol * scale:
            continue
        c = c / norm
        for u in (c, -c):
            if (u @ B <= tol).all():
                return u
    return None


# The largest force component (N) and torque (N m) the allocation takes as given: a million times
# any nozzle's capacity, small enough that no product or difference inside overflows.
WRENCH_BOUND = 1e9
_WRENCH_LOW = -WRENCH_BOUND

# Offsets in the slices allocation gets, bound from the record (a field missing from its
# group fails at import): ``wrench_in`` is the "body" group, ``achieved_out`` the "alloc"
# group. (Thrusts and duties are per nozzle, indexed by the nozzle.)
BODY_FX, BODY_FY, BODY_TAU = offsets("body", "body_fx", "body_fy", "body_tau")
(ALLOC_ACH_FX, ALLOC_ACH_FY, ALLOC_ACH_TAU, ALLOC_FORCE_SCALE, ALLOC_TORQUE_SCALE,
 ALLOC_SAT_FORCE, ALLOC_SAT_TORQUE) = offsets(
    "alloc", "ach_fx", "ach_fy", "ach_tau", "alloc_force_scale", "alloc_torque_scale",
    "sat_force", "sat_torque")
_N_BODY = len(GROUPS["body"])
_N_ALLOC = len(GROUPS["alloc"])


class ThrusterAllocator:
    """The per-tick allocation kernel, allocation-free (Python floats in lists).

    Reads the body-frame wrench from ``wrench_in`` (fx N, fy N, tau N m: the record's
    "body" group), writes

    - ``achieved_out``: (fx, fy, tau) the nozzles produce, then the force and torque
      scale factors, then the cumulative force- and torque-saturation counts
      (the record's "alloc" group);
    - ``thrust_out``: n thrusts, N;
    - ``duty_out``: n duty cycles, %.

    All three are caller-owned buffers (memoryview slices of the tick record).
    """

    def __init__(self, layout: ThrusterLayout, wrench_in, achieved_out, thrust_out, duty_out):
        n = layout.n
        for name, buf, size in (("wrench_in", wrench_in, _N_BODY),
                                ("achieved_out", achieved_out, _N_ALLOC),
                                ("thrust_out", thrust_out, n), ("duty_out", duty_out, n)):
            if len(buf) != size:
                raise ValueError(f"ThrusterAllocator: {name}: expected {size} values, "
                                 f"got {len(buf)}")
        self.layout = layout
        self._n = n
        self._win = wrench_in
        self._ach = achieved_out
        self._thrust = thrust_out
        self._duty = duty_out
        self._p_fx = [float(v) for v in layout.P[:, 0]]
        self._p_fy = [float(v) for v in layout.P[:, 1]]
        self._p_tau = [float(v) for v in layout.P[:, 2]]
        self._cap = [float(v) for v in layout.cap]
        self._inv_cap = [1.0 / float(v) for v in layout.cap]
        self._duty_per_n = [100.0 / float(v) for v in layout.max_thrust]
        self._duty_max = [100.0 * float(c) / float(m) for c, m in zip(layout.cap, layout.max_thrust)]
        self._pa = [i for i, _ in layout.pairs]
        self._pb = [j for _, j in layout.pairs]
        self._npairs = len(layout.pairs)
        self._unpaired = list(layout.unpaired)
        self._nun = len(layout.unpaired)
        self._null = [float(v) for v in layout.null]
        self._ft = [0.0] * n  # torque part
        self._ff = [0.0] * n  # force part
        self._f = [0.0] * n
        self._isfinite = math.isfinite

    def reset(self) -> None:
        """Zero outputs and counters (a new run)."""
        ach = self._ach
        fill(ach, _N_ALLOC, 0.0)
        ach[ALLOC_FORCE_SCALE] = 1.0
        ach[ALLOC_TORQUE_SCALE] = 1.0
        fill(self._thrust, self._n, 0.0)
        fill(self._duty, self._n, 0.0)

    def update(self, t: float) -> None:
        """One tick: allocate the wrench in ``wrench_in``. A non-finite wrench
        allocates nothing (every thrust 0; the safety monitor ends the run on it)."""
        w = self._win
        fx = w[BODY_FX]
        fy = w[BODY_FY]
        tau = w[BODY_TAU]
        isfinite = self._isfinite
        if not (isfinite(fx) and isfinite(fy) and isfinite(tau)):
            fx = 0.0
            fy = 0.0
            tau = 0.0
        # A finite wrench near the largest float overflows inside the allocation (inf -
        # inf is NaN, and a NaN scale passes every check). The force is scaled, its
        # direction kept, and the torque clamped, each to WRENCH_BOUND, first: torque
        # and force are allocated one after the other (torque first), so bounding them
        # apart keeps that priority. A wrench that large saturates the nozzles anyway;
        # the scales in ``ach`` are then relative to the bounded wrench.
        if fx > WRENCH_BOUND or fx < _WRENCH_LOW or fy > WRENCH_BOUND or fy < _WRENCH_LOW:
            m = fx if fx > 0.0 else -fx        # (only here: no float made otherwise)
            a = fy if fy > 0.0 else -fy
            if a > m:
                m = a
            m = WRENCH_BOUND / m
            fx = fx * m
            fy = fy * m
        if tau > WRENCH_BOUND:
            tau = WRENCH_BOUND
        elif tau < _WRENCH_LOW:
            tau = _WRENCH_LOW
        self.allocate(fx, fy, tau)

    def _balance(self, f: list) -> None:
        """Make ``f`` non-negative along null directions of B (wrench unchanged)."""
        pa, pb = self._pa, self._pb
        k = 0
        while k < self._npairs:
            i = pa[k]
            j = pb[k]
            fi = f[i]
            fj = f[j]
            if fi < fj:
                f[i] = 0.0
                f[j] = fj - fi
            else:
                f[i] = fi - fj
                f[j] = 0.0
            k += 1
        if self._nun:
            # Lift the unpaired nozzles along n > 0 until the most negative is zero.
            un, null = self._unpaired, self._null
            lam = 0.0
            k = 0
            while k < self._nun:
                i = un[k]
                need = -f[i] / null[i]
                if need > lam:
                    lam = need
                k += 1
            if lam > 0.0:
                i = 0
                while i < self._n:
                    f[i] = f[i] + lam * null[i]
                    i += 1

    def allocate(self, fx: float, fy: float, tau: float) -> None:
        """Allocate (fx N, fy N, tau N m), body frame, into the output buffers."""
        n = self._n
        ft, ff, f = self._ft, self._ff, self._f
        cap, inv_cap = self._cap, self._inv_cap
        p_fx, p_fy, p_tau = self._p_fx, self._p_fy, self._p_tau
        ach = self._ach

        # 1. Torque alone; scale it down if even that does not fit. (The vector loops of
        # a tick stay inline: through helpers of flightsw.tick.kernels their calls cost
        # about 0.3 us a tick, measured.)
        i = 0
        while i < n:
            ft[i] = p_tau[i] * tau
            i += 1
        self._balance(ft)
        worst = 0.0
        i = 0
        while i < n:
            r = ft[i] * inv_cap[i]
            if r > worst:
                worst = r
            i += 1
        tscale = 1.0
        if worst > 1.0:
            tscale = 1.0 / worst
            tau = tau * tscale
            i = 0
            while i < n:
                ft[i] = ft[i] * tscale
                i += 1
            ach[ALLOC_SAT_TORQUE] = ach[ALLOC_SAT_TORQUE] + 1.0

        # 2. Force alone, added with the largest beta in [0, 1] for which the final,
        # balanced thrusts fit. Both parts are non-negative, so the sum needs no
        # lift; a pair ends up firing only the side of its signed value
        # s = (ft_i - ft_j) + beta (ff_i - ff_j), and an unpaired nozzle gives
        # ft_u + beta ff_u. Every constraint is linear in beta.
        i = 0
        while i < n:
            ff[i] = p_fx[i] * fx + p_fy[i] * fy
            i += 1
        self._balance(ff)
        beta = 1.0
        pa, pb = self._pa, self._pb
        k = 0
        while k < self._npairs:
            i = pa[k]
            j = pb[k]
            a = ft[i] - ft[j]
            b = ff[i] - ff[j]
            if b > 0.0:
                room = cap[i] - a
                if room < beta * b:
                    beta = room / b if room > 0.0 else 0.0
            elif b < 0.0:
                room = cap[j] + a
                if room < -beta * b:
                    beta = room / -b if room > 0.0 else 0.0
            k += 1
        un = self._unpaired
        k = 0
        while k < self._nun:
            i = un[k]
            fi = ff[i]
            if fi > 0.0:
                room = cap[i] - ft[i]
                if room < beta * fi:
                    beta = room / fi if room > 0.0 else 0.0
            k += 1
        if beta < 1.0:
            ach[ALLOC_SAT_FORCE] = ach[ALLOC_SAT_FORCE] + 1.0

        # 3. Sum, drop thrust that cancels, clamp rounding, write out.
        i = 0
        while i < n:
            f[i] = ft[i] + beta * ff[i]
            i += 1
        self._balance(f)
        # (one name a line: a tuple of four or more on the right is built, per tick)
        thrust = self._thrust
        duty = self._duty
        per_n = self._duty_per_n
        dmax = self._duty_max
        i = 0
        while i < n:
            fi = f[i]
            if fi > 0.0:                # written so that NaN (an overflow) gives 0
                if fi > cap[i]:
                    fi = cap[i]
            else:
                fi = 0.0
            thrust[i] = fi
            d = fi * per_n[i]
            duty[i] = d if d < dmax[i] else dmax[i]
            i += 1
        ach[ALLOC_ACH_FX] = beta * fx
        ach[ALLOC_ACH_FY] = beta * fy
        ach[ALLOC_ACH_TAU] = tau
        ach[ALLOC_FORCE_SCALE] = beta
        ach[ALLOC_TORQUE_SCALE] = tscale
