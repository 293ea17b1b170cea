"""The GPIO valves (flightsw.io.actuators.gpio) on rpi-lgpio's real code.

``import RPi.GPIO`` is rpi-lgpio's own module, imported fresh for every test against a
new instance of the stand-in lgpio C layer (tests/fake_lgpio), with RPI_LGPIO_REVISION
and RPI_LGPIO_CHIP set so that it reads neither the device tree nor sysfs. The tests
assert the exact lgpio calls (tx_pwm, gpio_write, gpio_claim_output) and that every
valve and the air bearing are written low on each way out of a run: normal end, pose
timeout, no pose, geofence, abort, a signal, an exception in the tick, and a failure
while the flight is being built. The runs are flown on a VirtualClock with scripted
poses, with the real GpioValves made by Flight itself (flightsw.io.actuators.make_actuator).

Each recorded call is stamped with the loop's tick count when it was made: None while
the Flight is built, k during tick k, and the number of ticks once the loop is over
(GpioValves.close()).

SIGTERM/SIGINT/SIGKILL of a real ``flightsw run`` process: tests/e2e/test_gpio_signals.py.
"""

from __future__ import annotations

import array
import math
import os
import signal
import sys
import threading
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from flightsw.io.actuators import make_actuator
from flightsw.io.clock import VirtualClock
from flightsw.config import with_overrides
from flightsw.host.flight import Flight
from flightsw.tick.ports import PoseSourceBase
from flightsw.tick.safety import State

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))   # tests/, for gpio_kit

from gpio_kit import (AIR_GPIO, AIR_PIN, ALL_GPIOS, VALVE_GPIOS, VALVE_PINS,
                      close_sequence, is_low, last_call, open_calls, open_sequence,
                      stand_in_lgpio)  # noqa: E402

PERIOD = 0.002                     # loop.rate_hz = 500
START = (1.752, 0.406)             # where the circle starts for a pose on this bearing
HELD = (START[0], START[1] - 0.030)  # 30 mm radially outside it: the controller pushes


# ----------------------------------------------------------------------------------
# rpi-lgpio on the stand-in lgpio, fresh for every test


@pytest.fixture
def lgpio(monkeypatch):
    """A new stand-in lgpio in sys.modules["lgpio"], and no cached RPi.GPIO, so that
    GpioValves' ``import RPi.GPIO`` runs rpi-lgpio's real module against it, with module
    state (_chip, _mode, _pwms) of its own. Objects of an earlier test (whose PWMs stop
    themselves when collected) still talk to that test's instance, not to this one."""
    yield from stand_in_lgpio(monkeypatch)


class Timeline:
    """Every call the stand-in lgpio records, with ``stamp()`` at the time of the call."""

    def __init__(self, fake):
        self.entries = []
        self.stamp = lambda: None
        record = fake._record

        def stamped(*call):
            record(*call)
            self.entries.append((self.stamp(), call))

        fake._record = stamped      # the fake's functions look _record up per call

    def calls(self, when=lambda k: True):
        return [c for k, c in self.entries if when(k)]


@pytest.fixture
def timeline(lgpio):
    return Timeline(lgpio)


@pytest.fixture
def gpio_cfg(cfg):
    assert cfg.actuator.kind == "gpio"
    assert tuple(cfg.actuator.gpio.pins) == VALVE_PINS
    assert cfg.actuator.gpio.air_bearing_pin == AIR_PIN
    assert cfg.actuator.pwm_hz == 5.0
    return cfg


def command(duties=(), air=0.0, n=8):
    c = array.array("d", bytes(8 * (n + 1)))
    for i, d in enumerate(duties):
        c[i] = d
    c[n] = air
    return c


def new_calls(fake, mark):
    return fake.CALLS[mark:]


# ----------------------------------------------------------------------------------
# GpioValves on its own


def test_real_rpi_lgpio_runs_on_the_stand_in(lgpio, gpio_cfg):
    valves = make_actuator(gpio_cfg)
    assert type(valves).__name__ == "GpioValves"
    assert valves.GPIO is sys.modules["RPi.GPIO"]
    assert valves.GPIO.lgpio is lgpio           # rpi-lgpio talks to this very fake
    assert valves.GPIO.__file__.endswith(os.path.join("RPi", "GPIO", "__init__.py"))
    assert "fake_lgpio" not in valves.GPIO.__file__
    assert valves.GPIO.getmode() == valves.GPIO.BOARD


def test_construction_closes_every_output_before_anything_else(lgpio, gpio_cfg):
    valves = make_actuator(gpio_cfg)
    assert lgpio.CALLS == [
        ("gpio_claim_output", 4, 0), ("gpio_claim_output", 18, 0),
        ("gpio_claim_output", 27, 0), ("gpio_claim_output", 22, 0),
        ("gpio_claim_output", 23, 0), ("gpio_claim_output", 24, 0),
        ("gpio_claim_output", 25, 0), ("gpio_claim_output", 11, 0),
        ("gpio_claim_output", 5, 0),
        ("tx_pwm", 4, 5.0, 0.0), ("tx_pwm", 18, 5.0, 0.0), ("tx_pwm", 27, 5.0, 0.0),
        ("tx_pwm", 22, 5.0, 0.0), ("tx_pwm", 23, 5.0, 0.0), ("tx_pwm", 24, 5.0, 0.0),
        ("tx_pwm", 25, 5.0, 0.0), ("tx_pwm", 11, 5.0, 0.0),
    ]
    assert lgpio.CALLS == open_sequence(5.0)
    assert list(valves.counters) == [0.0, 0.0, 0.0]


def test_outputs_left_high_are_claimed_low(lgpio, gpio_cfg):
    """Outputs still high (a previous process killed with its valves open) are driven
    low when claimed, not claimed at the level they were left at."""
    for g in ALL_GPIOS:
        lgpio._levels[g] = 1
    valves = make_actuator(gpio_cfg)
    assert lgpio.CALLS == open_sequence(5.0)
    assert valves.counters[2] == 0.0
    for g in ALL_GPIOS:
        assert lgpio._levels[g] == 0


def test_wrong_number_of_pins_is_refused_before_touching_a_pin(lgpio, gpio_cfg):
    from flightsw.io.actuators.gpio import GpioValves

    with pytest.raises(ValueError, match="pins: expected 7, got 8"):
        GpioValves(gpio_cfg.actuator, 7)
    assert lgpio.CALLS == []


def test_write_sends_exactly_the_changes(lgpio, gpio_cfg):
    valves = make_actuator(gpio_cfg)
    mark = len(lgpio.CALLS)

    valves.write(command([25.0], air=1.0))
    assert new_calls(lgpio, mark) == [("tx_pwm", 4, 5.0, 25.0), ("gpio_write", 5, 1)]

    mark = len(lgpio.CALLS)
    valves.write(command([25.0], air=1.0))            # nothing changed: nothing sent
    assert new_calls(lgpio, mark) == []

    mark = len(lgpio.CALLS)
    valves.write(command([25.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0], air=0.7))
    assert new_calls(lgpio, mark) == [("tx_pwm", 11, 5.0, 100.0)]

    mark = len(lgpio.CALLS)
    valves.write(command([0.0, 12.5, 0.0, 0.0, 0.0, 60.0, 0.0, 100.0], air=0.2))
    assert new_calls(lgpio, mark) == [("tx_pwm", 4, 5.0, 0.0), ("tx_pwm", 18, 5.0, 12.5),
                                      ("tx_pwm", 24, 5.0, 60.0), ("gpio_write", 5, 0)]

    mark = len(lgpio.CALLS)
    valves.write(command([0.0, 12.5, 0.0, 0.0, 0.0, 60.0, 0.0, 100.0], air=0.49))
    assert new_calls(lgpio, mark) == []                # air bearing stays off below 0.5

    mark = len(lgpio.CALLS)
    valves.write(command([0.0, 12.5, 0.0, 0.0, 0.0, 60.0, 0.0, 100.0], air=0.5))
    assert new_calls(lgpio, mark) == [("gpio_write", 5, 1)]   # on at 0.5
    assert list(valves.counters) == [5.0, 0.0, 0.0]           # duty changes sent


def test_write_every_valve_maps_to_its_gpio(lgpio, gpio_cfg):
    valves = make_actuator(gpio_cfg)
    for i, g in enumerate(VALVE_GPIOS):
        duties = [0.0] * 8
        duties[i] = 10.0 + i
        mark = len(lgpio.CALLS)
        valves.write(command(duties))
        expected = [("tx_pwm", g, 5.0, 10.0 + i)]
        if i:
            expected.insert(0, ("tx_pwm", VALVE_GPIOS[i - 1], 5.0, 0.0))
        assert new_calls(lgpio, mark) == expected


def test_write_uses_the_configured_pwm_frequency(lgpio, gpio_cfg):
    cfg = with_overrides(gpio_cfg, **{"actuator.pwm_hz": 50})
    valves = make_actuator(cfg)
    assert lgpio.CALLS == open_sequence(50.0)
    mark = len(lgpio.CALLS)
    valves.write(command([0.0, 0.0, 33.0]))
    assert new_calls(lgpio, mark) == [("tx_pwm", 27, 50.0, 33.0)]


def test_write_never_raises_and_counts_a_refused_duty(lgpio, gpio_cfg):
    valves = make_actuator(gpio_cfg)
    mark = len(lgpio.CALLS)
    valves.write(command([150.0, -1.0, math.nan, 40.0]))   # rpi-lgpio refuses 3 of them
    assert new_calls(lgpio, mark) == [("tx_pwm", 22, 5.0, 40.0)]
    assert list(valves.counters) == [1.0, 0.0, 3.0]


@pytest.mark.parametrize("hz", [35.0, 49.0, 70.0])
def test_full_duty_after_a_carried_pulse_reaches_the_valve(lgpio, gpio_cfg, hz):
    from flightsw.tick.valves import ValveCommand

    cfg = with_overrides(gpio_cfg, **{"actuator.pwm_hz": hz})
    valves = make_actuator(cfg)
    duties = array.array("d", [10.0] * 8)
    out = array.array("d", bytes(8 * 9))
    stage = ValveCommand(8, hz, cfg.actuator.min_on_time_s,
                         cfg.thrusters.duty_max_percent, duties, out)
    stage.update(0.0)             # 10 % of a period is under 5 ms: carried, not fired
    mark = len(lgpio.CALLS)
    valves.write(out)
    assert new_calls(lgpio, mark) == [("gpio_write", AIR_GPIO, 1)]
    for i in range(8):
        duties[i] = 100.0
    stage.update(1.0 / hz)        # the next period: full on (plus the carry, clamped)
    mark = len(lgpio.CALLS)
    valves.write(out)
    assert new_calls(lgpio, mark) == [("tx_pwm", g, hz, 100.0) for g in VALVE_GPIOS]
    assert valves.counters[2] == 0.0


def test_without_an_air_bearing_pin(lgpio, gpio_cfg):
    cfg = with_overrides(gpio_cfg, **{"actuator.gpio.air_bearing_pin": 0})
    valves = make_actuator(cfg)
    assert lgpio.CALLS == open_sequence(5.0, air=0)
    mark = len(lgpio.CALLS)
    valves.write(command([5.0], air=1.0))
    assert new_calls(lgpio, mark) == [("tx_pwm", 4, 5.0, 5.0)]
    mark = len(lgpio.CALLS)
    valves.close()
    assert new_calls(lgpio, mark) == close_sequence(air=0)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(steps=st.lists(st.tuples(
    st.lists(st.one_of(st.sampled_from([0.0, 0.0, 25.0, 100.0]),
                       st.floats(0.0, 100.0),
                       st.floats(-1e3, 1e3), st.just(math.nan)),
             min_size=8, max_size=8),
    st.one_of(st.sampled_from([0.0, 1.0]), st.floats(-2.0, 2.0), st.just(math.nan))),
    min_size=1, max_size=12))
def test_write_matches_a_model_of_the_outputs(lgpio, gpio_cfg, steps):
    """Any sequence of commands: each accepted duty change is one tx_pwm, each air
    bearing change one gpio_write, nothing else, never an exception; a duty rpi-lgpio
    refuses (outside [0, 100], NaN) is counted and leaves the valve as it was."""
    for k in ("RPi", "RPi.GPIO"):           # a fresh rpi-lgpio (its own PWM registry)
        sys.modules.pop(k, None)
    valves = make_actuator(gpio_cfg)
    last = [0.0] * 8
    air_on = False
    sent = errors = 0.0
    for duties, air in steps:
        expected = []
        for i, d in enumerate(duties):
            if d != last[i]:
                if 0.0 <= d <= 100.0:
                    expected.append(("tx_pwm", VALVE_GPIOS[i], 5.0, float(d)))
                    last[i] = d
                    sent += 1.0
                else:
                    errors += 1.0
        if (air >= 0.5) != air_on:
            air_on = air >= 0.5
            expected.append(("gpio_write", AIR_GPIO, int(air_on)))
        mark = len(lgpio.CALLS)
        valves.write(command(duties, air))
        assert new_calls(lgpio, mark) == expected
        assert list(valves.counters) == [sent, 0.0, errors]


def test_close_writes_every_valve_low(lgpio, gpio_cfg):
    valves = make_actuator(gpio_cfg)
    valves.write(command([10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0], air=1.0))
    mark = len(lgpio.CALLS)
    valves.close()
    assert new_calls(lgpio, mark) == [
        ("tx_pwm", 4, 0.0, 0.0), ("gpio_write", 4, 0),
        ("tx_pwm", 18, 0.0, 0.0), ("gpio_write", 18, 0),
        ("tx_pwm", 27, 0.0, 0.0), ("gpio_write", 27, 0),
        ("tx_pwm", 22, 0.0, 0.0), ("gpio_write", 22, 0),
        ("tx_pwm", 23, 0.0, 0.0), ("gpio_write", 23, 0),
        ("tx_pwm", 24, 0.0, 0.0), ("gpio_write", 24, 0),
        ("tx_pwm", 25, 0.0, 0.0), ("gpio_write", 25, 0),
        ("tx_pwm", 11, 0.0, 0.0), ("gpio_write", 11, 0),
        ("gpio_write", 4, 0), ("gpio_write", 18, 0), ("gpio_write", 27, 0),
        ("gpio_write", 22, 0), ("gpio_write", 23, 0), ("gpio_write", 24, 0),
        ("gpio_write", 25, 0), ("gpio_write", 11, 0),
        ("gpio_write", 5, 0),
    ]
    assert new_calls(lgpio, mark) == close_sequence()
    for g in ALL_GPIOS:
        assert lgpio._levels[g] == 0


def test_close_twice_is_harmless_and_write_after_close_does_nothing(lgpio, gpio_cfg):
    valves = make_actuator(gpio_cfg)
    valves.write(command([0.0, 0.0, 0.0, 0.0, 90.0], air=1.0))
    valves.close()
    mark = len(lgpio.CALLS)
    valves.close()                                     # again: only more "low"
    again = new_calls(lgpio, mark)
    assert again and all(is_low(c) for c in again)
    assert {c[1] for c in again} == set(ALL_GPIOS)

    mark = len(lgpio.CALLS)
    valves.write(command([50.0] * 8, air=1.0))         # closed: nothing reaches lgpio
    valves.write(command([0.0, 70.0], air=0.0))
    assert new_calls(lgpio, mark) == []
    for g in ALL_GPIOS:
        assert is_low(last_call(lgpio.CALLS, g)), g
        assert lgpio._levels[g] == 0


# ----------------------------------------------------------------------------------
# Ways out of a run: Flight on a VirtualClock, the real GpioValves made by Flight


class ScriptedPoses(PoseSourceBase):
    """Poses of the platform at (x, y) + (vx, vy) t, theta pi/2, one fresh pose per
    poll, stamped with the virtual clock. ``until``: none after that time;
    ``none``: never any; ``on_poll(n)``: called at the n-th poll (1, 2, ...), before
    the pose is written."""

    def __init__(self, clock, xy=HELD, v=(0.0, 0.0), until=math.inf, none=False,
                 on_poll=None):
        self.clock = clock
        self.x, self.y = xy
        self.vx, self.vy = v
        self.until = until
        self.none = none
        self.on_poll = on_poll
        self.polls = 0
        self.seq = 0

    def poll(self, out):
        self.polls += 1
        if self.on_poll is not None:
            self.on_poll(self.polls)
        t = self.clock.now()
        if self.none or t > self.until:
            out[0] = 0.0
            return
        self.seq += 1
        out[0] = 1.0
        out[1] = float(self.seq)
        out[2] = t
        out[3] = self.x + self.vx * t
        out[4] = self.y + self.vy * t
        out[5] = math.pi / 2
        out[6] = 1.0


def make_flight(cfg, timeline, duration_s=1.0, **pose_kw):
    clk = VirtualClock()
    poses = ScriptedPoses(clk, **pose_kw)
    flight = Flight(cfg, duration_s=duration_s, clock=clk, poses=poses, log_dir=False,
                    live=False, realtime=False)
    timeline.stamp = lambda: int(flight.loop.ticks)
    return flight, poses


def state_at(flight, name):
    return float(flight.pipeline.values[flight.pipeline.layout.index[name]])


def assert_closed_at_the_end(timeline, summary):
    """The Flight made the valves closed before anything else; the loop's ticks sent
    lgpio calls; once it was over, close() sent exactly the close sequence; and every
    valve and the air bearing were left low."""
    ticks = summary["ticks"]
    assert timeline.calls(lambda k: k is None) == open_sequence(5.0)
    assert timeline.calls(lambda k: k is not None and k > ticks) == []
    assert timeline.calls(lambda k: k == ticks) == close_sequence()
    everything = timeline.calls()
    for g in VALVE_GPIOS:
        assert last_call(everything, g) == ("gpio_write", g, 0), g
    assert last_call(everything, AIR_GPIO) == ("gpio_write", AIR_GPIO, 0)


def assert_safe_tick_zeroed_the_valves(timeline, flight, summary):
    """In the tick SAFE was entered, every valve was already sent duty 0 (before
    close()), the air bearing switched off (safety.air_bearing_in_safe = false), and
    from that tick on no valve was opened."""
    safe_tick = summary["ticks"] - 1            # the loop stops after the SAFE tick
    assert flight.monitor.t_safe == pytest.approx(safe_tick * PERIOD, abs=1e-9)
    assert state_at(flight, "state") == float(State.SAFE)
    assert open_calls(timeline.calls(lambda k: k is not None and k >= safe_tick)) == []
    upto = timeline.calls(lambda k: k is None or k <= safe_tick)
    for g in VALVE_GPIOS:
        c = last_call(upto, g)
        assert c[0] == "tx_pwm" and c[3] == 0.0, (g, c)
    assert last_call(upto, AIR_GPIO) == ("gpio_write", AIR_GPIO, 0)
    for i in range(8):                          # and the record says so
        assert state_at(flight, f"valve_{i}") == 0.0


def assert_valves_opened_while_running(timeline, flight, before_tick):
    """The controller really drove valves open (a run whose valves never opened would
    close trivially), with the configured PWM frequency, and the air bearing on."""
    running = timeline.calls(lambda k: k is not None and k < before_tick)
    opened = open_calls(running)
    assert opened, "the valves never opened"
    assert {c[2] for c in opened} == {5.0}
    assert {c[1] for c in opened} <= set(VALVE_GPIOS)
    assert ("gpio_write", AIR_GPIO, 1) in running


def test_normal_end(timeline, gpio_cfg):
    flight, poses = make_flight(gpio_cfg, timeline, duration_s=1.0)
    assert type(flight.actuator).__name__ == "GpioValves"
    s = flight.run()
    assert s["state"] == "safe" and s["ended"] is True
    assert s["faults"] == [] and s["error"] is None and flight.error is None
    assert s["running_s"] == pytest.approx(1.0)
    assert flight.monitor.t_running == 0.0
    # the first pose arrives in tick 0: RUNNING at once, the air bearing on with it
    assert ("gpio_write", AIR_GPIO, 1) in timeline.calls(lambda k: k == 0)
    assert_valves_opened_while_running(timeline, flight, s["ticks"] - 1)
    assert_safe_tick_zeroed_the_valves(timeline, flight, s)
    assert_closed_at_the_end(timeline, s)
    assert s["actuator"]["sent"] == len(open_calls(timeline.calls())) + sum(
        1 for k, c in timeline.entries
        if k is not None and k < s["ticks"] and c[0] == "tx_pwm" and c[3] == 0.0)


def test_pose_timeout(timeline, gpio_cfg):
    flight, poses = make_flight(gpio_cfg, timeline, duration_s=5.0, until=0.5)
    s = flight.run()
    m = flight.monitor
    assert s["faults"] == ["pose_timeout"] and s["ended"] is False and s["state"] == "safe"
    timeout = gpio_cfg.pose.timeout_s
    # SAFE in the first tick more than pose.timeout_s after the last accepted pose
    assert m.t_last_pose == pytest.approx(0.5 - PERIOD, abs=1e-9)
    assert timeout < m.t_safe - m.t_last_pose <= timeout + PERIOD + 1e-9
    assert_valves_opened_while_running(timeline, flight, s["ticks"] - 1)
    assert_safe_tick_zeroed_the_valves(timeline, flight, s)
    assert_closed_at_the_end(timeline, s)


def test_no_pose_after_arming(timeline, gpio_cfg):
    cfg = with_overrides(gpio_cfg, **{"pose.start_timeout_s": 0.2})
    flight, poses = make_flight(cfg, timeline, duration_s=5.0, none=True)
    s = flight.run()
    assert s["faults"] == ["no_pose"] and s["ended"] is False and s["state"] == "safe"
    assert flight.monitor.t_running is None
    assert flight.monitor.t_safe == pytest.approx(0.2, abs=PERIOD / 2)
    safe_tick = s["ticks"] - 1
    # the only thing that happened while ARMED: the air bearing on, then off in SAFE
    assert timeline.entries[-len(close_sequence()) - 2:-len(close_sequence())] == [
        (0, ("gpio_write", AIR_GPIO, 1)), (safe_tick, ("gpio_write", AIR_GPIO, 0))]
    assert timeline.calls(lambda k: k is not None and k < s["ticks"]) == [
        ("gpio_write", AIR_GPIO, 1), ("gpio_write", AIR_GPIO, 0)]
    assert open_calls(timeline.calls()) == []
    assert_closed_at_the_end(timeline, s)


@pytest.mark.parametrize("xy, v, axis, op", [
    ((1.752, 0.30), (0.0, -0.5), "est_y", "<"),
    ((1.752, 2.10), (0.0, 0.5), "est_y", ">"),
    ((0.30, 1.206), (-0.5, 0.0), "est_x", "<"),
    ((3.40, 1.206), (0.5, 0.0), "est_x", ">"),
], ids=["y-min", "y-max", "x-min", "x-max"])
def test_geofence(timeline, gpio_cfg, xy, v, axis, op):
    """Poses drifting out towards each edge of the 3.7 x 2.4 m table: SAFE in the
    first tick whose estimate is closer than 0.2 m to that edge."""
    assert gpio_cfg.table.size_m == (3.7, 2.4) and gpio_cfg.safety.geofence_margin_m == 0.2
    size = gpio_cfg.table.size_m[0 if axis == "est_x" else 1]
    edge = 0.2 if op == "<" else size - 0.2
    flight, poses = make_flight(gpio_cfg, timeline, duration_s=5.0, xy=xy, v=v)
    s = flight.run()
    assert s["faults"] == ["geofence"] and s["ended"] is False and s["state"] == "safe"
    # SAFE in the first tick whose estimate is past the margin
    est = state_at(flight, axis)
    step = abs(v[0] + v[1]) * PERIOD
    if op == "<":
        assert edge - step <= est < edge
    else:
        assert edge < est <= edge + step
    assert_valves_opened_while_running(timeline, flight, s["ticks"] - 1)
    assert_safe_tick_zeroed_the_valves(timeline, flight, s)
    assert_closed_at_the_end(timeline, s)


def test_abort(timeline, gpio_cfg):
    holder = {}
    flight, poses = make_flight(gpio_cfg, timeline, duration_s=5.0,
                                on_poll=lambda n: n == 300 and holder["f"].abort())
    holder["f"] = flight
    s = flight.run()
    assert s["faults"] == ["abort"] and s["ended"] is False and s["state"] == "safe"
    assert s["ticks"] == 300                     # SAFE in the very tick of the abort
    assert_valves_opened_while_running(timeline, flight, s["ticks"] - 1)
    assert_safe_tick_zeroed_the_valves(timeline, flight, s)
    assert_closed_at_the_end(timeline, s)


def test_signal_in_process(timeline, gpio_cfg):
    """SIGTERM delivered to this very process during a run (Flight.run() handles it in
    the main thread): SAFE, valves low, and the previous handler put back."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    seen = []

    def ours(signum, frame):     # in place should Flight fail to take SIGTERM over
        seen.append(signum)

    old = signal.signal(signal.SIGTERM, ours)
    try:
        flight, poses = make_flight(
            gpio_cfg, timeline, duration_s=5.0,
            on_poll=lambda n: n == 300 and os.kill(os.getpid(), signal.SIGTERM))
        s = flight.run()
        assert signal.getsignal(signal.SIGTERM) is ours      # restored after the run
    finally:
        signal.signal(signal.SIGTERM, old)
    assert seen == []                                        # Flight's handler took it
    assert s["faults"] == ["signal"] and s["ended"] is False and s["state"] == "safe"
    assert s["ticks"] in (300, 301)           # acted on in that tick or the next one
    assert_valves_opened_while_running(timeline, flight, s["ticks"] - 1)
    assert_safe_tick_zeroed_the_valves(timeline, flight, s)
    assert_closed_at_the_end(timeline, s)


def test_exception_in_the_tick(timeline, gpio_cfg):
    def broken(n):
        if n == 301:
            raise RuntimeError("pose source broke")

    flight, poses = make_flight(gpio_cfg, timeline, duration_s=5.0, on_poll=broken)
    s = flight.run()                             # returns: the exception is kept
    assert isinstance(flight.error, RuntimeError)
    assert str(flight.error) == "pose source broke"
    assert s["error"] == repr(flight.error)
    assert s["faults"] == ["exception"] and s["ended"] is False and s["state"] == "safe"
    assert s["ticks"] == 300                     # tick 300 raised: 300 ticks completed
    assert flight.monitor.t_safe == pytest.approx(300 * PERIOD, abs=1e-9)
    # the valves were open when the tick raised; close() then wrote every one low
    before = timeline.calls(lambda k: k is None or k < 300)
    assert any(last_call(before, g)[3] > 0.0 for g in VALVE_GPIOS)
    assert_valves_opened_while_running(timeline, flight, 300)
    assert_closed_at_the_end(timeline, s)


def test_failure_while_building_the_flight_closes_the_valves(lgpio, gpio_cfg):
    """The valves are made first; if anything after them fails, they are closed."""
    clk = VirtualClock()
    with pytest.raises(ValueError, match="controller"):
        Flight(gpio_cfg, controller="pid", duration_s=1.0, clock=clk,
               poses=ScriptedPoses(clk), log_dir=False, live=False, realtime=False)
    n = len(open_sequence()) + len(close_sequence())
    assert lgpio.CALLS[:n] == open_sequence(5.0) + close_sequence()
    # then, perhaps, rpi-lgpio's PWM.__del__ (the half-built Flight collected): low too
    assert all(is_low(c) for c in lgpio.CALLS[n:])
