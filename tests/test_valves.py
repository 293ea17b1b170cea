"""VALVE-1..3: what each valve is told (flightsw.valves)."""

from __future__ import annotations

import pytest

from conftest import buf
from flightsw.valves import ValveCommand

DT = 0.002


def make(pwm_hz=5.0, min_on=0.0, duty_max=100.0, n=2):
    d_in, out = buf(n), buf(n + 1)
    return ValveCommand(n, pwm_hz, min_on, duty_max, d_in, out), d_in, out


def test_duties_are_held_for_whole_pwm_periods():
    vc, d, out = make(pwm_hz=100.0)          # 10 ms: five ticks
    seen = []
    for k in range(20):
        d[0] = float(k)                       # a new request every tick
        vc.update(k * DT)
        seen.append(out[0])
    # taken at the start of each period (ticks 0, 5, 10, 15), held in between
    assert seen == [0.0] * 5 + [5.0] * 5 + [10.0] * 5 + [15.0] * 5


def test_five_hz_holds_for_a_hundred_ticks():
    vc, d, out = make(pwm_hz=5.0)
    d[0] = 40.0
    vc.update(0.0)
    d[0] = 90.0
    for k in range(1, 100):
        vc.update(k * DT)
        assert out[0] == 40.0
    vc.update(100 * DT)
    assert out[0] == 90.0


def test_sub_minimum_pulses_are_carried_and_the_impulse_kept():
    # 50 Hz PWM (20 ms), 5 ms minimum on-time, 10 % asked = 2 ms per period: fired as
    # 6 ms every third period (2 + 2 + 2), never as a 2 ms pulse.
    vc, d, out = make(pwm_hz=50.0, min_on=0.005)
    d[0] = 10.0
    on_time = 0.0
    fired = []
    periods = 0
    for k in range(0, 3000):          # 6 s, 300 periods
        t = k * DT
        vc.update(t)
        if k % 10 == 0:               # a period starts every 10 ticks
            periods += 1
            pulse = out[0] / 100.0 * 0.02
            on_time += pulse
            fired.append(pulse)
    assert all(p == 0.0 or p >= 0.005 - 1e-12 for p in fired)
    assert sum(1 for p in fired if p) == periods // 3
    assert on_time == pytest.approx(periods * 0.002, rel=0.02)   # the impulse is kept


def test_carry_never_exceeds_the_minimum():
    vc, d, out = make(pwm_hz=50.0, min_on=0.005)
    d[0] = 1.0                      # 0.2 ms per period
    for k in range(10000):
        vc.update(k * DT)
        assert max(vc._carry) < 0.005


def test_clamped_and_disabled():
    vc, d, out = make(pwm_hz=500.0, duty_max=80.0)
    d[0], d[1] = 120.0, -5.0
    vc.update(0.0)
    assert (out[0], out[1], out[2]) == (80.0, 0.0, 1.0)
    vc.enabled = False
    vc.update(DT)
    assert (out[0], out[1]) == (0.0, 0.0)
    assert out[2] == 1.0            # the air bearing is commanded separately
    vc.air_bearing = False
    vc.update(2 * DT)
    assert out[2] == 0.0
    # re-enabled: a new period starts at once
    vc.enabled = True
    d[0] = 30.0
    vc.update(3 * DT)
    assert out[0] == 30.0


def test_buffer_sizes_are_named():
    with pytest.raises(ValueError, match=r"^ValveCommand: valves_out: expected 3 values, got 2$"):
        ValveCommand(2, 5.0, 0.0, 100.0, buf(2), buf(2))
