"""``flightsw daemon``: the platform's service (systemd, Type=notify).

It listens for the ground on TCP (flightsw.service.link: HMAC-authenticated, replay-protected
frames, the platform's name bound into the hand-shake) and answers commands:

    status | ping           release, state, the run, the last run, health
    releases | rollback     the installed builds; back to the previous good one
    deploy_begin/_chunk/_commit   a wheel in chunks, sha256-checked, installed,
                            selftested and qualified, switched to, or rolled back
                            (flightsw.service.releases, flightsw.service.qualify)
    run_start               a run: its configuration travels with the command and is
                            validated before anything moves
    abort                   the running run goes SAFE, whatever state it is in
    clock                   the platform's capture clock, for the ground's offset
                            measurement (cmd_clock: t1 at receipt, t2 at the answer)
    run_info                how a run ended (exit code, summary), or that it runs
    logs | log_info | log_read | log_delete    onboard logs, by run id

**Runs.** A run is a child process (``flightsw run`` of the current release, with the
real-time set-up), so a crash of the loop never takes the daemon down. The daemon
supervises it through a status pipe (the child's ``--status-fd``): the child says
when its signal handlers are in place (an abort before that waits for it, so that an
early abort never kills the child by SIGUSR1's default action: the daemon ignores
SIGUSR1, and children inherit that), its tick watchdog beats every 0.1 s, and it
says when its loop has ended. The daemon kills the child (SIGKILL) when it is not
ready within ``ready_timeout_s``, when its heartbeat stops for
``heartbeat_timeout_s`` (a loop stuck where even its watchdog thread cannot run), or
when it has not finished ``end_timeout_s`` after its loop ended. **Abort** is
SIGUSR1, then SIGTERM after ``abort_escalation_s``, then SIGKILL after as much again,
whatever the child says on its pipe meanwhile: its "loop ended" cannot be checked
(a hostile or broken release could say it with the valves open), so an abort is
bounded by the daemon alone. The price: a child whose log close (an fsync on a slow
SD card) outlasts the escalation loses its printed summary; the run's record then
says how it was ended, and the log keeps what it had written.

However a run ends, the daemon then closes every valve with its own code
(``python -P -m flightsw valves-off`` from the daemon's installation, never the
release's: a hostile build cannot replace it), retrying, with file descriptors held
in reserve so that a full descriptor table cannot stop it; writes how it ended into
``exit.json`` atomically (a temporary file, fsync, rename); and clears the run, in a
``finally`` that nothing skips. A summary the disk could not take is kept in memory,
served by ``run_info``, and written again every few seconds until it fits.

**Resources.** At most ``max_pending_connections`` connections may be
unauthenticated at a time (more are closed at once, counted), each must finish the
hand-shake within ``handshake_timeout_s`` and may send at most 1 KiB before it; at
most ``max_connections`` authenticated ones, each closed after ``idle_timeout_s``
without a request (the ground pings). Every request is checked field by field before
anything is done (:data:`REQUESTS`): a malformed one is refused with the code
``bad_request`` and counted; a bug in a command answers ``internal`` and the link
stays up: nothing a peer sends raises out of a connection.

**Files.** Run names are checked by ``fullmatch`` of :data:`RUN_NAME`. Logs are opened
relative to a descriptor of the runs directory, one path component at a time with
``O_NOFOLLOW``, and must be regular files with one link: a symbolic link swapped in
between a check and the open, a hard link to a file elsewhere, a FIFO, serve nothing.
A run folder is made under a temporary name and renamed into place whole, so a
refused or failed ``run_start`` leaves nothing behind. An ``exit.json`` that cannot
be read (a full disk left it empty) is reported in ``status`` and never stops the
daemon starting; a run folder without one (the daemon was killed mid-run) gets one at
start-up, its child killed if still alive.

Layout under ``daemon.root``::

    releases/, current      flightsw.service.releases
    runs/<run>/config.toml  the run's configuration, as sent
    runs/<run>/request.json the command that started it
    runs/<run>/<run>.fswlog the onboard log
    runs/<run>/summary.json the run's summary (flightsw run --json)
    runs/<run>/stderr.log   what the child wrote on stderr (the last 64 KiB)
    runs/<run>/exit.json    how the process ended
    runs/<run>/pid          the child's pid while it runs
    uploads/                wheels being received

Requirements (tests/e2e/test_daemon.py, tests/e2e/test_daemon_faults.py,
tests/e2e/test_ground.py, tests/fuzz): DAEMON-1 a protocol violation closes the
connection, is logged and counted, and changes nothing under the root; DAEMON-2 no
run name reads or deletes outside ``runs/``, links and races included; DAEMON-3 a
refused command changes nothing; DAEMON-4 a run killed mid-flight leaves the daemon
serving and every valve closed; DAEMON-5 READY, WATCHDOG and STOPPING reach
$NOTIFY_SOCKET; DAEMON-6 abort closes the valves within 50 ms; DAEMON-7 an abort of
a wedged child ends the run with the valves closed by the daemon's own code and the
next run accepted; DAEMON-8 a full disk or a full descriptor table leaves the daemon
consistent and restartable; DAEMON-9 no request raises out of a connection (fuzzed).
"""

from __future__ import annotations

import asyncio
import errno
import fcntl
import hashlib
import json
import logging
import math
import os
import re
import reprlib
import secrets
import shutil
import signal
import stat
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from flightsw import __version__
from flightsw.config import RUN_DURATION_MAX_S, load_config_text, parse_allow
from flightsw.io import capture_offset_from_env
from flightsw.schema import (ConfigError, build, choice, flag, integer, number, read_toml,
                             section, text, texts)
from flightsw.service.link import MAX_FRAME, LinkError, read_key, server_handshake
from flightsw.service.releases import ReleaseError, Releases
from flightsw.service.sdnotify import until_stopped

__all__ = ["DaemonConfig", "PlatformDaemon", "load_daemon_config", "RUN_NAME", "REQUESTS",
           "MAX_DURATION_S"]

log = logging.getLogger("flightsw.daemon")   # (the name operators grep the journal for)

RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,95}")
CHUNK = 256 * 1024
MAX_DURATION_S = RUN_DURATION_MAX_S   # a run's duration, s: run.duration_s's bound
MAX_CONFIG_BYTES = 1 << 20
MAX_UPLOADS = 2                   # wheels being received at once
SUMMARY_MAX = 256 * 1024          # bytes of a child's stdout kept (its JSON summary: a
                                  # few KiB; a status that carries it must fit a frame)
STDERR_TAIL = 64 * 1024           # bytes of a child's stderr kept
_RESERVE_FDS = 8                  # descriptors held back for valves-off and a run


@dataclass(frozen=True, kw_only=True)
class DaemonSection:
    name: str = text()
    listen: str = text()
    port: int = integer(ge=1, le=65535)
    key_file: str = text()
    root: str = text()
    max_frame_bytes: int = integer(ge=64 * 1024, le=64 << 20, default=MAX_FRAME)
    # "lockstep" for a HIL bench: runs take their time from the simulator's poses
    clock: str = choice("monotonic", "lockstep", default="monotonic")
    realtime: bool = flag(default=True)
    # Connections: unauthenticated and authenticated at once, and their timeouts.
    max_pending_connections: int = integer(ge=1, le=256, default=8)
    max_connections: int = integer(ge=1, le=256, default=8)
    handshake_timeout_s: float = number("s", ge=0.1, le=60, default=5.0)
    idle_timeout_s: float = number("s", ge=1, le=86400, default=120.0)
    # A run's supervision (the child's status pipe) and the abort's escalation.
    ready_timeout_s: float = number("s", ge=1, le=600, default=60.0)
    heartbeat_timeout_s: float = number("s", ge=0.2, le=60, default=1.0)
    end_timeout_s: float = number("s", ge=1, le=600, default=60.0)
    abort_escalation_s: float = number("s", ge=0.01, le=10, default=0.2)
    # An abort that comes before the child can take it: this long, then SIGKILL.
    abort_grace_s: float = number("s", ge=0.1, le=60, default=2.0)
    # PX4's data-link-loss failsafe: no request from the ground for this long while a
    # run flies ends it in SAFE (fault link_lost; the ground pings every 5 s). 0: off.
    link_loss_timeout_s: float = number("s", ge=0, le=3600, default=0.0)
    # Who may connect: "a.b.c.d" entries (the ground stations); empty: anyone. And at
    # most this many connections of one address waiting to authenticate.
    allow: tuple[str, ...] = texts(default=())
    max_pending_per_host: int = integer(ge=1, le=256, default=2)
    # Releases: what a wheel may unpack to, and how many are kept.
    release_max_bytes: int = integer(ge=1 << 20, le=1 << 32, default=64 << 20)
    release_max_files: int = integer(ge=16, le=1 << 16, default=4096)
    keep_failed_releases: int = integer(ge=0, le=100, default=2)
    keep_good_releases: int = integer(ge=1, le=100, default=5)
    # The daemon's own flight of each new release (flightsw.service.qualify).
    qualify: bool = flag(default=True)


@dataclass(frozen=True)
class DaemonConfig:
    daemon: DaemonSection = section()


class NoLog(ValueError):
    """The run has no onboard log (it never flew, or never reached the platform)."""

    code = "no_log"


class BadRequest(ValueError):
    """A request whose fields are not what its command takes."""

    code = "bad_request"


class Busy(ValueError):
    code = "busy"


def load_daemon_config(path: str | Path) -> DaemonConfig:
    cfg = build(DaemonConfig, read_toml(path), source=Path(path).name)
    for i, entry in enumerate(cfg.daemon.allow):
        try:
            ok = parse_allow(entry)[1] is None
        except ValueError:
            ok = False
        if not ok:
            raise ConfigError(f"{Path(path).name}: daemon.allow[{i}]: expected an IPv4 "
                              f"address, got {entry!r}")
    return cfg


def health(root: Path) -> dict:
    out = {"time_unix": time.time(), "monotonic": time.monotonic(), "load": os.getloadavg()}
    try:
        out["cpu_temp_c"] = int(Path("/sys/class/thermal/thermal_zone0/temp").read_text()) / 1000
    except (OSError, ValueError):
        out["cpu_temp_c"] = None
    try:
        du = shutil.disk_usage(root)
        out["disk_free_bytes"] = du.free
        out["disk_total_bytes"] = du.total
    except OSError:
        out["disk_free_bytes"] = out["disk_total_bytes"] = None
    return out


# ----------------------------------------------------------------------------------
# Requests: every field of every command, checked before the command runs.

def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _run_name(v) -> bool:
    return isinstance(v, str) and RUN_NAME.fullmatch(v) is not None


def _short_text(limit: int):
    def ok(v) -> bool:
        return isinstance(v, str) and len(v) <= limit and v.isprintable()
    return ok


_ANY_ID = (lambda v: (_is_int(v) and -2**63 <= v < 2**63)
           or (isinstance(v, str) and len(v) <= 64))
_WHEEL_NAME = re.compile(r"[A-Za-z0-9_.+!-]{1,200}\.whl")
# command -> {field: (required, check, what it must be)}
REQUESTS: dict[str, dict[str, tuple]] = {
    "status": {}, "ping": {}, "releases": {}, "rollback": {}, "abort": {}, "logs": {},
    # t0: the ground's send time (s, its clock), echoed so that an answer names its
    # request; optional
    "clock": {"t0": (False, lambda v: (_is_int(v) or isinstance(v, float)) and math.isfinite(v),
                     "seconds, a finite number")},
    "deploy_begin": {
        "name": (True, lambda v: isinstance(v, str) and _WHEEL_NAME.fullmatch(v) is not None,
                 "a wheel file name"),
        "size": (True, lambda v: _is_int(v) and 0 < v <= 256 << 20,
                 "a size in bytes, at most 256 MiB"),
        "sha256": (True, lambda v: isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v)
                   is not None, "64 hex digits")},
    "deploy_chunk": {
        "upload": (True, lambda v: isinstance(v, str) and re.fullmatch(r"[0-9a-f]{16}", v)
                   is not None, "an upload id"),
        "offset": (True, lambda v: _is_int(v) and 0 <= v <= 256 << 20, "an offset >= 0"),
        "data": (True, lambda v: isinstance(v, bytes) and len(v) <= CHUNK,
                 f"bytes, at most {CHUNK}")},
    "deploy_commit": {
        "upload": (True, lambda v: isinstance(v, str) and re.fullmatch(r"[0-9a-f]{16}", v)
                   is not None, "an upload id")},
    "run_start": {
        "run": (True, _run_name, "a run name of letters, digits, '.', '_' and '-'"),
        "config": (True, lambda v: isinstance(v, str) and len(v) <= MAX_CONFIG_BYTES,
                   "the run's configuration text"),
        "controller": (False, lambda v: v in ("pd", "sac"), "'pd' or 'sac'"),
        "duration": (False, lambda v: (_is_int(v) or isinstance(v, float))
                     and math.isfinite(v) and 0 < v <= MAX_DURATION_S,
                     f"seconds in (0, {MAX_DURATION_S:g}]"),
        "scenario": (False, _short_text(128), "a line of text"),
        "token": (False, lambda v: _is_int(v) and 0 <= v < 2 ** 32,
                  "an integer in [0, 2^32)")},
    "run_info": {"run": (True, _run_name, "a run name")},
    "log_info": {"run": (True, _run_name, "a run name")},
    "log_delete": {"run": (True, _run_name, "a run name")},
    "log_read": {
        "run": (True, _run_name, "a run name"),
        "offset": (False, lambda v: _is_int(v) and 0 <= v < 2 ** 63, "an offset >= 0"),
        "length": (False, lambda v: _is_int(v) and 0 < v <= CHUNK,
                   f"a length in (0, {CHUNK}]")}}


def check_request(req: dict) -> tuple[str, dict]:
    """The command and the fields it takes, or BadRequest naming the field, the
    expected and the actual value (cut short). ``cmd`` and ``id`` are the envelope;
    LookupError for an unknown command."""
    cmd = req.get("cmd")
    if not isinstance(cmd, str) or cmd not in REQUESTS:
        raise LookupError(cmd)
    spec = REQUESTS[cmd]
    if "id" in req and not _ANY_ID(req["id"]):
        raise BadRequest(f"{cmd}: id: expected an integer or a short string, "
                         f"got {_shown(req['id'])}")
    # Fields a command does not take are ignored (a newer ground may send more); the
    # frame limit bounds them.
    for key, (required, ok, what) in spec.items():
        if key not in req:
            if required:
                raise BadRequest(f"{cmd}: {key}: expected {what}, got nothing")
            continue
        try:
            good = ok(req[key])
        except Exception:        # noqa: BLE001 - a check never raises out of here
            good = False
        if not good:
            raise BadRequest(f"{cmd}: {key}: expected {what}, got {_shown(req[key])}")
    return cmd, {k: v for k, v in req.items() if k in spec}


_REPR = reprlib.Repr()
_REPR.maxlevel = 3            # (a request nested hundreds deep: repr() would recurse)
_REPR.maxstring = 50
_REPR.maxother = 50


def _shown(v) -> str:
    """A short repr of a peer's value, whatever it is (never raises)."""
    try:
        r = _REPR.repr(v)
    except Exception:         # noqa: BLE001
        return f"a {type(v).__name__}"
    return r if len(r) <= 60 else r[:57] + "..."


# ----------------------------------------------------------------------------------
# Files.

def atomic_write(dir_fd: int, name: str, data: bytes) -> None:
    """``name`` in the directory ``dir_fd`` holds ``data``, or is untouched: a
    temporary file, written, fsynced and renamed over it; the directory fsynced."""
    tmp = f".{name}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o640,
                 dir_fd=dir_fd)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.rename(tmp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
    except BaseException:
        try:
            os.unlink(tmp, dir_fd=dir_fd)
        except OSError:
            pass
        raise
    os.fsync(dir_fd)


class _FdReserve:
    """A few descriptors held open, given back while something must be started (the
    valves-off process, a run): a full descriptor table cannot stop it."""

    def __init__(self, n: int = _RESERVE_FDS):
        self.n = n
        self._fds: list[int] = []
        self.refill()

    def refill(self) -> None:
        while len(self._fds) < self.n:
            try:
                self._fds.append(os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC))
            except OSError:
                return

    def release(self) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds.clear()


# ----------------------------------------------------------------------------------
# A run and its supervision.

class Run:
    """A child process flying a run, and what its status pipe said."""

    def __init__(self, name: str, folder: Path, proc, request: dict, status_fd: int):
        self.name = name
        self.folder = folder
        self.proc = proc
        self.request = request
        self.started = time.time()
        self.t0 = time.monotonic()
        self.status_fd = status_fd
        self.ready_at: float | None = None
        self.last_beat: float | None = None
        self.ended_at: float | None = None     # the child said its loop ended
        self.abort_at: float | None = None     # an abort was asked for
        self.abort_sent: float | None = None   # SIGUSR1 went out
        self.escalation: list[str] = []        # what the daemon did to end it
        self.killed: str | None = None
        self.killed_at = 0.0
        self.link_lost_sent: float | None = None
        self.stdout = bytearray()
        self.stderr = bytearray()

    def on_status(self, data: bytes) -> None:
        now = time.monotonic()
        for b in data:
            if b == 0x52:               # "R": signal handlers in place
                self.ready_at = self.ready_at or now
                self.last_beat = now
            elif b == 0x68:             # "h": a heartbeat
                self.last_beat = now
            elif b == 0x45:             # "E": the loop ended, the valves are closed
                self.ended_at = self.ended_at or now


class PlatformDaemon:
    def __init__(self, cfg: DaemonConfig):
        d = cfg.daemon
        self.cfg = d
        try:
            self.key = read_key(d.key_file)
        except ValueError as exc:
            raise ConfigError(f"daemon.key_file: {exc}") from None
        # the capture clock's injected offset (s), added to every clock answer; the
        # runs inherit the variable (flightsw.io.clock)
        self.capture_offset_s = capture_offset_from_env()
        self.root = Path(d.root)
        self.runs_dir = self.root / "runs"
        self.uploads = self.root / "uploads"
        for p in (self.runs_dir, self.uploads):
            p.mkdir(parents=True, exist_ok=True)
        # One daemon a root: a second would take the first's live run for an orphan.
        self._lock_fd = os.open(self.root / ".daemon.lock", os.O_RDWR | os.O_CREAT | os.O_CLOEXEC,
                                0o600)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._lock_fd)
            raise ConfigError(f"daemon.root: expected a root no other daemon serves, got "
                              f"{self.root}, which one does") from None
        self.subreaper = _become_subreaper()
        self._runs_fd = os.open(self.runs_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        self.releases = Releases(
            self.root, max_members=d.release_max_files, max_total_bytes=d.release_max_bytes,
            keep_failed=d.keep_failed_releases, keep_good=d.keep_good_releases,
            qualify=self._qualify if d.qualify else None)
        self._deploying = False
        for stale in self.uploads.glob("*.part"):        # an upload a crash cut short
            stale.unlink(missing_ok=True)
        self.run: Run | None = None
        self.damaged: list[dict] = []          # exit.json files that could not be read
        self.unsaved: dict[str, dict] = {}     # exit records the disk did not take yet
        self.last_run: dict | None = None
        self._uploads: dict[str, dict] = {}
        self._server = None
        self._reserve = _FdReserve()
        self.rejected = 0            # connections closed for protocol violations
        self.refused_busy = 0        # connections closed at once: too many
        self.bad_requests = 0        # requests refused field by field
        self.internal_errors = 0     # commands that raised (bugs): answered, logged
        self._pending = 0
        self._pending_by: dict[str, int] = {}
        self._connected = 0
        self._tasks: set[asyncio.Task] = set()
        self._clients: dict[asyncio.Task, asyncio.StreamWriter] = {}
        self._own_children: set[int] = set()   # processes of the daemon's own (valves-off)
        self._last_request = time.monotonic()
        self._stopping = False
        # children inherit SIG_IGN: an abort that comes before a child's handler is in
        # place waits for it (see Run) instead of killing it by SIGUSR1's default
        signal.signal(signal.SIGUSR1, signal.SIG_IGN)
        self.last_run = self._read_last_run()

    # -- life -----------------------------------------------------------------------

    async def serve(self) -> None:
        await self._recover_orphans()          # before anyone can ask about them
        self._server = await asyncio.start_server(self._client, self.cfg.listen, self.cfg.port)
        self.address = self._server.sockets[0].getsockname()
        log.info("listening on %s:%s (release %s)", *self.address[:2],
                 self.releases.current() or f"installed {__version__}")
        try:
            await until_stopped(f"READY=1\nSTATUS=listening on port {self.address[1]}",
                                housekeeping=self._housekeeping)
        finally:
            self._stopping = True
            self._server.close()
            run = self.run
            if run is not None:
                log.warning("stopping during run %s: ending it", run.name)
                self._signal(run, signal.SIGTERM, "daemon stopping: SIGTERM")
                try:
                    await asyncio.wait_for(run.proc.wait(), 3.0)
                except asyncio.TimeoutError:
                    self._signal(run, signal.SIGKILL, "daemon stopping: SIGKILL after 3 s")
                # the supervisor task finishes the run (valves off, exit.json)
                for _ in range(300):
                    if self.run is None:
                        break
                    await asyncio.sleep(0.05)
            # Connections end by being closed: each handler sees its connection go and
            # returns. One still busy after 2 s (a command in a thread: a deploy's
            # selftest) is cancelled here and awaited, its cancellation swallowed in
            # _client: left to asyncio.run, Python 3.11's streams log every handler
            # that ends cancelled as an error with a CancelledError traceback.
            for writer in list(self._clients.values()):
                writer.transport.abort()
            if self._clients:
                await asyncio.wait(list(self._clients), timeout=2.0)
            busy = list(self._clients)
            if busy:
                log.info("stopping: %d connections still busy, cancelled", len(busy))
                for t in busy:
                    t.cancel()
                await asyncio.gather(*busy, return_exceptions=True)
            for t in list(self._tasks):
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            await self._server.wait_closed()

    def _spawn(self, coro) -> asyncio.Task:
        t = asyncio.create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    def _housekeeping(self) -> None:
        """Every 2 s: records the disk did not take are written again."""
        for name, info in list(self.unsaved.items()):
            try:
                self._write_exit(name, info)
                del self.unsaved[name]
                log.info("run %s: exit record written (the disk has room again)", name)
            except OSError:
                pass

    def _read_last_run(self) -> dict | None:
        best = None
        try:
            entries = list(os.scandir(self._runs_fd))
        except OSError:
            return None
        for e in entries:
            if not _run_name(e.name) or not e.is_dir(follow_symlinks=False):
                continue
            try:
                raw = self._read_run_file(e.name, "exit.json", 1 << 20)
            except FileNotFoundError:
                continue
            except OSError as exc:
                self._damaged(e.name, f"unreadable: {exc.strerror}")
                continue
            try:
                info = json.loads(raw)
                if not isinstance(info, dict):
                    raise ValueError("not an object")
            except (ValueError, RecursionError) as exc:
                self._damaged(e.name, f"not JSON ({len(raw)} bytes): {exc}")
                continue
            ended = info.get("ended_unix")
            if not isinstance(ended, (int, float)):
                ended = 0
            if best is None or ended > best[0]:
                best = (ended, info)
        return best[1] if best else None

    def _damaged(self, run: str, why: str) -> None:
        log.warning("run %s: exit.json %s; left as it is", run, why)
        self.damaged.append({"run": run, "file": "exit.json", "problem": why})

    async def _recover_orphans(self) -> None:
        """Run folders without an exit record: the daemon was killed mid-run. Its child
        may still fly (it has a session of its own): kill it, close the valves, and
        write the record, so that the ground learns how it ended."""
        try:
            entries = list(os.scandir(self._runs_fd))
        except OSError:
            return
        for e in entries:
            if not _run_name(e.name) or not e.is_dir(follow_symlinks=False):
                continue
            try:
                self._read_run_file(e.name, "exit.json", 1)
                continue
            except FileNotFoundError:
                pass
            except OSError:
                continue
            try:
                self._read_run_file(e.name, "request.json", 1 << 16)
            except OSError:
                continue                    # not a run this daemon started
            detail = "the daemon was not running when the run ended"
            pids = set(_run_processes(e.name))    # (the pid file may not be there yet)
            try:
                pids.add(int(self._read_run_file(e.name, "pid", 64).split()[0]))
            except (OSError, ValueError, IndexError):
                pass
            killed = []
            for pid in sorted(pids):
                if not _is_our_run(pid, e.name):
                    continue
                for kill in (os.killpg, os.kill):     # its group, and itself
                    try:
                        kill(pid, signal.SIGKILL)
                    except OSError:
                        pass
                killed.append(pid)
            if killed:
                detail = (f"the daemon restarted mid-run; its child "
                          f"{', '.join(map(str, killed))} was killed")
            log.warning("run %s: no exit record (%s)", e.name, detail)
            folder = self.runs_dir / e.name
            off = await self._valves_off(folder / "config.toml")
            info = {"run": e.name, "exit": None, "orphaned": True, "detail": detail,
                    "started_unix": None, "ended_unix": time.time(),
                    "summary": self._read_json_file(e.name, "summary.json"), **off}
            self._keep_exit(e.name, info)

    # -- connections -----------------------------------------------------------------

    async def _client(self, reader, writer) -> None:
        task = asyncio.current_task()
        self._clients[task] = writer
        try:
            await self._serve_client(reader, writer)
        except asyncio.CancelledError:
            if not self._stopping:
                raise
            # the daemon stopping: the expected end of a connection, not an error
            writer.transport.abort()
        finally:
            self._clients.pop(task, None)

    async def _serve_client(self, reader, writer) -> None:
        peer = writer.get_extra_info("peername")
        host = peer[0] if isinstance(peer, tuple) and peer else "?"
        if self.cfg.allow and host not in self.cfg.allow:
            self.refused_busy += 1
            if self.refused_busy & (self.refused_busy - 1) == 0:
                log.warning("refused %s: not in daemon.allow", peer)
            writer.transport.abort()
            return
        if (self._pending >= self.cfg.max_pending_connections or self._stopping
                or self._pending_by.get(host, 0) >= self.cfg.max_pending_per_host):
            self.refused_busy += 1
            if self.refused_busy & (self.refused_busy - 1) == 0:      # 1, 2, 4, ...
                log.warning("refused %s: %d connections waiting to authenticate, %d of "
                            "its address (%d refused so far)", peer, self._pending,
                            self._pending_by.get(host, 0), self.refused_busy)
            writer.transport.abort()
            return
        self._pending += 1
        self._pending_by[host] = self._pending_by.get(host, 0) + 1
        try:
            link = await asyncio.wait_for(
                server_handshake(reader, writer, self.key, self.cfg.name,
                                 self.cfg.max_frame_bytes),
                self.cfg.handshake_timeout_s)
        except asyncio.TimeoutError:
            self.rejected += 1
            log.warning("refused %s: no authentication within %g s", peer,
                        self.cfg.handshake_timeout_s)
            writer.transport.abort()
            return
        except Exception as exc:        # noqa: BLE001 - any input: a rejection
            if isinstance(exc, LinkError) and str(exc) == "connection closed":
                # gone before a word (a port probe, a monitor): not an attack
                log.info("%s left before authenticating", peer)
            else:
                self.rejected += 1
                log.warning("refused %s: %s", peer, exc if isinstance(exc, LinkError)
                            else f"{type(exc).__name__}: {exc}")
            writer.transport.abort()
            return
        finally:
            self._pending -= 1
            left = self._pending_by.get(host, 1) - 1
            if left:
                self._pending_by[host] = left
            else:
                self._pending_by.pop(host, None)
        if self._connected >= self.cfg.max_connections:
            self.refused_busy += 1
            log.warning("refused %s: %d links already", peer, self._connected)
            link.close()
            return
        self._connected += 1
        log.info("ground connected from %s", peer)
        try:
            while True:
                try:
                    req = await asyncio.wait_for(link.recv(), self.cfg.idle_timeout_s)
                except asyncio.TimeoutError:
                    log.info("closing %s: idle for %g s", peer, self.cfg.idle_timeout_s)
                    return
                self._last_request = time.monotonic()
                resp = await self._answer(req, received=link.rx_unix)
                if _ANY_ID(req.get("id")):
                    resp["id"] = req["id"]
                await self._send(link, resp)
        except LinkError as exc:
            if str(exc) != "connection closed":
                self.rejected += 1
                log.warning("closing %s: %s", peer, exc)
        except (ConnectionError, OSError) as exc:
            log.info("%s went away: %s", peer, exc)
        finally:
            self._connected -= 1
            link.close()

    async def _send(self, link, resp: dict) -> None:
        """Send an answer; one the link cannot carry (past the frame limit, a value
        msgpack cannot pack) is replaced by a refusal that says so, never a dead link."""
        try:
            await link.send(resp)
            return
        except LinkError as exc:
            if not str(exc).startswith("frame of"):
                raise
            why = f"the answer does not fit the link ({exc})"
        except (TypeError, ValueError, OverflowError) as exc:
            why = f"the answer cannot be packed ({type(exc).__name__})"
        self.internal_errors += 1
        log.error("%s", why)
        small = {"ok": False, "error": why, "code": "internal"}
        if "id" in resp:
            small["id"] = resp["id"]
        await link.send(small)

    async def _answer(self, req: dict, received: float | None = None) -> dict:
        """The answer to one request; never raises. ``received``: time.time() when its
        frame had been read (Link.rx_unix; now if None), the clock answer's t1."""
        if received is None:
            received = time.time()
        try:
            cmd, fields = check_request(req)
        except LookupError:
            return {"ok": False, "error": f"unknown command {_shown(req.get('cmd'))}",
                    "code": "unknown_command"}
        except BadRequest as exc:
            self.bad_requests += 1
            return {"ok": False, "error": str(exc), "code": exc.code}
        try:
            if cmd == "clock":            # (the one command that needs the receipt time)
                resp = self.cmd_clock(fields, received)
            else:
                resp = await getattr(self, f"cmd_{cmd}")(fields)
        except (ConfigError, ReleaseError, ValueError, OSError) as exc:
            resp = {"ok": False, "error": str(exc)}
            if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
                resp["code"] = "disk_full"
            if getattr(exc, "code", None) and isinstance(exc.code, str):
                resp["code"] = exc.code
        except Exception as exc:          # noqa: BLE001 - a bug: answered, logged
            self.internal_errors += 1
            log.exception("%s failed", cmd)
            resp = {"ok": False, "error": f"internal error in {cmd}: {type(exc).__name__}",
                    "code": "internal"}
        resp.setdefault("ok", True)
        return resp

    # -- commands ----------------------------------------------------------------------

    async def cmd_ping(self, req) -> dict:
        return {"platform": self.cfg.name}

    def cmd_clock(self, req, received: float) -> dict:
        """One sample of the four-timestamp exchange (NTP's; ground.clocksync does the
        arithmetic): ``t1`` the request's receipt and ``t2`` this answer, both on the
        platform's capture clock (time.time() + FLIGHTSW_CAPTURE_CLOCK_OFFSET_S: the clock
        the pose packets' capture times are judged against), s; ``t0`` echoed.

        Synchronous, two clock reads and a dict: it never waits on anything, so it
        answers at once whatever else the daemon does (a command in a thread runs
        beside it). Accuracy: t1 is taken when the event loop has read the whole frame
        (Link.rx_unix), so the loop's wake-up after the bytes arrived (tens of us on a
        quiet Pi, more while it is busy) counts as inbound delay; t2 is taken before
        the answer is packed, tagged (HMAC-SHA256) and written (about 20 us), which
        counts as outbound delay. Each side's own pack/tag/write mirrors the other's,
        so most of it cancels; what does not (a loop busy on one side only) is at
        most half the round trip, the bound the ground reports, and the ground keeps
        the sample of the shortest round trip."""
        off = self.capture_offset_s
        resp = {"t1": received + off}
        if "t0" in req:
            resp["t0"] = req["t0"]
        resp["t2"] = time.time() + off
        return resp

    async def cmd_status(self, req) -> dict:
        run = None
        if self.run is not None:
            r = self.run
            run = {"run": r.name, "pid": r.proc.pid, "started_unix": r.started,
                   "request": r.request, "ready": r.ready_at is not None,
                   "loop_ended": r.ended_at is not None,
                   "abort": r.abort_at is not None, "escalation": list(r.escalation)}
        h = health(self.root)
        # the platform's time as its capture clock tells it (the injected offset
        # included: what `ground status` compares with its own), and that offset
        h["time_unix"] += self.capture_offset_s
        h["capture_offset_injected_s"] = self.capture_offset_s
        return {"platform": self.cfg.name, "release": self.releases.current(),
                "daemon_version": __version__, "state": "running" if run else "idle",
                "run": run, "last_run": self.last_run, "health": h,
                "rejected_connections": self.rejected,
                "refused_connections": self.refused_busy,
                "bad_requests": self.bad_requests, "internal_errors": self.internal_errors,
                "damaged_records": list(self.damaged),
                "unsaved_records": sorted(self.unsaved)}

    async def cmd_releases(self, req) -> dict:
        return {"releases": self.releases.list(), "current": self.releases.current()}

    def _qualify(self, site: Path) -> dict:
        """The daemon's own flight of a release (flightsw.service.qualify), in the install's
        thread; limited like the release's selftest."""
        from flightsw.service.qualify import qualify_release

        env = dict(os.environ)
        try:
            return qualify_release(site, env=env)
        except Exception as exc:      # noqa: BLE001 - no verdict is a failed one
            log.exception("qualification of %s could not run", site)
            return {"ok": False, "checks": {}, "error": f"{type(exc).__name__}: {exc}"}

    async def cmd_rollback(self, req) -> dict:
        if self.run is not None:
            return {"ok": False, "error": "a run is in progress", "code": "busy"}
        if self._deploying:
            return {"ok": False, "error": "a deploy is in progress", "code": "busy"}
        target = await asyncio.to_thread(self.releases.rollback)
        log.info("rolled back to %s", target)
        return {"current": target}

    async def cmd_deploy_begin(self, req) -> dict:
        free = shutil.disk_usage(self.uploads).free
        # the wheel, and its release unpacked (the release's own limit) besides
        if req["size"] + self.cfg.release_max_bytes > free:
            return {"ok": False, "code": "disk_full",
                    "error": f"deploy_begin: expected room for the wheel and its release "
                             f"({(req['size'] + self.cfg.release_max_bytes) >> 20} MiB), "
                             f"got {free >> 20} MiB free"}
        while len(self._uploads) >= MAX_UPLOADS:     # the oldest unfinished one goes
            old, up = next(iter(self._uploads.items()))
            self._uploads.pop(old)
            up["path"].unlink(missing_ok=True)
        upload = secrets.token_hex(8)
        path = self.uploads / f"{upload}.part"
        path.write_bytes(b"")
        self._uploads[upload] = {"name": req["name"], "size": req["size"],
                                 "sha256": req["sha256"], "path": path}
        return {"upload": upload, "chunk": CHUNK}

    async def cmd_deploy_chunk(self, req) -> dict:
        up = self._uploads.get(req["upload"])
        data, offset = req["data"], req["offset"]
        if up is None:
            return {"ok": False, "error": "deploy_chunk: unknown upload"}
        path = up["path"]
        have = path.stat().st_size
        if offset != have:
            return {"ok": False, "error": f"deploy_chunk: offset {offset}, expected {have}",
                    "have": have}
        if have + len(data) > up["size"]:
            return {"ok": False, "error": "deploy_chunk: more bytes than announced"}
        with open(path, "ab") as f:
            f.write(data)
        return {"have": have + len(data)}

    async def cmd_deploy_commit(self, req) -> dict:
        up = self._uploads.pop(req["upload"], None)
        if up is None:
            return {"ok": False, "error": "deploy_commit: unknown upload"}
        if self.run is not None or self._deploying:
            up["path"].unlink(missing_ok=True)
            what = "a run" if self.run is not None else "a deploy"
            return {"ok": False, "error": f"{what} is in progress", "code": "busy"}
        path = up["path"]
        self._deploying = True
        try:
            if path.stat().st_size != up["size"]:
                return {"ok": False, "error": f"deploy_commit: {path.stat().st_size} of "
                                              f"{up['size']} bytes received"}
            before = self.releases.current()
            record = await asyncio.to_thread(self.releases.install, path, up["name"],
                                             up["sha256"])
        finally:
            self._deploying = False
            path.unlink(missing_ok=True)
        if record["selftest"]["ok"]:
            log.info("deployed %s (selftest and qualification passed)", record["id"])
            return {"release": record["id"], "current": self.releases.current(),
                    "selftest": record["selftest"], "pruned": record.get("pruned", [])}
        log.warning("deploy of %s failed its selftest; still on %s", record["id"], before)
        return {"ok": False, "error": "selftest failed; current unchanged",
                "code": "selftest_failed", "release": record["id"],
                "current": self.releases.current(), "rolled_back_to": before,
                "selftest": record["selftest"], "pruned": record.get("pruned", [])}

    async def cmd_run_start(self, req) -> dict:
        if self.run is not None:
            return {"ok": False, "error": f"run {self.run.name} is in progress",
                    "code": "busy"}
        if self._deploying:
            return {"ok": False, "error": "a deploy is in progress", "code": "busy"}
        name = req["run"]
        try:
            os.stat(name, dir_fd=self._runs_fd, follow_symlinks=False)
            return {"ok": False, "error": f"run_start: run {name} exists"}
        except FileNotFoundError:
            pass
        text_ = req["config"]
        cfg = load_config_text(text_, source=f"{name}.toml")     # ConfigError -> refused
        current = self.releases.current()
        if current is not None:
            changed = await asyncio.to_thread(self.releases.verify, current)
            if changed is not None:         # something wrote into it since its install
                log.error("run_start refused: %s", changed)
                return {"ok": False, "error": f"run_start: {changed}; deploy it again",
                        "code": "release_modified"}
        controller = req.get("controller", cfg.control.position)
        duration = float(req.get("duration", cfg.run.duration_s))
        token = req.get("token", 0)
        request = {k: req[k] for k in ("run", "controller", "duration", "scenario", "token")
                   if k in req}
        request["release"] = self.releases.current()
        # The folder, whole or not at all: made under a temporary name, then renamed.
        folder = self.runs_dir / name
        staging = self.runs_dir / f".new-{name}-{secrets.token_hex(4)}"
        try:
            staging.mkdir()
            (staging / "config.toml").write_text(text_, encoding="utf-8")
            (staging / "request.json").write_text(json.dumps(request, indent=2))
            os.rename(staging, folder)
        except OSError:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        cmd = [sys.executable, "-m", "flightsw", "run", "--config", str(folder / "config.toml"),
               "--controller", controller, "--duration", repr(duration), "--run-id", name,
               "--log-dir", str(folder), "--json", "--telemetry-token", str(token)]
        if self.cfg.clock == "lockstep":
            cmd += ["--clock", "lockstep"]
        if not self.cfg.realtime:
            cmd.append("--no-realtime")
        r_fd, w_fd = os.pipe2(os.O_CLOEXEC | os.O_NONBLOCK)
        cmd += ["--status-fd", str(w_fd)]
        self._reserve.release()
        try:
            proc = await asyncio.create_subprocess_exec(
                *cmd, stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE, env=self.releases.env(),
                start_new_session=True, pass_fds=(w_fd,), cwd=folder)
        except BaseException:
            os.close(r_fd)
            shutil.rmtree(folder, ignore_errors=True)
            raise
        finally:
            os.close(w_fd)
            self._reserve.refill()
        run = Run(name, folder, proc, request, r_fd)
        self.run = run
        try:
            dfd = self._run_dir_fd(name)
            try:
                atomic_write(dfd, "pid", f"{proc.pid}\n".encode())
            finally:
                os.close(dfd)
        except OSError as exc:
            log.warning("run %s: pid file not written: %s", name, exc)
        loop = asyncio.get_running_loop()
        loop.add_reader(r_fd, self._read_status, run)
        self._spawn(self._supervise(run))
        log.info("run %s started (pid %d, %s, %g s)", name, proc.pid, controller, duration)
        return {"run": name, "pid": proc.pid, "release": request["release"]}

    def _read_status(self, run: Run) -> None:
        try:
            data = os.read(run.status_fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:                       # the child closed its end: it is gone
            asyncio.get_running_loop().remove_reader(run.status_fd)
            return
        run.on_status(data)
        self._deliver_abort(run)

    def _deliver_abort(self, run: Run) -> None:
        """SIGUSR1 the moment both an abort is asked for and the child can take it."""
        if (run.abort_at is not None and run.abort_sent is None
                and run.ready_at is not None):
            run.abort_sent = time.monotonic()
            self._signal(run, signal.SIGUSR1, "abort: SIGUSR1")

    def _signal(self, run: Run, sig: int, why: str) -> None:
        if run.proc.returncode is not None:
            return
        try:
            run.proc.send_signal(sig)
        except ProcessLookupError:
            return
        run.escalation.append(why)
        log.warning("run %s: %s", run.name, why)

    async def _supervise(self, run: Run) -> None:
        """Watch the child until it exits, kill it when its status says it must go;
        then finish the run (valves, records), whatever happened on the way.

        The child's exit is its return code (set the moment it exits), not the end of
        its pipes: a descendant that holds them must not keep the run "running". And
        an abort escalates whatever the child said on its pipe ("E" included: a child
        that lies about its loop having ended still gets SIGKILL)."""
        try:
            readers = [self._spawn(_drain(run.proc.stdout, run.stdout, SUMMARY_MAX, True)),
                       self._spawn(_drain(run.proc.stderr, run.stderr, STDERR_TAIL, False))]
            c = self.cfg
            while run.proc.returncode is None:
                await asyncio.sleep(0.02)
                now = time.monotonic()
                if run.killed:
                    if now - run.killed_at > 1.0:         # (re-sent: a group that grew)
                        self._kill_group(run)
                        run.killed_at = now
                    continue
                if run.abort_at is not None:
                    self._deliver_abort(run)
                    if run.abort_sent is None:
                        if now - run.abort_at > c.abort_grace_s:
                            self._kill(run, f"abort: not ready to take it within "
                                            f"{c.abort_grace_s:g} s: SIGKILL")
                    else:
                        since = now - run.abort_sent
                        if since > 2 * c.abort_escalation_s:
                            self._kill(run, f"abort: still running {since:.2f} s after "
                                            f"SIGUSR1: SIGKILL")
                        elif (since > c.abort_escalation_s
                              and not any("SIGTERM" in e for e in run.escalation)):
                            self._signal(run, signal.SIGTERM,
                                         f"abort: still running {since:.2f} s after "
                                         f"SIGUSR1: SIGTERM")
                self._link_watch(run, now)
                if run.ready_at is None:
                    if now - run.t0 > c.ready_timeout_s:
                        self._kill(run, f"not ready within {c.ready_timeout_s:g} s: SIGKILL")
                elif run.ended_at is None:
                    if now - run.last_beat > c.heartbeat_timeout_s:
                        self._kill(run, f"no heartbeat for {now - run.last_beat:.2f} s "
                                        f"(its loop is stuck): SIGKILL")
                elif now - run.ended_at > c.end_timeout_s:
                    self._kill(run, f"not finished {c.end_timeout_s:g} s after its loop "
                                    f"ended: SIGKILL")
            # The child is gone: whatever it left behind goes with it (its process group,
            # and anything that escaped it: the daemon is their subreaper).
            killed = await self._kill_leftovers(run)
            if killed:
                run.escalation.append(f"killed what the run left behind: pids "
                                      f"{', '.join(map(str, killed))}")
                log.warning("run %s left processes behind: %s killed", run.name, killed)
            await asyncio.wait(readers, timeout=2.0)
            for t in readers:
                t.cancel()
        except asyncio.CancelledError:
            if run.proc.returncode is None:
                self._kill(run, "daemon stopping: SIGKILL")
                for _ in range(250):
                    if run.proc.returncode is not None:
                        break
                    await asyncio.sleep(0.02)
                await self._kill_leftovers(run)
            raise
        finally:
            await asyncio.shield(self._finish_run(run))

    def _kill(self, run: Run, why: str) -> None:
        run.killed = why
        run.killed_at = time.monotonic()
        run.escalation.append(why)
        log.warning("run %s: %s", run.name, why)
        self._kill_group(run)

    def _kill_group(self, run: Run) -> None:
        """SIGKILL the run's process group (the child leads it: start_new_session)."""
        try:
            os.killpg(run.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass

    async def _kill_leftovers(self, run: Run) -> list[int]:
        """Kill the run's process group and every process that was the run's and now
        has the daemon for its parent (it escaped its group with setsid, and its
        parent exited: as the daemon is a subreaper, it came here); reap them. Bounded:
        fifty rounds, in case they fork as fast as they die."""
        killed: list[int] = []
        me = os.getpid()
        own = set(self._own_children)
        for _ in range(50):
            self._kill_group(run)
            strays = [p for p in _children_of(me) if p not in own and p != run.proc.pid]
            if not strays:
                break
            for p in strays:
                try:
                    os.kill(p, signal.SIGKILL)
                    killed.append(p)
                except ProcessLookupError:
                    pass
            await asyncio.sleep(0.02)
            for p in strays:
                try:
                    os.waitpid(p, os.WNOHANG)
                except ChildProcessError:
                    pass
        return sorted(set(killed))

    def _link_watch(self, run: Run, now: float) -> None:
        """PX4's data-link-loss failsafe, where configured: no request from the ground
        for ``link_loss_timeout_s`` while a run flies: SAFE (fault link_lost)."""
        limit = self.cfg.link_loss_timeout_s
        if (limit <= 0 or run.ready_at is None or run.ended_at is not None
                or run.link_lost_sent is not None):
            return
        last = max(self._last_request, run.t0)
        if now - last > limit:
            run.link_lost_sent = now
            self._signal(run, signal.SIGUSR2,
                         f"no request from the ground for {now - last:.1f} s: SIGUSR2 "
                         f"(link lost)")
            if run.abort_at is None:      # and it ends like an abort: escalated
                run.abort_at = now
                run.abort_sent = now

    async def _finish_run(self, run: Run) -> None:
        """Valves off, the run's records written, the run cleared: each step whatever
        the one before raised."""
        try:
            try:
                asyncio.get_running_loop().remove_reader(run.status_fd)
            except Exception:        # noqa: BLE001
                pass
            try:
                os.close(run.status_fd)
            except OSError:
                pass
            code = run.proc.returncode
            off = await self._valves_off(run.folder / "config.toml")
            summary = _summary(run.stdout)
            info = {"run": run.name, "exit": code, "started_unix": run.started,
                    "ended_unix": time.time(), **off, "summary": summary,
                    "release": run.request.get("release")}
            if run.escalation:
                info["escalation"] = list(run.escalation)
            if run.killed:
                info["killed"] = run.killed
            dfd = None
            try:
                dfd = self._run_dir_fd(run.name)
                if run.stdout:
                    atomic_write(dfd, "summary.json", bytes(run.stdout))
                if run.stderr:
                    atomic_write(dfd, "stderr.log", bytes(run.stderr))
            except OSError as exc:
                info["files_error"] = f"{type(exc).__name__}: {exc}"
            finally:
                if dfd is not None:
                    os.close(dfd)
            self._keep_exit(run.name, info)
            try:
                dfd = self._run_dir_fd(run.name)
                try:
                    os.unlink("pid", dir_fd=dfd)
                finally:
                    os.close(dfd)
            except OSError:
                pass
            log.info("run %s ended (exit %s); valves %s", run.name, code,
                     "closed" if off["valves_off"] else "NOT CONFIRMED CLOSED")
        except Exception:                # noqa: BLE001 - the run is cleared regardless
            log.exception("run %s: finishing it failed", run.name)
        finally:
            if self.run is run:
                self.run = None

    def _keep_exit(self, name: str, info: dict) -> None:
        """The record of how a run ended: on disk if it fits, in memory either way."""
        self.last_run = info
        try:
            self._write_exit(name, info)
            self.unsaved.pop(name, None)
        except OSError as exc:
            info["saved"] = False
            self.unsaved[name] = info
            log.error("run %s: exit record not written (%s); kept in memory, written "
                      "again once there is room", name, exc)

    def _write_exit(self, name: str, info: dict) -> None:
        dfd = self._run_dir_fd(name)
        try:
            atomic_write(dfd, "exit.json", json.dumps(
                {k: v for k, v in info.items() if k != "saved"}, indent=2).encode())
        finally:
            os.close(dfd)

    async def _valves_off(self, config: Path) -> dict:
        """Every valve closed by the daemon's own installation (``-P``: not the
        working directory's packages; the daemon's environment: not the release's),
        up to three tries."""
        cmd = [sys.executable, "-P", "-m", "flightsw", "valves-off", "--config", str(config)]
        env = dict(os.environ)
        err = ""
        for attempt in range(1, 4):
            self._reserve.release()
            try:
                proc = await asyncio.create_subprocess_exec(
                    *cmd, env=env, cwd="/", stdin=asyncio.subprocess.DEVNULL,
                    stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
            except OSError as exc:
                err = f"could not start valves-off: {exc}"
                proc = None
            finally:
                self._reserve.refill()
            if proc is not None:
                self._own_children.add(proc.pid)
                try:
                    _, e = await asyncio.wait_for(proc.communicate(), 30.0)
                    if proc.returncode == 0:
                        return {"valves_off": True, "valves_off_attempts": attempt}
                    err = e.decode(errors="replace")[-500:]
                except asyncio.TimeoutError:
                    proc.kill()
                    await proc.wait()
                    err = "valves-off did not finish in 30 s"
                finally:
                    self._own_children.discard(proc.pid)
            log.error("valves-off failed (try %d of 3): %s", attempt, err.strip())
            await asyncio.sleep(0.2 * attempt)
        return {"valves_off": False, "valves_off_attempts": 3, "valves_off_error": err}

    async def cmd_abort(self, req) -> dict:
        run = self.run
        if run is None:
            return {"ok": False, "error": "no run in progress", "code": "no_run"}
        if run.abort_at is None:
            run.abort_at = time.monotonic()
            log.info("abort of run %s%s", run.name,
                     "" if run.ready_at else " (delivered once it is ready)")
            self._deliver_abort(run)
        return {"run": run.name, "delivered": run.ready_at is not None}

    async def cmd_run_info(self, req) -> dict:
        """How a run ended (its exit.json), or that it is still running."""
        name = req["run"]
        if self.run is not None and self.run.name == name:
            return {"run": name, "running": True}
        if name in self.unsaved:
            return {"run": name, "running": False, "exit": self.unsaved[name]}
        try:
            raw = self._read_run_file(name, "exit.json", 1 << 20)
        except FileNotFoundError:
            return {"ok": False, "error": f"no record of how run {name} ended"}
        except (NotADirectoryError, OSError):
            return {"ok": False, "error": f"no run {name}"}
        try:
            return {"run": name, "running": False, "exit": json.loads(raw)}
        except (ValueError, RecursionError):
            return {"ok": False, "error": f"the record of run {name} is damaged",
                    "code": "damaged"}

    # -- files, relative to the runs directory's descriptor ----------------------------

    def _run_dir_fd(self, name: str) -> int:
        """A descriptor of ``runs/<name>``: a directory, not a link (ELOOP, ENOTDIR)."""
        if not _run_name(name):
            raise ValueError(f"expected a run name, got {_shown(name)}")
        return os.open(name, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC,
                       dir_fd=self._runs_fd)

    def _open_in_run(self, name: str, filename: str) -> int:
        """``runs/<name>/<filename>`` opened for reading: each component with
        O_NOFOLLOW, a regular file with one link, or OSError/ValueError."""
        dfd = self._run_dir_fd(name)
        try:
            fd = os.open(filename, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC,
                         dir_fd=dfd)
        finally:
            os.close(dfd)
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise ValueError(f"expected a run in {self.runs_dir}, got {_shown(name)} "
                             f"({filename} is not a plain file of its own)")
        return fd

    def _read_run_file(self, name: str, filename: str, limit: int) -> bytes:
        try:
            fd = self._open_in_run(name, filename)
        except ValueError as exc:
            raise OSError(errno.EINVAL, str(exc)) from None
        try:
            return os.read(fd, limit)
        finally:
            os.close(fd)

    def _read_json_file(self, name: str, filename: str):
        try:
            return _summary(self._read_run_file(name, filename, SUMMARY_MAX))
        except OSError:
            return None

    def _open_log(self, name: str) -> int:
        try:
            return self._open_in_run(name, f"{name}.fswlog")
        except FileNotFoundError:
            raise NoLog(f"no log for run {name}") from None
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.ENOTDIR, errno.EMLINK):
                raise ValueError(f"expected a run in {self.runs_dir}, got {name!r}") from None
            raise

    async def cmd_logs(self, req) -> dict:
        out = []
        for e in sorted(os.scandir(self._runs_fd), key=lambda e: e.name):
            if not _run_name(e.name) or not e.is_dir(follow_symlinks=False):
                continue
            try:
                fd = self._open_log(e.name)
            except (ValueError, OSError):
                continue
            try:
                st = os.fstat(fd)
            finally:
                os.close(fd)
            out.append({"run": e.name, "size": st.st_size, "mtime": st.st_mtime,
                        "running": self.run is not None and self.run.name == e.name})
        return {"logs": out}

    async def cmd_log_info(self, req) -> dict:
        name = req["run"]
        if self.run is not None and self.run.name == name:
            return {"ok": False, "error": "the run is in progress", "code": "busy"}
        fd = self._open_log(name)
        try:
            size, digest = await asyncio.to_thread(_hash_fd, fd)
        finally:
            os.close(fd)
        return {"run": name, "size": size, "sha256": digest}

    async def cmd_log_read(self, req) -> dict:
        name = req["run"]
        offset, length = req.get("offset", 0), req.get("length", CHUNK)
        fd = self._open_log(name)
        try:
            data = os.pread(fd, length, offset)
        finally:
            os.close(fd)
        return {"run": name, "offset": offset, "data": data}

    async def cmd_log_delete(self, req) -> dict:
        name = req["run"]
        if self.run is not None and self.run.name == name:
            return {"ok": False, "error": "the run is in progress", "code": "busy"}
        os.close(self._open_log(name))          # a run with a log of its own, here
        shutil.rmtree(name, dir_fd=self._runs_fd)
        self.unsaved.pop(name, None)
        return {"deleted": name}


async def _drain(stream, into: bytearray, limit: int, head: bool) -> None:
    """Read ``stream`` to its end into ``into``: its first ``limit`` bytes (``head``)
    or its last."""
    while True:
        chunk = await stream.read(65536)
        if not chunk:
            return
        if head:
            if len(into) < limit:
                into += chunk[:limit - len(into)]
        else:
            into += chunk
            if len(into) > limit:
                del into[:len(into) - limit]


def _summary(raw: bytes) -> dict | None:
    """The child's JSON summary, if it is one the link can carry: an object, packable
    by msgpack (no integer past 64 bits), within SUMMARY_MAX bytes; else None."""
    if len(raw) >= SUMMARY_MAX:
        return None
    try:
        summary = json.loads(raw.decode(errors="replace"))
        if not isinstance(summary, dict):
            return None
        import msgpack

        msgpack.packb(summary, use_bin_type=True)
    except (ValueError, TypeError, OverflowError, RecursionError):
        return None
    return summary


def _hash_fd(fd: int) -> tuple[int, str]:
    h = hashlib.sha256()
    size = 0
    off = 0
    while True:
        chunk = os.pread(fd, 1 << 20, off)
        if not chunk:
            return size, h.hexdigest()
        h.update(chunk)
        size += len(chunk)
        off += len(chunk)


def _is_our_run(pid: int, run: str) -> bool:
    """Whether process ``pid`` is a ``flightsw run`` of run ``run`` (Linux /proc)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return (b"flightsw" in b" ".join(argv) and b"run" in argv and b"--run-id" in argv
            and run.encode() in argv)


def _run_processes(run: str) -> list[int]:
    """Every process that is a ``flightsw run`` of run ``run`` (a scan of /proc: the
    pid file may not have been written when the daemon died)."""
    out = []
    for entry in os.scandir("/proc"):
        if entry.name.isdigit() and _is_our_run(int(entry.name), run):
            out.append(int(entry.name))
    return out


def _children_of(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (Linux /proc), zombies included."""
    out = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat_ = Path(f"/proc/{entry.name}/stat").read_bytes()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses
        fields = stat_[stat_.rfind(b")") + 2:].split()
        if len(fields) > 1 and fields[1] == str(pid).encode():
            out.append(int(entry.name))
    return out


_PR_SET_CHILD_SUBREAPER = 36


def _become_subreaper() -> bool:
    """Orphaned descendants are re-parented to this process, not to init: what a run
    leaves behind (a child that forked and exited) stays where the daemon can find it
    and kill it. Linux >= 3.4; False elsewhere."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def main(config: str) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    cfg = load_daemon_config(config)
    daemon = PlatformDaemon(cfg)
    asyncio.run(daemon.serve())
    return 0
