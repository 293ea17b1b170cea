"""The simulated plant: a 3-DOF rigid body floating on the table.

State (table frame): position (x, y) m, attitude theta rad, velocity (vx, vy) m/s,
rate omega rad/s. Forces:

- the nozzles, each pushing the body along its direction with the thrust the valve
  model gives, rotated from body to table frame with the true attitude;
- the table slope, a constant acceleration (m/s^2);
- a perturbation force (N) in a fixed table-frame direction, eq. (4.3):
  ``P(t) = bias + amplitude sin(2 pi t / period + phase)``;
- an external force that depends on the state: chapter 5's fan
  (:class:`hil.model.fan.Fan`, ``force(t, h, x, y, theta)`` -> (fx, fy) N, asked
  every sub-step).

Integration is explicit Euler at the tick (0.002 s), as in the thesis' simulations,
optionally split into ``substeps`` equal sub-steps; the valve model is asked for the
mean thrust over every sub-step, so a PWM model can switch inside a tick.

With the air bearing off (``floating = False``) the platform rests on the granite:
friction holds it, so it does not move.

Mass and inertia are the scenario's (nominal or off-nominal); nothing here is told to
the flight code.

Requirements (tests/hil/test_plant.py): PLANT-1 a constant force gives the Euler
solution of a double integrator; PLANT-2 nozzle forces are rotated by the true
attitude; PLANT-3 the perturbation follows eq. (4.3) at its direction.
"""

from __future__ import annotations

import array
import math

import numpy as np

__all__ = ["Plant", "Perturbation"]


class Perturbation:
    """``P(t) = bias + amplitude sin(2 pi (t - start) / period + phase)`` N for
    ``t >= start``, along ``direction_deg`` (counter-clockwise from table +x)."""

    def __init__(self, amplitude_n: float, bias_n: float, period_s: float,
                 direction_deg: float, phase_deg: float = 0.0, start_s: float = 0.0):
        self.amplitude = amplitude_n
        self.bias = bias_n
        self.w = 2.0 * math.pi / period_s
        self.phase = math.radians(phase_deg)
        self.ux = math.cos(math.radians(direction_deg))
        self.uy = math.sin(math.radians(direction_deg))
        self.start = start_s

    def magnitude(self, t: float) -> float:
        if t < self.start:
            return 0.0
        return self.bias + self.amplitude * math.sin(self.w * (t - self.start) + self.phase)


class Plant:
    """The rigid body. ``state`` is an ``array('d')`` (x, y, theta, vx, vy, omega) and
    ``state_np`` a numpy view of it, shape (6,).

    Args:
        mass_kg, inertia_kgm2: the true mass and inertia
        slope_mps2: (ax, ay) table-slope acceleration
        directions: (n, 2) nozzle push directions, body frame
        positions: (n, 2) nozzle positions, body frame, m
        valves: the valve model (``thrust(t, h, out)`` fills the n mean thrusts over
            [t, t + h] in N)
        perturbation: a :class:`Perturbation` or None
        substeps: Euler sub-steps per tick
        external: a state-dependent force (chapter 5's fan) or None
    """

    def __init__(self, mass_kg: float, inertia_kgm2: float, slope_mps2, directions,
                 positions, valves, perturbation: Perturbation | None = None,
                 substeps: int = 1, external=None):
        if substeps < 1:
            raise ValueError(f"Plant: substeps: expected an integer >= 1, got {substeps!r}")
        d = np.asarray(directions, dtype=float)
        p = np.asarray(positions, dtype=float)
        self.n = len(d)
        self._bx = [float(v) for v in d[:, 0]]
        self._by = [float(v) for v in d[:, 1]]
        self._bt = [float(v) for v in p[:, 0] * d[:, 1] - p[:, 1] * d[:, 0]]
        self.mass = mass_kg
        self.inertia = inertia_kgm2
        self._inv_m = 1.0 / mass_kg
        self._inv_j = 1.0 / inertia_kgm2
        self._ax, self._ay = (float(v) for v in slope_mps2)
        self.valves = valves
        self.perturbation = perturbation
        self.external = external
        self.substeps = substeps
        self._thrust = [0.0] * self.n
        self.state = array.array("d", bytes(48))
        self.state_np = np.frombuffer(self.state, dtype=np.float64)
        # Table-frame force of the last sub-step (nozzles + perturbation), N, N m.
        self.force = array.array("d", bytes(24))
        self.floating = True

    def set_state(self, x: float, y: float, theta: float, vx: float = 0.0, vy: float = 0.0,
                  omega: float = 0.0) -> None:
        s = self.state
        s[0] = x
        s[1] = y
        s[2] = theta
        s[3] = vx
        s[4] = vy
        s[5] = omega

    def step(self, t: float, dt: float) -> None:
        """Advance from ``t`` to ``t + dt`` (s)."""
        s = self.state
        if not self.floating:          # landed: friction holds it where it is
            s[3] = s[4] = s[5] = 0.0
            self.force[0] = self.force[1] = self.force[2] = 0.0
            return
        x, y, th, vx, vy, w = s[0], s[1], s[2], s[3], s[4], s[5]
        n = self.n
        bx, by, bt = self._bx, self._by, self._bt
        f = self._thrust
        thrust = self.valves.thrust
        pert = self.perturbation
        ext = self.external
        inv_m = self._inv_m
        inv_j = self._inv_j
        h = dt / self.substeps
        k = 0
        while k < self.substeps:
            ts = t + k * h
            thrust(ts, h, f)
            fbx = 0.0
            fby = 0.0
            tau = 0.0
            i = 0
            while i < n:
                fi = f[i]
                fbx += bx[i] * fi
                fby += by[i] * fi
                tau += bt[i] * fi
                i += 1
            c = math.cos(th)
            sn = math.sin(th)
            fx = c * fbx - sn * fby
            fy = sn * fbx + c * fby
            if pert is not None:
                p = pert.magnitude(ts)
                fx += p * pert.ux
                fy += p * pert.uy
            if ext is not None:
                efx, efy = ext.force(ts, h, x, y, th)
                fx += efx
                fy += efy
            ax = fx * inv_m + self._ax
            ay = fy * inv_m + self._ay
            # Explicit Euler: positions move with the velocities at the step's start.
            x += h * vx
            y += h * vy
            th += h * w
            vx += h * ax
            vy += h * ay
            w += h * tau * inv_j
            k += 1
        s[0] = x
        s[1] = y
        s[2] = th
        s[3] = vx
        s[4] = vy
        s[5] = w
        self.force[0] = fx
        self.force[1] = fy
        self.force[2] = tau
