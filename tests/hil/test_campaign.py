"""CAMP-1..3: N-trial campaigns (hil.study.campaign): numpy's statistics, trials
reproduced alone by their seeds, outputs holding the same numbers."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from flightsw.config import default_config
from hil.cli import main as hil_main
from hil.study.campaign import (SERIES, CampaignSpec, run_campaign, run_trial, trial_draws,
                                write_outputs)
from hil.model.scenario import builtin_scenarios
from ground.campaign.stats import Campaign, ControllerStats, Trial

SPEC = CampaignSpec(duration_s=40.0)


@pytest.fixture(scope="module")
def campaign():
    """3 trials of 40 s of the fan scenario, PD and SAC, on two processes."""
    return run_campaign(default_config(), builtin_scenarios()["fan"], ("pd", "sac"), trials=3,
                        seed=11, spec=SPEC, jobs=2)


def test_the_statistics_are_numpys(campaign):
    """CAMP-1: mean and sample standard deviation (ddof = 1) at every sampled time, and
    the figures of merit from them."""
    for name, st in campaign.stats.items():
        stack = np.stack([tr.series for tr in st.trials])
        assert stack.shape == (3, len(SERIES), campaign.t.size)
        assert np.array_equal(st.mean, np.mean(stack, axis=0))
        assert np.array_equal(st.sd, np.std(stack, axis=0, ddof=1))
        steady = campaign.t >= 30.0
        err, sd = st.mean[0], st.sd[0]
        assert st.steady_max_of_mean_mm == err[steady].max()
        assert st.steady_max_of_upper_mm == (err + 3 * sd)[steady].max()
        assert st.steady_max_3sd_mm == (3 * sd)[steady].max()
        assert st.seeds == [11, 12, 13]
    # the trials differ (fan, noise, scatter), PD and SAC fly the same draws
    pd, sac = campaign.stats["pd"], campaign.stats["sac"]
    assert not np.array_equal(pd.trials[0].series, pd.trials[1].series)
    assert np.any(sac.mean[3:] != 0.0, axis=1).all() and np.all(pd.mean[3:] == 0.0)  # K_e: SAC


def test_a_trial_re_run_alone_gives_its_series_to_the_bit(campaign):
    """CAMP-2: the second SAC trial, flown here on its own from its seed."""
    tr = campaign.stats["sac"].trials[1]
    again = run_trial(default_config(), builtin_scenarios()["fan"], "sac", tr.seed, SPEC)
    assert again.seed == 12
    assert np.array_equal(again.t, tr.t) and np.array_equal(again.series, tr.series)
    assert again.steady_max_mm == tr.steady_max_mm


def test_a_trials_draws_are_its_seeds():
    scen = builtin_scenarios()["fan"]
    a, b, c = (trial_draws(scen, s, CampaignSpec()) for s in (5, 5, 6))
    assert a == b and a != c
    assert a.scenario.fan.seed != c.scenario.fan.seed
    assert a.pose_noise.seed != c.pose_noise.seed
    dx = np.array([trial_draws(scen, s, CampaignSpec()).scenario.initial_position_m[0]
                   for s in range(400)]) - scen.initial_position_m[0]
    assert np.std(dx, ddof=1) == pytest.approx(0.005, rel=0.15)
    # a scenario without a fan keeps none; no noise asked for, none drawn
    quiet = trial_draws(builtin_scenarios()["nominal"], 5, CampaignSpec(noise_m=0, noise_rad=0))
    assert quiet.scenario.fan is None and quiet.pose_noise is None


def test_the_outputs_hold_the_same_numbers(campaign, tmp_path):
    """CAMP-3: summary.json, the stats and trials CSVs and campaign.mat."""
    pytest.importorskip("scipy")
    from scipy.io import loadmat

    files = write_outputs(campaign, tmp_path, mat=True, make_figures=False)
    assert {f.name for f in files} == {"summary.json", "pd-stats.csv", "pd-trials.csv",
                                       "sac-stats.csv", "sac-trials.csv", "campaign.mat"}
    summ = json.loads((tmp_path / "summary.json").read_text())
    sac = campaign.stats["sac"]
    assert summ["trials"] == 3 and summ["seed"] == 11
    c = summ["controllers"]["sac"]
    assert c["steady_max_of_mean_mm"] == round(sac.steady_max_of_mean_mm, 4)
    assert [t["seed"] for t in c["trials"]] == [11, 12, 13]
    with open(tmp_path / "sac-stats.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0][:5] == ["t_s", "err_mm_mean", "err_mm_sd", "err_mm_lo3", "err_mm_hi3"]
    got = np.array(rows[1:], float)
    assert np.array_equal(got[:, 0], campaign.t) and np.array_equal(got[:, 1], sac.mean[0])
    assert np.array_equal(got[:, 2], sac.sd[0])
    assert np.array_equal(got[:, 3], sac.mean[0] - 3 * sac.sd[0])
    assert np.array_equal(got[:, 4], sac.mean[0] + 3 * sac.sd[0])
    trials = np.loadtxt(tmp_path / "sac-trials.csv", delimiter=",", skiprows=1)
    assert trials.shape == (3 * campaign.t.size, 2 + len(SERIES))
    assert np.array_equal(trials[:, 0], np.repeat([11, 12, 13], campaign.t.size))
    assert np.array_equal(trials[:campaign.t.size, 1], campaign.t)
    assert np.array_equal(trials[campaign.t.size:2 * campaign.t.size, 2:].T,
                          sac.trials[1].series)
    m = loadmat(tmp_path / "campaign.mat")
    assert np.array_equal(m["sac_mean"], sac.mean) and np.array_equal(m["sac_sd"], sac.sd)
    assert m["sac_seeds"].ravel().tolist() == [11, 12, 13]
    assert m["sac_trials"].shape == (3, len(SERIES), campaign.t.size)


def test_one_trial_has_no_spread_and_summary_json_stays_json(tmp_path):
    """N = 1: the sample standard deviation is undefined; NaN, not 0 (which would read
    as no dispersion), and null in summary.json (NaN is not JSON)."""
    t = np.arange(0.0, 40.0, 0.05)
    tr = Trial(7, "pd", t, np.ones((len(SERIES), t.size)), 1.0, 1.0, 1.0, [], 0.0)
    st = ControllerStats.of("pd", [tr])
    assert np.isnan(st.sd).all() and np.array_equal(st.mean, tr.series)
    assert st.steady_max_of_mean_mm == 1.0
    assert math.isnan(st.steady_max_of_upper_mm) and math.isnan(st.steady_max_3sd_mm)
    camp = Campaign("fan", 7, {}, t, {"pd": st}, 0.0, 1)
    write_outputs(camp, tmp_path, make_figures=False)
    summ = json.loads((tmp_path / "summary.json").read_text(),
                      parse_constant=lambda c: pytest.fail(f"{c} in summary.json"))
    assert summ["controllers"]["pd"]["steady_max_3sd_mm"] is None
    assert summ["controllers"]["pd"]["steady_max_of_mean_plus_3sd_mm"] is None


def test_the_command_runs_a_small_campaign(tmp_path, capsys):
    out = tmp_path / "c"
    assert hil_main(["campaign", "--scenario", "fan-unknown-mass", "--controller", "sac",
                     "--trials", "2", "--duration", "35", "--jobs", "1", "--seed", "3",
                     "--out", str(out)]) == 0
    stdout, err = capsys.readouterr()
    assert "fan-unknown-mass: 2 trials per controller, seeds 3..4" in stdout
    assert stdout.splitlines()[-2].startswith("SAC")
    assert "[2/2] fan-unknown-mass sac seed 4" in err
    summ = json.loads((out / "summary.json").read_text())
    assert list(summ["controllers"]) == ["sac"]
    assert summ["spec"]["duration_s"] == 35.0
    # bad counts and spreads: one line, exit status 2
    for bad, msg in ((["--trials", "0"], "--trials: expected an integer >= 1, got 0"),
                     (["--noise-m", "nan"], "--noise-m: expected a number >= 0, got nan"),
                     (["--scatter-deg", "-1"], "--scatter-deg: expected a number >= 0, got -1.0")):
        assert hil_main(["campaign", "--scenario", "fan", *bad, "--out", str(out)]) == 2
        assert msg in capsys.readouterr().err



def test_the_figures_draw_the_bands(campaign, tmp_path):
    """Figs. 5.8-5.16 in kind: each band is mean -+ 3 sigma of its series, the files
    are written (with matplotlib: the figures extra)."""
    from hil.study import figures

    if not figures.available():
        pytest.skip("matplotlib not installed")
    from matplotlib.collections import PolyCollection

    fig = figures.campaign_error_figure("fan", campaign.t, campaign.stats)
    a = fig.axes[0]
    bands = [c for c in a.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 2                                  # PD and SAC
    early = campaign.t < 30.0
    for band, st in zip(bands, campaign.stats.values()):
        ys = band.get_paths()[0].vertices[:, 1]
        hi = (st.mean[0] + 3 * st.sd[0])[early]
        lo = (st.mean[0] - 3 * st.sd[0])[early]
        assert np.isclose(ys.max(), max(hi.max(), lo.max()))
        assert np.isclose(ys.min(), min(hi.min(), lo.min()))
    figures.save(fig, tmp_path / "e")
    fig = figures.campaign_trajectory_figure("fan", campaign.t, campaign.stats,
                                             (1.752, 1.206), 0.8)
    from matplotlib.patches import Ellipse

    ells = [e for e in fig.axes[1].patches if isinstance(e, Ellipse)]
    assert len(fig.axes) == 2 and len(ells) == len(range(0, campaign.t.size, 10))  # every 0.5 s
    sac = campaign.stats["sac"]
    k = 40                                           # the fifth: t = 20 s
    assert ells[4].center == pytest.approx((sac.mean[2][k], sac.mean[1][k]))
    assert (ells[4].width, ells[4].height) == pytest.approx((6 * sac.sd[2][k], 6 * sac.sd[1][k]))
    figures.save(fig, tmp_path / "t")
    cfg = default_config()
    files = write_outputs(campaign, tmp_path / "all", cfg=cfg, formats=("png", "svg"))
    names = {f.name for f in files}
    for stem in ("trajectory", "error", "gains"):
        assert {f"{stem}.png", f"{stem}.svg"} <= names
        png = (tmp_path / "all" / f"{stem}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_hil_experiments_reports_the_table_and_the_three_checks(tmp_path, capsys):
    """The command's report and experiments.json hold the campaigns' figures (a short
    run: 2 trials of 35 s; whether the conclusions hold is for the full runs)."""
    from hil.study.experiments import SCENARIOS

    out = tmp_path / "ex"
    code = hil_main(["experiments", "--trials", "2", "--duration", "35", "--jobs", "2",
                     "--out", str(out), "--no-figures"])
    assert code in (0, 1)
    stdout = capsys.readouterr().out
    summ = json.loads((out / "experiments.json").read_text())
    assert list(summ["scenarios"]) == list(SCENARIOS) and summ["trials"] == 2
    assert [c["conclusion"] for c in summ["checks"]] == [1, 2, 3]
    assert code == (0 if all(c["passed"] for c in summ["checks"]) else 1)
    for s in SCENARIOS:
        assert (out / s / "summary.json").exists()
        for c in ("pd", "sac"):
            want = summ["scenarios"][s]["controllers"][c]["steady_max_of_mean_mm"]
            row = [line for line in stdout.splitlines()
                   if line.startswith(f"{s:<18}{c.upper():<5}")]
            assert len(row) == 1 and float(row[0].split()[2]) == pytest.approx(want, abs=0.006)
    for n, c in enumerate(summ["checks"], 1):
        assert f"({n}) {'PASS' if c['passed'] else 'FAIL'}  {c['text']}" in stdout
    assert hil_main(["experiments", "--trials", "1", "--out", str(out)]) == 2
    assert "--trials: expected an integer >= 2" in capsys.readouterr().err


# (mean, mean + 3 sigma, largest 3 sigma) per scenario and controller: hil experiments
# at N = 5 with the shipped fan
MEASURED = {
    ("nominal", "pd"): (1.41, 1.47, 0.10), ("nominal", "sac"): (4.43, 4.50, 0.13),
    ("unknown-mass", "pd"): (2.20, 2.25, 0.10), ("unknown-mass", "sac"): (4.41, 4.47, 0.11),
    ("fan", "pd"): (7.02, 8.35, 3.20), ("fan", "sac"): (5.64, 5.87, 0.90),
    ("fan-unknown-mass", "pd"): (7.80, 9.22, 3.24), ("fan-unknown-mass", "sac"): (5.63, 5.82, 0.90),
}


class _Figures:
    def __init__(self, table):
        self.table = table

    def figure(self, scenario, controller, what):
        return self.table[(scenario, controller)][("mean", "upper", "width").index(what)]


def _passed(**changes):
    from hil.study.experiments import checks

    table = dict(MEASURED)
    for key, (i, value) in changes.items():
        s, c = key.rsplit("_", 1)
        row = list(table[(s.replace("_", "-"), c)])
        row[i] = value
        table[(s.replace("_", "-"), c)] = tuple(row)
    return [c.passed for c in checks(_Figures(table))]


def test_the_three_checks_on_the_measured_figures_and_each_one_failing():
    """Each conclusion's check passes on the measured table and fails when one figure
    it rests on moves the wrong way (0 mean, 1 mean + 3 sigma, 2 largest 3 sigma)."""
    assert _passed() == [True, True, True]
    # 1: SAC's growth over nominal above PD's; SAC's mean + 3 sigma above PD's with the fan
    assert _passed(unknown_mass_sac=(1, 5.40)) == [False, True, True]
    assert _passed(fan_sac=(1, 8.40)) == [False, True, True]
    # 2: the fan below the mass; PD with both below the fan, or its width below either
    assert _passed(fan_pd=(1, 2.20)) == [False, False, True]
    assert _passed(fan_unknown_mass_pd=(1, 8.30)) == [True, False, True]
    assert _passed(fan_unknown_mass_pd=(2, 3.19)) == [True, False, True]
    assert _passed(unknown_mass_sac=(1, 5.83)) == [False, False, True]
    # 2 for SAC: both against the fan is printed, not checked (SAC adapts to the mass)
    assert _passed(fan_unknown_mass_sac=(2, 0.89)) == [True, True, True]
    # 3: PD's largest 3 sigma under twice SAC's in either fan scenario
    assert _passed(fan_sac=(2, 1.61)) == [True, True, False]
    assert _passed(fan_unknown_mass_sac=(2, 1.63)) == [True, True, False]
    assert _passed(fan_sac=(2, 1.60)) == [True, True, True]
