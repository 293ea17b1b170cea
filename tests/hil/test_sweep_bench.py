"""hil sweep bench: the command runs and prints its figures (their values are this
machine's and are not asserted: only that each way flew its trials, and the shapes)."""

from __future__ import annotations

import json

from flightsw.config import default_config
from hil.bench.sweep import format_bench, format_trial_times, run_bench, trial_times
from hil.cli import main as hil_main


def test_the_scale_out_bench_flies_its_trials_each_way(capsys):
    code = hil_main(["sweep", "bench", "--tasks", "2", "--duration", "31", "--no-dask",
                     "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and (out["tasks"], out["duration_s"]) == (2, 31.0)
    assert [(w["way"], w["workers"], w["trials"], w["failed"]) for w in out["ways"]] == [
        ("local, 1 process", 1, 2, 0), ("local, 2 processes", 2, 2, 0)]
    assert out["ways"][0]["efficiency"] == 1.0
    assert all(w["trials_per_s"] > 0 and w["trial_loop_s"] > 0 for w in out["ways"])
    table = format_bench(out)
    assert "local, 2 processes" in table and "efficiency" in table


def test_trial_times_before_and_after_side_by_side():
    t = trial_times(default_config(), duration_s=2.0, repeats=1)
    assert set(t["in_process"]) == {"python", "compiled"}
    py, co = t["in_process"]["python"], t["in_process"]["compiled"]
    for m in (py, co):
        assert 0 < m["ticks_s"] <= m["loop_s"] <= m["call_s"]
        assert m["tick_us"] > 0 and m["around_us"] > 0
    assert py["steady_max_mm"] != py["steady_max_mm"]        # 2 s: no steady state (NaN)
    assert set(t["wire"]) == {"sleeping", "busy_poll"}
    assert all(w["wall_s"] > 0 for w in t["wire"].values())
    lines = format_trial_times(t)
    assert lines[0].startswith("one trial, off-nominal PD, 2 s")
    assert any("(Python world)" in x and "(compiled world)" in x for x in lines)
    assert any("(sleeping)" in x and "(--busy-poll)" in x for x in lines)
