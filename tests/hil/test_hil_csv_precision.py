"""hil's CSV of a run (write_csv, ``hil run --out``) gives every value back to the bit,
as ``flightsw log csv`` does: %.10g cut the record's Unix pose times to 0.1 s."""

from __future__ import annotations

import numpy as np

from flightsw.config import default_config
from hil.lockstep.runner import run_scenario
from hil.model.scenario import builtin_scenarios
from hil.study.results import csv_columns, write_csv


def test_the_csv_of_a_run_is_exact(tmp_path):
    res = run_scenario(default_config(), builtin_scenarios()["nominal"], "pd", duration_s=0.5)
    path = write_csv(res, tmp_path / "run.csv")
    lines = path.read_text().splitlines()
    assert lines[0].split(",") == csv_columns(res)
    back = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    keep = [i for i, n in enumerate(res.names) if n != "t"]
    want = np.column_stack([res.t, res.true, res.force, res.error_m, res.record[:, keep]])
    assert back.shape == want.shape
    assert back.view(np.uint64).tobytes() == want.view(np.uint64).tobytes()
    # and the values it cut: the record's times and the tracking error's small digits
    assert len(np.unique(back[:, csv_columns(res).index("t")])) == len(res.t)
