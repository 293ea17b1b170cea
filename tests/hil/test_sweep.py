"""SWP-1..4, SWP-7: hil sweep's file, designs, keys, store and report; a small sweep
flown on the local pool, interrupted and resumed; the map of where SAC loses.
(SWP-5, SWP-6 on a real Dask cluster: tests/e2e/test_sweep_dask.py.)"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flightsw.config import default_config, with_overrides
from flightsw.schema import ConfigError
from hil.cli import main as hil_main
from hil.study.sweep import ResultStore, parse_sweep, plan_tasks, run_sweep, run_task, trial_key
from hil.study.sweep.report import point_figures, write_report

GRID = """
[sweep]
name = "period-mass"
scenario = "off-nominal"
trials = 1
[sweep.fixed]
"scenario.perturbation.amplitude_n" = 0.2
"scenario.perturbation.bias_n" = 0.1
"scenario.perturbation.direction_deg" = 45.0
[[sweep.parameter]]
key = "scenario.perturbation.period_s"
values = [7.0, 30.0]
[[sweep.parameter]]
key = "scenario.mass_kg"
values = [17.24, 35.0]
"""


def _spec(body: str, head: str = '[sweep]\nname = "s"\n'):
    return parse_sweep(head + body, "s.toml")


@pytest.mark.parametrize("body, message", [
    ('design = "random"\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\n',
     "s.toml: sweep.design: expected one of 'grid', 'lhs', 'list', got 'random'"),
    ('controllers = ["pd", "lqr"]\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\n',
     "s.toml: sweep.controllers: expected a list of 'pd' and/or 'sac', each once, got "
     "['pd', 'lqr']"),
    ('trials = 0\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\n',
     "s.toml: sweep.trials: expected an integer in [1, 10000], got 0"),
    ('[[sweep.parameter]]\nkey = "mass_kg"\nvalues = [1.0]\n',
     "s.toml: sweep.parameter[0].key: expected 'scenario.<key>' or 'config.<section>.<key>', "
     "got 'mass_kg'"),
    ('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = []\n',
     "s.toml: sweep.parameter[0].values: expected a non-empty list of finite numbers, got []"),
    ('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nmin = 2.0\nmax = 1.0\nn = 3\n',
     "s.toml: sweep.parameter[0].min: expected min and max, finite numbers, min <= max, "
     "got 2.0 and 1.0"),
    ('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\nstep = 1\n',
     "s.toml: sweep.parameter[0].step: expected one of: key, values, min, max, n, got 'step'"),
    ('design = "lhs"\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\nmin = 1.0\nmax = 2.0\n',
     "s.toml: sweep.samples: expected the number of points, with the design 'lhs', got nothing"),
    ('design = "list"\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\n'
     '[[sweep.point]]\n"scenario.inertia_zz_kgm2" = 1.0\n',
     "s.toml: sweep.point[0]: expected a value for each parameter (scenario.mass_kg), got no "
     "'scenario.mass_kg'"),
    ('colour = 1\n', "s.toml: sweep.colour: expected one of: controllers, design, duration_s, "
     "fixed, group, name, parameter, point, samples, scenario, seed, trials, got 'colour'"),
    ('', "s.toml: sweep.parameter: expected an array of tables ([[sweep.parameter]]), at "
     "least one, got []"),
])
def test_a_specs_errors_name_the_key_the_expected_and_the_actual(body, message):
    """SWP-1."""
    with pytest.raises(ConfigError) as e:
        _spec(body)
    assert str(e.value) == message


def test_a_points_bad_value_is_refused_naming_the_point_and_the_key():
    s = _spec('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [17.0, -1.0]\n')
    with pytest.raises(ConfigError, match=r"sweep point 1: scenario.mass_kg: expected a "
                                          r"number > 0 \(kg\), got -1.0"):
        s.points(default_config())
    s = _spec('[[sweep.parameter]]\nkey = "config.control.pd.kp"\nvalues = [-1.0]\n')
    with pytest.raises(ConfigError, match=r"sweep point 0: override: control.pd.kp: "
                                          r"expected a number in \[0, 1000\]"):
        s.points(default_config())


def test_the_designs():
    """SWP-2: the grid is the product; the Latin hypercube one sample per stratum and
    parameter, seeded; the list its points."""
    g = _spec('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [17.0, 35.0]\n'
              '[[sweep.parameter]]\nkey = "scenario.perturbation.period_s"\nmin = 5.0\n'
              'max = 15.0\nn = 3\n').designed()
    assert g == [{"scenario.mass_kg": m, "scenario.perturbation.period_s": p}
                 for m in (17.0, 35.0) for p in (5.0, 10.0, 15.0)]
    body = ('design = "lhs"\nsamples = 10\nseed = 4\n[[sweep.parameter]]\n'
            'key = "scenario.mass_kg"\nmin = 10.0\nmax = 30.0\n[[sweep.parameter]]\n'
            'key = "config.control.pd.kp"\nmin = 0.0\nmax = 1.0\n')
    h = _spec(body).designed()
    assert h == _spec(body).designed() and len(h) == 10
    for key, lo, hi in (("scenario.mass_kg", 10.0, 30.0), ("config.control.pd.kp", 0.0, 1.0)):
        strata = sorted(int((p[key] - lo) / (hi - lo) * 10) for p in h)
        assert strata == list(range(10))
    assert _spec(body.replace("seed = 4", "seed = 5")).designed() != h
    lst = _spec('design = "list"\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\n'
                '[[sweep.point]]\n"scenario.mass_kg" = 20\n[[sweep.point]]\n'
                '"scenario.mass_kg" = 30.5\n').designed()
    assert lst == [{"scenario.mass_kg": 20.0}, {"scenario.mass_kg": 30.5}]


def test_a_points_key_is_what_decides_its_trials():
    """SWP-3: the values, fixed values, the configuration and the code's version change
    it; the sweep's name and its other points do not."""
    cfg = default_config()
    base = _spec(GRID.split("\n", 3)[3], head='[sweep]\nname = "a"\n')
    keys = [p.key for p in base.points(cfg, version="1.0")]
    assert len(set(keys)) == 4
    assert [p.key for p in base.points(cfg, version="1.0")] == keys
    renamed = _spec(GRID.split("\n", 3)[3], head='[sweep]\nname = "b"\n')
    assert [p.key for p in renamed.points(cfg, version="1.0")] == keys
    assert [p.key for p in base.points(cfg, version="1.1")][0] != keys[0]
    other = with_overrides(cfg, **{"control.pd.kp": 0.03})
    assert base.points(other, version="1.0")[0].key != keys[0]
    fewer = _spec(GRID.split("\n", 3)[3].replace("values = [7.0, 30.0]", "values = [7.0]"),
                  head='[sweep]\nname = "a"\n')
    assert [p.key for p in fewer.points(cfg, version="1.0")] == [keys[0], keys[1]]
    changed = _spec(GRID.split("\n", 3)[3].replace('"scenario.perturbation.bias_n" = 0.1',
                                                   '"scenario.perturbation.bias_n" = 0.11'),
                    head='[sweep]\nname = "a"\n')
    assert changed.points(cfg, version="1.0")[0].key != keys[0]


def _row(key, controller="pd", seed=0, steady=1.0, point="p"):
    return {"sweep": "s", "point": point, "point_index": 0, "controller": controller,
            "seed": seed, "trial_key": key, "steady_max_mm": steady}


def test_the_store_records_a_trial_once_and_a_part_whole(tmp_path):
    """SWP-4."""
    st = ResultStore(tmp_path)
    assert st.write([_row("a"), _row("b")]) == 2
    assert st.write([_row("b"), _row("c"), _row("c")]) == 1
    (st.folder / ".part-x.tmp").write_bytes(b"half a file")    # a write cut short
    again = ResultStore(tmp_path)
    assert again.done() == {"a", "b", "c"}
    assert sorted(again.table().column("trial_key").to_pylist()) == ["a", "b", "c"]


def test_the_report_s_advantage_is_pds_mean_over_sacs(tmp_path):
    """SWP-7: over the trials on record; SAC loses under 1."""
    (tmp_path / "spec.json").write_text(json.dumps({
        "name": "s", "controllers": ["pd", "sac"], "trials": 2, "parameters": ["scenario.mass_kg"],
        "points": [{"index": 0, "key": "p0", "values": {"scenario.mass_kg": 17.0}},
                   {"index": 1, "key": "p1", "values": {"scenario.mass_kg": 35.0}}]}))
    st = ResultStore(tmp_path)
    st.write([_row("p0:pd:0", "pd", 0, 10.0, "p0"), _row("p0:pd:1", "pd", 1, 12.0, "p0"),
              _row("p0:sac:0", "sac", 0, 5.0, "p0"), _row("p0:sac:1", "sac", 1, 6.0, "p0"),
              _row("p1:pd:0", "pd", 0, 10.0, "p1"), _row("p1:sac:0", "sac", 0, 14.0, "p1")])
    _, pts = point_figures(tmp_path)
    assert pts[0].mean == {"pd": 11.0, "sac": 5.5} and pts[0].advantage == 2.0
    assert pts[0].sd["pd"] == pytest.approx(np.std([10.0, 12.0], ddof=1))
    assert not pts[0].sac_loses
    assert pts[1].advantage == pytest.approx(10.0 / 14.0) and pts[1].sac_loses
    assert math.isnan(pts[1].sd["pd"])
    files = write_report(tmp_path, make_figures=True)
    rows = (tmp_path / "points.csv").read_text().splitlines()
    assert rows[0].split(",")[-2:] == ["advantage", "sac_loses"]
    assert rows[2].split(",")[-1] == "1" and rows[1].split(",")[-1] == "0"
    assert any(f.name == "map-scenario.mass_kg.png" for f in files)


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    """The small grid of the issue: periods 7 s and 30 s, masses 17.24 and 35 kg, the
    perturbation 0.2 N, bias 0.1 N, towards 45 deg; one trial per point and
    controller, on two local processes."""
    out = tmp_path_factory.mktemp("grid")
    spec = parse_sweep(GRID)
    run = run_sweep(spec, default_config(), out, jobs=2)
    return spec, out, run


def test_the_map_has_sac_losing_at_a_short_period_on_a_heavy_platform(grid_run):
    spec, out, run = grid_run
    assert (run.trials, run.before, run.flown, run.failed) == (8, 0, 8, {})
    _, pts = point_figures(out)
    loses = {(p.values["scenario.perturbation.period_s"], p.values["scenario.mass_kg"])
             for p in pts if p.sac_loses}
    at = {(p.values["scenario.perturbation.period_s"], p.values["scenario.mass_kg"]): p
          for p in pts}
    # the point: 35 kg, 7 s: SAC about 13.9 mm against PD's 10.0
    assert (7.0, 35.0) in loses
    assert at[7.0, 35.0].mean["sac"] == pytest.approx(13.9, abs=0.1)
    assert at[7.0, 35.0].mean["pd"] == pytest.approx(10.0, abs=0.1)
    # and the other side of the map: a slow perturbation on the heavy platform, SAC ahead
    assert (30.0, 35.0) not in loses and at[30.0, 35.0].advantage > 1.05
    # the short period is where SAC does worst, at either mass
    for m in (17.24, 35.0):
        assert at[7.0, m].advantage < at[30.0, m].advantage - 0.2
    files = write_report(out)
    assert (out / "map-scenario.perturbation.period_s--scenario.mass_kg.png") in files


def test_the_thesis_off_nominal_point_has_sac_ahead(tmp_path):
    """The thesis' off-nominal scenario as a one-point list sweep (its own values)."""
    spec = parse_sweep('[sweep]\nname = "thesis"\nscenario = "off-nominal"\ndesign = "list"\n'
                       '[[sweep.parameter]]\nkey = "scenario.mass_kg"\n'
                       '[[sweep.point]]\n"scenario.mass_kg" = 26.37\n')
    run_sweep(spec, default_config(), tmp_path, jobs=2)
    _, (p,) = point_figures(tmp_path)
    assert p.advantage > 1.3 and not p.sac_loses


def test_an_interrupted_sweep_resumed_flies_only_what_is_missing(tmp_path):
    """SWP-6's local half: stopped after one task, then run again: the rest only, and
    each trial once; a third run flies nothing."""
    spec = parse_sweep('[sweep]\nname = "r"\nscenario = "nominal"\ntrials = 2\ngroup = 1\n'
                       'duration_s = 31.0\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\n'
                       'values = [17.24, 20.0]\n')
    first = run_sweep(spec, default_config(), tmp_path, jobs=1, stop_after=3)
    assert (first.trials, first.flown) == (8, 3)
    second = run_sweep(spec, default_config(), tmp_path, jobs=2)
    assert (second.before, second.flown, second.failed) == (3, 5, {})
    keys = ResultStore(tmp_path).table().column("trial_key").to_pylist()
    assert sorted(keys) == sorted({trial_key(p.key, c, s) for p in spec.points(default_config())
                                   for c in ("pd", "sac") for s in (0, 1)})
    third = run_sweep(spec, default_config(), tmp_path, jobs=2)
    assert (third.before, third.flown) == (8, 0)
    assert plan_tasks(spec, spec.points(default_config()), ResultStore(tmp_path).done()) == []


def test_the_command(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text('[sweep]\nname = "c"\nscenario = "nominal"\nduration_s = 31.0\n'
                    '[[sweep.parameter]]\nkey = "config.control.pd.kp"\nvalues = [0.02, 0.03]\n')
    out = tmp_path / "out"
    assert hil_main(["sweep", str(path), "--out", str(out), "--jobs", "1", "--json"]) == 0
    summ = json.loads(capsys.readouterr().out)
    assert summ["trials"] == 4 and summ["flown"] == 4 and summ["where"] == "local pool of 1"
    assert hil_main(["sweep", "report", str(out)]) == 0
    assert "advantage" in capsys.readouterr().out
    assert hil_main(["sweep", str(path), "--jobs", "2", "--scheduler", "tcp://h:1"]) == 2
    assert "--jobs: expected none with --scheduler" in capsys.readouterr().err
    assert hil_main(["sweep", "report", str(tmp_path)]) == 2
    assert "report: expected a sweep's output folder (with spec.json)" in capsys.readouterr().err


@pytest.mark.parametrize("body, message", [
    ('[[sweep.parameter]]\nkey = "scenario.name"\nvalues = [1.0]\n',
     "sweep.parameter[0].key: expected a key a sweep may set (the sweep names each point's "
     "scenario), got 'scenario.name'"),
    ('[[sweep.parameter]]\nkey = "scenario.pose_noise.attitude_rad"\nvalues = [0.1]\n',
     "sweep.parameter[0].key: expected a key a sweep may set (each trial draws its pose noise"),
    ('[[sweep.parameter]]\nkey = "scenario.fan.seed"\nvalues = [1.0]\n',
     "expected a key a sweep may set (each trial draws its own (its seed))"),
    ('[sweep.fixed]\n"scenario.duration_s" = 60.0\n[[sweep.parameter]]\n'
     'key = "scenario.mass_kg"\nvalues = [1.0]\n',
     "sweep.fixed.\"scenario.duration_s\": expected a key a sweep may set (a trial's length "
     "is sweep.duration_s)"),
    ('[sweep.fixed]\n"scenario.perturbation" = 1.0\n[[sweep.parameter]]\n'
     'key = "scenario.perturbation.period_s"\nvalues = [7.0]\n',
     "sweep.parameter: expected keys none of which holds another, got 'scenario.perturbation' "
     "and 'scenario.perturbation.period_s'"),
    ('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\nmin = 1.0\n',
     "sweep.parameter[0].min: expected values, or min, max and n (grid); min and max (lhs); "
     "none (list: the points give them), got min with the design 'grid'"),
    ('design = "lhs"\nsamples = 3\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\nmin = 1.0\n'
     'max = 2.0\nn = 3\n', "sweep.parameter[0].n: expected values, or min, max and n"),
    ('samples = 3\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\n',
     "sweep.samples: expected none unless design = 'lhs', got 3"),
    ('duration_s = 30.0\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\n',
     "sweep.duration_s: expected more than 30 s (a trial's figures are its steady state's, "
     "from 30 s), got 30.0"),
])
def test_what_a_sweep_may_not_set_is_refused_before_it_flies(body, message):
    """SWP-1: keys that would be keyed and then not flown (a trial's own draws, the
    sweep's own), keys inside keys, settings that do not apply, a run with no steady
    state."""
    with pytest.raises(ConfigError) as e:
        _spec(body)
    assert message in str(e.value)


def test_a_design_with_a_point_twice_is_refused():
    s = _spec('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nmin = 20.0\nmax = 20.0\nn = 2\n')
    with pytest.raises(ConfigError, match=r"sweep point 1: expected a point not in the design "
                                          r"already, got the values of point 0"):
        s.points(default_config())
    # -0.0 and 0.0 are one value
    s = _spec('[[sweep.parameter]]\nkey = "scenario.perturbation.phase_deg"\nvalues = [-0.0, 0.0]\n',
              head='[sweep]\nname = "s"\nscenario = "perturbation"\n')
    with pytest.raises(ConfigError, match="sweep point 1: expected a point not in the design"):
        s.points(default_config())


def test_one_writer_at_a_time_and_a_key_once_on_read(tmp_path):
    from hil.study.sweep.store import StoreBusy

    a, b = ResultStore(tmp_path), ResultStore(tmp_path)
    a.lock()
    try:
        with pytest.raises(StoreBusy, match="another sweep is writing to it"):
            b.lock()
    finally:
        a.unlock()
    b.lock()
    b.unlock()
    # parts from two writers of old, one key in both: read once
    import pyarrow as pa
    import pyarrow.parquet as pq

    for name in ("part-a.parquet", "part-b.parquet"):
        pq.write_table(pa.Table.from_pylist([_row("k", steady=1.0), _row(name, steady=2.0)]),
                       a.folder / name)
    keys = ResultStore(tmp_path).table().column("trial_key").to_pylist()
    assert sorted(keys) == ["k", "part-a.parquet", "part-b.parquet"]


def test_a_worker_with_other_code_refuses_its_task():
    from hil.study.sweep.run import plan_tasks, run_task

    spec = parse_sweep(GRID)
    task = plan_tasks(spec, spec.points(default_config()), set(), version="0.0+other")[0]
    with pytest.raises(RuntimeError, match=r"this worker's code \(.*\) is not the sweep's "
                                           r"\(0.0\+other\)"):
        run_task(task)


def test_the_map_of_three_parameters_marks_a_loss_beside_a_point_not_flown(tmp_path):
    """Worst over the third parameter: a point with no SAC trial yet does not hide one
    where SAC loses."""
    pts = [{"index": i, "key": f"p{i}", "values": {"a": 1.0, "b": 1.0, "c": float(i)}}
           for i in range(2)]
    (tmp_path / "spec.json").write_text(json.dumps({
        "name": "s", "controllers": ["pd", "sac"], "trials": 1, "parameters": ["a", "b", "c"],
        "points": pts}))
    ResultStore(tmp_path).write([_row("p0:pd:0", "pd", 0, 10.0, "p0"),
                                 _row("p1:pd:0", "pd", 0, 10.0, "p1"),
                                 _row("p1:sac:0", "sac", 0, 20.0, "p1")])
    from hil.study.sweep import report

    _, figs = report.point_figures(tmp_path)
    cells = {}
    for p in figs:
        cells.setdefault((p.values["a"], p.values["b"]), []).append(p.advantage)
    assert math.isnan(cells[1.0, 1.0][0]) and cells[1.0, 1.0][1] == 0.5
    assert write_report(tmp_path)         # draws: the (a, b) cell is a loss, 0.5


def test_a_lost_local_worker_is_a_new_pool_not_a_failed_sweep(tmp_path, monkeypatch):
    """A pool worker dies (os._exit) in its first task: the pool is rebuilt, the tasks
    not back go to it, and every trial is on record once, none failed."""
    import hil.study.sweep.run as run_mod

    marker = tmp_path / "died"
    monkeypatch.setattr(run_mod, "run_task", _dies_once)
    monkeypatch.setenv("SWEEP_TEST_DIE_MARKER", str(marker))
    spec = parse_sweep('[sweep]\nname = "k"\nscenario = "nominal"\ngroup = 1\n'
                       'duration_s = 31.0\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\n'
                       'values = [17.24, 20.0]\n')
    run = run_sweep(spec, default_config(), tmp_path / "out", jobs=2)
    assert marker.exists() and run.failed == {} and run.flown == 4
    assert len(ResultStore(tmp_path / "out").table()) == 4


def test_a_scheduler_that_cannot_be_reached_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    import hil.study.sweep.run as run_mod

    monkeypatch.setattr(run_mod, "CONNECT_TIMEOUT_S", 1.0)
    spec = parse_sweep(GRID)
    with pytest.raises(ConnectionError, match=r"--scheduler: cannot reach tcp://127.0.0.1:9 "):
        run_sweep(spec, default_config(), tmp_path, scheduler="tcp://127.0.0.1:9")


def _dies_once(task):
    """A pool worker's task that kills its process the first time (a marker file says
    it has), then flies as run_task does. Module level: the pool pickles it by name."""
    import os

    marker = os.environ["SWEEP_TEST_DIE_MARKER"]
    if not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write("x")
        os._exit(3)
    return _REAL_RUN_TASK(task)


_REAL_RUN_TASK = run_task      # the real one (the test above replaces the module's)


# -- what a mutation run found untested ------------------------------------------------

def test_the_latin_hypercube_pairs_its_strata_at_random():
    h = _spec('design = "lhs"\nsamples = 10\nseed = 4\n[[sweep.parameter]]\n'
              'key = "scenario.mass_kg"\nmin = 10.0\nmax = 30.0\n[[sweep.parameter]]\n'
              'key = "config.control.pd.kp"\nmin = 0.0\nmax = 1.0\n').designed()
    a = [int((p["scenario.mass_kg"] - 10.0) / 20.0 * 10) for p in h]
    b = [int(p["config.control.pd.kp"] * 10) for p in h]
    assert a != b and a != list(range(10))


def test_the_key_holds_the_base_scenario_the_campaign_and_minus_zero_is_zero():
    """SWP-3."""
    cfg = default_config()
    body = '[[sweep.parameter]]\nkey = "scenario.perturbation.phase_deg"\nvalues = [{}]\n'
    head = '[sweep]\nname = "s"\nscenario = "{}"\n'
    k = lambda scen, v, extra="": _spec(body.format(v), head.format(scen) + extra).points(  # noqa: E731
        cfg, version="1")[0]
    assert k("perturbation", "-0.0").key == k("perturbation", "0.0").key
    assert k("perturbation", "-0.0").values == {"scenario.perturbation.phase_deg": 0.0}
    assert k("perturbation", "0.0").key != k("off-nominal", "0.0").key
    assert (k("perturbation", "0.0", "duration_s = 60.0\n").key
            != k("perturbation", "0.0", "duration_s = 90.0\n").key)


@pytest.mark.parametrize("body, message", [
    ('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [1.0]\n'
     '[[sweep.parameter]]\nkey = "scenario.mass_kg"\nvalues = [2.0]\n',
     "sweep.parameter[1].key: expected a key not swept by an earlier parameter, got "
     "'scenario.mass_kg'"),
    ('[sweep.fixed]\n"scenario.mass_kg" = 20.0\n[[sweep.parameter]]\nkey = "scenario.mass_kg"\n'
     'values = [1.0]\n', 'sweep.fixed."scenario.mass_kg": expected a key not also swept'),
    ('[[sweep.parameter]]\nkey = "scenario.mass_kg"\nmin = 1.0\nmax = 2.0\nn = 101\n'
     '[[sweep.parameter]]\nkey = "scenario.inertia_zz_kgm2"\nmin = 1.0\nmax = 2.0\nn = 101\n'
     '[[sweep.parameter]]\nkey = "config.control.pd.kp"\nmin = 0.0\nmax = 1.0\nn = 101\n',
     "sweep.parameter: expected a design of at most 1000000 points, got 1030301"),
])
def test_more_a_spec_refuses(body, message):
    """SWP-1."""
    with pytest.raises(ConfigError) as e:
        _spec(body)
    assert message in str(e.value)


def test_the_lock_reads_what_is_on_record_afresh(tmp_path):
    a, b = ResultStore(tmp_path), ResultStore(tmp_path)
    assert b.done() == set()
    a.write([_row("a")])
    b.lock()
    try:
        assert b.write([_row("a")]) == 0 and b.done() == {"a"}
    finally:
        b.unlock()


def test_seeds_from_the_sweeps_and_stop_after_on_the_pool_and_before_counts_its_own(tmp_path):
    spec = parse_sweep('[sweep]\nname = "r"\nscenario = "nominal"\ntrials = 2\nseed = 5\n'
                       'group = 1\nduration_s = 31.0\n[[sweep.parameter]]\n'
                       'key = "scenario.mass_kg"\nvalues = [17.24, 20.0]\n')
    tasks = plan_tasks(spec, spec.points(default_config()), set())
    assert sorted({t.seeds for t in tasks}) == [(5,), (6,)]
    ResultStore(tmp_path).write([_row("another sweep's trial")])
    run = run_sweep(spec, default_config(), tmp_path, jobs=2, stop_after=1)
    assert run.flown == 1 and run.before == 0
    seeds = set(ResultStore(tmp_path).table().column("seed").to_pylist())
    assert seeds <= {5, 6, 0}


def test_a_tie_is_not_a_loss_and_a_trial_with_no_steady_state_is_not_counted(tmp_path):
    from hil.study.sweep.report import PointFigures

    assert PointFigures(0, "k", {}, {}, {"pd": 5.0, "sac": 5.0}, {}).sac_loses is False
    (tmp_path / "spec.json").write_text(json.dumps({
        "name": "s", "controllers": ["pd", "sac"], "trials": 2, "parameters": ["a"],
        "points": [{"index": 0, "key": "p1", "values": {"a": 1.0}}]}))
    ResultStore(tmp_path).write([_row("p1:pd:0", "pd", 0, 10.0, "p1"),
                                 _row("p1:sac:0", "sac", 0, 20.0, "p1"),
                                 _row("p1:sac:1", "sac", 1, math.nan, "p1")])
    _, (p,) = point_figures(tmp_path)
    assert p.n["sac"] == 1 and p.advantage == 0.5


def test_the_three_parameter_map_marks_the_loss(tmp_path):
    """The (a, b) cell's worst over c is the loss (0.50), beside c's point not flown."""
    test_the_map_of_three_parameters_marks_a_loss_beside_a_point_not_flown(tmp_path)
    from ground import figstyle
    from hil.study.sweep import report

    meta, figs = report.point_figures(tmp_path)
    with figstyle.styled() as plt:
        fig = report._map(plt, figs, ("a", "b"), meta)
        assert [t.get_text() for t in fig.axes[0].texts] == ["0.50"]
        plt.close(fig)


def test_the_commands_exit_status_when_a_task_fails_or_the_folder_is_busy(tmp_path, capsys,
                                                                          monkeypatch):
    import hil.study.sweep.run as run_mod

    path = tmp_path / "s.toml"
    path.write_text('[sweep]\nname = "c"\nscenario = "nominal"\nduration_s = 31.0\n'
                    'controllers = ["pd"]\n[[sweep.parameter]]\nkey = "config.control.pd.kp"\n'
                    'values = [0.02]\n')
    out = tmp_path / "out"

    def fails(task):
        raise ValueError("no")

    monkeypatch.setattr(run_mod, "run_task", fails)
    assert hil_main(["sweep", str(path), "--out", str(out), "--jobs", "1", "--json",
                     "--no-report"]) == 1
    summ = json.loads(capsys.readouterr().out)
    assert list(summ["failed_tasks"].values()) == ["ValueError: no"]
    holder = ResultStore(out)
    holder.lock()
    try:
        assert hil_main(["sweep", str(path), "--out", str(out), "--jobs", "1", "--json"]) == 1
        err = json.loads(capsys.readouterr().out)
        assert err["code"] == "busy" and "another sweep is writing to it" in err["error"]
    finally:
        holder.unlock()
