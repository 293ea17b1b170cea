"""``flightsw``: the flight software's command line.

    flightsw bench [--controller pd|sac] [--config FILE] [--ticks N] [--json]
    flightsw config show            print the shipped configuration (Table 4.1)
    flightsw config check FILE      validate a configuration file

Exit status: 0 on success, 2 on a usage or configuration error (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import __version__
from .config import ConfigError, default_config_text, load_config

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flightsw", description="Flight software for an "
                                "air-bearing spacecraft platform.")
    p.add_argument("--version", action="version", version=f"flightsw {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    b = sub.add_parser("bench", help="time the tick stage by stage and count its allocations")
    b.add_argument("--controller", choices=("pd", "sac"), help="default: control.position")
    b.add_argument("--config", type=Path, help="configuration (default: shipped Table 4.1)")
    b.add_argument("--ticks", type=int, default=50_000, help="timed ticks (default 50000)")
    b.add_argument("--json", action="store_true", help="print one JSON object")

    c = sub.add_parser("config", help="show or check a configuration")
    csub = c.add_subparsers(dest="action", required=True, metavar="ACTION")
    csub.add_parser("show", help="print the shipped configuration")
    chk = csub.add_parser("check", help="validate a configuration file")
    chk.add_argument("file", type=Path)
    return p


def cmd_bench(args) -> int:
    from .bench import format_bench, run_bench

    if args.ticks < 20_000:
        raise ConfigError(f"--ticks: expected an integer >= 20000, got {args.ticks}")
    cfg = load_config(args.config)
    result = run_bench(cfg, args.controller, ticks=args.ticks)
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0


def cmd_config(args) -> int:
    if args.action == "show":
        sys.stdout.write(default_config_text())
        return 0
    cfg = load_config(args.file)
    print(f"{args.file}: ok ({len(cfg.thrusters.nozzle)} nozzles, {cfg.loop.rate_hz:g} Hz, "
          f"{cfg.control.position} position control)")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return {"bench": cmd_bench, "config": cmd_config}[args.command](args)
    except ConfigError as exc:
        print(f"flightsw: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
