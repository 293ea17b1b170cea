"""Edges of the clock arithmetic (ground.clocksync), the relay's transform and
calibration, and SPOT's decoder that their own tests left open, each pinned by a
mutant that survived them (issue 11's review). Numbers in, numbers out."""

from __future__ import annotations

import argparse
import json
import math
import time
import tomllib

import numpy as np
import pytest

from flightsw.schema import ConfigError
from ground.clocksync import (DRIFT_WARN_PPM, HISTORY, STALE_S, ClockTrack, Measurement,
                              Sample, best, drift_ppm)
from ground.relay import calibrate
from ground.relay.calibrate import section_text, solve
from ground.relay.spot_source import SpotDecoder, SpotSource, spot_index
from ground.relay.transform import Transform

T = 1_800_000_000.0


def meas(t, off, rtt=100e-6):
    return Measurement(off, rtt, t, 8)


# ----------------------------------------------------------------------------------
# clocksync


def test_a_sample_of_zero_round_trip_is_plausible_and_ties_keep_the_first():
    s = Sample(T, T + 5.0, T + 5.0, T)               # loopback, coarse clocks: rtt 0
    assert s.rtt == 0.0 and s.plausible()
    a, b = Sample(T, T + 1, T + 1, T + 1e-4), Sample(T + 1, T + 2, T + 2, T + 1 + 1e-4)
    assert a.rtt == b.rtt and best([a, b]) is a and best([b, a]) is b


def test_drift_needs_three_measurements_even_over_a_long_span():
    assert drift_ppm([meas(T, 1.0), meas(T + 30, 1.0 + 30e-4)]) is None
    assert drift_ppm([meas(T, 1.0), meas(T + 15, 1.0), meas(T + 30, 1.0 + 30e-4)]) \
        == pytest.approx(100.0, rel=1e-6)


def test_drift_at_an_offset_of_1e9_s_keeps_its_microseconds():
    # centred offsets: without it the products of 1e9 s and 1e2 s lose everything
    hist = [meas(T + 10 * k, 1e9 + 20e-6 * 10 * k) for k in range(30)]
    assert drift_ppm(hist) == pytest.approx(20.0, abs=1e-3)
    hist = [meas(T + 10 * k, -1e9 - 20e-6 * 10 * k) for k in range(30)]
    assert drift_ppm(hist) == pytest.approx(-20.0, abs=1e-3)


def test_drift_is_weighted_by_the_inverse_square_of_the_uncertainty():
    # two lines: 0 ppm measured at rtt 100 us (three of them), 1000 ppm at rtt 1 ms
    # (three): weights 1 / (50 us)^2 vs 1 / (500 us)^2 = 100 : 1
    ts = [T, T + 10, T + 20]
    hist = [meas(t, 2.0) for t in ts] + [meas(t, 2.0 + 1e-3 * (t - T), rtt=1e-3) for t in ts]
    # weighted least squares by hand: the slope is the weighted mean of the two slopes
    want = (100.0 * 0.0 + 1.0 * 1000.0) / 101.0
    assert drift_ppm(hist) == pytest.approx(want, rel=1e-6)


def test_a_negative_drift_warns_too():
    tr = ClockTrack()
    for k in range(4):
        tr.add(meas(T + 10 * k, 5.0 - 80e-6 * 10 * k))
    assert tr.drift_ppm == pytest.approx(-80.0, abs=0.01) and -tr.drift_ppm > DRIFT_WARN_PPM
    assert tr.warning(T + 30) == "drifting"


def test_the_history_is_bounded():
    tr = ClockTrack()
    for k in range(HISTORY + 25):
        tr.add(meas(T + 10 * k, 1.0))
    assert len(tr.history) == HISTORY
    assert tr.history[0].measured_at == T + 10 * 25 and tr.last.measured_at == T + 10 * (HISTORY + 24)


def test_stale_is_said_before_stepped():
    tr = ClockTrack()
    tr.add(meas(T, 1.0))
    tr.add(meas(T + 10, 2.0))                        # a step
    assert tr.warning(T + 10) == "stepped"
    assert tr.warning(T + 10 + STALE_S + 1) == "stale"


# ----------------------------------------------------------------------------------
# transform


def test_theta_is_in_minus_pi_exclusive_to_pi():
    # yaw -180 deg: rz's sine is -1.2e-16 and the heading of the identity comes out
    # as atan2(-0.0, -1) = -pi before it is folded
    th = Transform(yaw_deg=-180.0).planar((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))[2]
    assert th == math.pi


@pytest.mark.parametrize("key,kw", [("yaw_deg", {"yaw_deg": True}),
                                    ("offset_m", {"offset_m": [0.0, False, 0.0]})])
def test_a_boolean_is_not_a_number_in_the_transform(key, kw):
    with pytest.raises(ConfigError, match=rf"^relay\.transform\.{key}: expected"):
        Transform(**kw)


# ----------------------------------------------------------------------------------
# calibrate


def planar_points(rng, n=5):
    return np.c_[rng.uniform(0, 3, (n, 2)), np.zeros(n)]


def test_coplanar_points_give_a_proper_rotation_every_time():
    """Points on the table's plane (how a calibration is made): the SVD's third axis
    has no preferred sign, and about half the raw Kabsch solutions are mirrors; each
    must come out a rotation (det +1) equal to the true one."""
    rng = np.random.default_rng(3)
    for k in range(40):
        tr = Transform(up="y", units="mm", yaw_deg=float(rng.uniform(-180, 180)),
                       offset_m=[float(v) for v in rng.uniform(-2, 2, 3)])
        table = planar_points(rng)
        mocap = np.array([tr.to_mocap(x, y, 0.0)[0] for x, y, _ in table])
        c = solve(mocap, table, units="mm", up="y")
        assert np.linalg.det(c.rotation) == pytest.approx(1.0, abs=1e-12), k
        assert np.max(np.abs(c.rotation - tr.rotation)) < 1e-9, k
        assert np.max(np.abs(c.offset_m - np.array(tr.offset_m))) < 1e-9, k
        assert c.fit_scale == pytest.approx(1.0, abs=1e-9), k
        assert c.tilt_deg < 1e-5 and c.max_mm < 1e-6, k


def test_collinear_table_points_are_refused_even_if_the_mocap_points_are_not():
    # (a typo in the table coordinates: no rotation about that line is determined)
    mocap = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    table = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]
    with pytest.raises(ConfigError, match=r"^point: expected points not all on one line, "
                                          r"got 3 table points within 0 mm of a line$"):
        solve(mocap, table)


def test_residuals_rms_max_and_the_printed_section_to_twelve_digits():
    rng = np.random.default_rng(5)
    tr = Transform(up="z", units="m", yaw_deg=37.0, offset_m=[0.5, -0.25, 0.0])
    table = planar_points(rng, 4)
    mocap = np.array([tr.to_mocap(x, y, 0.0)[0] for x, y, _ in table])
    c = solve(mocap, table)
    c.residuals_m = np.array([0.003, 0.004, 0.0, 0.0])     # as if measured
    assert c.rms_mm == pytest.approx(math.sqrt((9 + 16) / 4), rel=1e-12)
    assert c.max_mm == pytest.approx(4.0, rel=1e-12)
    printed = tomllib.loads(section_text(c))["relay"]["transform"]
    assert np.max(np.abs(np.array(printed["matrix"]) - c.rotation)) < 1e-11
    assert np.max(np.abs(np.array(printed["offset_m"]) - c.offset_m)) < 1e-11


def test_the_command_line_units_win_over_the_files(tmp_path, capsys):
    rng = np.random.default_rng(7)
    tr = Transform(up="z", units="mm", yaw_deg=-20.0, offset_m=[1.0, 2.0, 0.0])
    table = planar_points(rng, 4)
    lines = ['units = "m"', 'up = "y"']
    for x, y, _ in table:
        p = tr.to_mocap(x, y, 0.0)[0]
        lines += ["[[point]]", f"mocap = [{p[0]!r}, {p[1]!r}, {p[2]!r}]",
                  f"table = [{float(x)!r}, {float(y)!r}]"]
    path = tmp_path / "points.toml"
    path.write_text("\n".join(lines) + "\n")
    assert calibrate.main(argparse.Namespace(points_file=path, units="mm", up="z",
                                             json=True)) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["transform"]["units"] == "mm" and out["transform"]["up"] == "z"
    assert out["residuals_mm"]["max"] < 1e-6 and out["fit_scale"] == pytest.approx(1.0)


# ----------------------------------------------------------------------------------
# SPOT


def test_spot_names_are_trimmed_and_case_blind():
    assert [spot_index(n) for n in (" Red ", "BLACK", "0", " 1", "blue", "2")] == \
        [0, 1, 0, 1, None, None]


@pytest.mark.parametrize("value", ["3", -1, 1001, 2.5, None])
def test_a_recordings_lost_after_is_not_trusted(value):
    assert SpotDecoder.from_description({"lost_after": value}).lost_after == 2
    assert SpotDecoder.from_description({"lost_after": 0}).lost_after == 0
    assert SpotDecoder.from_description({"lost_after": 1000}).lost_after == 1000


def test_an_answer_late_before_the_next_request_is_not_that_requests():
    """Request 1's answer comes after its timeout but before request 2 is sent: it
    waits in the socket, and must be thrown away then (late), not read as request 2's
    answer (a stale frame as a fresh one)."""
    from tests.ground import test_relay_spot as kit      # its scripted server

    def script(k):
        if k == 1:
            return ("late", kit.answer(999.0), 0.12)    # timeout 0.05, next at 0.2
        return kit.answer(float(k))

    srv = kit.Scripted(script)
    try:
        src = SpotSource(kit.section(srv.port, rate_hz=5.0, timeout_s=0.05), None)
        src.open()                       # request 0
        while src.counters["drops"] == 0:               # request 1 timed out ...
            assert src.next_frame(0.01) is None
        # ... and the relay is busy elsewhere while its answer comes (0.12 s) and the
        # next request falls due (0.2 s): the queued answer is request 1's, not 2's
        time.sleep(0.2)
        frames = kit.collect(src, 3)     # requests 2, 3, 4
        src.close()
        assert [f.source_time for f in frames] == [2.0, 3.0, 4.0]
        assert src.counters["late"] == 1 and src.counters["drops"] == 1
    finally:
        srv.close()
