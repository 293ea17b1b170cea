"""``ground campaign`` end to end on loopback: the real ground daemon and platform
daemon, ``hil serve --flights`` in lockstep as the platform's world (one plant for
every flight, as a real table), three short PD trials with the return to the start
flown by the flight software between them, every log collected, and the report built
from the logs (CLOG-1, CLOG-2 of ground/campaign/fromlogs.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flightsw.io import read_log
from ground.campaign.fromlogs import final_pose, first_pose, read_run, trials_on_grid
from ground.campaign.stats import SERIES
from hil.bench.station import Station, checkout_wheel

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    return checkout_wheel(tmp_path_factory.mktemp("wheel"))


def test_three_trials_with_returns_to_the_start(tmp_path, wheel):
    station = Station(tmp_path).start()
    try:
        station.ground("deploy", "red", str(wheel))
        serve = station.platforms["red"].serve("nominal", 90.0, "--flights", "5", "--log", str(tmp_path / "shim.fswlog"))
        out_dir = tmp_path / "report"
        code, out, err = station.ground("--json", "campaign", "red", "--scenario", "nominal",
                                        "--controller", "pd", "--trials", "3", "--duration",
                                        "20", "--yes", "--out", str(out_dir), timeout=600,
                                        check=False)
        assert code == 0, (out, err[-3000:])
        shim = json.loads(serve.communicate(timeout=60)[0])
    finally:
        station.stop()
    r = json.loads(out)
    runs = r["spec"]["runs"]["pd"]
    returns = r["spec"]["returns"]
    assert len(runs) == 3 and len(returns) == 2 and r["trials"] == 3
    # five flights on one world, each ended by the flight (SAFE, then gone)
    assert [f["ended"] for f in shim["flights"]] == ["flight ended"] * 5
    assert shim["bad_frames"] == 0
    # every log collected (trials and returns), byte for byte what the platform wrote
    for name in runs + [x["run"] for x in returns]:
        meta = json.loads((station.runs / name / "run.json").read_text())
        assert meta["state"] == "collected" and meta["exit"] == 0, meta
        log = read_log(station.runs / name / "flight.fswlog")
        assert log.complete and log.records.shape[0] > 1000
    # the returns: the hold guidance, ended settled, within 2 cm and 2 deg of the start
    start = first_pose(station.runs / runs[0])
    assert r["spec"]["start"] == pytest.approx(list(start), abs=1e-12)
    for x in returns:
        cfg_text = (station.runs / x["run"] / "config.toml").read_text()
        assert 'kind = "hold"' in cfg_text
        end = final_pose(station.runs / x["run"])
        d = math.hypot(end[0] - start[0], end[1] - start[1])
        a = abs(math.degrees(math.remainder(end[2] - start[2], 2 * math.pi)))
        assert d <= 0.02 and a <= 2.0, (d, a)
        assert x["error_m"] == pytest.approx(d, abs=1e-5)
        assert x["error_deg"] == pytest.approx(a, abs=1e-4)
    # each trial after the first starts where its return left the platform
    for x, trial in zip(returns, runs[1:]):
        assert first_pose(station.runs / trial)[:2] == pytest.approx(
            final_pose(station.runs / x["run"])[:2], abs=0.005)
    # CLOG-1: a trial's series are its log's columns at the sample times
    logged = [read_run(station.runs / name) for name in runs]
    t, trials = trials_on_grid(logged)
    log0 = read_log(station.runs / runs[0] / "flight.fswlog")
    running = log0.column("state") == 2.0
    t0 = log0.column("t")[running]
    k = np.searchsorted(t0 - t0[0], 10.0)          # a tick that is a sample (10 s)
    j = int(round(10.0 / 0.05))
    assert t[j] == pytest.approx(t0[k] - t0[0], abs=1e-9)
    assert trials[0].series[0, j] == pytest.approx(log0.column("track_err")[running][k] * 1e3)
    assert trials[0].series[1, j] == pytest.approx(log0.column("est_x")[running][k] - 1.752)
    # CLOG-2: the report's statistics are numpy's over those series
    stats = np.loadtxt(out_dir / "pd-stats.csv", delimiter=",", skiprows=1)
    stack = np.stack([tr.series for tr in trials])
    i = 1 + 4 * SERIES.index("err_mm")
    assert np.allclose(stats[:, 0], t)
    assert np.allclose(stats[:, i], stack[:, 0].mean(axis=0), rtol=0, atol=1e-9)
    assert np.allclose(stats[:, i + 1], stack[:, 0].std(axis=0, ddof=1), rtol=0, atol=1e-9)
    assert (out_dir / "summary.json").is_file()


def test_both_controllers_and_the_operator_stopping_it(tmp_path, wheel):
    """PD then SAC in a trial, a return before each flight but the first, and the
    operator answering "n" before trial 2: the campaign stops there (exit 1, nothing
    more flown), and the report is built from the two trials that flew."""
    station = Station(tmp_path).start()
    try:
        station.ground("deploy", "red", str(wheel))
        serve = station.platforms["red"].serve("nominal", 60.0, "--flights", "3")
        out_dir = tmp_path / "report"
        code, out, err = station.ground("--json", "campaign", "red", "--scenario", "nominal",
                                        "--controller", "both", "--trials", "2", "--duration",
                                        "12", "--out", str(out_dir), input="y\nyes\nn\n",
                                        timeout=600, check=False)
        shim = json.loads(serve.communicate(timeout=60)[0])
    finally:
        station.stop()
    assert code == 1, (out, err[-3000:])
    # the questions: one per flight, asked before it moves; the third answered "n"
    assert err.count("[y/N]") == 3
    assert ("trial 2/2 (3/4) of nominal with PD on red: fly the return to the start, "
            "then the trial? [y/N]") in err
    # three flights: PD, the return, SAC; trial 2's return was asked for first, and not flown
    assert [f["ended"] for f in shim["flights"]] == ["flight ended"] * 3, shim["flights"]
    metas = sorted((json.loads((p / "run.json").read_text()) for p in station.runs.iterdir()
                    if (p / "run.json").is_file()), key=lambda m: m["requested_utc"])
    assert [(m["controller"], m["scenario"]) for m in metas] == [
        ("pd", "nominal"), ("pd", "return-to-start"), ("sac", "nominal")]
    assert all(m["state"] == "collected" and m["exit"] == 0 for m in metas)
    # the report, from the two trials, with the stop on record
    summary = json.loads((out_dir / "summary.json").read_text())
    assert "operator stopped before trial 2/2" in summary["spec"]["stopped"]
    assert set(summary["controllers"]) == {"pd", "sac"}
    for c in ("pd", "sac"):
        assert len(summary["controllers"][c]["trials"]) == 1
    assert (out_dir / "pd-stats.csv").is_file() and (out_dir / "sac-stats.csv").is_file()
