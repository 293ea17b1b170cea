"""The simulator's valve models (hil.model.valves): ideal and PWM."""

from __future__ import annotations

import pytest

from hil.model.valves import IdealValves, PwmValves, make_valves


def mean(model, t, h):
    out = [0.0] * model.n
    model.thrust(t, h, out)
    return out


def test_ideal_is_duty_times_full_thrust():
    v = IdealValves([0.25, 0.5])
    v.command(0.0, [40.0, 10.0, 1.0])
    assert mean(v, 0.0, 0.002) == pytest.approx([0.1, 0.05])


def test_pwm_opens_at_the_start_of_each_period_for_duty_times_period():
    v = PwmValves([0.25], period_s=0.2)          # 5 Hz
    v.command(0.0, [30.0])
    # open 0 .. 60 ms, closed 60 .. 200 ms, in every period
    assert mean(v, 0.0, 0.002) == pytest.approx([0.25])
    assert mean(v, 0.058, 0.002) == pytest.approx([0.25])
    assert mean(v, 0.059, 0.002) == pytest.approx([0.125])     # half of the step open
    assert mean(v, 0.060, 0.002) == pytest.approx([0.0], abs=1e-12)
    assert mean(v, 0.198, 0.002) == pytest.approx([0.0], abs=1e-12)
    assert mean(v, 0.200, 0.002) == pytest.approx([0.25])
    # the impulse over a period is duty x period x thrust, whatever the step
    for h in (0.002, 0.0005, 0.0333):
        v = PwmValves([0.25], period_s=0.2)
        v.command(0.0, [30.0])
        t, total = 0.0, 0.0
        while t < 0.2 - 1e-12:
            step = min(h, 0.2 - t)
            total += mean(v, t, step)[0] * step
            t += step
        assert total == pytest.approx(0.3 * 0.2 * 0.25, rel=1e-9)


def test_a_duty_takes_effect_at_the_next_period():
    v = PwmValves([1.0], period_s=0.02)          # 50 Hz
    v.command(0.0, [50.0])
    assert mean(v, 0.0, 0.002) == pytest.approx([1.0])
    v.command(0.004, [0.0])                      # mid-period: the valve stays open
    assert mean(v, 0.006, 0.002) == pytest.approx([1.0])
    assert mean(v, 0.012, 0.002) == pytest.approx([0.0], abs=1e-12)   # closed anyway
    assert mean(v, 0.020, 0.002) == pytest.approx([0.0], abs=1e-12)   # new period: 0 %


def test_an_interval_across_a_period_boundary():
    v = PwmValves([1.0], period_s=0.003)
    v.command(0.0, [100.0])
    # [0.002, 0.004]: 1 ms at 100 % in the first period, 1 ms in the next
    assert mean(v, 0.002, 0.002) == pytest.approx([1.0])
    v.command(0.004, [0.0])
    # [0.005, 0.007]: 1 ms of the period starting at 0.003 (still 100 %), then 0 %
    assert mean(v, 0.005, 0.002) == pytest.approx([0.5])


def test_make_valves():
    assert isinstance(make_valves("ideal", [0.25], 5.0), IdealValves)
    assert make_valves("pwm", [0.25], 5.0).period == 0.2
    with pytest.raises(ValueError, match=r"^make_valves: kind: expected 'ideal' or 'pwm', got 'x'$"):
        make_valves("x", [0.25], 5.0)
