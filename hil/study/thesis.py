"""Chapter 4 reproduced: the eight simulations (four scenarios, PD and SAC each).

Every run uses the same flight configuration (the shipped Table 4.1 unless told
otherwise): no tuning per scenario. Runs are independent, so they go to a process pool.

Output folder::

    summary.json              list of run summaries (hil.study.results.summary)
    <scenario>-<pd|sac>.csv   time series, every ``csv_every``-th tick
    <scenario>.png            trajectory and tracking error, PD and SAC (matplotlib)
    nominal-transient.png     the first 15 s of the nominal runs (Fig. 4.4a)
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from flightsw.config import FlightConfig

from hil.study import figures
from hil.study.results import summary, write_csv, write_json
from hil.lockstep.runner import run_scenario
from hil.model.scenario import SCENARIO_NAMES, builtin_scenarios

__all__ = ["RUNS", "ThesisOutcome", "run_thesis", "run_one"]

RUNS: tuple[tuple[str, str], ...] = tuple((s, c) for s in SCENARIO_NAMES for c in ("pd", "sac"))


@dataclass
class ThesisOutcome:
    rows: list[dict]                 # summaries, in RUNS order
    out_dir: Path | None
    files: list[Path]
    wall_s: float


def run_one(cfg: FlightConfig, scenario_name: str, controller: str, out_dir: Path | None,
            csv_every: int) -> tuple[dict, figures.Trace, list[Path]]:
    """One run; writes its CSV when ``out_dir`` is given. Returns what the parent needs
    (summary, a decimated trace for the figures, files written)."""
    scen = builtin_scenarios()[scenario_name]
    res = run_scenario(cfg, scen, controller)
    files = []
    if out_dir is not None:
        files.append(write_csv(res, out_dir / f"{scenario_name}-{controller}.csv", csv_every))
    return summary(res), figures.Trace.of(res), files


def run_thesis(cfg: FlightConfig, out_dir: Path | None = None, *, jobs: int | None = None,
               csv_every: int = 25, make_figures: bool = True,
               progress: Callable[[str], None] | None = None) -> ThesisOutcome:
    """Run the eight simulations; write results into ``out_dir`` if given."""
    t0 = time.perf_counter()
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    jobs = jobs or min(len(RUNS), os.cpu_count() or 1)
    results: dict[tuple[str, str], tuple[dict, figures.Trace, list[Path]]] = {}
    say = progress or (lambda line: None)

    def done(key, value):
        results[key] = value
        row = value[0]
        say(f"[{len(results)}/{len(RUNS)}] {key[0]:<13} {key[1]:<4} steady max "
            f"{row['steady_max_mm']:6.2f} mm  RMS {row['steady_rms_mm']:5.2f} mm  "
            f"({row['wall_s']:.1f} s)")

    if jobs == 1:
        for key in RUNS:
            done(key, run_one(cfg, *key, out_dir, csv_every))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(run_one, cfg, *key, out_dir, csv_every): key for key in RUNS}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())

    rows = [results[key][0] for key in RUNS]
    files = [f for key in RUNS for f in results[key][2]]
    if out_dir is not None:
        files.insert(0, write_json(rows, out_dir / "summary.json"))
        if make_figures and figures.available():
            c, r = cfg.guidance.center_m, cfg.guidance.radius_m
            for scen in SCENARIO_NAMES:
                traces = [results[(scen, ctl)][1] for ctl in ("pd", "sac")]
                desc = builtin_scenarios()[scen].description
                files.append(figures.scenario_figure(out_dir / f"{scen}.png",
                                                     f"{scen}: {desc}", traces, c, r))
            traces = [results[("nominal", ctl)][1] for ctl in ("pd", "sac")]
            files.append(figures.transient_figure(out_dir / "nominal-transient.png",
                                                  "nominal: transient", traces))
    return ThesisOutcome(rows, out_dir, files, time.perf_counter() - t0)


def stderr_progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
