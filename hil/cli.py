"""``hil``: the simulated plant in place of the real one.

    hil thesis [--out DIR] [--json] [--jobs N] [--csv-every N] [--no-figures] [--config FILE]
               [--format png|pdf|svg] [--mat DIR [--force]]
    hil run --scenario NAME|FILE[:NAME] --controller pd|sac [--config FILE] [--json]
            [--duration S] [--noise-m SIGMA] [--noise-rad SIGMA] [--seed N]
            [--substeps N] [--latency S] [--estimator kalman|difference]
            [--out DIR] [--format png|pdf|svg] [--mat FILE [--force]]
    hil serve --platform HOST:PORT [--transport serial|udp] [--device DEV] [--udp-port P]
              [--framing spot|checked] [--timing lockstep|realtime] [--valves ideal|pwm]
              [--scenario NAME|FILE] [--duration S] [--config FILE] [...]
    hil bench-run --scenario NAME --controller pd|sac [--transport serial|udp]
                  [--timing lockstep|realtime] [--valves ideal|pwm] [--max-slips N]
                  [--json] [...]
    hil bench-ground [--wheel WHEEL] [--deploys N] [--rates 50,500] [--duration S]
                     [--keep DIR] [--json]
    hil bench relay [--duration S] [--rate HZ] [--keep DIR] [--json]
    hil campaign --scenario NAME|FILE[:NAME] [--controller pd|sac|both] [--trials N]
                 [--seed S] [--jobs N] [--duration S] [--noise-m SIGMA] [--noise-rad SIGMA]
                 [--scatter-m SIGMA] [--scatter-deg SIGMA] [--out DIR] [--mat] [--json]
    hil experiments [--trials N] [--seed S] [--jobs N] [--duration S] [--out DIR] [--json]
    hil sweep SPEC [--out DIR] [--jobs N | --scheduler tcp://HOST:8786] [--scenarios FILE]
              [--config FILE] [--no-report] [--json]
    hil sweep report DIR [--format png|pdf|svg]
    hil sweep bench [--tasks N] [--duration S] [--no-dask] [--trial-times[-only]] [--json]
    hil scenarios

Exit status: 0 on success, 2 on a usage or configuration error (one line on stderr),
1 on a run that failed (hil serve: no flight within --start-timeout).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from flightsw.clitools import Parser, UsageError, Version, error, usage_error
from flightsw.config import ConfigError, load_config

from hil.study import figures
from hil.study.progress import Follow, open_bar
from hil.study.results import format_table, summary, write_csv, write_json
from hil.model.metrics import mm_text
from hil.model.scenario import PoseNoise, builtin_scenarios, get_scenario

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="hil", description="Simulated plant for the flight software.")
    p.add_argument("--version", action=Version, version="hil (flightsw) {}")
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
    t.add_argument("--mat", type=Path, metavar="DIR",
                   help="also write each run's every tick as DIR/SCENARIO-CONTROLLER.mat "
                        "(MATLAB; needs pip install 'flightsw[export]')")
    t.add_argument("--force", action="store_true",
                   help="with --mat: overwrite the .mat files there (default: refuse)")
    t.add_argument("--format", action="append", metavar="png|pdf|svg",
                   help="figure format: repeatable or a comma list (default png)")
    t.add_argument("--config", type=Path, help="flight configuration (default: shipped Table 4.1)")

    cp = sub.add_parser("campaign", help="N trials of a scenario (chapter 5): mean and "
                        "+-3 sigma of the tracking error, seeded trial by trial")
    cp.add_argument("--scenario", required=True,
                    help="nominal, unknown-mass, perturbation, off-nominal, fan, "
                         "fan-unknown-mass, or FILE[:NAME]")
    cp.add_argument("--controller", choices=("pd", "sac", "both"), default="both")
    cp.add_argument("--trials", type=int, default=5, help="trials per controller (default 5)")
    cp.add_argument("--seed", type=int, default=0,
                    help="trial i flies seed SEED + i (default 0)")
    cp.add_argument("--config", type=Path, help="flight configuration (default: shipped)")
    cp.add_argument("--jobs", type=int, default=None, help="parallel trials (default: CPU count)")
    cp.add_argument("--duration", type=float, metavar="S", help="seconds (default: the scenario's)")
    cp.add_argument("--noise-m", type=float, default=2e-4, metavar="SIGMA",
                    help="pose noise per trial, m (default 0.0002)")
    cp.add_argument("--noise-rad", type=float, default=5e-4, metavar="SIGMA",
                    help="attitude noise per trial, rad (default 0.0005)")
    cp.add_argument("--scatter-m", type=float, default=0.005, metavar="SIGMA",
                    help="initial position scatter per axis, m (default 0.005)")
    cp.add_argument("--scatter-deg", type=float, default=1.0, metavar="SIGMA",
                    help="initial attitude scatter, deg (default 1)")
    cp.add_argument("--out", type=Path, default=Path("hil-results/campaign"),
                    help="output folder (default: hil-results/campaign)")
    cp.add_argument("--mat", action="store_true",
                    help="also write campaign.mat (needs pip install 'flightsw[export]')")
    cp.add_argument("--json", action="store_true", help="print summary.json")
    cp.add_argument("--no-figures", action="store_true", help="do not draw figures")
    cp.add_argument("--format", action="append", metavar="png|pdf|svg",
                    help="figure format: repeatable or a comma list (default png)")

    ex = sub.add_parser("experiments", help="chapter 5: its four scenarios x PD, SAC x N "
                        "trials, and its three conclusions checked")
    ex.add_argument("--trials", type=int, default=5, help="trials per scenario and "
                    "controller (default 5, as the thesis flew)")
    ex.add_argument("--seed", type=int, default=0, help="trial i flies seed SEED + i")
    ex.add_argument("--config", type=Path, help="flight configuration (default: shipped)")
    ex.add_argument("--jobs", type=int, default=None, help="parallel trials (default: CPU count)")
    ex.add_argument("--duration", type=float, metavar="S", help="seconds (default: 180)")
    ex.add_argument("--out", type=Path, default=Path("hil-results/experiments"),
                    help="output folder: a campaign's outputs per scenario, experiments.json")
    ex.add_argument("--no-figures", action="store_true", help="do not draw figures")
    ex.add_argument("--format", action="append", metavar="png|pdf|svg",
                    help="figure format: repeatable or a comma list (default png)")
    ex.add_argument("--json", action="store_true", help="print experiments.json")

    sw = sub.add_parser("sweep", help="campaigns over a design of parameters (a TOML "
                        "spec) on a local pool or a Dask cluster; or: hil sweep report DIR")
    sw.add_argument("spec", metavar="SPEC|report|bench",
                    help="the sweep's TOML file; 'report' DIR; or 'bench'")
    sw.add_argument("folder", nargs="?", type=Path, metavar="DIR",
                    help="with 'report': the sweep's output folder")
    sw.add_argument("--out", type=Path, help="output folder (default: hil-results/sweeps/NAME)")
    sw.add_argument("--jobs", type=int, default=None,
                    help="local processes (default: CPU count; not with --scheduler)")
    sw.add_argument("--scheduler", metavar="tcp://HOST:8786",
                    help="a Dask scheduler's address: run the tasks on its workers")
    sw.add_argument("--scenarios", type=Path, metavar="FILE",
                    help="a scenario file whose scenarios the spec may start from")
    sw.add_argument("--config", type=Path, help="flight configuration (default: shipped)")
    sw.add_argument("--no-report", action="store_true",
                    help="do not write points.csv and the maps at the end")
    sw.add_argument("--format", action="append", metavar="png|pdf|svg",
                    help="figure format: repeatable or a comma list (default png)")
    sw.add_argument("--json", action="store_true", help="print the run's summary as JSON")
    sw.add_argument("--tasks", type=int, default=12, help="with 'bench': trials (default 12)")
    sw.add_argument("--duration", type=float, default=60.0, metavar="S",
                    help="with 'bench': each trial's seconds (default 60)")
    sw.add_argument("--no-dask", action="store_true",
                    help="with 'bench': the local pool only (no loopback Dask cluster)")
    sw.add_argument("--trial-times", action="store_true",
                    help="with 'bench': also one 180 s trial before and after: in process "
                         "(the Python and the compiled world) and over the wire (lockstep "
                         "UDP, sleeping and busy-polling)")
    sw.add_argument("--trial-times-only", action="store_true",
                    help="with 'bench': the trial times alone (no scale-out)")

    r = sub.add_parser("run", help="one scenario with one controller")
    r.add_argument("--scenario", required=True,
                   help="nominal, unknown-mass, perturbation, off-nominal, fan, "
                        "fan-unknown-mass, or FILE[:NAME]")
    r.add_argument("--controller", choices=("pd", "sac"), help="default: control.position")
    r.add_argument("--config", type=Path, help="flight configuration (default: shipped Table 4.1)")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    r.add_argument("--duration", type=float, metavar="S", help="seconds (default: the scenario's)")
    r.add_argument("--noise-m", type=float, metavar="SIGMA",
                   help="Gaussian pose noise, m, per position axis")
    r.add_argument("--noise-rad", type=float, metavar="SIGMA", help="Gaussian attitude noise, rad")
    r.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    r.add_argument("--substeps", type=int, default=1, help="plant Euler sub-steps per tick")
    r.add_argument("--latency", type=float, default=0.0, metavar="S",
                   help="pose latency: each pose the plant's of S before, stamped when "
                        "delivered (as the wire relay sends it); the flight compensates it "
                        "only with estimator.latency_s set (--config)")
    r.add_argument("--estimator", choices=("kalman", "difference"),
                   help="estimator.kind for this run (default: the configuration's)")
    r.add_argument("--out", type=Path,
                   help="write SCENARIO-CONTROLLER.json (the summary), .csv (the record) "
                        "and .png (a figure, with the figures extra) into this folder")
    r.add_argument("--format", action="append", metavar="png|pdf|svg",
                   help="figure format with --out: repeatable or a comma list (default png)")
    r.add_argument("--csv-every", type=int, default=25, metavar="N",
                   help="write every N-th tick to the CSV (default 25: 20 Hz)")
    r.add_argument("--mat", type=Path, metavar="FILE",
                   help="write the run's every tick as MATLAB .mat (the layout of flightsw "
                        "log export; needs pip install 'flightsw[export]')")
    r.add_argument("--force", action="store_true",
                   help="with --mat: overwrite FILE if it exists (default: refuse)")

    def wire_options(q, bench: bool):
        q.add_argument("--scenario", default="nominal" if not bench else None, required=bench,
                       help="nominal, unknown-mass, perturbation, off-nominal, fan, "
                            "fan-unknown-mass, or FILE[:NAME]")
        q.add_argument("--config", type=Path, help="the flight configuration (default: shipped)")
        q.add_argument("--transport", choices=("serial", "udp"), default="udp",
                       help="how the valve frames come (default udp)")
        q.add_argument("--framing", choices=("spot", "checked"), default="checked",
                       help="serial framing (default checked)")
        q.add_argument("--device", help="a real serial port instead of a pseudo-terminal")
        q.add_argument("--timing", choices=("lockstep", "realtime"), default="lockstep")
        q.add_argument("--valves", choices=("ideal", "pwm"), default="ideal")
        q.add_argument("--pwm-hz", type=float, help="valve PWM frequency (default: the config's)")
        q.add_argument("--duration", type=float, metavar="S")
        q.add_argument("--latency", type=float, default=0.0, metavar="S", help="pose latency")
        q.add_argument("--noise-m", type=float, metavar="SIGMA")
        q.add_argument("--noise-rad", type=float, metavar="SIGMA")
        q.add_argument("--drop", type=float, default=0.0, help="probability of a dropped pose")
        q.add_argument("--dropout", action="append", default=[], metavar="START:LENGTH",
                       help="withhold poses from START for LENGTH seconds (repeatable)")
        q.add_argument("--dropout-silent", action="store_true",
                       help="send nothing in a dropout (real time; default: untracked)")
        q.add_argument("--garbage", type=float, default=0.0, metavar="P",
                       help="serial: probability per read of line noise before the bytes read")
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--busy-poll", action="store_true",
                       help="lockstep over udp: wait for frames by spinning, not sleeping "
                            "(faster; a core kept busy)" + (", the flight's too" if bench else
                                                              "; the flight has its own "
                                                              "flightsw run --busy-poll"))
        q.add_argument("--json", action="store_true")

    b = sub.add_parser("bench-run", help="the shim and an unmodified flightsw run, together")
    wire_options(b, bench=True)
    b.add_argument("--controller", choices=("pd", "sac"), required=True)
    b.add_argument("--out", type=Path, help="output folder (default: hil-results/bench-run/...)")
    b.add_argument("--max-slips", type=int, metavar="N",
                   help="safety.max_consecutive_slips for this run: deadlines missed in a row "
                        "before SAFE (a loaded machine's stalls end a real-time run with "
                        "'slips' at the configured 5)")

    sv = sub.add_parser("serve", help="the simulated plant for a flight process elsewhere")
    wire_options(sv, bench=False)
    sv.add_argument("--platform", metavar="HOST:PORT",
                    help="where the pose packets go (the flight config's pose.port); "
                         "required with --mocap pose")
    sv.add_argument("--udp-port", type=int, default=0, help="with --transport udp: the board's port")
    sv.add_argument("--log", type=Path, help="the shim's log (true state every tick)")
    sv.add_argument("--start-timeout", type=float, default=None, metavar="S",
                    help="how long to wait for the flight process's first valve frame "
                         "(default: until interrupted); none by then: exit status 1")
    sv.add_argument("--flights", type=int, default=1, metavar="N",
                    help="lockstep: serve N flights back to back on one world (a "
                         "campaign's trials and returns); --duration caps each")
    sv.add_argument("--mocap", choices=("pose", "natnet", "spot"), default="pose",
                    help="what the motion capture speaks: pose packets to --platform "
                         "(default), NatNet as OptiTrack Motive (for a ground relay), "
                         "or SPOT's request/answer protocol")
    sv.add_argument("--mocap-port", type=int, metavar="N",
                    help="natnet: the command port (default 1510); spot: the server's "
                         "port (default 2000); 0: any free one (printed)")
    sv.add_argument("--mocap-bind", default="127.0.0.1", metavar="ADDR",
                    help="natnet, spot: the address to listen on (default 127.0.0.1)")
    sv.add_argument("--mocap-frame", metavar="KEY=VALUE,...",
                    help="natnet: the emulated mocap frame, as [relay.transform]: "
                         "up=y|z,units=m|mm,yaw_deg=D,offset_m=X:Y:Z[,matrix=9 numbers "
                         "with :][,z_m=HEIGHT] (default up=z,units=m)")
    sv.add_argument("--rigid-body", default="platform", metavar="NAME",
                    help="natnet: the platform's rigid-body name (id 1; default "
                         "'platform'); spot: red|black|0|1 (default red)")
    sv.add_argument("--extra-body", metavar="NAME",
                    help="natnet: a second rigid body (id 2, standing still) streamed too")
    sv.add_argument("--lose-at", type=float, metavar="S",
                    help="natnet, spot: the rigid body is lost from simulated time S on")
    sv.add_argument("--sign-key", type=Path, metavar="FILE",
                    help="pose: sign the pose packets with the platform's link key file "
                         "(64 hex digits; the flight's pose.key_file)")

    gb = sub.add_parser("bench-ground", help="deploy round trip and live-telemetry loss "
                                             "of a ground station on loopback")
    gb.add_argument("--wheel", type=Path, help="the build to deploy (default: one of this "
                                               "checkout, built first and not counted)")
    gb.add_argument("--deploys", type=int, default=5)
    gb.add_argument("--rates", default="50,500", help="live rates to measure, Hz (default 50,500)")
    gb.add_argument("--duration", type=float, default=60.0, metavar="S",
                    help="each real-time run (default 60)")
    gb.add_argument("--keep", type=Path, metavar="DIR",
                    help="build the station in DIR and keep it (keys, logs, runs)")
    gb.add_argument("--json", action="store_true")

    bn = sub.add_parser("bench", help="benchmarks of the ground station's parts")
    bsub = bn.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    br = bsub.add_parser("relay", help="ground relay latency on loopback: a NatNet emulator "
                                       "at 500 Hz, 2 rigid bodies, a real ground relay run")
    br.add_argument("--duration", type=float, default=8.0, metavar="S",
                    help="seconds of frames (default 8: the relay's latency ring)")
    br.add_argument("--rate", type=float, default=500.0, metavar="HZ",
                    help="frame rate (default 500)")
    br.add_argument("--keep", type=Path, metavar="DIR",
                    help="write the ground configuration, keys, status and relay log in DIR "
                         "and keep them")
    br.add_argument("--json", action="store_true")

    sub.add_parser("scenarios", help="list the shipped scenarios")
    return p


def _positive(name: str, value, minimum=0.0, strict=True):
    if value is None:
        return
    if (value <= minimum) if strict else (value < minimum):
        raise ConfigError(f"--{name}: expected a number {'>' if strict else '>='} "
                          f"{minimum:g}, got {value!r}")


def _need_mat(where) -> None:
    """With --mat: scipy importable, checked before the simulation (one line, exit 2)."""
    if where is None:
        return
    from flightsw.io import ExportError, require_extra

    try:
        require_extra("mat", "--mat")
    except ExportError as exc:
        raise ConfigError(str(exc)) from None


def _mat_free(paths: list[Path], force: bool) -> None:
    """With --mat and no --force: none of ``paths`` there yet, checked before the
    simulation (one line, exit 2), as flightsw log export refuses an existing OUT."""
    there = [q for q in paths if q.exists()]
    if there and not force:
        more = (f"{len(there)} of the {len(paths)} runs' files are there; "
                if len(there) > 1 else "")
        raise ConfigError(f"--mat: {there[0]}: exists already ({more}--force to overwrite)")


def cmd_thesis(args) -> int:
    from flightsw.io import ExportError

    from hil.study.thesis import RUNS, mat_path, run_thesis, stderr_progress

    _positive("jobs", args.jobs)
    _positive("csv-every", args.csv_every)
    formats = figures.parse_formats(args.format)
    _need_mat(args.mat)
    if args.mat is not None:
        if args.mat.exists() and not args.mat.is_dir():
            raise ConfigError(f"--mat: expected a folder, got a file: {args.mat}")
        _mat_free([mat_path(args.mat, s, c) for s, c in RUNS], args.force)
    cfg = load_config(args.config)
    if not args.no_figures and not figures.available():
        print("hil: matplotlib is not installed: no figures (pip install 'flightsw[figures]')",
              file=sys.stderr)
    bar = open_bar(None, "hil thesis")       # a terminal only (hil.study.progress)
    try:
        out = run_thesis(cfg, args.out, jobs=args.jobs, csv_every=args.csv_every,
                         make_figures=not args.no_figures,
                         progress=bar.write if bar else stderr_progress, formats=formats,
                         ticks=bar.set if bar else None, mat_dir=args.mat,
                         mat_force=args.force)
    except ExportError as exc:       # --mat DIR that cannot be written (from a worker)
        raise ConfigError(f"--mat: {exc}") from None
    finally:
        if bar:
            bar.close()
    if args.json:
        print(json.dumps(out.rows, indent=2))
    else:
        print(format_table(out.rows))
        print(f"\n8 runs in {out.wall_s:.1f} s; results in {out.out_dir}/")
    return 0


def cmd_campaign(args) -> int:
    from hil.study.campaign import CampaignSpec, run_campaign, write_outputs

    if args.trials is None or args.trials < 1:
        raise ConfigError(f"--trials: expected an integer >= 1, got {args.trials!r}")
    for name in ("noise_m", "noise_rad", "scatter_m", "scatter_deg"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"--{name.replace('_', '-')}: expected a number >= 0, got {v!r}")
    _positive("duration", args.duration)
    _positive("jobs", args.jobs)
    if args.mat:
        _need_mat(args.out)
    formats = figures.parse_formats(args.format)
    cfg = load_config(args.config)
    scen = get_scenario(args.scenario)
    spec = CampaignSpec(noise_m=args.noise_m, noise_rad=args.noise_rad,
                        scatter_m=args.scatter_m, scatter_deg=args.scatter_deg,
                        duration_s=args.duration)
    ctls = ("pd", "sac") if args.controller == "both" else (args.controller,)
    camp = run_campaign(cfg, scen, ctls, trials=args.trials, seed=args.seed, spec=spec,
                        jobs=args.jobs,
                        progress=lambda line: print(line, file=sys.stderr, flush=True))
    write_outputs(camp, args.out, mat=args.mat, cfg=cfg, formats=formats,
                  make_figures=not args.no_figures)
    summ = camp.summary()
    if args.json:
        print(json.dumps(summ, indent=2))
        return 0
    print(f"{scen.name}: {args.trials} trials per controller, seeds {args.seed}.."
          f"{args.seed + args.trials - 1}, {camp.wall_s:.1f} s on {camp.jobs} processes")
    print(f"{'controller':<11}{'max of mean':>13}{'max of mean+3sd':>17}{'largest 3sd':>13}"
          "   (steady state, mm)")
    for name, c in summ["controllers"].items():
        cell = lambda v: f"{v:.2f}" if v is not None else "n/a"
        print(f"{name.upper():<11}{cell(c['steady_max_of_mean_mm']):>13}"
              f"{cell(c['steady_max_of_mean_plus_3sd_mm']):>17}"
              f"{cell(c['steady_max_3sd_mm']):>13}")
    print(f"results in {args.out}/")
    return 0


def cmd_experiments(args) -> int:
    """Exit status 0 when all three conclusions hold, 1 when one does not."""
    from hil.study.campaign import CampaignSpec
    from hil.study.experiments import checks, format_report, run_experiments

    if args.trials is None or args.trials < 2:
        raise ConfigError(f"--trials: expected an integer >= 2 (a standard deviation needs "
                          f"two), got {args.trials!r}")
    _positive("duration", args.duration)
    _positive("jobs", args.jobs)
    formats = figures.parse_formats(args.format)
    cfg = load_config(args.config)
    ex = run_experiments(cfg, trials=args.trials, seed=args.seed,
                         spec=CampaignSpec(duration_s=args.duration), jobs=args.jobs,
                         out_dir=args.out, formats=formats, make_figures=not args.no_figures,
                         progress=lambda line: print(line, file=sys.stderr, flush=True))
    summ = ex.summary()
    write_json(summ, args.out / "experiments.json")
    print(json.dumps(summ, indent=2) if args.json else format_report(ex))
    return 0 if all(c.passed for c in checks(ex)) else 1


def cmd_sweep(args) -> int:
    """Fly what is missing of a sweep, then its report; ``report DIR``: the report.
    Exit status 1 when a task failed (the rest is on record: run it again)."""
    from hil.study.sweep import load_sweep, run_sweep
    from hil.study.sweep.report import point_figures, write_report
    from hil.model.scenario import scenario_data

    formats = figures.parse_formats(args.format)
    if args.spec == "bench":
        from hil.bench.sweep import format_bench, run_bench

        _positive("tasks", args.tasks)
        _positive("duration", args.duration)
        from hil.bench.sweep import trial_times

        say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
        cfg = load_config(args.config)
        if args.trial_times_only:
            from hil.bench.sweep import format_trial_times

            t = trial_times(cfg, say=say)
            print(json.dumps({"trial": t}, indent=2) if args.json
                  else "\n".join(format_trial_times(t)))
            return 0
        b = run_bench(cfg, tasks=args.tasks, duration_s=args.duration, dask=not args.no_dask,
                      say=say)
        if args.trial_times:
            b["trial"] = trial_times(cfg, say=say)
        print(json.dumps(b, indent=2) if args.json else format_bench(b))
        return 1 if any(w["failed"] for w in b["ways"]) else 0
    if args.spec == "report":
        if args.folder is None or not (args.folder / "spec.json").is_file():
            raise ConfigError(f"report: expected a sweep's output folder (with spec.json), "
                              f"got {str(args.folder) if args.folder else 'nothing'}")
        files = write_report(args.folder, formats)
        _, pts = point_figures(args.folder)
        if args.json:
            print(json.dumps({"points": [{"index": p.index, "values": p.values, "trials": p.n,
                                          "mean_mm": p.mean, "sd_mm": p.sd,
                                          "advantage": p.advantage, "sac_loses": p.sac_loses}
                                         for p in pts], "files": [str(f) for f in files]},
                             indent=2, default=lambda x: None))
        else:
            print(_sweep_table(pts))
            print(f"{len(files)} files in {args.folder}")
        return 0
    if args.folder is not None:
        raise ConfigError(f"DIR: expected only with 'report', got {str(args.folder)!r}")
    if args.scheduler is not None and args.jobs is not None:
        raise ConfigError("--jobs: expected none with --scheduler (the cluster's workers "
                          f"are its processes), got {args.jobs}")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        raise ConfigError(f"--scheduler: expected tcp://HOST:PORT, got {args.scheduler!r}")
    _positive("jobs", args.jobs)
    spec = load_sweep(args.spec)
    cfg = load_config(args.config)
    out = args.out or Path("hil-results/sweeps") / spec.name
    from hil.study.sweep.store import ResultStore, StoreBusy

    try:
        run = run_sweep(spec, cfg, out, jobs=args.jobs, scheduler=args.scheduler,
                        scenarios=scenario_data(args.scenarios),
                        progress=lambda line: print(line, file=sys.stderr, flush=True))
    except (StoreBusy, ConnectionError) as exc:
        return error("hil", args.json, str(exc), "busy" if isinstance(exc, StoreBusy)
                     else "scheduler", 1)
    except KeyboardInterrupt:
        n = len(ResultStore(out).done())
        return error("hil", args.json, f"sweep {spec.name}: interrupted: {n} trials on record "
                     f"in {out}; run it again to fly the rest", "interrupted", 130)
    summ = run.summary()
    summ["out"] = str(out)
    if not args.no_report:
        summ["files"] = [str(f) for f in write_report(out, formats)]
    if args.json:
        print(json.dumps(summ, indent=2))
    else:
        where = f"{run.where}, {run.wall_s:.1f} s" if run.where else "nothing to fly"
        print(f"sweep {spec.name}: {run.points} points, {run.trials} trials: {run.before} on "
              f"record before, {run.flown} flown now ({where})"
              + (f"; {len(run.failed)} tasks FAILED (run it again)" if run.failed else ""))
        if not args.no_report:
            print(_sweep_table(point_figures(out)[1]))
        print(f"results: {out}")
    return 1 if run.failed else 0


def _sweep_table(pts) -> str:
    lines = []
    for p in pts:
        vals = ", ".join(f"{k.split('.')[-1]}={v:g}" for k, v in p.values.items())
        figs = "  ".join(f"{c.upper()} {p.mean[c]:.2f}±{3 * p.sd[c]:.2f}" if p.sd[c] == p.sd[c]
                         else f"{c.upper()} {p.mean[c]:.2f}" for c in p.mean)
        adv = p.advantage
        lines.append(f"  {p.index:>4}  {vals:<44} {figs}  advantage {adv:.2f}"
                     + ("  SAC LOSES" if p.sac_loses else ""))
    return "\n".join(lines)


def cmd_run(args) -> int:
    from flightsw.config import with_overrides
    from hil.lockstep.runner import run_scenario

    _positive("duration", args.duration)
    _positive("noise-m", args.noise_m, strict=False)
    _positive("noise-rad", args.noise_rad, strict=False)
    _positive("substeps", args.substeps)
    _positive("csv-every", args.csv_every)
    if not 0.0 <= args.latency <= 1.0:          # (NaN fails it too)
        raise ConfigError(f"--latency: expected a number in [0, 1] (s), got {args.latency!r}")
    formats = figures.parse_formats(args.format)
    _need_mat(args.mat)
    if args.mat is not None:
        _mat_free([args.mat], args.force)
    cfg = load_config(args.config)
    if args.estimator is not None:
        cfg = with_overrides(cfg, **{"estimator.kind": args.estimator})
    scen = get_scenario(args.scenario)
    noise = None
    if args.noise_m is not None or args.noise_rad is not None:
        s = args.noise_m or 0.0
        noise = PoseNoise(position_m=(s, s), attitude_rad=args.noise_rad or 0.0, seed=args.seed)
    bar = open_bar(None, f"{scen.name}")     # a terminal only (hil.study.progress)
    try:
        res = run_scenario(cfg, scen, args.controller, duration_s=args.duration,
                           pose_noise=noise, substeps=args.substeps,
                           latency_s=args.latency, progress=bar.set if bar else None)
    finally:
        if bar:
            bar.close()
    row = summary(res)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = f"{scen.name}-{res.controller}"
        write_json(row, args.out / f"{stem}.json")
        write_csv(res, args.out / f"{stem}.csv", args.csv_every)
        if figures.available():
            figures.save(figures.scenario_figure(f"{scen.name}: {res.controller.upper()}",
                                                 [figures.Trace.of(res)], cfg.guidance.center_m,
                                                 cfg.guidance.radius_m),
                         args.out / stem, formats)
    if args.mat is not None:
        from flightsw.io import ExportError

        from hil.study.results import write_mat

        args.mat.parent.mkdir(parents=True, exist_ok=True)
        try:
            write_mat(res, cfg, args.mat, args.force)
        except ExportError as exc:
            raise ConfigError(f"--mat: {exc}") from None
    if args.json:
        print(json.dumps(row, indent=2))
    else:
        print(format_table([row]))
        print(f"\n{row['ticks']} ticks ({row['duration_s']:g} s simulated) in {row['wall_s']:.2f} s"
              f"; force saturated on {row['force_saturated_ticks']} ticks")
    return 0


def _wire_common(args):
    if args.busy_poll and (args.timing != "lockstep" or args.transport != "udp"):
        raise ConfigError(f"--busy-poll: expected with --timing lockstep and --transport udp, "
                          f"got --timing {args.timing} --transport {args.transport}")
    _positive("duration", args.duration)
    _positive("pwm-hz", args.pwm_hz)
    _positive("latency", args.latency, strict=False)
    _positive("noise-m", args.noise_m, strict=False)
    _positive("noise-rad", args.noise_rad, strict=False)
    if not 0.0 <= args.drop < 1.0:
        raise ConfigError(f"--drop: expected a probability in [0, 1), got {args.drop!r}")
    if not 0.0 <= args.garbage <= 1.0:
        raise ConfigError(f"--garbage: expected a probability in [0, 1], got {args.garbage!r}")
    dropouts = []
    for d in args.dropout:
        a, _, b = d.partition(":")
        try:
            dropouts.append((float(a), float(b)))
        except ValueError:
            raise ConfigError(f"--dropout: expected START:LENGTH in seconds, got {d!r}") from None
    noise = None
    if args.noise_m is not None or args.noise_rad is not None:
        s = args.noise_m or 0.0
        noise = PoseNoise(position_m=(s, s), attitude_rad=args.noise_rad or 0.0, seed=args.seed)
    return load_config(args.config), get_scenario(args.scenario), noise, dropouts


def cmd_bench_run(args) -> int:
    from hil.bench.wire import bench_run

    from flightsw.config import with_overrides

    cfg, scen, noise, dropouts = _wire_common(args)
    if args.max_slips is not None:       # the key's own check (bounds, an integer)
        try:
            cfg = with_overrides(cfg, **{"safety.max_consecutive_slips": args.max_slips})
        except ConfigError as exc:
            raise ConfigError("--max-slips: " + str(exc).removeprefix("override: ")) from None
    out = args.out or Path("hil-results/bench-run") / (
        f"{scen.name}-{args.controller}-{args.transport}-{args.timing}-{args.valves}")
    bar = open_bar(None, f"{scen.name} {args.controller}")   # a terminal only
    follow = []

    def on_start(proc, shim):            # the shim counts its ticks: follow them
        follow.append(Follow(bar, lambda: shim.ticks, lambda: shim.ticks_total))

    try:
        summary = bench_run(cfg, scen, args.controller, transport=args.transport,
                            framing=args.framing, timing=args.timing, valves=args.valves,
                            pwm_hz=args.pwm_hz, duration_s=args.duration, out_dir=out,
                            noise=noise, seed=args.seed, latency_s=args.latency,
                            drop=args.drop, dropouts=dropouts,
                            dropout_silent=args.dropout_silent, device=args.device,
                            garbage=args.garbage, on_start=on_start,
                            busy_poll=args.busy_poll,
                            progress=bar.write if bar else
                            (lambda line: print(line, file=sys.stderr, flush=True)))
    finally:
        for f in follow:
            f.close()
        if bar:
            bar.close()
    if args.timing == "realtime" and "slips" in (summary["flight_faults"] or ()):
        print(f"hil bench-run: the flight missed {cfg.safety.max_consecutive_slips} deadlines "
              f"in a row (safety.max_consecutive_slips); on a loaded machine raise it for the "
              f"run with --max-slips N", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['scenario']} {summary['controller'].upper()}, {summary['timing']} over "
              f"{summary['transport']}, {summary['valves']} valves "
              f"({summary['pwm_hz']:g} Hz PWM)")
        if summary["steady_max_mm"] is None:
            print(f"  tracking error (true state): max {mm_text(None)}")
        else:
            print(f"  tracking error (true state, from 30 s): max "
                  f"{mm_text(summary['steady_max_mm'])}, RMS {mm_text(summary['steady_rms_mm'])}")
        print(f"  {summary['ticks']} ticks in {summary['wall_s']:.1f} s; flight: "
              f"{summary['flight_state']}, faults {summary['flight_faults']}, "
              f"{summary['slips']} slips; shim: {summary['shim_ended']}")
        print(f"  frames {summary['frames']} ({summary['bad_frames']} bad), "
              f"watchdog trips {summary['watchdog_trips']}; results in {out}/")
    ok = summary["shim_ended"] in ("duration", "flight ended") and summary["flight_exit"] == 0
    return 0 if ok else 1


def cmd_bench_ground(args) -> int:
    from hil.bench.ground import bench_ground, format_bench

    try:
        rates = tuple(float(x) for x in args.rates.split(","))
    except ValueError:
        raise ConfigError(f"--rates: expected numbers separated by commas, got {args.rates!r}") \
            from None
    for r in rates:
        _positive("rates", r)
    _positive("duration", args.duration)
    if args.deploys < 1:
        raise ConfigError(f"--deploys: expected an integer >= 1, got {args.deploys}")
    if args.wheel is not None and not args.wheel.is_file():
        raise ConfigError(f"--wheel: expected a wheel file, got nothing at {args.wheel}")
    r = bench_ground(args.wheel, args.deploys, rates, args.duration, folder=args.keep,
                     progress=lambda line: print(line, file=sys.stderr, flush=True))
    print(json.dumps(r, indent=2) if args.json else format_bench(r))
    return 0


def _serve_mocap(args, cfg):
    """hil serve's motion capture from --mocap and its options: (a factory of the
    shim's relay or None for the plain pose relay, what to print). Every refusal is a
    ConfigError (one line, exit 2) before anything is bound but the vendor's port."""
    import functools

    if args.mocap == "pose":
        for name in ("mocap_port", "mocap_frame", "extra_body", "lose_at"):
            if getattr(args, name) is not None:
                raise ConfigError(f"--{name.replace('_', '-')}: expected with --mocap natnet "
                                  f"or spot, got --mocap pose")
        if args.rigid_body != "platform":
            raise ConfigError("--rigid-body: expected with --mocap natnet or spot, "
                              "got --mocap pose")
        if args.platform is None:
            raise ConfigError("--platform: expected HOST:PORT with --mocap pose, got none")
        host, _, port = args.platform.rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError(f"--platform: expected HOST:PORT, got {args.platform!r}")
        if args.sign_key is None:
            return None, (host, int(port)), f"poses to {host}:{port}"
        from flightsw.keyfile import read_key
        from flightsw.wire import pose_key

        from hil.wire.mocap import Relay

        try:
            key = pose_key(read_key(args.sign_key))
        except ValueError as exc:
            raise ConfigError(f"--sign-key: {exc}") from None
        return (functools.partial(Relay, (host, int(port)), cfg.pose.body_id, sign_key=key),
                (host, int(port)), f"signed poses to {host}:{port}")
    from hil.wire.mocapframe import parse_mocap_frame
    from hil.wire.vendor import NatNetRelay, SpotRelay

    if args.sign_key is not None:
        raise ConfigError(f"--sign-key: expected with --mocap pose, got --mocap {args.mocap} "
                          f"(the ground relay signs the pose packets)")
    if args.platform is not None:
        raise ConfigError(f"--platform: expected with --mocap pose, got --mocap {args.mocap} "
                          f"(the ground relay sends the pose packets)")
    _positive("lose-at", args.lose_at, strict=False)
    port = args.mocap_port if args.mocap_port is not None else \
        (1510 if args.mocap == "natnet" else 2000)
    if not 0 <= port <= 65535:
        raise ConfigError(f"--mocap-port: expected 0..65535, got {port}")
    try:
        if args.mocap == "natnet":
            frame = parse_mocap_frame(args.mocap_frame)
            relay = NatNetRelay(args.mocap_bind, port, frame, rigid_body=args.rigid_body,
                                extra=args.extra_body, rate_hz=cfg.loop.rate_hz,
                                lose_at=args.lose_at)
            what = f"NatNet 3.1 (Motive) on {relay.address[0]}:{relay.address[1]}"
        else:
            from hil.wire.spot_server import spot_index

            for name in ("mocap_frame", "extra_body"):
                if getattr(args, name) is not None:
                    raise ConfigError(f"--{name.replace('_', '-')}: expected with --mocap "
                                      f"natnet, got --mocap spot (SPOT's bodies are in the "
                                      f"table frame, two of them)")
            relay = SpotRelay(args.mocap_bind, port, index=spot_index(args.rigid_body),
                              lose_at=args.lose_at)
            what = f"SPOT mocap on {relay.address[0]}:{relay.address[1]}"
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:
        raise ConfigError(f"--mocap-port: {exc}") from None

    def made(**imperfect):
        # bound already (its port is printed before the flight starts); the shim's
        # imperfections are set on it here
        relay.set_imperfections(**imperfect)
        return relay
    return made, relay.address, what


def cmd_serve(args) -> int:
    import signal

    from hil.wire.board import Board
    from hil.wire.serve import Shim

    cfg, scen, noise, dropouts = _wire_common(args)
    _positive("start-timeout", args.start_timeout)
    if args.flights < 1 or (args.flights > 1 and args.timing != "lockstep"):
        raise ConfigError(f"--flights: expected 1, or more with --timing lockstep, got "
                          f"{args.flights} ({args.timing})")
    if args.flights > 1 and cfg.safety.air_bearing_in_safe:
        raise ConfigError(f"--flights: expected 1 with safety.air_bearing_in_safe true in "
                          f"the flight configuration (a flight's end is its frame with the "
                          f"air bearing off), got {args.flights}")
    mocap, (host, port), poses = _serve_mocap(args, cfg)
    board = Board(len(cfg.thrusters.nozzle), args.transport, args.framing, device=args.device,
                  udp_port=args.udp_port, garbage=args.garbage, seed=args.seed,
                  busy_poll=args.busy_poll)
    where = (f"serial {board.device} ({args.framing} framing)" if args.transport == "serial"
             else f"udp {board.address[0]}:{board.address[1]} (checked framing)")
    # (on stdout also with --json, before the JSON: callers read it as the sign that
    # the board is bound, hil.bench.station among them)
    print(f"hil serve: valves on {where}; {poses}; {args.timing}, "
          f"{args.valves} valves; scenario {scen.name}; waiting for the flight code's "
          f"first valve frame", flush=True)
    # Real time: the clock starts at the flight's first frame and the serving ends when
    # the flight has ended (hil.wire.serve: the two-terminal recipe, either order).
    shim = Shim(cfg, scen, board, (host, int(port)), timing=args.timing, valves=args.valves,
                duration_s=args.duration, latency_s=args.latency, noise=noise, drop=args.drop,
                dropouts=dropouts, dropout_silent=args.dropout_silent, seed=args.seed,
                log=args.log, start_timeout_s=args.start_timeout, start_on_frame=True,
                until_flight_ends=True, mocap=mocap, flights=args.flights)
    signal.signal(signal.SIGTERM, lambda *a: shim.stop())
    signal.signal(signal.SIGINT, lambda *a: shim.stop())
    try:
        res = shim.run()
    finally:
        board.close()
    if res.ended == "no frame from the flight code":
        # The start timeout expired with no flight: a failure a script must see (exit 1).
        wanted = "valve frame with the air bearing on" if args.timing == "realtime" \
            else "valve frame"
        off = f" ({res.frames} with it off)" if args.timing == "realtime" and res.frames \
            else ""
        return error("hil serve", args.json,
                     f"no flight within --start-timeout {args.start_timeout:g} s: no "
                     f"{wanted} came to {where.partition(' (')[0]}{off}", "no_flight", 1)
    row = {"scenario": scen.name, "ticks": res.ticks, "ended": res.ended,
           "steady_max_mm": res.metrics.steady.max_mm, "steady_rms_mm": res.metrics.steady.rms_mm,
           "frames": res.frames, "bad_frames": res.bad_frames,
           "watchdog_trips": res.watchdog_trips, "wall_s": round(res.wall_s, 3),
           "log": str(res.log) if res.log else None, "flights": res.flights}
    if row["steady_max_mm"] != row["steady_max_mm"]:    # NaN: null in the JSON
        row["steady_max_mm"] = row["steady_rms_mm"] = None
    print(json.dumps(row, indent=2) if args.json else
          f"hil serve: {res.ended} after {res.ticks} ticks; tracking error"
          f"{' from 30 s' if row['steady_max_mm'] is not None else ''}: max "
          f"{mm_text(row['steady_max_mm'])}; {res.frames} frames ({res.bad_frames} bad), "
          f"{res.watchdog_trips} watchdog trips")
    return 0


def cmd_bench(args) -> int:
    from hil.bench.relay import bench_relay, format_relay_bench

    _positive("duration", args.duration)
    _positive("rate", args.rate)
    if args.keep is not None and args.keep.exists() and not args.keep.is_dir():
        raise ConfigError(f"--keep: expected a folder, got a file: {args.keep}")
    try:
        r = bench_relay(args.duration, args.rate, folder=args.keep,
                        progress=lambda line: print(f"hil bench relay: {line}",
                                                    file=sys.stderr, flush=True))
    except RuntimeError as exc:       # the relay did not come up or died
        return error("hil bench relay", args.json, str(exc), "failed", 1)
    print(json.dumps(r, indent=2) if args.json else format_relay_bench(r))
    return 0


def cmd_scenarios(args) -> int:
    shipped = builtin_scenarios()
    width = max(len(n) for n in shipped) + 2
    for name, s in shipped.items():
        print(f"{name:<{width}}{s.description}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parser().parse_args(argv)
    except UsageError as exc:
        return usage_error(exc, argv)
    try:
        return {"thesis": cmd_thesis, "run": cmd_run, "scenarios": cmd_scenarios,
                "campaign": cmd_campaign, "experiments": cmd_experiments, "sweep": cmd_sweep,
                "bench-run": cmd_bench_run, "serve": cmd_serve,
                "bench-ground": cmd_bench_ground, "bench": cmd_bench}[args.command](args)
    except ConfigError as exc:
        return error("hil", getattr(args, "json", False), str(exc), "config", 2)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
