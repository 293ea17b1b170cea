"""Sweeps (the thesis' future work): chapter 5's campaigns over a design of
parameters, on a local pool or a Dask cluster, the results in Parquet, resumable, and
the maps of where SAC beats PD. :mod:`.spec` (the file, the points, their keys),
:mod:`.store` (the results), :mod:`.run` (flying it), :mod:`.report` (the maps)."""

from hil.study.sweep.run import SweepRun, plan_tasks, run_sweep, run_task
from hil.study.sweep.spec import SweepSpec, code_version, load_sweep, parse_sweep, trial_key
from hil.study.sweep.store import METRICS, ResultStore

__all__ = ["SweepSpec", "SweepRun", "ResultStore", "METRICS", "load_sweep", "parse_sweep",
           "plan_tasks", "run_sweep", "run_task", "code_version", "trial_key"]
