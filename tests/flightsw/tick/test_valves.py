"""VALVE-1..3: what each valve is told (flightsw.tick.valves)."""

from __future__ import annotations

import pytest

from conftest import buf
from flightsw.tick.valves import ValveCommand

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


def test_a_nan_duty_closes_that_valve_for_the_period():
    vc, d, out = make(pwm_hz=100.0)          # 10 ms: five ticks
    d[0], d[1] = 60.0, 40.0
    vc.update(0.0)
    assert (out[0], out[1], out[2]) == (60.0, 40.0, 1.0)
    d[0] = float("nan")                       # asked while the period runs: not taken yet
    vc.update(DT)
    assert (out[0], out[1]) == (60.0, 40.0)
    for k in range(5, 10):                    # the next period: NaN is "nothing"
        vc.update(k * DT)
        assert (out[0], out[1], out[2]) == (0.0, 40.0, 1.0)
        d[0] = 70.0                           # held off until the period after
    vc.update(10 * DT)
    assert (out[0], out[1]) == (70.0, 40.0)


def test_a_nan_duty_fires_nothing_and_keeps_the_carry_finite():
    # 50 Hz (20 ms), 5 ms minimum on-time: 10 % is 2 ms, carried; a NaN period adds
    # nothing to it (and does not replace it with NaN); 20 % then fires 4 + 2 ms.
    vc, d, out = make(pwm_hz=50.0, min_on=0.005)
    scale = 0.02 / 100.0
    d[0] = 10.0
    vc.update(0.0)
    assert out[0] == 0.0 and vc._carry[0] == 10.0 * scale
    d[0] = float("nan")
    vc.update(0.02)
    assert out[0] == 0.0 and vc._carry[0] == 10.0 * scale
    d[0] = 20.0
    vc.update(0.04)
    assert out[0] == (20.0 * scale + 10.0 * scale) / scale and vc._carry[0] == 0.0


def test_a_jump_in_time_starts_the_period_it_lands_in_by_arithmetic():
    # 4 Hz: 0.25 s periods from t = 0 (exact in binary). The clock jumps to 1000.125 s,
    # 3999.5 periods on: the period taken there is the one that started at 1000 s (the
    # grid from the first update), and the next starts at 1000.25 s.
    vc, d, out = make(pwm_hz=4.0)
    d[0] = 10.0
    vc.update(0.0)
    assert vc._next == 0.25
    d[0] = 20.0
    vc.update(1000.125)
    assert out[0] == 20.0 and vc._next == 1000.25
    d[0] = 30.0
    vc.update(1000.125 + DT)                  # inside that period: held
    vc.update(1000.25 - DT)
    assert out[0] == 20.0 and vc._next == 1000.25
    vc.update(1000.25)
    assert out[0] == 30.0 and vc._next == 1000.5


@pytest.mark.timeout(10, method="signal")    # a loop over 4e15 periods never ends
def test_a_jump_of_4e15_periods_costs_one_step():
    vc, d, out = make(pwm_hz=4.0)
    vc.update(0.0)
    d[0] = 50.0
    vc.update(1e15)                           # 4e15 periods on, exactly on the grid
    assert out[0] == 50.0 and vc._next == 1e15 + 0.25
    d[0] = 60.0
    vc.update(1e15 + 0.125)
    assert out[0] == 50.0
    vc.update(1e15 + 0.25)
    assert out[0] == 60.0 and vc._next == 1e15 + 0.5
