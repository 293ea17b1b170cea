"""``flightsw log noise`` (flightsw.io.posenoise): the motion capture's noise measured
from a log's poses, the platform flying or at rest, outliers hardly moving it."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from flightsw.cli import main as flightsw_main
from flightsw.io.posenoise import pose_noise
from flightsw.io.telemetry import LogWriter
from flightsw.tick.record import RecordLayout


def _stream(n, sigma_m, sigma_rad, seed=3, step=0.002, outliers=0):
    """Poses of a platform on the thesis' circle (0.8 m, 180 s), turning through
    +-pi, with Gaussian noise; one record per pose."""
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.arange(n) * step
    w = 2 * math.pi / 180.0
    x = 1.752 + 0.8 * np.cos(w * (t - t[0])) + rng.normal(0, sigma_m, n)
    y = 1.206 + 0.8 * np.sin(w * (t - t[0])) + rng.normal(0, sigma_m, n)
    th = np.remainder(3.0 + 0.5 * (t - t[0]) + rng.normal(0, sigma_rad, n) + math.pi,
                      2 * math.pi) - math.pi
    if outliers:
        k = rng.choice(np.arange(1, n - 1), outliers, replace=False)
        x[k] += 0.03
    return np.ones(n), np.arange(1.0, n + 1), t, x, y, th


def test_the_noise_of_a_moving_platform_is_found():
    est = pose_noise(*_stream(20000, 2e-4, 5e-4))
    assert est.poses == 20000 and est.triples == 19998
    assert est.step_s == pytest.approx(0.002, rel=1e-4)     # (float steps at 1.7e9 s)
    assert est.x_m == pytest.approx(2e-4, rel=0.03) and est.y_m == pytest.approx(2e-4, rel=0.03)
    assert est.theta_rad == pytest.approx(5e-4, rel=0.03)     # through +-pi: no 2 pi steps
    assert est.theta_rms_rad == pytest.approx(5e-4, rel=0.03)  # (the RMS would see them)
    assert est.x_rms_m == pytest.approx(2e-4, rel=0.03)


def test_outliers_move_the_robust_figure_little_and_the_rms_much():
    est = pose_noise(*_stream(20000, 2e-4, 5e-4, outliers=20))
    assert est.x_m == pytest.approx(2e-4, rel=0.04)
    assert est.x_rms_m > 2.0 * est.x_m


def test_repeated_records_and_gaps_are_left_out():
    fresh, seq, t, x, y, th = _stream(6000, 1e-4, 3e-4)
    # every pose held for two records (a 250 Hz mocap under a 500 Hz loop), and a gap
    rep = lambda a: np.repeat(a, 2)
    fresh2, seq2, t2, x2, y2, th2 = map(rep, (fresh, seq, t, x, y, th))
    fresh2[1::2] = 0.0
    keep = np.ones(seq2.size, bool)
    keep[4000:4100] = False
    est = pose_noise(*(a[keep] for a in (fresh2, seq2, t2, x2, y2, th2)))
    assert est.poses == 6000 - 50
    assert est.triples == 5950 - 2 - 2            # none of the two across the gap
    assert est.x_m == pytest.approx(1e-4, rel=0.05)


def test_too_few_poses_are_named():
    with pytest.raises(ValueError, match="expected at least 100 runs of three consecutive "
                                         "poses at an even step .*got 48"):
        pose_noise(*_stream(50, 1e-4, 1e-4))


def _write_log(path, values):
    layout = RecordLayout(8)
    w = LogWriter(path, layout, {"run": "noise-test", "config": "x = 1\n"}, block_records=200)
    rec = layout.new_buffer()
    view = layout.as_numpy(rec)
    for k, row in enumerate(values):
        view[:] = row
        w.append(rec)
        deadline = time.monotonic() + 30.0
        while w.blocks_written < (k + 1) // 200 - 4 and w.error is None:
            assert time.monotonic() < deadline
            time.sleep(0.001)
    w.close()
    assert w.error is None


def test_the_command_reads_a_real_flights_log(tmp_path, capsys):
    """An in-process flight of the off-nominal scenario with 0.2 mm / 0.5 mrad of
    pose noise, its records written as the onboard log: the command finds the noise
    and prints the [estimator] lines."""
    from flightsw.config import default_config
    from hil.lockstep.runner import run_scenario
    from hil.model.scenario import PoseNoise, builtin_scenarios

    r = run_scenario(default_config(), builtin_scenarios()["off-nominal"], "sac",
                     duration_s=20.0,
                     pose_noise=PoseNoise(position_m=(2e-4, 2e-4), attitude_rad=5e-4, seed=4))
    path = tmp_path / "run.fswlog"
    _write_log(path, r.record)
    assert flightsw_main(["log", "noise", str(path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["poses"] == 10000
    assert got["position_noise_m"] == pytest.approx(2e-4, rel=0.05)
    assert got["theta_rad"] == pytest.approx(5e-4, rel=0.05)
    assert flightsw_main(["log", "noise", str(path)]) == 0
    out = capsys.readouterr().out
    assert "[estimator]" in out and "position_noise_m = 0.000" in out
    assert "attitude_noise_rad = 0.000" in out


def test_a_log_without_poses_is_one_line(tmp_path, capsys):
    path = tmp_path / "empty.fswlog"
    _write_log(path, np.zeros((10, RecordLayout(8).size)))
    assert flightsw_main(["log", "noise", str(path)]) == 2
    err = capsys.readouterr().err
    assert "empty.fswlog: pose noise: expected at least 102 new poses in the log, got 0" in err


def test_a_non_finite_pose_is_left_out():
    fresh, seq, t, x, y, th = _stream(5000, 2e-4, 5e-4)
    x[100] = np.nan
    y[200] = np.inf
    th[300] = 1e308
    est = pose_noise(fresh, seq, t, x, y, th)
    assert est.poses == 4997 and est.triples == 5000 - 2 - 9
    assert est.x_m == pytest.approx(2e-4, rel=0.05) and math.isfinite(est.x_rms_m)
    assert math.isfinite(est.theta_rms_rad)



def test_a_sequence_gap_and_a_time_gap_each_break_the_triples():
    """Consecutive sequence numbers and even steps are each required: a gap of
    sequence numbers at even times, or a step of 3 ms between consecutive ones."""
    fresh, seq, t, x, y, th = _stream(3000, 1e-4, 3e-4)
    seq_gap = seq.copy()
    seq_gap[1500:] += 4                       # 4 poses missing, times even
    est = pose_noise(fresh, seq_gap, t, x, y, th)
    assert est.triples == 3000 - 2 - 2
    t_gap = t.copy()
    t_gap[1500:] += 0.001                     # one step of 3 ms, sequence consecutive
    est = pose_noise(fresh, seq, t_gap, x, y, th)
    assert est.triples == 3000 - 2 - 2
    t_near = t.copy()
    t_near[1500:] += 0.00009                  # 4.5 % off: within the 5 % tolerance
    assert pose_noise(fresh, seq, t_near, x, y, th).triples == 3000 - 2
