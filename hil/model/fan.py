"""Chapter 5's perturbation: a fan blowing on the chaser (thesis section 5.4).

A Honeywell HV180 fan stands at ``position_m`` in the table frame (the thesis':
(5.436 m, -0.343 m), off the table), always aimed at the chaser's centre by an
operator, so its force pushes the chaser away from the fan: with the chaser on the
thesis' circle, negative x and positive y components. Per tick, on the true state:

    F = level(setting) x (d_ref / d)^falloff x width(alpha) x gust(t) x trial_level

along the unit vector from the fan to the chaser, turned by the operator's aim error,
where

- **the schedule** (the operator, section 5.4): off until ``on_s`` (point B, the chaser
  reaching the circle, about 15 s), then LOW; MEDIUM from the bearing
  ``medium_from_deg`` of the chaser about the circle's centre (point C), LOW again from
  ``low_from_deg`` (point D): MEDIUM on the arc from C counter-clockwise to D
  (across the start bearing if D's number is below C's);
- **the distance**: an air jet's pressure falls off as 1/d^2 far from the fan
  (``falloff``; ``d_ref`` where ``level`` is the force); the operator raises the
  setting where the chaser is far ("the fan speed is varied inversely with the
  chaser's distance"), which MEDIUM on the far arc does;
- **the width**: the cube's width across the flow, ``|cos alpha| + |sin alpha|`` of its
  side, alpha the flow's direction in the body frame: 1 face-on (30 cm), sqrt 2
  corner-on (42 cm, the thesis' +40 %). The force is taken through the centre (no
  torque: a symmetric body in a uniform flow);
- **the gusts**: an Ornstein-Uhlenbeck process g of standard deviation ``gust_sd`` and
  correlation time ``gust_tau_s``, exactly discretised per tick, as the factor
  ``max(gust_floor, 1 + g)``: it fluctuates and never returns to zero while on;
- **the trial**: the operator's level (``level_sd``, relative, one draw per trial), the
  moment B (``on_sd_s``), the points C and D (``bearing_sd_deg``) and the aim
  (``aim_sd_deg``) vary from trial to trial. Every draw comes from one generator seeded
  by ``seed``: a trial is reproduced by its seed.

What the thesis leaves open, and what is chosen here (scenario keys, all
configurable): where C and D are (figure 5.5 shows them, the text does not): C at
90 deg and D at 225 deg, the far arc, where the chaser is more than 4.3 m from the
fan; the fan's force (the text says only "similar in magnitude" to chapter 4's): the
levels are calibrated so that, along the ideal trajectory from B to the end, the mean
force is chapter 4's mean (0.125 N, eq. 4.3's bias) and the largest about its
largest (0.25 N); the gusts (5 %, 3 s); the motor (1 s to spin up to a higher
setting, 6 s to slow to a lower one: the motor drives the blades up, only the air's
drag slows them); and the trial spreads (3 % level, 2 s for B, 6 deg for C and D,
1 deg of aim). Those spreads are a human operator's, and they are calibrated: the
thesis gives none of them, only what they did (section 5.6: the dispersion of PD's
tracking error at least twice SAC's where the fan blows), so conclusion 3 of ``hil
experiments`` is a calibration target here, not an independent prediction.

The calibration (hil/study/experiments.py's figures; fan scenario, 20 trials, the
largest steady-state 3 sigma, PD / SAC, mm; each source alone, the pose noise and
initial scatter always on): none 0.50 / 0.56; level 10 % 1.57 / 0.92; gusts 10 %
1.79 / 1.18; B 3 s 0.50 / 0.56 (its spread ends before the steady state, 30 s); C
and D 10 deg 2.89 / 1.74. Every source moves SAC too, and the timing of D most:
past D SAC's error climbs back from about 0.3 mm to its nominal 4.4 mm, and D's
timing spreads that climb across trials (PD's largest spread is at C, SAC's at D).
With the earlier defaults (gusts 10 %, C and D 10 deg, a 1 s spin-down) PD's largest
3 sigma was 1.6x SAC's at 30 trials; a 6 s spin-down alone made it 2.15x (20 trials),
and with the gusts at 5 % and C, D at 6 deg, 2.8x in both fan scenarios at 30 trials
(``hil experiments --trials 30``). tests/hil/test_fan.py holds the model's parts.

Requirements (tests/hil/test_fan.py): FAN-1 the force points from the fan to the
chaser (negative x, positive y on the thesis' circle) and follows the schedule;
FAN-2 corner-on over face-on is sqrt 2 (1 %); FAN-3 the gust process has its variance
and correlation time (10 %); FAN-4 a seed reproduces a trial exactly, another seed
does not.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from flightsw.schema import integer, number, vector

__all__ = ["FanSpec", "Fan", "OFF", "LOW", "MEDIUM"]

OFF, LOW, MEDIUM = 0, 1, 2
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class FanSpec:
    """A scenario's ``[fan]`` section (see the module docstring). Forces in N, at
    ``reference_distance_m`` from the fan, face-on, before gusts."""

    position_m: tuple[float, float] = vector(2, "m, table frame", default=(5.436, -0.343))
    on_s: float = number("s", ge=0, default=15.0)
    medium_from_deg: float = number("deg, bearing about the circle's centre",
                                    ge=-360, le=360, default=90.0)
    low_from_deg: float = number("deg, bearing about the circle's centre",
                                 ge=-360, le=360, default=225.0)
    low_n: float = number("N", ge=0, le=10, default=0.0736)
    medium_n: float = number("N", ge=0, le=10, default=0.1471)
    reference_distance_m: float = number("m", gt=0, le=100, default=4.0)
    falloff: float = number("", ge=0, le=4, default=2.0)
    gust_sd: float = number("", ge=0, le=2, default=0.05)
    gust_tau_s: float = number("s", gt=0, le=100, default=3.0)
    gust_floor: float = number("", ge=0, le=1, default=0.2)
    level_sd: float = number("", ge=0, le=1, default=0.03)
    on_sd_s: float = number("s", ge=0, le=10, default=2.0)
    bearing_sd_deg: float = number("deg", ge=0, le=45, default=6.0)
    aim_sd_deg: float = number("deg", ge=0, le=45, default=1.0)
    # the fan's motor: a higher setting is reached with this time constant (s), the
    # motor driving it; a lower one with spindown_s, the blades slowed by the air only
    spinup_s: float = number("s", ge=0, le=30, default=1.0)
    spindown_s: float = number("s", ge=0, le=60, default=6.0)
    seed: int = integer(ge=0, default=0)


class Fan:
    """The fan of one trial: ``spec``, the circle's ``center`` (m) and the chaser's
    start bearing ``start_deg`` about it (C and D are bearings about the centre, table
    frame, from +x; the start says which way round the arc between them is met first),
    ``seed`` (None: the spec's). ``force(t, h, x, y, th)``
    steps the gusts by ``h`` (s) and returns the table-frame force (fx, fy) N on the
    chaser at (x, y) m, attitude th rad."""

    def __init__(self, spec: FanSpec, center, start_deg: float, seed: int | None = None):
        self.spec = spec
        rng = random.Random(spec.seed if seed is None else seed)
        self._gauss = rng.gauss
        # the trial's own operator (drawn first, in this order, so a trial is its seed)
        self.level_scale = max(0.0, 1.0 + spec.level_sd * rng.gauss(0.0, 1.0))
        self.on_s = max(0.0, spec.on_s + spec.on_sd_s * rng.gauss(0.0, 1.0))
        c = spec.medium_from_deg + spec.bearing_sd_deg * rng.gauss(0.0, 1.0)
        d = spec.low_from_deg + spec.bearing_sd_deg * rng.gauss(0.0, 1.0)
        self.aim_rad = math.radians(spec.aim_sd_deg * rng.gauss(0.0, 1.0))
        # C and D as angles travelled from the start, in [0, 2 pi)
        self._c = math.radians(c - start_deg) % _TWO_PI
        self._d = math.radians(d - start_deg) % _TWO_PI
        self.start = math.radians(start_deg)
        self.cx, self.cy = float(center[0]), float(center[1])
        self.fx0, self.fy0 = float(spec.position_m[0]), float(spec.position_m[1])
        self.g = 0.0               # the gust process, started at its mean
        self._setting = OFF
        self.level = 0.0           # N at d_ref face-on: follows the setting's (spin-up)
        self._cos_aim = math.cos(self.aim_rad)
        self._sin_aim = math.sin(self.aim_rad)

    def setting(self, t: float, x: float, y: float) -> int:
        """OFF before B; then MEDIUM on the arc from C counter-clockwise to D (the
        chaser's bearing about the centre), LOW elsewhere. Once on, it stays on."""
        if t < self.on_s:
            return OFF
        b = (math.atan2(y - self.cy, x - self.cx) - self.start) % _TWO_PI
        lo, hi = (self._c, self._d) if self._c <= self._d else (self._d, self._c)
        inside = lo <= b < hi
        medium = inside if self._c <= self._d else not inside
        return MEDIUM if medium else LOW

    @staticmethod
    def width(alpha: float) -> float:
        """The cube's width across a flow at ``alpha`` (rad, body frame), in sides."""
        return abs(math.cos(alpha)) + abs(math.sin(alpha))

    def step_gust(self, h: float) -> float:
        """The Ornstein-Uhlenbeck gust moved on by ``h`` s (exact discretisation):
        stationary standard deviation gust_sd, correlation time gust_tau_s."""
        s = self.spec
        a = math.exp(-h / s.gust_tau_s)
        self.g = a * self.g + s.gust_sd * math.sqrt(1.0 - a * a) * self._gauss(0.0, 1.0)
        return self.g

    def force(self, t: float, h: float, x: float, y: float, th: float):
        s = self.spec
        g = self.step_gust(h)             # the air moves whether or not the fan is on
        setting = self.setting(t, x, y)
        self._setting = setting
        want = (0.0 if setting == OFF else s.medium_n if setting == MEDIUM else s.low_n)
        tau = s.spinup_s if want > self.level else s.spindown_s
        if tau > 0.0:                     # the motor: first order, exact for the step h
            self.level += (want - self.level) * (1.0 - math.exp(-h / tau))
        else:
            self.level = want
        if setting == OFF or self.level <= 0.0:
            return 0.0, 0.0
        dx = x - self.fx0
        dy = y - self.fy0
        # not math.hypot: CPython's own algorithm differs from libm's in the last bit
        # for about 1 in 160 arguments, and hil.model.compiled must give this force to
        # the bit; at 1 to 10 m the plain formula neither overflows nor loses digits
        d = math.sqrt(dx * dx + dy * dy)
        if d <= 0.0:
            return 0.0, 0.0
        ux, uy = dx / d, dy / d
        # the operator's aim error turns the flow
        ux, uy = self._cos_aim * ux - self._sin_aim * uy, self._sin_aim * ux + self._cos_aim * uy
        f = (self.level * self.level_scale * (s.reference_distance_m / d) ** s.falloff
             * self.width(math.atan2(uy, ux) - th) * max(s.gust_floor, 1.0 + g))
        return f * ux, f * uy
