"""``ground``: the ground station's command line.

    ground daemon --config FILE          the ground station's service
    ground install-service [--dry-run] [--root DIR] [...]   ground.service for this venv
    ground keygen [--out FILE]           a new pre-shared key (64 hex digits)
    ground platforms | runs
    ground status PLATFORM | releases PLATFORM | rollback PLATFORM | abort PLATFORM
    ground deploy PLATFORM [WHEEL]       (a wheel of this checkout when none is given)
    ground run PLATFORM --controller pd|sac [--scenario NAME] [--duration S]
               [--config FLIGHT.toml] [--wait]
    ground watch PLATFORM [--once] [--interval S]
    ground logs list PLATFORM | ground logs fetch RUN [--force]
    ground logs export RUN --format csv|npz|mat|parquet [-o OUT] [--force]
    ground report RUN [--figures] [--format png|pdf|svg]
    ground relay run|status|calibrate [-c FILE]   the motion-capture relay (ground.relay.cli)

Every command but ``daemon``, ``keygen`` and ``report`` talks to the daemon over its
Unix socket. ``--config`` (default ``$FLIGHTSW_GROUND_CONFIG`` or
/etc/flightsw/ground.toml) says where that is. ``--json`` (before or after the
command) prints the answer as one JSON document, and every error as one JSON object on
stdout, ``{"ok": false, "error": ..., "code": ...}``. Exit status, with --json or
without: 0 on success; 1 when the operation failed (the reason in one line on stderr);
2 for a usage or configuration error. Progress (uploads, fetches) goes to stderr as
tqdm bars on a terminal only (ground.progress); ``watch`` rewrites its line in place
on a terminal only.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from flightsw.clitools import Parser, UsageError, Version, error, usage_error
from flightsw.config import ConfigError

__all__ = ["main"]

DEFAULT_CONFIG = "/etc/flightsw/ground.toml"


class Failed(Exception):
    """The operation failed: exit 1 with this reason; ``code`` names it for ``--json``
    (the platform's or the ground daemon's code when they gave one)."""

    def __init__(self, message: str, code: str = "failed"):
        super().__init__(message)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="ground", description="Ground station for flightsw platforms.")
    p.add_argument("--version", action=Version, version="ground (flightsw) {}")
    p.add_argument("--config", type=Path,
                   default=Path(os.environ.get("FLIGHTSW_GROUND_CONFIG", DEFAULT_CONFIG)),
                   help=f"ground configuration (default: $FLIGHTSW_GROUND_CONFIG or {DEFAULT_CONFIG})")
    p.add_argument("--json", action="store_true", help="print the answer as JSON")
    # --json after the command too (``ground runs --json``): each command takes it, and
    # leaves the one given before the command alone when it is not repeated.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                        help="print the answer as JSON")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser("daemon", parents=[common], help="run the ground station's service")
    from ground.install import add_arguments as install_arguments

    install_arguments(sub.add_parser("install-service", help="write ground.service for this "
                                     "venv, add its user and folders"))
    k = sub.add_parser("keygen", parents=[common], help="a new pre-shared key for a platform")
    k.add_argument("--out", type=Path, help="write it here (mode 0600) instead of printing")
    sub.add_parser("platforms", parents=[common], help="the platforms and their links")
    sub.add_parser("runs", parents=[common], help="the runs on record")
    for name, helptext in (("status", "a platform's state, release and health"),
                           ("releases", "the builds installed on a platform"),
                           ("rollback", "back to the previous build that passed its selftest"),
                           ("abort", "end the running run: SAFE, valves closed")):
        sp = sub.add_parser(name, parents=[common], help=helptext)
        sp.add_argument("platform")
    d = sub.add_parser("deploy", parents=[common], help="send a build, selftest it, switch to it")
    d.add_argument("platform")
    d.add_argument("wheel", nargs="?", type=Path, help="default: build one of this checkout")
    r = sub.add_parser("run", parents=[common], help="start a run")
    r.add_argument("platform")
    r.add_argument("--controller", choices=("pd", "sac"), required=True)
    r.add_argument("--scenario", default="", help="what was set up (recorded with the run)")
    r.add_argument("--duration", type=float, metavar="S")
    r.add_argument("--flight-config", type=Path, metavar="FILE",
                   help="the flight configuration (default: the platform's in the ground config)")
    r.add_argument("--wait", action="store_true", help="until the run ends and its log is in")
    w = sub.add_parser("watch", parents=[common], help="the live telemetry of a platform")
    w.add_argument("platform")
    w.add_argument("--once", action="store_true", help="one reading, then exit")
    w.add_argument("--interval", type=float, default=0.2, help="refresh period, s")
    lg = sub.add_parser("logs", parents=[common], help="onboard logs")
    lsub = lg.add_subparsers(dest="action", required=True, metavar="ACTION")
    ll = lsub.add_parser("list", parents=[common], help="the logs on a platform")
    ll.add_argument("platform")
    lf = lsub.add_parser("fetch", parents=[common], help="collect (or finish collecting) a run's log")
    lf.add_argument("run")
    lf.add_argument("--force", action="store_true",
                    help="fetch it again even when the log here is the platform's")
    le = lsub.add_parser("export", parents=[common],
                         help="a collected run's log as CSV, NPZ, MATLAB .mat or Parquet")
    le.add_argument("run")
    le.add_argument("--format", required=True, metavar="csv|npz|mat|parquet",
                    help="mat and parquet need the export extra: pip install 'flightsw[export]'")
    le.add_argument("-o", "--out", type=Path,
                    help="output file (default: RUN with the format's suffix, here)")
    le.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    cp = sub.add_parser("campaign", parents=[common],
                        help="N trials of a scenario back to back, the return to the start "
                             "between them, and chapter 5's report from their logs")
    cp.add_argument("platform")
    cp.add_argument("--scenario", required=True, help="what is set up (the fan, the mass)")
    cp.add_argument("--controller", choices=("pd", "sac", "both"), default="both")
    cp.add_argument("--trials", type=int, default=5, help="per controller (default 5)")
    cp.add_argument("--duration", type=float, metavar="S", help="each trial's (default: "
                    "the flight configuration's run.duration_s)")
    cp.add_argument("--start", metavar="X,Y,THETA_DEG",
                    help="the start pose (m, m, deg): flown to before every trial; default: "
                         "where the first trial starts")
    cp.add_argument("--yes", action="store_true", help="no confirmation before each trial")
    cp.add_argument("--return-timeout", type=float, default=120.0, metavar="S",
                    help="the longest a return to the start may take (default 120)")
    cp.add_argument("--flight-config", type=Path, metavar="FILE",
                    help="the flight configuration (default: the platform's)")
    cp.add_argument("--out", type=Path, help="the report's folder (default: "
                    "RUNS_DIR/campaigns/<platform>-<scenario>-<time>)")
    cp.add_argument("--mat", action="store_true", help="also campaign.mat (the export extra)")
    cp.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    cp.add_argument("--format", action="append", metavar="png|pdf|svg",
                    help="figure format: repeatable or a comma list (default png)")
    rp = sub.add_parser("report", parents=[common], help="the metrics of a collected run")
    rp.add_argument("run")
    rp.add_argument("--figures", action="store_true", help="also draw them (matplotlib)")
    rp.add_argument("--format", action="append", metavar="png|pdf|svg",
                    help="figure format (implies --figures): repeatable or a comma list "
                         "(default png)")
    from ground.relay.cli import add_parser as relay_parser

    relay_parser(sub, common)
    return p


# -- talking to the daemon ------------------------------------------------------------

def _ground_config(args):
    from ground.config import load_ground_config

    return load_ground_config(args.config)


def call(args, op: str, **params) -> dict:
    cfg = _ground_config(args)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(cfg.ground.socket)
    except OSError as exc:
        raise Failed(f"the ground daemon is not running ({cfg.ground.socket}: "
                     f"{exc.strerror})", "no_daemon") from None
    from ground.progress import Transfers

    transfers = Transfers()
    try:
        with s, s.makefile("rwb") as f:
            f.write((json.dumps({"op": op, **params}) + "\n").encode())
            f.flush()
            for line in f:
                try:
                    msg = json.loads(line)
                except ValueError:
                    raise Failed(f"the ground daemon answered something else than JSON: "
                                 f"{line[:80]!r}", "bad_answer") from None
                if "progress" in msg:
                    _progress(msg, args, transfers)
                    continue
                if not msg.get("ok"):
                    raise Failed(msg.get("error") or "failed", msg.get("code") or "failed")
                return msg
    except OSError as exc:              # the daemon went away mid-answer
        raise Failed(f"the ground daemon closed the connection ({exc.strerror or exc})",
                     "no_daemon") from None
    finally:
        transfers.close()
    raise Failed("the ground daemon closed the connection", "no_daemon")


def _progress(msg: dict, args, transfers) -> None:
    """A progress message of the daemon's: on stderr, bars on a terminal only
    (ground.progress); nothing with --json."""
    if args.json:
        return
    if "total" in msg:
        transfers.update(msg["progress"], msg["done"], msg["total"])
    else:
        print(f"{msg['progress']}: {msg.get('detail') or msg.get('run', '')}", file=sys.stderr)


def _out(args, obj, text: str) -> None:
    print(json.dumps(obj, indent=2) if args.json else text)


# -- commands ---------------------------------------------------------------------------

def cmd_keygen(args) -> int:
    from flightsw.service import new_key

    key = new_key().hex()
    if args.out is None:
        print(key)
        return 0
    fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key + "\n")
    print(f"key written to {args.out}", file=sys.stderr)
    return 0


def cmd_platforms(args) -> int:
    r = call(args, "platforms")
    lines = [f"{p['name']:<12}{p['address']:<24}" + _link_state(p)
             + (f"; {_clock_text(p['clock'], short=True)}" if p.get("clock") else "")
             for p in r["platforms"]]
    from ground.relay.status import platform_summary

    lines = [line + (f"\n{'':<12}{platform_summary(p['relay'])}" if p.get("relay") else "")
             for line, p in zip(lines, r["platforms"])]
    t = r["telemetry"]
    lines = lines or ["no platforms configured"]
    lines.append(f"live telemetry on UDP {t['port']}: {t['malformed']} malformed datagrams, "
                 f"{t['unknown_run']} frames of no run of ours")
    _out(args, r["platforms"], "\n".join(lines))
    return 0


def _link_state(p: dict) -> str:
    """``connected since T``, ``disconnected since T (why)`` or ``not connected (why)``
    (never yet)."""
    state = p.get("state") or ("connected" if p["connected"] else "disconnected")
    since = f" since {p['since']}" if p.get("since") else ""
    if state == "connected":
        return f"connected{since}"
    if state == "disconnected":
        lost, now = p.get("lost"), p["error"]
        why = f"{lost}; now: {now}" if lost and now and lost != now else (lost or now)
        return f"disconnected{since} ({why})"
    return f"not connected ({p['error']})"


def _clock_text(c: dict, short: bool = False) -> str:
    """A platform's clock offset as the ground measured it (ground.link
    clock_entry): ``clock +37.250012 s +-45 us (rtt 90 us, 8 samples, 3 s ago), drift
    +1.2 ppm``, ``WARNING: clock offset unknown (why)``; a warning after it.
    ``short``: offset, its uncertainty and the warning only."""
    warning = c.get("warning")
    if c.get("offset_s") is None:
        why = f" ({c['error']})" if c.get("error") else ""
        return f"WARNING: clock offset unknown{why}"
    text = f"clock {c['offset_s']:+.6f} s +-{c['rtt_s'] / 2 * 1e6:.0f} us"
    if not short:
        drift = c.get("drift_ppm")
        text += (f" (rtt {c['rtt_s'] * 1e6:.0f} us, {c['samples']} samples, "
                 f"{c['age_s']:.0f} s ago), drift "
                 + (f"{drift:+.1f} ppm" if drift is not None else "n/a"))
    return text + (f" WARNING: {warning}" if warning else "")


def cmd_status(args) -> int:
    r = call(args, "status", platform=args.platform)
    h = r["health"]
    run = r["run"]
    last = r["last_run"]
    temp = f"{h['cpu_temp_c']:.1f} C" if h.get("cpu_temp_c") is not None else "n/a"
    text = "\n".join([
        f"{r['platform']}: {r['state']}, release {r['release'] or '(none deployed)'}",
        f"  run: {run['run'] if run else '-'}; last run: "
        + (f"{last['run']} (exit {last['exit']})" if last else "-"),
        f"  health: cpu {temp}, load {h['load'][0]:.2f}, disk free "
        f"{h['disk_free_bytes'] / 1e9:.1f} GB, clock {time.strftime('%H:%M:%S', time.gmtime(h['time_unix']))} UTC "
        f"({h['time_unix'] - time.time():+.3f} s from here)",
    ] + ([f"  {_clock_text(r['clock'])}"] if r.get("clock") else []))
    from ground.relay.status import platform_summary

    if r.get("relay"):
        text += f"\n  {platform_summary(r['relay'])}"
    _out(args, r, text)
    return 0


def cmd_releases(args) -> int:
    r = call(args, "releases", platform=args.platform)
    # the version (flightsw.__version__ of the build: its commit) beside the id; a
    # damaged record has neither version nor date
    width = max([30] + [len(x["id"]) + 2 for x in r["releases"]])
    lines = [f"{'*' if x['current'] else ' '} {x['id']:<{width}}"
             f"{(x.get('installed_utc') or '-')[:19]:<19}  "
             f"version {x.get('version') or '-'}  "
             f"selftest {'passed' if x['selftest']['ok'] else 'FAILED'}" for x in r["releases"]]
    _out(args, r, "\n".join(lines) or "no releases")
    return 0


def cmd_rollback(args) -> int:
    r = call(args, "rollback", platform=args.platform)
    _out(args, r, f"{args.platform}: current release {r['current']}")
    return 0


def cmd_abort(args) -> int:
    r = call(args, "abort", platform=args.platform)
    _out(args, r, f"{args.platform}: run {r['run']} aborted")
    return 0


def find_checkout(start: Path) -> Path | None:
    import tomllib

    for d in [start, *start.parents]:
        p = d / "pyproject.toml"
        if p.is_file():
            try:
                if tomllib.loads(p.read_text()).get("project", {}).get("name") == "flightsw":
                    return d
            except (OSError, tomllib.TOMLDecodeError):
                pass
    return None


def _source_files(checkout: Path) -> list[str] | None:
    """What git tracks in ``checkout`` (and new files it does not ignore), or None
    when it is not a git work tree."""
    try:
        p = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"],
                           cwd=checkout, capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if p.returncode != 0:
        return None
    return [f for f in p.stdout.decode().split("\0") if f]


def copy_source(checkout: Path, dest: Path) -> bool:
    """Copy the files git knows of ``checkout`` into ``dest``; False (and nothing
    copied) when it is not a git work tree."""
    files = _source_files(checkout)
    if files is None:
        return False
    for rel in files:
        f = checkout / rel
        if f.is_file():                      # not sockets, fifos, or deleted-but-tracked
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dest / rel)
    return True


def _git_env() -> dict:
    """This environment without GIT_DIR, GIT_WORK_TREE... (a hook's): git finds the
    repository of the folder it is run in."""
    return {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}


def give_history(checkout: Path, src: Path) -> bool:
    """Make the copy ``src`` of ``checkout``'s files a git work tree at the checkout's
    commit (a clone sharing its objects, its index that commit's), so that the build's
    setuptools-scm versions the copy as it would the checkout: the same commit and
    tags, dirty where the files differ from the commit. Nothing of the checkout is
    written. False (nothing done) when the checkout has no commit or git fails."""
    env = _git_env()

    def git(*args: str, cwd: Path) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True,
                              timeout=120, env=env)

    try:
        head = git("rev-parse", "--verify", "-q", "HEAD^{commit}", cwd=checkout)
        if head.returncode != 0:
            return False
        # cloned beside the copy (git clones into an empty folder only), its .git moved in
        hist = src.parent / f"{src.name}-history"
        if git("clone", "-q", "--shared", "--no-checkout", str(checkout), str(hist),
               cwd=src.parent).returncode != 0:
            return False
        os.rename(hist / ".git", src / ".git")
        shutil.rmtree(hist, ignore_errors=True)
        # the index at the checkout's commit, the copy's files left as they are
        return git("reset", "-q", head.stdout.strip(), cwd=src).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def build_wheel(checkout: Path, out: Path, version: str | None = None) -> Path:
    """A wheel of ``checkout`` in ``out``: with this environment's setuptools if it
    has what pyproject.toml's build-system requires (no network), else in pip's
    isolated build environment.

    It is built from a clean copy of the files git knows: setuptools reuses a
    ``build/`` folder in the source tree, and a module deleted from the checkout
    would otherwise still fly. The copy gets the checkout's git history
    (:func:`give_history`), so the wheel's version is the checkout's
    (``0.1.devN+gHASH``, flightsw.__version__); ``version`` gives it another one
    instead (a copy whose history is not the checkout's)."""
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if version is not None:
        env["SETUPTOOLS_SCM_PRETEND_VERSION_FOR_FLIGHTSW"] = version
    with tempfile.TemporaryDirectory(prefix="flightsw-src-") as tmp:
        src = Path(tmp) / "src"
        if copy_source(checkout, src):
            give_history(checkout, src)
        else:
            src = checkout
        base = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out)]
        p = subprocess.run(base + ["--no-build-isolation", "--check-build-dependencies",
                                   str(src)], capture_output=True, text=True, env=env)
        if p.returncode != 0:
            p = subprocess.run(base + [str(src)], capture_output=True, text=True, env=env)
    wheels = sorted(out.glob("flightsw-*.whl"), key=lambda w: w.stat().st_mtime)
    if p.returncode != 0 or not wheels:
        raise Failed(f"building a wheel of {checkout} failed: "
                     f"{(p.stderr or p.stdout).strip().splitlines()[-1:]}")
    return wheels[-1]


def cmd_deploy(args) -> int:
    wheel = args.wheel
    tmp = None
    if wheel is None:
        checkout = find_checkout(Path.cwd())
        if checkout is None:
            raise Failed("no wheel given and no flightsw checkout here to build one")
        tmp = tempfile.TemporaryDirectory()
        print(f"building a wheel of {checkout} ...", file=sys.stderr)
        wheel = build_wheel(checkout, Path(tmp.name))
    elif not wheel.is_file():
        raise ConfigError(f"{wheel}: expected a wheel file, got nothing there")
    import base64

    try:
        data = wheel.read_bytes()
    finally:
        if tmp is not None:
            tmp.cleanup()
    r = call(args, "deploy", platform=args.platform, name=wheel.name,
             wheel_b64=base64.b64encode(data).decode("ascii"))
    _out(args, r, f"{args.platform}: release {r['release']} installed, selftest passed, "
                  f"current ({r['seconds']:.2f} s: upload {r['upload_seconds']:.2f} s, "
                  f"selftest {r['selftest'].get('seconds', 0.0):.2f} s)")
    return 0


def _flight_config_text(args) -> str | None:
    """``--flight-config FILE``'s text (None without it); ConfigError naming the file."""
    if args.flight_config is None:
        return None
    try:
        return args.flight_config.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{args.flight_config}: expected a readable file, got: "
                          f"{exc.strerror}") from None


def cmd_run(args) -> int:
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: expected a number > 0, got {args.duration!r}")
    text = _flight_config_text(args)
    r = call(args, "run", platform=args.platform, controller=args.controller,
             scenario=args.scenario, duration=args.duration, config_text=text, wait=args.wait)
    if args.wait:
        live = r.get("live") or {}
        _out(args, r, f"run {r['run']}: {r['state']}, exit {r.get('exit')}; log "
                      f"{(r.get('log') or {}).get('size', 0)} bytes collected; live frames "
                      f"{live.get('frames', 0)} ({live.get('lost', 0)} lost)")
        if r.get("exit") not in (0, None):
            raise Failed(f"run {r['run']} ended with exit {r.get('exit')}")
    else:
        _out(args, r, f"run {r['run']} started on {args.platform} (release {r.get('release')})")
    return 0


def _watch_line(r: dict) -> str:
    f = r.get("frame")
    if not f:
        return "no live telemetry yet"
    states = {0: "idle", 1: "armed", 2: "running", 3: "safe"}
    from flightsw.tick import Fault

    valves = " ".join(f"{v:5.1f}" for v in f["valves"])
    live = r.get("live") or {}
    state = states.get(int(f["state"]), "?")
    faults = Fault.names(int(f["faults"]))
    if r.get("state") not in (None, "started", "running"):
        # over: the run's own state (its last frame still says "running"), and the
        # faults it ended with (its summary's)
        faults = r.get("faults") or faults
        state = (f"{r['state']}{' (aborted)' if 'abort' in faults else ''}, "
                 f"exit {r.get('exit')}")
    return (f"{r['run']}  t {f['t']:7.2f} s  {state:<7} "
            f"faults {','.join(faults) or '-'}  "
            f"x {f['x']:.4f} y {f['y']:.4f} th {f['theta']:+.3f}  "
            f"err {f['track_err'] * 1000:6.2f} mm  slips {int(f['slips'])}  "
            f"valves [{valves}]  lost {live.get('lost', 0)}")


def cmd_watch(args) -> int:
    """On a terminal one line, rewritten in place; elsewhere (a pipe, a file) a line
    per reading that differs from the one before, and never a carriage return."""
    from ground.progress import is_terminal

    in_place = not args.once and not args.json and is_terminal(sys.stdout)
    last = None
    while True:
        r = call(args, "watch", platform=args.platform)
        if args.json:
            print(json.dumps(r), flush=True)
        elif in_place:
            print("\r" + _watch_line(r) + "\x1b[K", end="", flush=True)
        else:
            line = _watch_line(r)
            if line != last:
                print(line, flush=True)
            last = line
        if args.once:
            return 0
        time.sleep(args.interval)


def cmd_runs(args) -> int:
    r = call(args, "runs")
    lines = [f"{m['run']:<40}{m['platform']:<10}{m['controller']:<5}{m['state']:<10}"
             f"{m.get('scenario', '')}" for m in r["runs"]]
    _out(args, r["runs"], "\n".join(lines) or "no runs on record")
    return 0


def cmd_logs(args) -> int:
    if args.action == "list":
        r = call(args, "logs", platform=args.platform)
        _out(args, r["logs"], "\n".join(f"{x['run']:<40}{x['size']:>12} bytes"
                                        for x in r["logs"]) or "no logs")
        return 0
    if args.action == "export":
        return cmd_logs_export(args)
    r = call(args, "fetch", run=args.run, force=args.force)
    if r.get("already_collected"):
        text = (f"{args.run}: collected already, {r['log']['size']} bytes, sha256 "
                f"{r['log']['sha256']} (the platform's): nothing transferred "
                f"(--force fetches it again)")
    else:
        text = (f"{args.run}: {r['log']['size']} bytes, sha256 {r['log']['sha256']} "
                f"({r.get('transferred', 0)} bytes transferred)")
    _out(args, r, text)
    return 0


def cmd_logs_export(args) -> int:
    """``logs export RUN``: the run's collected log (RUNS_DIR/RUN/flight.fswlog), read
    here, not through the daemon, written by flightsw's export (flightsw.io.logexport)
    into OUT (default ./RUN.<format>). Every user error: one line, exit status 2."""
    from flightsw.io import ExportError, export, export_path, log_columns, require_extra

    try:
        require_extra(args.format)                 # before anything is read
    except ExportError as exc:
        raise ConfigError(str(exc)) from None
    if args.run in ("", ".", "..") or "/" in args.run:
        raise ConfigError(f"run: expected the name of a run on record, got {args.run!r}")
    folder = Path(_ground_config(args).ground.runs_dir) / args.run
    if not (folder / "run.json").is_file():
        raise ConfigError(f"run: expected a run on record, got {args.run!r}")
    log = folder / "flight.fswlog"
    if not log.is_file():
        state = json.loads((folder / "run.json").read_text()).get("state")
        raise ConfigError(f"run {args.run}: expected its log collected (state {state}), "
                          f"got none yet")
    try:
        out = args.out or export_path(f"{args.run}.fswlog", args.format)
        done = export(log_columns(log), args.format, out, force=args.force, source=log)
    except ExportError as exc:
        raise ConfigError(str(exc)) from None
    if not args.json:
        for old, new in done.renamed.items():
            print(f"ground: field {old!r} saved as {new!r} ({done.format} names)",
                  file=sys.stderr)
    _out(args, {"run": args.run, "file": str(done.path), "format": done.format,
                "records": done.records, "fields": done.fields, "renamed": done.renamed},
         f"{done.path}: {done.records} records x {done.fields} fields ({done.format})")
    return 0


def cmd_report(args) -> int:
    from ground.figstyle import parse_formats
    from ground.report import report

    formats = parse_formats(args.format)
    cfg = _ground_config(args)
    r = report(Path(cfg.ground.runs_dir) / args.run, figures=args.figures or bool(args.format),
               formats=formats)
    from ground.report import format_report

    _out(args, r, format_report(r))
    return 0


def _parse_start(text: str | None):
    if text is None:
        return None
    try:
        x, y, th = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--start: expected X,Y,THETA_DEG (m, m, deg), got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, th)):
        raise ConfigError(f"--start: expected finite numbers, got {text!r}")
    return (x, y, math.radians(th))


def _ask(question: str) -> bool:
    print(f"{question} [y/N] ", end="", file=sys.stderr, flush=True)
    answer = sys.stdin.readline()
    return answer.strip().lower() in ("y", "yes")


def cmd_campaign(args) -> int:
    """``ground campaign``: ground.campaign.runner flies it, ground.campaign.fromlogs
    reports it (the same statistics and figures as hil campaign)."""
    from ground.campaign.fromlogs import campaign_from_logs
    from ground.campaign.runner import CampaignError, CampaignPlan, fly_campaign
    from ground.campaign.stats import write_outputs
    from ground.figstyle import parse_formats

    if args.trials < 1 or args.trials > 1000:
        raise ConfigError(f"--trials: expected an integer in [1, 1000], got {args.trials}")
    for name in ("duration", "return_timeout"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--{name.replace('_', '-')}: expected a number > 0, got {v!r}")
    formats = parse_formats(args.format)
    text = _flight_config_text(args)
    controllers = ("pd", "sac") if args.controller == "both" else (args.controller,)
    plan = CampaignPlan(args.platform, args.scenario, controllers, args.trials,
                        duration_s=args.duration, start=_parse_start(args.start),
                        return_timeout_s=args.return_timeout, flight_config=text)
    runs_dir = Path(_ground_config(args).ground.runs_dir)
    out = args.out or runs_dir / "campaigns" / (
        f"{args.platform}-{args.scenario or 'campaign'}-{time.strftime('%Y%m%dT%H%M%S')}")
    say = (lambda line: None) if args.json else (
        lambda line: print(f"campaign: {line}", file=sys.stderr, flush=True))
    stopped, interrupted = None, False
    try:
        with _hangup_is_ctrl_c():
            flown = fly_campaign(plan, lambda op, **kw: call(args, op, **kw), runs_dir,
                                 confirm=None if args.yes else _ask, say=say)
    except CampaignError as exc:
        stopped, interrupted = str(exc), exc.interrupted
        flown = exc.flown
    done = {c: [runs_dir / r for r in rs] for c, rs in flown.trials.items()}
    # a trial that ended badly is on record but not in the statistics
    ok = {c: [f for f in fs if _trial_ok(f)] for c, fs in done.items()}
    ok = {c: fs for c, fs in ok.items() if fs}
    if not ok:
        if interrupted:
            return _error(args.json, f"campaign: {stopped}; no trial to report",
                          "interrupted", 130)
        raise Failed(f"campaign: {stopped or 'no trial flown'}; no trial to report",
                     "stopped" if stopped else "failed")
    camp = campaign_from_logs(args.scenario, ok, spec={
        "platform": args.platform, "start": list(flown.start) if flown.start else None,
        "returns": flown.returns, "stopped": stopped})
    files = write_outputs(camp, out, mat=args.mat, cfg=_run_config(ok),
                          formats=formats, make_figures=not args.no_figures)
    summary = camp.summary()
    summary["out"] = str(out)
    summary["files"] = [str(f) for f in files]
    # with --json one document: a campaign stopped early says so in it
    summary["ok"] = stopped is None
    if stopped:
        summary["error"] = f"campaign: {stopped}"
        summary["code"] = "interrupted" if interrupted else "stopped"
    lines = [f"campaign {args.scenario} on {args.platform}: "
             + ", ".join(f"{c.upper()} {len(fs)} trials" for c, fs in ok.items())]
    for c, st in camp.stats.items():
        lines.append(f"  {c.upper()}: steady max of the mean {st.steady_max_of_mean_mm:.2f} mm, "
                     f"of mean + 3σ {st.steady_max_of_upper_mm:.2f} mm, largest 3σ "
                     f"{st.steady_max_3sd_mm:.2f} mm")
    for r in flown.returns:
        lines.append(f"  return {r['run']}: {r['error_m'] * 1000:.1f} mm, {r['error_deg']:.2f} deg")
    lines.append(f"  report: {out}")
    if stopped:
        lines.append(f"  stopped early: {stopped}")
    _out(args, summary, "\n".join(lines))
    if stopped:
        if not args.json:
            print(f"ground: campaign: {stopped}", file=sys.stderr)
        return 130 if interrupted else 1
    return 0


@contextlib.contextmanager
def _hangup_is_ctrl_c():
    """SIGHUP (the terminal or the ssh session gone) and SIGTERM stop a campaign as
    Ctrl-C does: the platform told to abort, what flew reported."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGHUP, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _trial_ok(folder: Path) -> bool:
    """A trial for the statistics: collected, exit 0, no fault, the valves confirmed
    closed (ground.campaign.runner's test of a clean end)."""
    try:
        meta = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return False
    return (meta.get("state") == "collected" and meta.get("exit") == 0
            and meta.get("valves_off") is True
            and not (meta.get("summary") or {}).get("faults"))


def _run_config(done: dict):
    """The flight configuration of the campaign's first trial (the circle drawn)."""
    from flightsw.config import load_config_text

    for fs in done.values():
        for f in fs:
            try:
                return load_config_text((f / "config.toml").read_text())
            except (OSError, ConfigError):
                continue
    return None


def cmd_daemon(args) -> int:
    from ground.daemon import main as daemon_main

    return daemon_main(str(args.config))


def cmd_install_service(args) -> int:
    from ground.install import main as install_main

    return install_main(args)


def cmd_relay(args) -> int:
    from ground.relay.cli import main as relay_main

    return relay_main(args)


def _error(as_json: bool, message: str, code: str, status: int) -> int:
    """A command's error: one line on stderr, or with --json one JSON object on stdout
    (``{"ok": false, "error", "code"}``); the exit status is the same either way."""
    return error("ground", as_json, message, code, status)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parser().parse_args(argv)
    except UsageError as exc:
        return usage_error(exc, argv)
    handlers = {"daemon": cmd_daemon, "keygen": cmd_keygen, "platforms": cmd_platforms,
                "status": cmd_status, "releases": cmd_releases, "rollback": cmd_rollback,
                "abort": cmd_abort, "deploy": cmd_deploy, "run": cmd_run, "watch": cmd_watch,
                "runs": cmd_runs, "logs": cmd_logs, "report": cmd_report,
                "campaign": cmd_campaign,
                "install-service": cmd_install_service, "relay": cmd_relay}
    try:
        return handlers[args.command](args)
    except ConfigError as exc:
        return _error(args.json, str(exc), "config", 2)
    except Failed as exc:
        return _error(args.json, str(exc), exc.code, 1)
    except FileExistsError as exc:
        return _error(args.json, f"{exc.filename}: exists already", "exists", 1)
    except OSError as exc:              # a file of the command's (keygen --out DIR/...)
        where = f"{exc.filename}: " if exc.filename else ""
        return _error(args.json, f"{where}{exc.strerror or exc}", "os_error", 1)
    except KeyboardInterrupt:
        print(file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
