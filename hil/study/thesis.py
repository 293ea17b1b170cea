"""Chapter 4 reproduced: the eight simulations (four scenarios, PD and SAC each).

Every run uses the same flight configuration (the shipped Table 4.1 unless told
otherwise): no tuning per scenario. Runs are independent, so they go to a process pool.

Output folder::

    summary.json              list of run summaries (hil.study.results.summary)
    <scenario>-<pd|sac>.csv   time series, every ``csv_every``-th tick
    <scenario>.png            trajectory and tracking error, PD and SAC (matplotlib;
                              .pdf, .svg as well or instead with formats=)
    nominal-transient.png     the nominal runs' transient into the steady state (Fig. 4.4a)

and with ``mat_dir`` (``hil thesis --mat DIR``) ``<scenario>-<pd|sac>.mat`` there: every
tick, in the layout of ``flightsw log export --format mat`` (hil.study.results.write_mat).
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

from hil.model import compiled
from hil.study import figures
from hil.study.results import summary, write_csv, write_json, write_mat
from hil.lockstep.runner import run_scenario
from hil.model.metrics import mm_text
from hil.model.scenario import SCENARIO_NAMES, builtin_scenarios

__all__ = ["RUNS", "ThesisOutcome", "run_thesis", "run_one", "mat_path"]

RUNS: tuple[tuple[str, str], ...] = tuple((s, c) for s in SCENARIO_NAMES for c in ("pd", "sac"))


def mat_path(mat_dir: Path, scenario_name: str, controller: str) -> Path:
    """Where ``hil thesis --mat DIR`` writes one run's .mat."""
    return Path(mat_dir) / f"{scenario_name}-{controller}.mat"


@dataclass
class ThesisOutcome:
    rows: list[dict]                 # summaries, in RUNS order
    out_dir: Path | None
    files: list[Path]
    wall_s: float


# A worker's view of the ticks done per run (a shared array, handed over when the worker
# starts: see run_thesis), or None.
_ticks_done = None


def _init_worker(ticks_done) -> None:
    global _ticks_done
    _ticks_done = ticks_done


def run_one(cfg: FlightConfig, scenario_name: str, controller: str, out_dir: Path | None,
            csv_every: int, slot: int | None = None, mat_dir: Path | None = None,
            mat_force: bool = False) -> tuple[dict, figures.Trace, list[Path]]:
    """One run; writes its CSV when ``out_dir`` is given, its every tick as
    ``mat_dir``/SCENARIO-CONTROLLER.mat when that is (an existing one replaced only
    with ``mat_force``: ExportError otherwise). Returns what the parent needs
    (summary, a decimated trace for the figures, files written). With ``slot`` (and a
    shared array from run_thesis) it counts its ticks done there as it flies."""
    scen = builtin_scenarios()[scenario_name]
    counts = _ticks_done

    def moved(k, n):
        counts[slot] = k

    res = run_scenario(cfg, scen, controller,
                       progress=moved if counts is not None and slot is not None else None)
    files = []
    if out_dir is not None:
        files.append(write_csv(res, out_dir / f"{scenario_name}-{controller}.csv", csv_every))
    if mat_dir is not None:      # here, in the worker: the parent never holds the series
        files.append(write_mat(res, cfg, mat_path(mat_dir, scenario_name, controller),
                               mat_force))
    return summary(res), figures.Trace.of(res), files


def run_thesis(cfg: FlightConfig, out_dir: Path | None = None, *, jobs: int | None = None,
               csv_every: int = 25, make_figures: bool = True,
               progress: Callable[[str], None] | None = None,
               formats: tuple[str, ...] = ("png",),
               ticks: Callable[[int, int], None] | None = None,
               mat_dir: Path | None = None, mat_force: bool = False) -> ThesisOutcome:
    """Run the eight simulations; write results into ``out_dir`` if given (figures in
    each of ``formats``: png, pdf, svg); with ``mat_dir``, each run's every tick as
    .mat there (hil.study.results.write_mat; one there already is an ExportError from
    its run unless ``mat_force``: check :func:`mat_path` first to refuse before flying).

    ``progress(line)``: one line per run done. ``ticks(done, total)``: the ticks flown
    so far over all eight runs, about every 0.2 s from a thread of this process (the
    workers count into a shared array; without ``ticks`` nothing is counted).
    """
    global _ticks_done
    t0 = time.perf_counter()
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    if mat_dir is not None:
        mat_dir.mkdir(parents=True, exist_ok=True)
    jobs = jobs or min(len(RUNS), os.cpu_count() or 1)
    results: dict[tuple[str, str], tuple[dict, figures.Trace, list[Path]]] = {}
    say = progress or (lambda line: None)

    def done(key, value):
        results[key] = value
        row = value[0]
        steady = (f"steady max {mm_text(row['steady_max_mm']):>9}  RMS "
                  f"{mm_text(row['steady_rms_mm']):>8}" if row["steady_max_mm"] is not None
                  else f"steady {mm_text(None)}")
        say(f"[{len(results)}/{len(RUNS)}] {key[0]:<13} {key[1]:<4} {steady}  "
            f"({row['wall_s']:.1f} s)")

    counts = follower = None
    if ticks is not None:
        import multiprocessing
        import threading

        counts = multiprocessing.RawArray("q", len(RUNS))
        total = sum(int(round(builtin_scenarios()[s].duration(cfg) / cfg.period_s))
                    for s, _ in RUNS)
        stop = threading.Event()

        def follow():
            while not stop.wait(0.2):
                ticks(sum(counts), total)

        follower = threading.Thread(target=follow, name="thesis-progress", daemon=True)
        follower.start()
    try:
        if jobs == 1:
            _ticks_done = counts
            for i, key in enumerate(RUNS):
                done(key, run_one(cfg, *key, out_dir, csv_every, i, mat_dir, mat_force))
        else:
            compiled.usable()     # numba loaded once here: forked workers inherit it
            with ProcessPoolExecutor(max_workers=jobs, initializer=_init_worker,
                                     initargs=(counts,)) as pool:
                futures = {pool.submit(run_one, cfg, *key, out_dir, csv_every, i, mat_dir,
                                       mat_force): key
                           for i, key in enumerate(RUNS)}
                for fut in as_completed(futures):
                    done(futures[fut], fut.result())
    finally:
        _ticks_done = None
        if follower is not None:
            stop.set()
            follower.join()
            ticks(sum(counts), total)

    rows = [results[key][0] for key in RUNS]
    files = [f for key in RUNS for f in results[key][2]]
    if out_dir is not None:
        files.insert(0, write_json(rows, out_dir / "summary.json"))
        if make_figures and figures.available():
            c, r = cfg.guidance.center_m, cfg.guidance.radius_m
            for scen in SCENARIO_NAMES:
                traces = [results[(scen, ctl)][1] for ctl in ("pd", "sac")]
                desc = builtin_scenarios()[scen].description
                files += figures.save(figures.scenario_figure(f"{scen}: {desc}", traces, c, r),
                                      out_dir / scen, formats)
            traces = [results[("nominal", ctl)][1] for ctl in ("pd", "sac")]
            files += figures.save(figures.transient_figure("nominal: transient", traces),
                                  out_dir / "nominal-transient", formats)
    return ThesisOutcome(rows, out_dir, files, time.perf_counter() - t0)


def stderr_progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
