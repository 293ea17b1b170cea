"""ground.clocksync: the four-timestamp arithmetic, the best sample by round trip, the
drift by least squares, steps, the warnings and the clock file. Numbers in, numbers
out: every time is an argument (no clock is read)."""

from __future__ import annotations

import json
import os
import random

import pytest

from ground.clocksync import (DRIFT_MIN_SPAN_S, SLEW_MAX_PPM, STALE_S, ClockTrack,
                              Measurement, Sample, best, clock_file_json, drift_ppm, is_step,
                              measurement, offset_rtt, write_clock_file)

T = 1_800_000_000.0        # a Unix time of 2027: a float resolves 0.24 us there
US = 1e-6


def exchange(truth: float, t0: float, out_s: float, proc_s: float, back_s: float) -> Sample:
    """The timestamps of one exchange with a platform clock ``truth`` s ahead: the
    request takes ``out_s`` on the wire, the platform ``proc_s``, the answer ``back_s``."""
    t1 = t0 + out_s + truth
    t2 = t1 + proc_s
    t3 = t0 + out_s + proc_s + back_s
    return Sample(t0, t1, t2, t3)


def test_offset_and_round_trip_from_four_timestamps():
    # NTP's example: the platform 37.25 s ahead, 100 us each way, 30 us to answer
    s = exchange(37.25, T, 100e-6, 30e-6, 100e-6)
    off, rtt = offset_rtt(s.t0, s.t1, s.t2, s.t3)
    assert off == pytest.approx(37.25, abs=US) and rtt == pytest.approx(200e-6, abs=US)
    assert s.offset == off and s.rtt == rtt
    # by hand: ((t1-t0) + (t2-t3)) / 2 and (t3-t0) - (t2-t1)
    assert offset_rtt(10.0, 15.0, 16.0, 12.0) == (4.5, 1.0)
    assert offset_rtt(0.0, -5.0, -4.0, 3.0) == (-6.0, 2.0)
    # an asymmetric path: the error is half the difference, within rtt / 2
    s = exchange(-12.5, T, 400e-6, 0.0, 100e-6)
    assert s.offset - (-12.5) == pytest.approx(150e-6, abs=US)
    assert abs(s.offset + 12.5) <= s.rtt / 2 + US


def test_the_best_sample_is_the_shortest_round_trip():
    rng = random.Random(1)
    samples = [exchange(37.25, T + k, rng.uniform(50e-6, 5e-3), 20e-6, rng.uniform(50e-6, 5e-3))
               for k in range(8)]
    quick = exchange(37.25, T + 8, 30e-6, 20e-6, 31e-6)
    samples.insert(5, quick)
    assert best(samples) is quick
    m = measurement(samples)
    assert m.offset_s == quick.offset and m.rtt_s == quick.rtt and m.samples == 9
    assert m.measured_at == (quick.t0 + quick.t3) / 2
    assert m.uncertainty_s == quick.rtt / 2
    # implausible samples (out of order, NaN, a negative round trip) are left out
    bad = [Sample(T, T + 1, T + 0.5, T + 0.001), Sample(T, float("nan"), T, T + 1e-4),
           Sample(T + 1, T, T, T), Sample(T, T + 37, T + 37.1, T + 0.01)]
    assert best(bad + [quick]) is quick and measurement(bad + [quick]).samples == 1
    with pytest.raises(ValueError):
        best(bad[:3])
    with pytest.raises(ValueError):
        measurement([])


def meas(t: float, off: float, rtt: float = 100e-6) -> Measurement:
    return Measurement(off, rtt, t, 8)


def test_drift_by_least_squares():
    # 20 ppm over 5 minutes, each offset off by up to +-20 us: the slope within 1 ppm
    rng = random.Random(2)
    hist = [meas(T + 10 * k, 37.25 + 20e-6 * 10 * k + rng.uniform(-20e-6, 20e-6))
            for k in range(30)]
    assert drift_ppm(hist) == pytest.approx(20.0, abs=1.0)
    # exact data: exact slope, also of -80 ppm at offsets of 1e9 s
    hist = [meas(T + 7.5 * k, 1e9 - 80e-6 * 7.5 * k) for k in range(5)]
    assert drift_ppm(hist) == pytest.approx(-80.0, abs=0.01)
    # too few, or too short a span: None
    assert drift_ppm(hist[:2]) is None
    assert drift_ppm([meas(T + k, 1.0) for k in range(10)]) is None     # a 9 s span
    assert DRIFT_MIN_SPAN_S == 20.0
    # weighted: a measurement of a long round trip counts less
    hist = [meas(T + 10 * k, 5.0 + 10e-6 * 10 * k, rtt=50e-6) for k in range(6)]
    hist.append(meas(T + 25, 5.0 + 0.02, rtt=0.2))       # 20 ms off, +-100 ms
    assert drift_ppm(hist) == pytest.approx(10.0, abs=0.5)


def test_steps_and_warnings():
    tr = ClockTrack()
    assert tr.warning(T) == "unknown" and tr.entry(T)["offset_s"] is None
    tr.add(meas(T, 37.25))
    assert tr.warning(T + 1) is None
    assert tr.warning(T + STALE_S + 0.1) == "stale"
    # within the uncertainties (2 x 50 us) and the fastest slew: not a step
    tr.add(meas(T + 10, 37.25 + 100e-6 + SLEW_MAX_PPM * 1e-6 * 10 - 2e-6))
    assert not tr.stepped and tr.warning(T + 10) is None and tr.steps == 0
    # 10 ms in 10 s (1000 ppm): a step; the history restarts from it
    tr.add(meas(T + 20, 37.27))
    assert tr.stepped and tr.steps == 1 and tr.warning(T + 20) == "stepped"
    assert len(tr.history) == 1
    # one more that agrees with it: the warning goes
    tr.add(meas(T + 30, 37.27))
    assert not tr.stepped and tr.warning(T + 30) is None
    assert is_step(meas(T, 0.0), meas(T, 101e-6)) and not is_step(meas(T, 0.0), meas(T, 99e-6))


def test_drifting_warning():
    tr = ClockTrack()
    for k in range(4):                                    # 80 ppm: drifting
        tr.add(meas(T + 10 * k, -3.0 + 80e-6 * 10 * k))
    assert tr.drift_ppm == pytest.approx(80.0, abs=0.01)
    assert tr.warning(T + 30) == "drifting"
    e = tr.entry(T + 32)
    assert e["warning"] == "drifting" and e["age_s"] == pytest.approx(2.0)
    assert e["drift_ppm"] == pytest.approx(80.0, abs=0.01) and e["samples"] == 8
    ok = ClockTrack()
    for k in range(4):                                    # 30 ppm: not
        ok.add(meas(T + 10 * k, -3.0 + 30e-6 * 10 * k))
    assert ok.warning(T + 30) is None


def test_the_clock_file(tmp_path):
    red, blue = ClockTrack(), ClockTrack()
    red.add(meas(T, 37.25, rtt=120e-6))
    content = clock_file_json({"red": red, "blue": blue}, T + 2)
    assert content == {"version": 1, "written_at": T + 2, "platforms": {
        "red": {"offset_s": 37.25, "rtt_s": 120e-6, "measured_at": T, "samples": 8,
                "drift_ppm": None, "warning": None}}}       # blue: never measured, no entry
    path = tmp_path / "run" / "clock.json"            # its folder made
    write_clock_file(path, content)
    assert json.loads(path.read_text()) == content
    # replaced whole, by a rename: another inode, no temporary left
    ino = os.stat(path).st_ino
    red.add(meas(T + 10, 37.25001))
    write_clock_file(path, clock_file_json({"red": red}, T + 11))
    assert os.stat(path).st_ino != ino
    assert json.loads(path.read_text())["platforms"]["red"]["offset_s"] == 37.25001
    assert sorted(p.name for p in path.parent.iterdir()) == ["clock.json"]
