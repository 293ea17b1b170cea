"""``flightsw``: the flight software's command line.

    flightsw run --config FILE [--controller pd|sac] [--duration S] [--json] [...]
    flightsw bench [--controller pd|sac] [--config FILE] [--ticks N] [--json]
    flightsw bench --loop [--seconds S] [--config FILE] [--json]
    flightsw valves-off [--config FILE]
    flightsw daemon --config FILE   the platform service (systemd)
    flightsw selftest               check this release
    flightsw install-service [--dry-run] [--root DIR] [...]   the systemd unit for this venv
    flightsw log show FILE | flightsw log csv FILE [--out CSV]
    flightsw log export FILE --format csv|npz|mat|parquet [-o OUT] [--force]
    flightsw config show            print the shipped configuration (Table 4.1)
    flightsw config check FILE      validate a configuration file

Exit status: 0 on success; 1 when a run ended in SAFE by a fault; 2 on a usage or
configuration error (one line on stderr; ``config check``: one line per problem).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from flightsw.clitools import Parser, UsageError, Version, error, usage_error
from flightsw.config import ConfigError, default_config_text, load_config

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="flightsw", description="Flight software for an "
                                "air-bearing spacecraft platform.")
    p.add_argument("--version", action=Version, version="flightsw {}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="fly: the 500 Hz loop with real poses and valves")
    r.add_argument("--config", type=Path, required=True, help="platform configuration")
    r.add_argument("--controller", choices=("pd", "sac"), help="default: control.position")
    r.add_argument("--duration", type=float, metavar="S",
                   help="seconds of RUNNING (default: run.duration_s)")
    r.add_argument("--actuator", choices=("gpio", "serial", "udp"),
                   help="valve back-end (default: actuator.kind)")
    r.add_argument("--log-dir", type=Path, help="onboard log folder (default: telemetry.log_dir)")
    r.add_argument("--no-log", action="store_true", help="do not write the onboard log")
    r.add_argument("--run-id", help="name of the run (default: UTC time and controller)")
    r.add_argument("--no-realtime", action="store_true",
                   help="skip the real-time set-up (SCHED_FIFO, mlockall, affinity)")
    r.add_argument("--clock", choices=("monotonic", "lockstep"), default="monotonic",
                   help="lockstep: one tick per pose of a simulator, on its time (hil serve)")
    r.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="with --clock lockstep: seconds without a pose before SAFE (default 5)")
    r.add_argument("--busy-poll", action="store_true",
                   help="with --clock lockstep: wait for poses by spinning, not sleeping "
                        "(a faster bench; a core kept busy)")
    r.add_argument("--telemetry-token", type=int, default=0, metavar="N",
                   help="the run's token in every live frame (the ground's, 0..2^32-1)")
    r.add_argument("--status-fd", type=int, default=-1, metavar="FD",
                   help="report readiness, heartbeats and the end on this inherited pipe "
                        "(the platform daemon's)")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")

    b = sub.add_parser("bench", help="time the tick stage by stage, or the loop's lateness")
    b.add_argument("--controller", choices=("pd", "sac"), help="default: control.position")
    b.add_argument("--config", type=Path, help="configuration (default: shipped Table 4.1)")
    b.add_argument("--ticks", type=int, default=50_000,
                   help="timed ticks, at least 20000 (default 50000)")
    b.add_argument("--loop", action="store_true",
                   help="measure the scheduler alone at loop.rate_hz: wake-up lateness")
    b.add_argument("--seconds", type=float, default=10.0, help="with --loop: how long (default 10)")
    b.add_argument("--no-realtime", action="store_true", help="with --loop: skip the real-time set-up")
    b.add_argument("--no-watchdog", action="store_true",
                   help="with --loop: without the tick watchdog's thread (to compare)")
    b.add_argument("--watchdog", action="store_true",
                   help="measure the tick watchdog: stuck ticks injected, time to valves closed")
    b.add_argument("--trips", type=int, default=20,
                   help="with --watchdog: stuck ticks of each kind (default 20)")
    b.add_argument("--json", action="store_true", help="print one JSON object")

    d = sub.add_parser("daemon", help="the platform service: the ground's command link")
    d.add_argument("--config", type=Path, required=True, help="daemon configuration (TOML)")
    sub.add_parser("selftest", help="check this release: imports, configuration, a short flight")
    ins = sub.add_parser("install-service", help="write the systemd unit for this venv, add "
                         "its user, groups and folders (flightsw.service.install)")
    # flightsw.service.install.add_install_arguments' options, written here: building
    # the parser must not import the service layer (asyncio, ssl) into every run
    ins.add_argument("--prefix", metavar="VENV", help="the venv whose bin/flightsw the unit "
                     f"runs (default: this one, {sys.prefix})")
    ins.add_argument("--root", metavar="DIR", help="install under DIR (an image or a scratch "
                     "root): every path there, the user added to DIR/etc/passwd, no systemctl")
    ins.add_argument("--dry-run", action="store_true",
                     help="print every action (the unit's text too) and do nothing")
    ins.add_argument("--user", metavar="NAME", help="the service's system user (default flightsw)")
    ins.add_argument("--config", metavar="FILE", dest="service_config",
                     help="the daemon configuration the service "
                     "reads (default /etc/flightsw/daemon.toml)")
    ins.add_argument("--force", action="store_true", help="replace a unit that is there and differs")
    ins.add_argument("--enable", action="store_true", help="also systemctl enable --now the service")

    v = sub.add_parser("valves-off", help="drive every valve and the air bearing closed")
    v.add_argument("--config", type=Path, help="configuration (default: shipped)")
    v.add_argument("--actuator", choices=("gpio", "serial", "udp"))

    lg = sub.add_parser("log", help="read an onboard log")
    lsub = lg.add_subparsers(dest="action", required=True, metavar="ACTION")
    ls = lsub.add_parser("show", help="header and size of a log")
    ls.add_argument("file", type=Path)
    ln = lsub.add_parser("noise", help="the motion capture's noise in a log's poses: "
                         "what estimator.position_noise_m and attitude_noise_rad take")
    ln.add_argument("file", type=Path)
    ln.add_argument("--json", action="store_true", help="print one JSON object")
    lc = lsub.add_parser("csv", help="a log as CSV")
    lc.add_argument("file", type=Path)
    lc.add_argument("--out", type=Path, help="CSV file (default: standard output)")
    le = lsub.add_parser("export", help="a log as CSV, NPZ, MATLAB .mat or Parquet: every "
                         "value to the bit, with units and the configuration")
    le.add_argument("file", type=Path)
    le.add_argument("--format", required=True, metavar="csv|npz|mat|parquet",
                    help="mat and parquet need the export extra: pip install 'flightsw[export]'")
    le.add_argument("-o", "--out", type=Path,
                    help="output file (default: FILE with the format's suffix)")
    le.add_argument("--force", action="store_true", help="overwrite OUT if it exists")

    c = sub.add_parser("config", help="show or check a configuration")
    csub = c.add_subparsers(dest="action", required=True, metavar="ACTION")
    csub.add_parser("show", help="print the shipped configuration")
    chk = csub.add_parser("check", help="validate a configuration file")
    chk.add_argument("file", type=Path)
    return p


def cmd_run(args) -> int:
    from flightsw.config import check_duration, with_overrides
    from flightsw.host.flight import Flight, format_summary

    if args.duration is not None:     # the bound of run.duration_s
        args.duration = check_duration(args.duration, "--duration")
    if not 0.1 <= args.lockstep_timeout <= 600.0:
        raise ConfigError(f"--lockstep-timeout: expected seconds in [0.1, 600], got "
                          f"{args.lockstep_timeout!r}")
    if args.busy_poll and args.clock != "lockstep":
        raise ConfigError(f"--busy-poll: expected with --clock lockstep (a simulator's "
                          f"bench), got --clock {args.clock}")
    cfg = load_config(args.config)
    if args.actuator:
        cfg = with_overrides(cfg, **{"actuator.kind": args.actuator})
    text = args.config.read_text(encoding="utf-8")
    lockstep = args.clock == "lockstep"
    from flightsw.io.telemetry import LogError

    try:
        flight = Flight(cfg, controller=args.controller, duration_s=args.duration,
                        log_dir=False if args.no_log else args.log_dir, run_id=args.run_id,
                        realtime=not args.no_realtime and not lockstep, config_text=text,
                        clock="lockstep" if lockstep else None,
                        lockstep_timeout_s=args.lockstep_timeout, busy_poll=args.busy_poll,
                        telemetry_token=args.telemetry_token, status_fd=args.status_fd,
                        status_line=sys.stderr.isatty())   # a terminal only: quiet otherwise
    except LogError as exc:        # nothing moved: the valves were closed and stay so
        raise ConfigError(f"telemetry.log_dir: {exc}") from None
    summary = flight.run()
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    if flight.error is not None:
        raise flight.error
    return 0 if summary["ended"] else 1


def cmd_bench(args) -> int:
    from flightsw.host.bench import format_bench, run_bench

    if args.watchdog:
        from flightsw.host.bench import format_watchdog_bench, run_watchdog_bench

        if not 1 <= args.trips <= 1000:
            raise ConfigError(f"--trips: expected an integer in [1, 1000], got {args.trips}")
        result = run_watchdog_bench(load_config(args.config), args.trips)
        print(json.dumps(result, indent=2) if args.json else format_watchdog_bench(result))
        return 0
    if args.loop:
        from flightsw.host.bench import format_loop_bench, run_loop_bench

        if not args.seconds > 0:
            raise ConfigError(f"--seconds: expected a number > 0, got {args.seconds!r}")
        result = run_loop_bench(load_config(args.config), args.seconds,
                                realtime=not args.no_realtime, watchdog=not args.no_watchdog)
        print(json.dumps(result, indent=2) if args.json else format_loop_bench(result))
        return 0
    if args.ticks < 20_000:
        raise ConfigError(f"--ticks: expected an integer >= 20000, got {args.ticks}")
    cfg = load_config(args.config)
    result = run_bench(cfg, args.controller, ticks=args.ticks)
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0


def cmd_daemon(args) -> int:
    from flightsw.service.daemon import main as daemon_main

    return daemon_main(args.config)


def cmd_selftest(args) -> int:
    from flightsw.service.selftest import main as selftest_main

    return selftest_main()


def cmd_install_service(args) -> int:
    from flightsw.service import FLIGHTSW_SERVICE, install_command

    return install_command(FLIGHTSW_SERVICE, args)


def cmd_valves_off(args) -> int:
    from flightsw.io.actuators import make_actuator

    cfg = load_config(args.config)
    act = make_actuator(cfg, args.actuator)   # made with every output closed
    act.close()
    print(f"valves closed ({args.actuator or cfg.actuator.kind})")
    return 0


def cmd_log(args) -> int:
    """``log show`` / ``log csv``. A file that cannot be read or is not a log: one line
    on stderr (the file and the reason) and exit status 2, through ConfigError."""
    from flightsw.io.telemetry import LogFormatError, read_log

    if args.action == "export":
        return cmd_log_export(args)
    try:
        log = read_log(args.file)
    except LogFormatError as exc:       # its message starts with the file's name
        raise ConfigError(str(exc).replace("\n", " ")) from None
    except OSError as exc:
        raise ConfigError(f"{args.file}: expected a readable onboard log, got "
                          f"{type(exc).__name__}: {exc.strerror or exc}") from None
    if args.action == "noise":
        return _log_noise(args, log)
    if args.action == "show":
        # the reader let through JSON-like header values only: json.dumps cannot fail
        h = {k: v for k, v in log.header.items() if k not in ("fields", "units", "config")}
        print(json.dumps({**h, "records": int(log.records.shape[0]), "blocks": log.blocks,
                          "complete": log.complete, "trailing_bytes": log.trailing_bytes,
                          "dropped_records": log.dropped_records}, indent=2))
        return 0
    import numpy as np

    try:
        out = open(args.out, "w", encoding="utf-8") if args.out else sys.stdout
    except OSError as exc:
        raise ConfigError(f"{args.out}: expected a file to write the CSV to, got "
                          f"{type(exc).__name__}: {exc.strerror or exc}") from None
    try:
        # %.17g: every float64 back exactly (%.10g cut a Unix capture time to 0.1 s:
        # 10 distinct pose_time values in 4,536 rows)
        np.savetxt(out, log.records, delimiter=",", fmt="%.17g", header=",".join(log.fields),
                   comments="")
    except BrokenPipeError:
        # the reader went away (``flightsw log csv FILE | head``): no traceback; what
        # is still buffered goes nowhere (Python's own advice for SIGPIPE)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    finally:
        if args.out:
            out.close()
    return 0


def _log_noise(args, log) -> int:
    """``log noise``: flightsw.io.posenoise on the log's poses; the [estimator] lines
    to paste. Too few regular poses: one line, exit status 2."""
    from flightsw.io.posenoise import pose_noise

    try:
        n = pose_noise(*(log.column(c) for c in ("pose_fresh", "pose_seq", "pose_time",
                                                  "pose_x", "pose_y", "pose_theta")))
    except ValueError as exc:
        raise ConfigError(f"{args.file}: {exc}") from None
    if args.json:
        print(json.dumps({**dataclasses.asdict(n), "position_noise_m": n.position_m}))
        return 0
    print(f"{args.file}: {n.poses} poses, {n.triples} runs of three at {n.step_s * 1e3:.3g} ms")
    print(f"  x      {n.x_m * 1e3:.4f} mm    (RMS {n.x_rms_m * 1e3:.4f} mm)")
    print(f"  y      {n.y_m * 1e3:.4f} mm    (RMS {n.y_rms_m * 1e3:.4f} mm)")
    print(f"  theta  {n.theta_rad * 1e3:.4f} mrad  (RMS {n.theta_rms_rad * 1e3:.4f} mrad)")
    worst = max(n.x_rms_m / n.x_m if n.x_m else 1.0, n.y_rms_m / n.y_m if n.y_m else 1.0,
                n.theta_rms_rad / n.theta_rad if n.theta_rad else 1.0)
    if worst > 1.5:
        print(f"  the RMS is {worst:.1f} times the robust figure: the stream has outliers "
              f"(the filter's gate refuses them; README, Estimator)")
    print("[estimator]   # to paste (README, Estimator: how to choose the rest)")
    print(f"position_noise_m = {max(n.position_m, 1e-6):.3g}")
    print(f"attitude_noise_rad = {max(n.theta_rad, 1e-6):.3g}")
    return 0


def cmd_log_export(args) -> int:
    """``log export``: the log read once, written in one format (flightsw.io.logexport).
    A bad format, a missing extra, an existing OUT (without --force), a log that
    cannot be read: one line, exit status 2."""
    from flightsw.io import ExportError, export, export_path, log_columns, require_extra

    try:
        require_extra(args.format)       # before reading anything
        out = args.out or export_path(args.file, args.format)
        done = export(log_columns(args.file), args.format, out, force=args.force,
                      source=args.file)
    except ExportError as exc:
        raise ConfigError(str(exc)) from None
    for old, new in done.renamed.items():
        print(f"flightsw: field {old!r} saved as {new!r} ({done.format} names)", file=sys.stderr)
    print(f"{done.path}: {done.records} records x {done.fields} fields ({done.format})")
    return 0


def cmd_config(args) -> int:
    if args.action == "show":
        sys.stdout.write(default_config_text())
        return 0
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        for line in exc.errors:       # every problem of the file, one a line
            print(f"flightsw: {line}", file=sys.stderr)
        return 2
    print(f"{args.file}: ok ({len(cfg.thrusters.nozzle)} nozzles, {cfg.loop.rate_hz:g} Hz, "
          f"{cfg.control.position} position control)")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parser().parse_args(argv)
    except UsageError as exc:
        return usage_error(exc, argv)
    # numpy's OpenBLAS starts a thread per CPU at import (each with its 8 MiB stack and
    # buffers, all locked by the real-time set-up); the tick's small algebra wants
    # none. Only what is set before numpy is imported counts; the daemon's runs
    # inherit it (flightsw.host.rtsetup: the memory the loop locks).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        return {"run": cmd_run, "bench": cmd_bench, "valves-off": cmd_valves_off,
                "log": cmd_log, "config": cmd_config, "daemon": cmd_daemon,
                "selftest": cmd_selftest, "install-service": cmd_install_service,
                }[args.command](args)
    except ConfigError as exc:                      # every error, each on its line
        return error("flightsw", getattr(args, "json", False), str(exc), "config", 2)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
