"""``hil``: the simulated plant in place of the real one.

    hil thesis [--out DIR] [--json] [--jobs N] [--csv-every N] [--no-figures] [--config FILE]
    hil run --scenario NAME|FILE[:NAME] --controller pd|sac [--config FILE] [--json]
            [--duration S] [--noise-m SIGMA] [--noise-rad SIGMA] [--seed N]
            [--substeps N] [--out DIR]
    hil scenarios

Exit status: 0 on success, 2 on a usage or configuration error (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flightsw import __version__
from flightsw.config import ConfigError, load_config

from . import figures
from .results import format_table, summary, write_csv, write_json
from .scenario import PoseNoise, builtin_scenarios, get_scenario

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil", description="Simulated plant for the flight software.")
    p.add_argument("--version", action="version", version=f"hil (flightsw) {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    t = sub.add_parser("thesis", help="the eight simulations of chapter 4, beside the thesis' figures")
    t.add_argument("--out", type=Path, default=Path("hil-results/thesis"),
                   help="output folder (default: hil-results/thesis)")
    t.add_argument("--json", action="store_true",
                   help="print the summary as one JSON document instead of the table")
    t.add_argument("--jobs", type=int, default=None, help="parallel runs (default: CPU count)")
    t.add_argument("--csv-every", type=int, default=25, metavar="N",
                   help="write every N-th tick to the CSV time series (default 25: 20 Hz)")
    t.add_argument("--no-figures", action="store_true", help="do not draw figures")
    t.add_argument("--config", type=Path, help="flight configuration (default: shipped Table 4.1)")

    r = sub.add_parser("run", help="one scenario with one controller")
    r.add_argument("--scenario", required=True,
                   help="nominal, unknown-mass, perturbation, off-nominal, or FILE[:NAME]")
    r.add_argument("--controller", choices=("pd", "sac"), help="default: control.position")
    r.add_argument("--config", type=Path, help="flight configuration (default: shipped Table 4.1)")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    r.add_argument("--duration", type=float, metavar="S", help="seconds (default: the scenario's)")
    r.add_argument("--noise-m", type=float, metavar="SIGMA",
                   help="Gaussian pose noise, m, per position axis")
    r.add_argument("--noise-rad", type=float, metavar="SIGMA", help="Gaussian attitude noise, rad")
    r.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    r.add_argument("--substeps", type=int, default=1, help="plant Euler sub-steps per tick")
    r.add_argument("--out", type=Path, help="write summary.json, the CSV and a figure here")
    r.add_argument("--csv-every", type=int, default=25, metavar="N",
                   help="write every N-th tick to the CSV (default 25: 20 Hz)")

    sub.add_parser("scenarios", help="list the shipped scenarios")
    return p


def _positive(name: str, value, minimum=0.0, strict=True):
    if value is None:
        return
    if (value <= minimum) if strict else (value < minimum):
        raise ConfigError(f"--{name}: expected a number {'>' if strict else '>='} "
                          f"{minimum:g}, got {value!r}")


def cmd_thesis(args) -> int:
    from .thesis import run_thesis, stderr_progress

    _positive("jobs", args.jobs)
    _positive("csv-every", args.csv_every)
    cfg = load_config(args.config)
    if not args.no_figures and not figures.available():
        print("hil: matplotlib is not installed: no figures (pip install 'flightsw[figures]')",
              file=sys.stderr)
    out = run_thesis(cfg, args.out, jobs=args.jobs, csv_every=args.csv_every,
                     make_figures=not args.no_figures, progress=stderr_progress)
    if args.json:
        print(json.dumps(out.rows, indent=2))
    else:
        print(format_table(out.rows))
        print(f"\n8 runs in {out.wall_s:.1f} s; results in {out.out_dir}/")
    return 0


def cmd_run(args) -> int:
    from .runner import run_scenario

    _positive("duration", args.duration)
    _positive("noise-m", args.noise_m, strict=False)
    _positive("noise-rad", args.noise_rad, strict=False)
    _positive("substeps", args.substeps)
    _positive("csv-every", args.csv_every)
    cfg = load_config(args.config)
    scen = get_scenario(args.scenario)
    noise = None
    if args.noise_m is not None or args.noise_rad is not None:
        s = args.noise_m or 0.0
        noise = PoseNoise(position_m=(s, s), attitude_rad=args.noise_rad or 0.0, seed=args.seed)
    res = run_scenario(cfg, scen, args.controller, duration_s=args.duration, pose_noise=noise,
                       substeps=args.substeps)
    row = summary(res)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = f"{scen.name}-{res.controller}"
        write_json(row, args.out / f"{stem}.json")
        write_csv(res, args.out / f"{stem}.csv", args.csv_every)
        if figures.available():
            figures.scenario_figure(args.out / f"{stem}.png", f"{scen.name}: {res.controller.upper()}",
                                    [figures.Trace.of(res)], cfg.guidance.center_m,
                                    cfg.guidance.radius_m)
    if args.json:
        print(json.dumps(row, indent=2))
    else:
        print(format_table([row]))
        print(f"\n{row['ticks']} ticks ({row['duration_s']:g} s simulated) in {row['wall_s']:.2f} s"
              f"; force saturated on {row['force_saturated_ticks']} ticks")
    return 0


def cmd_scenarios(args) -> int:
    for name, s in builtin_scenarios().items():
        print(f"{name:<14}{s.description}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return {"thesis": cmd_thesis, "run": cmd_run, "scenarios": cmd_scenarios}[args.command](args)
    except ConfigError as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
