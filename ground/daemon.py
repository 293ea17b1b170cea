"""``ground daemon``: the ground station's service.

- holds a command link (flightsw.service.link) to every platform of its configuration,
  reconnecting with backoff (0.5 s doubling to 10 s);
- receives the live telemetry of every platform on one UDP port, telling runs apart
  by the token each run was given, and counts the gaps in their sequence numbers;
- serves the ``ground`` CLI on a local Unix socket (JSON lines);
- records every run it starts in the runs directory, and collects its onboard log by
  itself when the run ends, resuming and retrying until the sha256 matches; after a
  restart it picks up whatever was left uncollected.

Runs directory (``ground.runs_dir``)::

    <run>/run.json        platform, controller, scenario, duration, token, release,
                          state (started | running | ended | collected, or refused |
                          failed), live counts, the log's size and sha256 once
                          collected (docs/interfaces.md)
    <run>/config.toml     the flight configuration the run was started with
    <run>/live.bin        every live frame received: u16 big-endian length, frame
    <run>/flight.fswlog   the onboard log, once collected (its sha256 is the
                          platform's)

Requirements (tests/e2e/test_ground.py, tests/e2e/test_ground_cli.py): GROUND-1 a
run's log is collected by itself, its sha256 the platform's; GROUND-2 killed mid-run
and restarted, it collects the run complete and counts the live frames it missed;
GROUND-3 two platforms' runs keep their telemetry and logs apart; GROUND-4 stray and
malformed datagrams are counted, never routed.
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import hashlib
import json
import logging
import os
import secrets
import socket
import struct
import time
from pathlib import Path

from flightsw.config import ConfigError, dumps, load_config, load_config_text, with_overrides
from flightsw.service import LinkError, client_handshake, read_key
from flightsw.service import until_stopped
from flightsw.wire import decode_live

from ground.config import GroundConfig, PlatformEntry, load_ground_config

__all__ = ["GroundDaemon", "main"]

log = logging.getLogger("ground.daemon")
CHUNK = 256 * 1024


def refused_for(resp: dict, code: str, legacy_prefix: str) -> bool:
    """Whether the platform refused a request for the reason ``code`` (its answer's
    ``code``). A platform daemon older than the codes is recognised by the start of its
    error text, ``legacy_prefix``: deploys replace the release, not the daemon."""
    if resp.get("ok", True):
        return False
    if "code" in resp:
        return resp["code"] == code
    return str(resp.get("error", "")).startswith(legacy_prefix)


class PlatformLink:
    """One platform: connect, authenticate, one request at a time."""

    def __init__(self, entry: PlatformEntry):
        self.entry = entry
        try:
            self.key = read_key(entry.key_file)
        except ValueError as exc:
            raise ConfigError(f"platform {entry.name!r}: key_file: {exc}") from None
        self.link = None
        self.hello: dict | None = None
        self.local_address: str | None = None
        self.error: str | None = None
        self._lock = asyncio.Lock()
        self._task: asyncio.Task | None = None
        self.connected = asyncio.Event()

    def start(self) -> None:
        self._task = asyncio.create_task(self._keep_connected())

    async def _connect(self) -> None:
        reader, writer = await asyncio.wait_for(
            asyncio.open_connection(self.entry.address, self.entry.port), 5.0)
        try:
            # the name it must answer under: a wrong address, or a key shared by two
            # platforms, is refused at the hello (flightsw.service.link, LINK-5)
            self.link, self.hello = await client_handshake(reader, writer, self.key,
                                                           platform=self.entry.name)
        except BaseException:
            writer.close()
            raise
        self.local_address = writer.get_extra_info("sockname")[0]
        self.error = None
        self.connected.set()
        log.info("%s: connected (%s)", self.entry.name, self.hello.get("platform"))

    PING_S = 5.0        # an idle link is pinged: a platform gone is noticed, and the
                        # platform's idle timeout (120 s by default) never closes it

    async def _keep_connected(self) -> None:
        backoff = 0.5
        last = time.monotonic()
        while True:
            if self.link is None:
                try:
                    await self._connect()
                    backoff = 0.5
                    last = time.monotonic()
                except (OSError, LinkError, asyncio.TimeoutError) as exc:
                    self.error = str(exc) or type(exc).__name__
                    await asyncio.sleep(backoff)
                    backoff = min(10.0, backoff * 2)
                    continue
            await asyncio.sleep(0.5)
            if self.link is not None and not self._lock.locked() \
                    and time.monotonic() - last > self.PING_S:
                last = time.monotonic()
                try:
                    await self.call({"cmd": "ping"}, timeout=5.0)
                except ConnectionError:
                    pass                # dropped by call(): reconnect on the next turn

    def _drop(self, why: str) -> None:
        if self.link is not None:
            self.link.close()
        self.link = None
        self.connected.clear()
        self.error = why
        log.warning("%s: link lost: %s", self.entry.name, why)

    async def call(self, req: dict, timeout: float = 30.0) -> dict:
        """Send ``req``; the platform's answer. Raises ConnectionError if unreachable."""
        async with self._lock:
            if self.link is None:
                try:
                    await asyncio.wait_for(self.connected.wait(), 5.0)
                except asyncio.TimeoutError:
                    raise ConnectionError(f"{self.entry.name} is not reachable "
                                          f"({self.error or 'connecting'})") from None
            try:
                return await asyncio.wait_for(self.link.request(req), timeout)
            except (LinkError, OSError, asyncio.TimeoutError, asyncio.IncompleteReadError) as exc:
                self._drop(str(exc) or type(exc).__name__)
                raise ConnectionError(f"{self.entry.name} is not reachable (link lost: "
                                      f"{exc or type(exc).__name__})") from None


class LiveReceiver(asyncio.DatagramProtocol):
    """Live frames of every platform on one port; routed to runs by token."""

    def __init__(self, daemon: "GroundDaemon"):
        self.daemon = daemon
        self.unknown = 0
        self.malformed = 0

    def datagram_received(self, data: bytes, addr) -> None:
        frame = decode_live(data)
        if frame is None:
            self.malformed += 1
            if self.malformed & (self.malformed - 1) == 0:      # 1, 2, 4, 8, ...: not a flood
                log.warning("live telemetry: %d malformed datagrams (latest from %s)",
                            self.malformed, addr[0])
            return
        run = self.daemon.runs_by_token.get(frame["r"])
        if run is None:
            self.unknown += 1     # a run not started here, or already collected
            return
        run.live(frame, data)


class RunRecord:
    """A run in the runs directory."""

    def __init__(self, folder: Path, meta: dict):
        self.folder = folder
        self.meta = meta
        self.name = meta["run"]
        self._live = None
        self.last_frame: dict | None = None
        live = meta.setdefault("live", {"frames": 0, "gaps": 0, "lost": 0, "repeated": 0,
                                        "last_q": 0, "first_q": None})
        self._stats = live

    @classmethod
    def load(cls, folder: Path) -> "RunRecord":
        return cls(folder, json.loads((folder / "run.json").read_text()))

    def save(self) -> None:
        tmp = self.folder / "run.json.tmp"
        tmp.write_text(json.dumps(self.meta, indent=2))
        os.replace(tmp, self.folder / "run.json")

    def live(self, frame: dict, raw: bytes) -> None:
        if self._live is None:
            self._live = open(self.folder / "live.bin", "ab")
        self._live.write(struct.pack(">H", len(raw)) + raw)
        s = self._stats
        q = frame["q"]
        s["frames"] += 1
        if s["first_q"] is None:
            s["first_q"] = q
        if q > s["last_q"] + 1 and s["last_q"]:
            s["gaps"] += 1
            s["lost"] += q - s["last_q"] - 1
        elif q <= s["last_q"]:
            s["repeated"] += 1
        if q > s["last_q"]:
            s["last_q"] = q
        self.last_frame = frame

    def account_live(self) -> None:
        """Against what the flight process says it sent: frames missing however they
        went (gaps, the tail, while this daemon was down)."""
        sent = (self.meta.get("summary") or {}).get("live_frames")
        if isinstance(sent, int):
            s = self._stats
            s["sent"] = sent
            s["missing"] = max(0, sent - (s["frames"] - s["repeated"]))

    def close_live(self) -> None:
        if self._live is not None:
            self._live.close()
            self._live = None


class GroundDaemon:
    def __init__(self, cfg: GroundConfig):
        self.cfg = cfg
        self.runs_dir = Path(cfg.ground.runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.links = {p.name: PlatformLink(p) for p in cfg.platform}
        self.runs: dict[str, RunRecord] = {}
        self.runs_by_token: dict[int, RunRecord] = {}
        self._collectors: dict[str, asyncio.Task] = {}

    # -- life -----------------------------------------------------------------------

    async def serve(self) -> None:
        loop = asyncio.get_running_loop()
        for link in self.links.values():
            link.start()
        self.live = LiveReceiver(self)
        self._udp, _ = await loop.create_datagram_endpoint(
            lambda: self.live, local_addr=(self.cfg.ground.telemetry_bind,
                                           self.cfg.ground.telemetry_port))
        try:
            # room for seconds of every platform's 500 Hz stream while the loop is busy
            self._udp.get_extra_info("socket").setsockopt(socket.SOL_SOCKET,
                                                          socket.SO_RCVBUF, 4 << 20)
        except OSError:
            pass
        path = Path(self.cfg.ground.socket)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_socket() and _listening(path):
            raise SystemExit(f"ground daemon: another daemon is serving {path}")
        if path.exists() or path.is_socket():
            path.unlink()                     # a stale socket from a daemon that died
        # A request is one JSON line; a deploy's carries the wheel (base64).
        self._server = await asyncio.start_unix_server(self._client, path=str(path),
                                                       limit=128 << 20)
        os.chmod(path, 0o660)
        for folder in sorted(self.runs_dir.iterdir()):
            if (folder / "run.json").is_file():
                rec = RunRecord.load(folder)
                self._adopt(rec)
        log.info("serving %s; telemetry on UDP %d; %d platforms; %d runs on record",
                 path, self.cfg.ground.telemetry_port, len(self.links), len(self.runs))
        try:
            await until_stopped("READY=1", housekeeping=self._save_running)
        finally:
            self._server.close()
            self._udp.close()
            for rec in self.runs.values():
                rec.close_live()
                rec.save()

    def _save_running(self) -> None:
        for rec in self.runs.values():
            if rec.meta["state"] in ("started", "running"):
                rec.save()                    # the live counts, now and then

    def _adopt(self, rec: RunRecord) -> None:
        self.runs[rec.name] = rec
        if rec.meta["state"] in ("started", "running", "ended"):
            self.runs_by_token[rec.meta["token"]] = rec
            self._collectors[rec.name] = asyncio.create_task(self._collect_when_done(rec))

    # -- runs -------------------------------------------------------------------------

    def _new_run_name(self, platform: str, controller: str) -> str:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        base = f"{platform}-{stamp}-{controller}"
        name, k = base, 1
        while (self.runs_dir / name).exists():
            k += 1
            name = f"{base}-{k}"
        return name

    async def start_run(self, platform: str, controller: str, scenario: str,
                        duration: float | None, config_text: str | None) -> dict:
        """``config_text``: a flight configuration to use instead of the platform's."""
        link = self.links[platform]
        entry = link.entry
        cfg = (load_config_text(config_text, source="--flight-config") if config_text
               else load_config(entry.config))
        if link.link is None:
            try:
                await asyncio.wait_for(link.connected.wait(), 5.0)
            except asyncio.TimeoutError:
                raise ConnectionError(f"{platform} is not reachable ({link.error})") from None
        host = self.cfg.ground.telemetry_host or link.local_address or "127.0.0.1"
        cfg = with_overrides(cfg, **{"telemetry.host": host,
                                     "telemetry.port": self.cfg.ground.telemetry_port})
        name = self._new_run_name(platform, controller)
        token = secrets.randbelow(2 ** 32 - 1) + 1
        text = dumps(cfg)
        folder = self.runs_dir / name
        folder.mkdir()
        (folder / "config.toml").write_text(text)
        meta = {"run": name, "platform": platform, "controller": controller,
                "scenario": scenario, "duration": duration or cfg.run.duration_s,
                "token": token, "state": "started",
                "requested_utc": _dt.datetime.now(_dt.timezone.utc).isoformat()}
        rec = RunRecord(folder, meta)
        rec.save()
        try:
            resp = await link.call({"cmd": "run_start", "run": name, "config": text,
                                    "controller": controller, "duration": meta["duration"],
                                    "scenario": scenario, "token": token})
        except ConnectionError as exc:
            # The command may or may not have reached the platform: its collector
            # finds out (the run on the platform, or no log there: "failed").
            meta["error"] = str(exc)
            rec.save()
            self._adopt(rec)
            raise ConnectionError(f"{exc}; run {name} may have started: `ground runs` "
                                  f"says what became of it") from None
        if not resp.get("ok"):
            meta["state"] = "refused"
            meta["error"] = resp.get("error")
            rec.save()
            self.runs[name] = rec                 # on record, as after a restart
            return resp
        meta["state"] = "running"
        meta["release"] = resp.get("release")
        meta["started_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat()
        rec.save()
        self._adopt(rec)
        return {"ok": True, "run": name, "release": resp.get("release")}

    async def _collect_when_done(self, rec: RunRecord) -> None:
        """Wait for the run to end on its platform, then fetch its log until the
        sha256 matches. Survives link losses and daemon restarts (state on disk)."""
        link = self.links.get(rec.meta["platform"])
        if link is None:
            return
        delay = 0.5
        while True:
            try:
                ri = await link.call({"cmd": "run_info", "run": rec.name})
                if refused_for(ri, "unknown_command", "unknown command"):
                    ri = await self._run_info_from_status(link, rec.name)   # older daemon
                if ri.get("ok") and ri.get("running"):
                    await asyncio.sleep(0.5)
                    continue
                if rec.meta["state"] != "ended":
                    ended = ri.get("exit") or {}
                    rec.meta["state"] = "ended"
                    rec.meta["exit"] = ended.get("exit")
                    rec.meta["summary"] = ended.get("summary")
                    rec.meta["valves_off"] = ended.get("valves_off")
                    rec.account_live()
                    rec.save()
                info = await link.call({"cmd": "log_info", "run": rec.name})
                if refused_for(info, "no_log", "no log for"):
                    # the run never flew (or never reached the platform): nothing to fetch
                    rec.meta["state"] = "failed"
                    rec.meta["error"] = info["error"]
                    rec.close_live()
                    rec.save()
                    self.runs_by_token.pop(rec.meta["token"], None)
                    log.warning("%s: run %s has no onboard log", link.entry.name, rec.name)
                    return
                await self.fetch_log(rec)
                return
            except (ConnectionError, OSError, ValueError) as exc:
                log.info("%s: collecting %s: %s (again in %.1f s)", link.entry.name,
                         rec.name, exc, delay)
                await asyncio.sleep(delay)
                delay = min(10.0, delay * 2)

    @staticmethod
    async def _run_info_from_status(link: PlatformLink, run: str) -> dict:
        status = await link.call({"cmd": "status"})
        if (status.get("run") or {}).get("run") == run:
            return {"ok": True, "running": True}
        last = status.get("last_run") or {}
        return {"ok": True, "running": False, "exit": last if last.get("run") == run else None}

    async def fetch_log(self, rec: RunRecord, progress=None) -> dict:
        link = self.links[rec.meta["platform"]]
        info = await link.call({"cmd": "log_info", "run": rec.name})
        if not info.get("ok"):
            raise ValueError(info.get("error"))
        size, sha = info["size"], info["sha256"]
        final = rec.folder / "flight.fswlog"
        part = rec.folder / "flight.fswlog.part"
        for _attempt in range(5):
            have = part.stat().st_size if part.exists() else 0
            if have > size:
                part.unlink()
                have = 0
            with open(part, "ab") as f:
                while have < size:
                    r = await link.call({"cmd": "log_read", "run": rec.name, "offset": have,
                                         "length": min(CHUNK, size - have)})
                    if not r.get("ok"):
                        raise ValueError(r.get("error"))
                    f.write(r["data"])
                    have += len(r["data"])
                    if progress is not None:
                        await progress(have, size)
            got = await asyncio.to_thread(_sha256, part)    # the live frames keep coming
            if got == sha:
                os.replace(part, final)
                rec.meta["state"] = "collected"
                rec.meta["log"] = {"size": size, "sha256": sha}
                rec.close_live()
                rec.save()
                self.runs_by_token.pop(rec.meta["token"], None)
                log.info("collected %s (%d bytes)", rec.name, size)
                return rec.meta["log"]
            log.warning("%s: sha256 mismatch, fetching again", rec.name)
            part.unlink()
        raise ValueError(f"{rec.name}: the log's sha256 did not match after 5 attempts")

    # -- the CLI's socket ----------------------------------------------------------------

    async def _client(self, reader, writer) -> None:
        async def say(obj):
            writer.write((json.dumps(obj) + "\n").encode())
            await writer.drain()

        try:
            line = await reader.readline()
            if not line:
                return
            try:
                req = json.loads(line)
                op = req.pop("op")
                fn = getattr(self, f"op_{op.replace('-', '_')}")
            except (ValueError, KeyError, AttributeError, TypeError):
                await say({"ok": False, "error": f"bad request: {line[:80]!r}"})
                return
            try:
                result = await fn(say=say, **req)
            except ConnectionError as exc:
                result = {"ok": False, "error": str(exc)}
            except (ConfigError, ValueError, KeyError, OSError) as exc:
                result = {"ok": False, "error": str(exc)}
            result.setdefault("ok", True)
            await say(result)
        except (ConnectionError, BrokenPipeError):
            pass
        finally:
            writer.close()

    async def op_platforms(self, say) -> dict:
        return {"platforms": [
            {"name": n, "address": f"{l.entry.address}:{l.entry.port}",
             "connected": l.link is not None, "error": l.error,
             "platform": (l.hello or {}).get("platform")}
            for n, l in self.links.items()],
            "telemetry": {"port": self.cfg.ground.telemetry_port,
                          "malformed": self.live.malformed, "unknown_run": self.live.unknown}}

    def _link(self, platform: str) -> PlatformLink:
        if platform not in self.links:
            raise ValueError(f"platform: expected one of {', '.join(self.links)}, "
                             f"got {platform!r}")
        return self.links[platform]

    async def op_status(self, say, platform: str) -> dict:
        return await self._link(platform).call({"cmd": "status"})

    async def op_releases(self, say, platform: str) -> dict:
        return await self._link(platform).call({"cmd": "releases"})

    async def op_rollback(self, say, platform: str) -> dict:
        return await self._link(platform).call({"cmd": "rollback"}, timeout=300)

    async def op_deploy(self, say, platform: str, name: str, wheel_b64: str) -> dict:
        """The CLI sends the wheel itself (base64): the service may not see its files."""
        import base64

        link = self._link(platform)
        data = base64.b64decode(wheel_b64)
        sha = hashlib.sha256(data).hexdigest()
        t0 = time.perf_counter()
        r = await link.call({"cmd": "deploy_begin", "name": Path(name).name,
                             "size": len(data), "sha256": sha})
        if not r.get("ok"):
            return r
        up, chunk = r["upload"], r["chunk"]
        for off in range(0, len(data), chunk):
            r = await link.call({"cmd": "deploy_chunk", "upload": up, "offset": off,
                                 "data": data[off:off + chunk]})
            if not r.get("ok"):
                return r
            await say({"progress": "upload", "done": r["have"], "total": len(data)})
        t1 = time.perf_counter()
        await say({"progress": "install", "detail": "unpacking and selftest"})
        r = await link.call({"cmd": "deploy_commit", "upload": up}, timeout=600)
        r["seconds"] = round(time.perf_counter() - t0, 3)
        r["upload_seconds"] = round(t1 - t0, 3)
        r["sha256"] = sha
        return r

    async def op_run(self, say, platform: str, controller: str, scenario: str = "",
                     duration: float | None = None, config_text: str | None = None,
                     wait: bool = False) -> dict:
        self._link(platform)
        r = await self.start_run(platform, controller, scenario, duration, config_text)
        if not r.get("ok") or not wait:
            return r
        rec = self.runs[r["run"]]
        await say({"progress": "running", "run": rec.name})
        await self._collectors[rec.name]
        return {"ok": True, "run": rec.name, "state": rec.meta["state"],
                "exit": rec.meta.get("exit"), "log": rec.meta.get("log"),
                "live": rec.meta.get("live")}

    async def op_abort(self, say, platform: str) -> dict:
        return await self._link(platform).call({"cmd": "abort"})

    async def op_runs(self, say) -> dict:
        return {"runs": [rec.meta for rec in sorted(self.runs.values(), key=lambda r: r.name)]}

    async def op_fetch(self, say, run: str) -> dict:
        rec = self.runs.get(run)
        if rec is None:
            raise ValueError(f"run: expected one of the runs on record, got {run!r}")

        async def progress(have, total):
            await say({"progress": "fetch", "done": have, "total": total})

        got = await self.fetch_log(rec, progress)
        return {"run": run, "log": got}

    async def op_watch(self, say, platform: str) -> dict:
        self._link(platform)
        frame = None
        for rec in self.runs.values():
            if rec.meta["platform"] == platform and rec.last_frame is not None:
                if frame is None or rec.meta.get("started_utc", "") >= frame[0]:
                    frame = (rec.meta.get("started_utc", ""), rec.name, rec.last_frame,
                             rec.meta.get("live"))
        if frame is None:
            return {"frame": None}
        return {"run": frame[1], "frame": frame[2], "live": frame[3]}

    async def op_logs(self, say, platform: str) -> dict:
        return await self._link(platform).call({"cmd": "logs"})


def main(config: str) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = load_ground_config(config)
    asyncio.run(GroundDaemon(cfg).serve())
    return 0


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _listening(path: Path) -> bool:
    """Whether a process accepts connections on the Unix socket at ``path``."""
    with socket.socket(socket.AF_UNIX) as s:
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True
