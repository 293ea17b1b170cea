"""``flightsw daemon``: the platform's service (systemd, Type=notify).

It listens for the ground on TCP (flightsw.link: HMAC-authenticated, replay-protected
frames) and answers commands, one connection at a time per client:

    status                  release, state, the run, the last run, health
    releases | rollback     the installed builds; back to the previous good one
    deploy_begin/_chunk/_commit   a wheel in chunks, sha256-checked, installed,
                            selftested, switched to, or rolled back (flightsw.releases)
    run_start               a run: its configuration travels with the command and is
                            validated before anything moves
    abort                   the running run goes SAFE (SIGUSR1 to its process)
    run_info                how a run ended (exit code, summary), or that it runs
    logs | log_info | log_read | log_delete    onboard logs, by run id

A run is a child process (``flightsw run`` of the current release, with the real-time
set-up), so a crash of the loop never takes the daemon down; whatever way it ends,
the daemon then closes every valve itself (``flightsw valves-off`` with the run's
configuration). Input that is unauthenticated, malformed or oversized closes the
connection, is logged, and changes nothing. Run names are checked: nothing outside
the runs directory can be read or deleted.

Layout under ``daemon.root``::

    releases/, current      flightsw.releases
    runs/<run>/config.toml  the run's configuration, as sent
    runs/<run>/request.json the command that started it
    runs/<run>/<run>.fswlog the onboard log
    runs/<run>/summary.json the run's summary (flightsw run --json)
    runs/<run>/exit.json    how the process ended
    uploads/                wheels being received

Requirements (tests/e2e/test_daemon.py, tests/e2e/test_ground.py): DAEMON-1 a
protocol violation closes the connection, is logged and counted, and changes nothing
under the root; DAEMON-2 no run name reads or deletes outside ``runs/``, links
included; DAEMON-3 a refused command changes nothing; DAEMON-4 a run killed mid-flight
leaves the daemon serving and every valve closed; DAEMON-5 READY, WATCHDOG and
STOPPING reach $NOTIFY_SOCKET; DAEMON-6 abort closes the valves within 50 ms.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import re
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from . import __version__
from .config import (ConfigError, build, choice, flag, integer, load_config_text, read_toml,
                     section, text)
from .link import MAX_FRAME, LinkError, read_key, server_handshake
from .releases import ReleaseError, Releases
from .sdnotify import until_stopped

__all__ = ["DaemonConfig", "PlatformDaemon", "load_daemon_config", "RUN_NAME"]

log = logging.getLogger("flightsw.daemon")

RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}$")
CHUNK = 256 * 1024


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


@dataclass(frozen=True)
class DaemonConfig:
    daemon: DaemonSection = section()


class NoLog(ValueError):
    """The run has no onboard log (it never flew, or never reached the platform)."""

    code = "no_log"


def load_daemon_config(path: str | Path) -> DaemonConfig:
    return build(DaemonConfig, read_toml(path), source=Path(path).name)


def health(root: Path) -> dict:
    out = {"time_unix": time.time(), "monotonic": time.monotonic(), "load": os.getloadavg()}
    try:
        out["cpu_temp_c"] = int(Path("/sys/class/thermal/thermal_zone0/temp").read_text()) / 1000
    except (OSError, ValueError):
        out["cpu_temp_c"] = None
    du = shutil.disk_usage(root)
    out["disk_free_bytes"] = du.free
    out["disk_total_bytes"] = du.total
    return out


class Run:
    def __init__(self, name: str, folder: Path, proc, request: dict):
        self.name = name
        self.folder = folder
        self.proc = proc
        self.request = request
        self.started = time.time()


class PlatformDaemon:
    def __init__(self, cfg: DaemonConfig):
        d = cfg.daemon
        self.cfg = d
        try:
            self.key = read_key(d.key_file)
        except ValueError as exc:
            raise ConfigError(f"daemon.key_file: {exc}") from None
        self.root = Path(d.root)
        self.runs_dir = self.root / "runs"
        self.uploads = self.root / "uploads"
        for p in (self.runs_dir, self.uploads):
            p.mkdir(parents=True, exist_ok=True)
        self.releases = Releases(self.root)
        self.run: Run | None = None
        self.last_run: dict | None = self._read_last_run()
        self._uploads: dict[str, dict] = {}
        self._server = None
        self.rejected = 0            # connections closed for protocol violations

    # -- life -----------------------------------------------------------------------

    async def serve(self) -> None:
        self._server = await asyncio.start_server(self._client, self.cfg.listen, self.cfg.port)
        self.address = self._server.sockets[0].getsockname()
        log.info("listening on %s:%s (release %s)", *self.address[:2],
                 self.releases.current() or f"installed {__version__}")
        try:
            await until_stopped(f"READY=1\nSTATUS=listening on port {self.address[1]}")
        finally:
            self._server.close()
            await self._server.wait_closed()
            if self.run is not None:
                log.warning("stopping during run %s: ending it", self.run.name)
                self.run.proc.send_signal(signal.SIGTERM)
                await self.run.proc.wait()
                await self._finish_run()

    def _read_last_run(self) -> dict | None:
        best = None
        for d in self.runs_dir.iterdir() if self.runs_dir.exists() else []:
            ex = d / "exit.json"
            if ex.is_file():
                info = json.loads(ex.read_text())
                if best is None or info.get("ended_unix", 0) > best.get("ended_unix", 0):
                    best = info
        return best

    # -- connections -----------------------------------------------------------------

    async def _client(self, reader, writer) -> None:
        peer = writer.get_extra_info("peername")
        try:
            link = await server_handshake(reader, writer, self.key, self.cfg.name,
                                          self.cfg.max_frame_bytes)
        except (LinkError, OSError, asyncio.IncompleteReadError) as exc:
            self.rejected += 1
            log.warning("refused %s: %s", peer, exc)
            writer.close()
            return
        log.info("ground connected from %s", peer)
        try:
            while True:
                req = await link.recv()
                try:
                    resp = await self._handle(req)
                except (ConfigError, ReleaseError, ValueError, OSError) as exc:
                    resp = {"ok": False, "error": str(exc)}
                    if getattr(exc, "code", None):
                        resp["code"] = exc.code
                resp.setdefault("ok", True)
                if "id" in req:
                    resp["id"] = req["id"]
                await link.send(resp)
        except LinkError as exc:
            if str(exc) != "connection closed":
                self.rejected += 1
                log.warning("closing %s: %s", peer, exc)
        except (ConnectionError, OSError) as exc:
            log.info("%s went away: %s", peer, exc)
        finally:
            link.close()

    async def _handle(self, req: dict) -> dict:
        cmd = req.get("cmd")
        fn = getattr(self, f"cmd_{cmd}", None) if isinstance(cmd, str) else None
        if fn is None:
            return {"ok": False, "error": f"unknown command {cmd!r}", "code": "unknown_command"}
        return await fn(req)

    # -- commands ----------------------------------------------------------------------

    async def cmd_status(self, req) -> dict:
        run = None
        if self.run is not None:
            run = {"run": self.run.name, "pid": self.run.proc.pid,
                   "started_unix": self.run.started, "request": self.run.request}
        return {"platform": self.cfg.name, "release": self.releases.current(),
                "daemon_version": __version__, "state": "running" if run else "idle",
                "run": run, "last_run": self.last_run, "health": health(self.root),
                "rejected_connections": self.rejected}

    async def cmd_releases(self, req) -> dict:
        return {"releases": self.releases.list(), "current": self.releases.current()}

    async def cmd_rollback(self, req) -> dict:
        if self.run is not None:
            return {"ok": False, "error": "a run is in progress"}
        target = await asyncio.to_thread(self.releases.rollback)
        log.info("rolled back to %s", target)
        return {"current": target}

    async def cmd_deploy_begin(self, req) -> dict:
        name, size, sha = req.get("name"), req.get("size"), req.get("sha256")
        if not (isinstance(name, str) and re.fullmatch(r"[A-Za-z0-9_.+!-]+\.whl", name)
                and isinstance(size, int) and 0 < size <= 256 << 20
                and isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
            return {"ok": False, "error": "deploy_begin: expected a wheel name, its size "
                                          "(at most 256 MiB) and a sha256"}
        upload = hashlib.sha256(os.urandom(16)).hexdigest()[:16]
        path = self.uploads / f"{upload}.part"
        path.write_bytes(b"")
        self._uploads[upload] = {"name": name, "size": size, "sha256": sha, "path": path}
        return {"upload": upload, "chunk": CHUNK}

    async def cmd_deploy_chunk(self, req) -> dict:
        up = self._uploads.get(req.get("upload"))
        data, offset = req.get("data"), req.get("offset")
        if up is None or not isinstance(data, bytes) or not isinstance(offset, int):
            return {"ok": False, "error": "deploy_chunk: unknown upload or bad chunk"}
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
        up = self._uploads.pop(req.get("upload"), None)
        if up is None:
            return {"ok": False, "error": "deploy_commit: unknown upload"}
        if self.run is not None:
            return {"ok": False, "error": "a run is in progress"}
        path = up["path"]
        try:
            if path.stat().st_size != up["size"]:
                return {"ok": False, "error": f"deploy_commit: {path.stat().st_size} of "
                                              f"{up['size']} bytes received"}
            before = self.releases.current()
            record = await asyncio.to_thread(self.releases.install, path, up["name"],
                                             up["sha256"])
        finally:
            path.unlink(missing_ok=True)
        if record["selftest"]["ok"]:
            log.info("deployed %s (selftest passed)", record["id"])
            return {"release": record["id"], "current": self.releases.current(),
                    "selftest": record["selftest"]}
        log.warning("deploy of %s failed its selftest; still on %s", record["id"], before)
        return {"ok": False, "error": "selftest failed; rolled back",
                "release": record["id"], "current": self.releases.current(),
                "rolled_back_to": before, "selftest": record["selftest"]}

    async def cmd_run_start(self, req) -> dict:
        if self.run is not None:
            return {"ok": False, "error": f"run {self.run.name} is in progress"}
        name = req.get("run")
        if not isinstance(name, str) or not RUN_NAME.match(name):
            return {"ok": False, "error": f"run_start: expected a run name of letters, "
                                          f"digits, '.', '_' and '-', got {name!r}"}
        folder = self.runs_dir / name
        if folder.exists():
            return {"ok": False, "error": f"run_start: run {name} exists"}
        text_ = req.get("config")
        if not isinstance(text_, str):
            return {"ok": False, "error": "run_start: expected the run's configuration text"}
        cfg = load_config_text(text_, source=f"{name}.toml")     # ConfigError -> refused
        controller = req.get("controller", cfg.control.position)
        if controller not in ("pd", "sac"):
            return {"ok": False, "error": f"run_start: controller: expected 'pd' or 'sac', "
                                          f"got {controller!r}"}
        duration = req.get("duration", cfg.run.duration_s)
        if not isinstance(duration, (int, float)) or isinstance(duration, bool) \
                or not duration > 0:
            return {"ok": False, "error": f"run_start: duration: expected seconds > 0, "
                                          f"got {duration!r}"}
        token = req.get("token", 0)
        if not isinstance(token, int) or not 0 <= token < 2 ** 32:
            return {"ok": False, "error": "run_start: token: expected an integer in [0, 2^32)"}
        folder.mkdir()
        (folder / "config.toml").write_text(text_, encoding="utf-8")
        request = {k: req[k] for k in ("run", "controller", "duration", "scenario", "token")
                   if k in req}
        request["release"] = self.releases.current()
        (folder / "request.json").write_text(json.dumps(request, indent=2))
        cmd = [sys.executable, "-m", "flightsw", "run", "--config", str(folder / "config.toml"),
               "--controller", controller, "--duration", repr(float(duration)), "--run-id", name,
               "--log-dir", str(folder), "--json", "--telemetry-token", str(token)]
        if self.cfg.clock == "lockstep":
            cmd += ["--clock", "lockstep"]
        if not self.cfg.realtime:
            cmd.append("--no-realtime")
        out = open(folder / "summary.json", "wb")
        err = open(folder / "stderr.log", "wb")
        proc = await asyncio.create_subprocess_exec(*cmd, stdout=out, stderr=err,
                                                    env=self.releases.env(),
                                                    start_new_session=True)
        out.close()
        err.close()
        self.run = Run(name, folder, proc, request)
        asyncio.create_task(self._wait_run(self.run))
        log.info("run %s started (pid %d, %s, %g s)", name, proc.pid, controller, duration)
        return {"run": name, "pid": proc.pid, "release": request["release"]}

    async def _wait_run(self, run: Run) -> None:
        await run.proc.wait()
        await self._finish_run()

    async def _finish_run(self) -> None:
        run = self.run
        if run is None:
            return
        code = run.proc.returncode
        # However it ended: every valve closed, by a process of our own.
        off = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "flightsw", "valves-off", "--config",
            str(run.folder / "config.toml"), env=self.releases.env(),
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        _, off_err = await off.communicate()
        summary = None
        try:
            summary = json.loads((run.folder / "summary.json").read_text())
        except (OSError, json.JSONDecodeError):
            pass
        info = {"run": run.name, "exit": code, "started_unix": run.started,
                "ended_unix": time.time(), "valves_off": off.returncode == 0,
                "summary": summary, "release": run.request.get("release")}
        if off.returncode != 0:
            info["valves_off_error"] = off_err.decode(errors="replace")[-500:]
        (run.folder / "exit.json").write_text(json.dumps(info, indent=2))
        self.last_run = info
        self.run = None
        log.info("run %s ended (exit %s); valves closed", run.name, code)

    async def cmd_abort(self, req) -> dict:
        if self.run is None:
            return {"ok": False, "error": "no run in progress"}
        self.run.proc.send_signal(signal.SIGUSR1)       # flightsw run: SAFE, fault abort
        log.info("abort of run %s", self.run.name)
        return {"run": self.run.name}

    async def cmd_run_info(self, req) -> dict:
        """How a run ended (its exit.json), or that it is still running."""
        name = req.get("run")
        folder = self._run_folder(name)
        if self.run is not None and self.run.name == name:
            return {"run": name, "running": True}
        try:
            return {"run": name, "running": False,
                    "exit": json.loads((folder / "exit.json").read_text())}
        except FileNotFoundError:
            return {"ok": False, "error": f"no record of how run {name} ended"}

    def _run_folder(self, name, must_exist: bool = True) -> Path:
        """The folder of run ``name``: a checked name, and never a link out of the
        runs directory."""
        if not isinstance(name, str) or not RUN_NAME.match(name):
            raise ValueError(f"expected a run name, got {name!r}")
        folder = self.runs_dir / name
        if folder.is_symlink() or folder.resolve().parent != self.runs_dir.resolve():
            raise ValueError(f"expected a run in {self.runs_dir}, got {name!r}")
        if must_exist and not folder.is_dir():
            raise ValueError(f"no run {name}")
        return folder

    def _run_log(self, name) -> Path:
        """The onboard log of run ``name`` (a file, not a link)."""
        path = self._run_folder(name, must_exist=False) / f"{name}.fswlog"
        if path.is_symlink():
            raise ValueError(f"expected a run in {self.runs_dir}, got {name!r}")
        if not path.is_file():
            raise NoLog(f"no log for run {name}")
        return path

    async def cmd_logs(self, req) -> dict:
        out = []
        for d in sorted(self.runs_dir.iterdir()):
            p = d / f"{d.name}.fswlog"
            if (RUN_NAME.match(d.name) and not d.is_symlink() and not p.is_symlink()
                    and p.is_file()):
                st = p.stat()
                out.append({"run": d.name, "size": st.st_size, "mtime": st.st_mtime,
                            "running": self.run is not None and self.run.name == d.name})
        return {"logs": out}

    async def cmd_log_info(self, req) -> dict:
        path = self._run_log(req.get("run"))
        if self.run is not None and self.run.name == req.get("run"):
            return {"ok": False, "error": "the run is in progress"}
        data = await asyncio.to_thread(path.read_bytes)
        return {"run": req["run"], "size": len(data),
                "sha256": hashlib.sha256(data).hexdigest()}

    async def cmd_log_read(self, req) -> dict:
        path = self._run_log(req.get("run"))
        offset, length = req.get("offset", 0), req.get("length", CHUNK)
        if not (isinstance(offset, int) and isinstance(length, int) and offset >= 0
                and 0 < length <= CHUNK):
            return {"ok": False, "error": f"log_read: expected an offset >= 0 and a length "
                                          f"in (0, {CHUNK}]"}
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read(length)
        return {"run": req["run"], "offset": offset, "data": data}

    async def cmd_log_delete(self, req) -> dict:
        path = self._run_log(req.get("run"))
        if self.run is not None and self.run.name == req.get("run"):
            return {"ok": False, "error": "the run is in progress"}
        shutil.rmtree(path.parent)
        return {"deleted": req["run"]}


def main(config: str) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    cfg = load_daemon_config(config)
    daemon = PlatformDaemon(cfg)
    asyncio.run(daemon.serve())
    return 0

