"""Results of simulated runs: the summary (JSON), time series (CSV; every tick as
MATLAB .mat through flightsw's export: :func:`write_mat`), and the table.

The summary of one run is a flat JSON object whose keys scripts rely on:
``scenario``, ``controller``, ``steady_max_mm``, ``steady_rms_mm``,
``steady_mean_mm``, ``transient_max_mm``, ``transient_rms_mm``, ``transient_mean_mm``
(tracking error, eq. 4.4; transient [0, 15) s, steady state [30 s, end]), ``thesis``
(what the thesis reports for it, as text), ``duration_s``, ``ticks``, ``wall_s``,
``force_saturated_ticks``, ``torque_saturated_ticks``, ``kie_trace_final``,
``attitude_max_mrad`` (the largest attitude error over the run, guidance against the
true attitude), ``impulse_ns`` (the nozzles' total impulse, N s: the air it cost).
New keys may be added; these keep their names and meaning.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import flightsw
from flightsw.config import FlightConfig, dumps
from flightsw.io import Columns, export
from flightsw.tick import RecordLayout, si_unit

from hil.lockstep.runner import TRUE_STATE_NAMES, RunResult
from hil.model.metrics import STEADY_NA

__all__ = ["THESIS_STEADY", "SERIES_UNITS", "summary", "write_csv", "write_mat",
           "series_columns", "write_json", "format_table"]

# What chapter 4 reports for the steady state (read off Figs. 4.4-4.10 and the text).
THESIS_STEADY: dict[tuple[str, str], str] = {
    ("nominal", "pd"): "1-2",
    ("nominal", "sac"): "about 4",
    ("unknown-mass", "pd"): "above 2",
    ("unknown-mass", "sac"): "about 4",
    ("perturbation", "pd"): "up to 12",
    ("perturbation", "sac"): "up to 8",
    ("off-nominal", "pd"): "about 13",
    ("off-nominal", "sac"): "up to 8",
}


def _r(x: float, nd: int = 3) -> float | None:
    return None if x != x else round(float(x), nd)  # NaN -> null


def summary(res: RunResult) -> dict:
    """The JSON summary of one run (see the module docstring)."""
    m = res.metrics
    n = len(res.t)
    return {
        "scenario": res.scenario.name,
        "controller": res.controller,
        "steady_max_mm": _r(m.steady.max_mm),
        "steady_rms_mm": _r(m.steady.rms_mm),
        "steady_mean_mm": _r(m.steady.mean_mm),
        "transient_max_mm": _r(m.transient.max_mm),
        "transient_rms_mm": _r(m.transient.rms_mm),
        "transient_mean_mm": _r(m.transient.mean_mm),
        "thesis": THESIS_STEADY.get((res.scenario.name, res.controller)),
        "duration_s": _r(n * res.dt, 6),
        "ticks": n,
        "wall_s": _r(res.wall_s),
        "force_saturated_ticks": int(res.last("sat_force")),
        "torque_saturated_ticks": int(res.last("sat_torque")),
        "kie_trace_final": float(res.last("sac_kie_trace")),
        "attitude_max_mrad": _r(attitude_max_mrad(res)),
        "impulse_ns": _r(res.info.get("impulse_ns", float("nan")), 4),
    }


def attitude_max_mrad(res: RunResult) -> float:
    """The largest attitude error over the run, mrad: the guidance's theta against the
    plant's true theta, wrapped into [-pi, pi)."""
    err = np.remainder(res.column("des_theta") - res.true[:, 2] + np.pi, 2 * np.pi) - np.pi
    return float(np.abs(err).max() * 1000.0) if err.size else float("nan")


def csv_columns(res: RunResult) -> list[str]:
    return (["t"] + [f"true_{n}" for n in TRUE_STATE_NAMES]
            + ["force_x", "force_y", "force_tau", "error_m"]
            + [n for n in res.names if n != "t"])


def write_csv(res: RunResult, path: Path, every: int = 1) -> Path:
    """Write the time series (every ``every``-th tick) as CSV with a header row.

    Columns: t; the plant's true state (true_*); the table-frame force on the plant
    (force_*); the tracking error (m); then every field of the tick record.
    """
    keep = [i for i, n in enumerate(res.names) if n != "t"]
    data = np.column_stack([res.t, res.true, res.force, res.error_m, res.record[:, keep]])
    data = data[::every]
    # %.17g: every float64 back to the bit (%.10g cut a Unix capture time to 0.1 s)
    np.savetxt(path, data, delimiter=",", fmt="%.17g", header=",".join(csv_columns(res)),
               comments="")
    return path


# The units of what a simulation adds to the tick record (flightsw.tick.UNITS' strings).
SERIES_UNITS: dict[str, str] = {
    "true_x": "m", "true_y": "m", "true_theta": "rad", "true_vx": "m/s", "true_vy": "m/s",
    "true_omega": "rad/s", "force_x": "N", "force_y": "N", "force_tau": "N m", "error_m": "m"}


def series_columns(res: RunResult, cfg: FlightConfig) -> "Columns":
    """A run's series, every tick, as flightsw's export columns (flightsw.io.Columns):
    the CSV's columns (:func:`csv_columns`), each a float64 array (N,), with its unit
    (SI; the gain length unit in metres), ``cfg`` as TOML text and the run's summary
    in ``meta``: the layout of an exported flight log plus the plant's truth."""
    units = {f.name: f.unit for f in RecordLayout(len(cfg.thrusters.nozzle)).fields}
    units.update(SERIES_UNITS)
    g = cfg.control.gain_length_unit_m
    names = csv_columns(res)
    keep = [i for i, n in enumerate(res.names) if n != "t"]
    data = np.column_stack([res.t, res.true, res.force, res.error_m, res.record[:, keep]])
    meta = {"source": "hil", "release": flightsw.__version__, "scenario": res.scenario.name,
            "controller": res.controller, "dt_s": res.dt, "summary": summary(res)}
    return Columns.from_matrix(names, data, [si_unit(units[n], g) for n in names],
                               dumps(cfg), meta)


def write_mat(res: RunResult, cfg: FlightConfig, path: Path, force: bool = False) -> Path:
    """Write the run's series, every tick, as MATLAB .mat (:func:`series_columns`,
    through flightsw's one export: ``flightsw log export --format mat``'s layout).
    An existing ``path`` is kept (ExportError) unless ``force``, as flightsw log export
    does: a .mat is often a copy someone works on; needs the export extra (scipy)."""
    return export(series_columns(res, cfg), "mat", path, force=force).path


def write_json(obj, path: Path) -> Path:
    path.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
    return path


def format_table(rows: list[dict]) -> str:
    """Steady-state tracking error beside the thesis' figures, one line per run.

    The scenario column is as wide as the longest name (a scenario file's names are
    the user's). A figure a run has none of (null: the run ended before the steady
    state's 30 s) reads ``n/a``, explained under the table; a scenario of no thesis
    figure (not one of chapter 4's) says so in the thesis column.
    """
    w = max([len("scenario")] + [len(r["scenario"]) for r in rows]) + 2
    head = (f"{'scenario':<{w}}{'controller':<12}{'steady max':>12}{'steady RMS':>12}"
            f"{'transient max':>15}   {'thesis (steady)'}")
    lines = [head, "-" * len(head)]

    def cell(x, width, nd):
        return f"{'n/a':>{width + 3}}" if x is None else f"{x:>{width}.{nd}f} mm"

    for r in rows:
        thesis = f"{r['thesis']} mm" if r.get("thesis") else "n/a (not in chapter 4)"
        lines.append(
            f"{r['scenario']:<{w}}{r['controller'].upper():<12}"
            f"{cell(r['steady_max_mm'], 9, 2)}{cell(r['steady_rms_mm'], 9, 2)}"
            f"{cell(r['transient_max_mm'], 12, 1)}   {thesis}")
    if any(r["steady_max_mm"] is None for r in rows):
        lines.append(f"n/a: {STEADY_NA.removeprefix('n/a (').removesuffix(')')}")
    return "\n".join(lines)
