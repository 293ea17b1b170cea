"""``ground daemon``: the ground station's service, the wiring of its parts.

- a command link to every platform of its configuration (:mod:`ground.link`),
  reconnecting with backoff (0.5 s doubling to 10 s);
- the live telemetry of every platform on one UDP port, told apart by the token each
  run was given, the gaps in their sequence numbers counted, and the onboard log of
  every run it started collected by itself when the run ends, resuming and retrying
  until the sha256 matches (:mod:`ground.collector`);
- a record of every run it starts in the runs directory (:mod:`ground.runs`); after a
  restart it picks up whatever was left uncollected;
- each platform's clock offset, measured over its link (:mod:`ground.clocksync`), in
  ``ground status``/``platforms``, in each run's record (at its start and end), and in
  the clock file (``ground.clock_file``, for the relay), rewritten after each
  measurement; a warning (unknown, stale, stepped, drifting) logged when it appears;
- the ``ground`` CLI served on a local Unix socket (JSON lines; here).

Requirements (tests/e2e/test_ground.py, tests/e2e/test_ground_cli.py): GROUND-1 a
run's log is collected by itself, its sha256 the platform's; GROUND-2 killed mid-run
and restarted, it collects the run complete and counts the live frames it missed;
GROUND-3 two platforms' runs keep their telemetry and logs apart; GROUND-4 stray and
malformed datagrams are counted, never routed.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import secrets
import socket
import time
from pathlib import Path

from flightsw.config import ConfigError, dumps, load_config, load_config_text, with_overrides
from flightsw.service import until_stopped

from ground.clocksync import clock_file_json, write_clock_file
from ground.collector import Collector
from ground.config import GroundConfig, load_ground_config
from ground.link import PlatformLink
from ground.runs import RunRecord, RunStateError, load_records, new_run_name

__all__ = ["GroundDaemon", "main"]

log = logging.getLogger("ground.daemon")


class Refused(ValueError):
    """A request the ground daemon itself refuses; ``code`` names why (the CLI's
    ``--json`` error carries it)."""

    def __init__(self, message: str, code: str):
        super().__init__(message)
        self.code = code


class GroundDaemon:
    def __init__(self, cfg: GroundConfig):
        self.cfg = cfg
        self.runs_dir = Path(cfg.ground.runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.links = {p.name: PlatformLink(p) for p in cfg.platform}
        self.runs: dict[str, RunRecord] = {}
        self.collector = Collector(self.links)
        self._clock_warned: dict[str, str | None] = {}    # the warning last logged
        self._clock_file_error: str | None = None
        for link in self.links.values():
            link.on_clock = self._clock_measured

    # -- life -----------------------------------------------------------------------

    async def serve(self) -> None:
        loop = asyncio.get_running_loop()
        for link in self.links.values():
            link.start()
        self._udp, _ = await loop.create_datagram_endpoint(
            lambda: self.collector.live, local_addr=(self.cfg.ground.telemetry_bind,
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
        for rec in load_records(self.runs_dir):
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
            if rec.in_flight:
                rec.save()                    # the live counts, now and then
        self._clock_warnings(time.time())     # a measurement grown stale

    # -- clocks ---------------------------------------------------------------------------

    def _clock_measured(self, link: PlatformLink) -> None:
        """After each measurement (or failed attempt) of a platform's clock: the clock
        file rewritten, a new warning logged."""
        now = time.time()
        m = link.clock.last
        if m is not None and link.clock_error is None:
            log.info("%s: clock offset %+.6f s (rtt %.0f us, %d samples)", link.entry.name,
                     m.offset_s, m.rtt_s * 1e6, m.samples)
        self._clock_warnings(now, force_write=True)

    def _clock_warnings(self, now: float, force_write: bool = False) -> None:
        changed = force_write
        for name, link in self.links.items():
            w = link.clock.warning(now)
            if w != self._clock_warned.get(name):
                self._clock_warned[name] = w
                changed = True
                why = link.clock_error or (link.error if link.link is None else None)
                if w is not None:
                    log.warning("%s: clock offset %s%s", name, w, f" ({why})" if why else "")
        if changed:
            self._write_clock_file(now)

    def _write_clock_file(self, now: float) -> None:
        path = self.cfg.ground.clock_file
        try:
            write_clock_file(path, clock_file_json(
                {n: l.clock for n, l in self.links.items()}, now))
            self._clock_file_error = None
        except OSError as exc:
            why = f"{path}: {exc.strerror or exc}"
            if why != self._clock_file_error:          # once, not every measurement
                log.warning("clock file not written: %s", why)
            self._clock_file_error = why

    def _adopt(self, rec: RunRecord) -> None:
        self.runs[rec.name] = rec
        if rec.pending:
            self.collector.follow(rec)

    # -- runs -------------------------------------------------------------------------

    async def start_run(self, platform: str, controller: str, scenario: str,
                        duration: float | None, config_text: str | None,
                        overrides: dict | None = None) -> dict:
        """``config_text``: a flight configuration to use instead of the platform's;
        ``overrides``: {"section.key": value} on top of it, checked as the file is (a
        campaign's return to the start: the hold guidance)."""
        link = self.links[platform]
        entry = link.entry
        cfg = (load_config_text(config_text, source="--flight-config") if config_text
               else load_config(entry.config))
        if overrides:
            if not isinstance(overrides, dict) or not all(isinstance(k, str) for k in overrides):
                raise Refused(f"overrides: expected a table of dotted keys, got "
                              f"{overrides!r:.80}", "bad_request")
            cfg = with_overrides(cfg, **overrides)
        if link.link is None:
            try:
                await asyncio.wait_for(link.connected.wait(), 5.0)
            except asyncio.TimeoutError:
                raise ConnectionError(f"{platform} is not reachable ({link.error})") from None
        if link.clock.last is None:
            await link.measure_clock()        # (just connected) for the run's record
        host = self.cfg.ground.telemetry_host or link.local_address or "127.0.0.1"
        cfg = with_overrides(cfg, **{"telemetry.host": host,
                                     "telemetry.port": self.cfg.ground.telemetry_port})
        name = new_run_name(self.runs_dir, platform, controller)
        token = secrets.randbelow(2 ** 32 - 1) + 1
        text = dumps(cfg)
        rec = RunRecord.create(self.runs_dir / name, text, platform=platform,
                               controller=controller, scenario=scenario,
                               duration=duration or cfg.run.duration_s, token=token)
        try:
            resp = await link.call({"cmd": "run_start", "run": name, "config": text,
                                    "controller": controller, "duration": rec.meta["duration"],
                                    "scenario": scenario, "token": token})
        except ConnectionError as exc:
            # The command may or may not have reached the platform: its collector
            # finds out (the run on the platform, or no log there: "failed").
            rec.unconfirmed(str(exc))
            self._adopt(rec)
            raise ConnectionError(f"{exc}; run {name} may have started: `ground runs` "
                                  f"says what became of it") from None
        if not resp.get("ok"):
            rec.refused(resp.get("error"))
            self.runs[name] = rec                 # on record, as after a restart
            return resp
        rec.started(resp.get("release"))
        rec.note_clock("start", link.clock_entry())
        self._adopt(rec)
        return {"ok": True, "run": name, "release": resp.get("release")}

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
                await say({"ok": False, "error": f"bad request: {line[:80]!r}",
                           "code": "bad_request"})
                return
            try:
                result = await fn(say=say, **req)
            except ConnectionError as exc:
                result = {"ok": False, "error": str(exc), "code": "unreachable"}
            except ConfigError as exc:
                result = {"ok": False, "error": str(exc), "code": "config"}
            except (ValueError, KeyError, OSError) as exc:
                code = getattr(exc, "code", None)     # Refused's, RunStateError: "state"
                if not isinstance(code, str):
                    code = "state" if isinstance(exc, RunStateError) else "failed"
                result = {"ok": False, "error": str(exc), "code": code}
            result.setdefault("ok", True)
            await say(result)
        except (ConnectionError, BrokenPipeError):
            pass
        finally:
            writer.close()

    def _relay(self) -> dict | None:
        """The relay's status file (``ground relay``, a process of its own), or None."""
        from ground.relay.status import read_status

        return read_status(self.cfg.relay.status_file)

    async def op_platforms(self, say) -> dict:
        from ground.relay.status import platform_entry

        relay = self._relay()
        return {"platforms": [
            {"name": n, "address": f"{l.entry.address}:{l.entry.port}",
             "connected": l.link is not None, "state": l.state,
             "since": _utc(l.since), "error": l.error, "lost": l.lost,
             "platform": (l.hello or {}).get("platform"), "clock": l.clock_entry(),
             "relay": platform_entry(relay, n)}
            for n, l in self.links.items()],
            "telemetry": {"port": self.cfg.ground.telemetry_port,
                          "malformed": self.collector.live.malformed,
                          "unknown_run": self.collector.live.unknown},
            "logs": {"fetched_bytes": self.collector.fetched_bytes}}

    def _link(self, platform: str) -> PlatformLink:
        if platform not in self.links:
            raise Refused(f"platform: expected one of {', '.join(self.links)}, "
                          f"got {platform!r}", "unknown_platform")
        return self.links[platform]

    async def op_status(self, say, platform: str) -> dict:
        link = self._link(platform)
        r = await link.call({"cmd": "status"})
        r["clock"] = link.clock_entry()       # the ground's measurement of its clock
        from ground.relay.status import platform_entry

        r["relay"] = platform_entry(self._relay(), platform)    # its pose stream, if relayed
        return r

    async def op_releases(self, say, platform: str) -> dict:
        r = await self._link(platform).call({"cmd": "releases"})
        for rel in r.get("releases") or ():
            _selftest_report(rel.get("selftest"))
        return r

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
        _selftest_report(r.get("selftest"))
        r["seconds"] = round(time.perf_counter() - t0, 3)
        r["upload_seconds"] = round(t1 - t0, 3)
        r["sha256"] = sha
        return r

    async def op_run(self, say, platform: str, controller: str, scenario: str = "",
                     duration: float | None = None, config_text: str | None = None,
                     wait: bool = False, overrides: dict | None = None) -> dict:
        self._link(platform)
        r = await self.start_run(platform, controller, scenario, duration, config_text,
                                 overrides)
        if not r.get("ok") or not wait:
            return r
        rec = self.runs[r["run"]]
        await say({"progress": "running", "run": rec.name})
        await self.collector.done(rec)
        return {"ok": True, "run": rec.name, "state": rec.meta["state"],
                "exit": rec.meta.get("exit"), "log": rec.meta.get("log"),
                "live": rec.meta.get("live"), "valves_off": rec.meta.get("valves_off"),
                "summary": rec.meta.get("summary")}

    async def op_abort(self, say, platform: str) -> dict:
        return await self._link(platform).call({"cmd": "abort"})

    async def op_runs(self, say) -> dict:
        return {"runs": [rec.meta for rec in sorted(self.runs.values(), key=lambda r: r.name)]}

    async def op_fetch(self, say, run: str, force: bool = False) -> dict:
        """A run's onboard log; not transferred again when the one here is the
        platform's (size and sha256), unless ``force``."""
        rec = self.runs.get(run)
        if rec is None:
            raise Refused(f"run: expected one of the runs on record, got {run!r}",
                          "unknown_run")

        async def progress(have, total):
            await say({"progress": "fetch", "done": have, "total": total})

        got = await self.collector.fetch_log(rec, progress, force=bool(force))
        return {"run": run, "log": {"size": got["size"], "sha256": got["sha256"]},
                "transferred": got["transferred"], "already_collected": got["already"]}

    async def op_watch(self, say, platform: str) -> dict:
        self._link(platform)
        latest = None
        for rec in self.runs.values():
            if rec.meta["platform"] == platform and rec.last_frame is not None:
                if latest is None or (rec.meta.get("started_utc", "")
                                      >= latest.meta.get("started_utc", "")):
                    latest = rec
        if latest is None:
            return {"frame": None}
        # the record's state, not only the last frame's: once the run is over its
        # last frame still says "running"
        meta = latest.meta
        return {"run": latest.name, "frame": latest.last_frame, "live": meta.get("live"),
                "state": meta["state"], "exit": meta.get("exit"),
                "faults": (meta.get("summary") or {}).get("faults")}

    async def op_logs(self, say, platform: str) -> dict:
        return await self._link(platform).call({"cmd": "logs"})


def main(config: str) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = load_ground_config(config)
    asyncio.run(GroundDaemon(cfg).serve())
    return 0


def _utc(t: float | None) -> str | None:
    """Unix time ``t`` as ISO 8601 UTC to the second (``2026-12-17T22:30:01Z``)."""
    if t is None:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def _selftest_report(selftest: dict | None) -> None:
    """A release's selftest as the platform records it: ``detail`` is the selftest's
    output, its JSON report as text (after the qualification's verdict when that
    failed: "the installer's own flight ... failed: closes_in; {...}"). Parsed here,
    once, where the ground reads it, into ``report`` (an object); ``detail`` is left
    the line of text before it, or one made of the checks. A detail that is no JSON
    object (a release's own words, a report cut at 2000 characters) stays as it is."""
    if not isinstance(selftest, dict) or "report" in selftest:
        return
    detail = selftest.get("detail")
    start = detail.find("{") if isinstance(detail, str) else -1
    if start < 0:
        return
    try:
        report = json.loads(detail[start:])
    except (ValueError, RecursionError):
        return
    if isinstance(report, dict):
        selftest["report"] = report
        selftest["detail"] = detail[:start].rstrip("; ") or _checks_line(report)


def _checks_line(report: dict) -> str:
    """One line of a selftest report: which checks passed or failed."""
    checks = report.get("checks") if isinstance(report.get("checks"), dict) else {}
    failed = [k for k, c in checks.items() if not (isinstance(c, dict) and c.get("ok"))]
    if failed:
        return f"failed: {', '.join(failed)}"
    return f"passed: {', '.join(checks)}" if checks else "no checks"


def _listening(path: Path) -> bool:
    """Whether a process accepts connections on the Unix socket at ``path``."""
    with socket.socket(socket.AF_UNIX) as s:
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True
