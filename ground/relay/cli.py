"""``ground relay``: the motion-capture relay's commands.

    ground relay run [-c FILE]                the relay in the foreground (the service's)
    ground relay status [-c FILE] [--json]    its status file, as text or JSON
    ground relay calibrate ...                the mocap -> table transform from known points
    ground relay install-service [...]        ground-relay.service for this venv

``-c/--config`` (after ``relay``'s command) or ``ground --config`` (before it) names
the ground configuration; its [relay] section and [[platform]] entries are the relay's.
Exit status: 0; 1 (no status to show); 2 (a usage or configuration error).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["add_parser", "main"]


def add_parser(sub, common) -> None:
    """``relay`` and its commands under ``sub`` (ground's subparsers); ``common``: the
    parent parser of ``--json``."""
    import argparse

    rp = sub.add_parser("relay", parents=[common], help="the motion-capture relay: frames in, "
                        "pose packets out")
    rsub = rp.add_subparsers(dest="relay_command", required=True, metavar="ACTION")
    cfg = argparse.ArgumentParser(add_help=False)
    cfg.add_argument("-c", "--config", type=Path, dest="relay_config", metavar="FILE",
                     default=None, help="ground configuration (default: ground --config)")
    rsub.add_parser("run", parents=[common, cfg],
                    help="run the relay (foreground; the ground-relay service's command)")
    rsub.add_parser("status", parents=[common, cfg], help="the running relay's counters")
    from ground.install import RELAY_SERVICE, add_arguments

    add_arguments(rsub.add_parser("install-service", help="write ground-relay.service for "
                                  "this venv, add its user and folders"), RELAY_SERVICE)
    _calibrate_parser(rsub, [common, cfg])


def _calibrate_parser(rsub, parents) -> None:
    # RECONCILE (helper E): ground/relay/calibrate.py gives `add_parser(subparsers,
    # parents)` (adding "calibrate") and `main(args) -> int`; until it does, the
    # command says it is missing.
    try:
        from ground.relay import calibrate
    except ImportError:
        rsub.add_parser("calibrate", parents=parents,
                        help="(not in this build) the transform from known points")
        return
    calibrate.add_parser(rsub, parents)


def _config_path(args) -> Path:
    return args.relay_config if args.relay_config is not None else args.config


def main(args) -> int:
    """Run ``ground relay ACTION``; a ConfigError propagates (ground's main: exit 2)."""
    from ground.config import load_ground_config

    action = args.relay_command
    if action == "install-service":
        from ground.install import RELAY_SERVICE, main as install_main

        return install_main(args, RELAY_SERVICE)
    if action == "calibrate":
        try:
            from ground.relay import calibrate
        except ImportError:
            print("ground relay calibrate: not in this build (ground/relay/calibrate.py)",
                  file=sys.stderr)
            return 2
        return calibrate.main(args)
    cfg = load_ground_config(_config_path(args))
    if action == "run":
        from ground.relay.service import serve

        return serve(cfg)
    return _status(args, cfg)


def _status(args, cfg) -> int:
    from ground.relay.status import read_status

    st = read_status(cfg.relay.status_file)
    if st is None:
        msg = (f"no relay status at {cfg.relay.status_file} (is ground relay running? "
               f"relay.status_file)")
        if args.json:
            print(json.dumps({"ok": False, "error": msg, "code": "no_status"}))
        else:
            print(f"ground: {msg}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    print(format_status(st))
    return 0


def _us(x) -> str:
    return f"{x:.0f} us" if isinstance(x, (int, float)) else "-"


def format_status(st: dict) -> str:
    """The status as text: the source's line, the latency, one line per platform."""
    src = st.get("source") or {}
    age = st.get("age_s")
    lines = [f"relay {st.get('state')} ({src.get('kind')})"
             + (f", status {age:.1f} s old" if isinstance(age, (int, float)) else "")
             + f": {src.get('frames', 0)} frames, {src.get('decode_errors', 0)} decode errors, "
             f"{src.get('drops', 0)} dropped, {src.get('unknown_bodies', 0)} unknown bodies"
             + (f" ({', '.join(src['unknown_names'])})" if src.get("unknown_names") else "")]
    lat = st.get("latency_us") or {}
    lines.append(f"latency (arrival -> last packet sent): p50 {_us(lat.get('p50'))}, "
                 f"p99 {_us(lat.get('p99'))}, max {_us(lat.get('max'))} ({lat.get('n', 0)} frames)")
    for name, p in (st.get("platforms") or {}).items():
        off = p.get("clock_offset_s")
        age_t = p.get("last_tracked_age_s")
        lines.append(
            f"  {name:<12} {p.get('poses_out', 0)} poses, {p.get('untracked_out', 0)} untracked "
            f"({p.get('lost', 0)} lost), {p.get('send_errors', 0)} send errors; clock offset "
            + (f"{off:+.6f} s" if isinstance(off, (int, float)) else "unknown")
            + (f" ({p['clock_warning']})" if p.get("clock_warning") else "")
            + (f"; last tracked {age_t:.2f} s ago" if isinstance(age_t, (int, float)) else ""))
    for w in st.get("warnings") or ():
        lines.append(f"warning: {w}")
    return "\n".join(lines)
