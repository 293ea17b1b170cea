"""What the ground collects of its runs:

- their live telemetry, every platform's on one UDP port (:class:`LiveReceiver`),
  told apart by the token each run was given; stray and malformed datagrams counted,
  never routed;
- their onboard logs (:class:`Collector`): once a run ends on its platform its log is
  fetched in chunks, resumed and fetched again until its sha256 is the platform's;
  link losses and restarts only delay it (the state is the run's record, on disk);
  a log collected already, the same size and sha256 as the platform's, is not
  fetched again (``ground logs fetch``; ``--force`` does). :attr:`Collector.fetched_bytes`
  counts every byte of log received.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import os
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path

from flightsw.wire import decode_live

from ground.link import PlatformLink, refused_for
from ground.runs import RunRecord, RunState

__all__ = ["Collector", "LiveReceiver", "CHUNK"]

log = logging.getLogger("ground.daemon")      # the daemon's log, as before the split
CHUNK = 256 * 1024                            # bytes of a log_read


class LiveReceiver(asyncio.DatagramProtocol):
    """Live frames of every platform on one port; routed to runs by token."""

    def __init__(self, runs_by_token: Mapping[int, RunRecord]):
        self.runs_by_token = runs_by_token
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
        run = self.runs_by_token.get(frame["r"])
        if run is None:
            self.unknown += 1     # a run not started here, or already collected
            return
        run.live(frame, data)


class Collector:
    """The live frames and onboard logs of the runs it follows, over ``links`` (by
    platform name)."""

    def __init__(self, links: Mapping[str, PlatformLink]):
        self.links = links
        self.runs_by_token: dict[int, RunRecord] = {}
        self.live = LiveReceiver(self.runs_by_token)
        self._tasks: dict[str, asyncio.Task] = {}
        self.fetched_bytes = 0        # of onboard logs received, since the daemon started

    def follow(self, rec: RunRecord) -> None:
        """Route ``rec``'s live frames to it, and collect its log once it ends."""
        self.runs_by_token[rec.meta["token"]] = rec
        self._tasks[rec.name] = asyncio.create_task(self._collect_when_done(rec))

    async def done(self, rec: RunRecord) -> None:
        """Until ``rec`` (followed) is collected, or failed."""
        await self._tasks[rec.name]

    def _finished(self, rec: RunRecord) -> None:
        self.runs_by_token.pop(rec.meta["token"], None)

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
                    ri = await _run_info_from_status(link, rec.name)     # older daemon
                if ri.get("ok") and ri.get("running"):
                    await asyncio.sleep(0.5)
                    continue
                if rec.meta["state"] != RunState.ENDED:
                    rec.ended(ri.get("exit"))
                    # the clock at the run's end: measured now (never raises)
                    if await link.measure_clock() is not None:
                        rec.note_clock("end", link.clock_entry())
                info = await link.call({"cmd": "log_info", "run": rec.name})
                if refused_for(info, "no_log", "no log for"):
                    # the run never flew (or never reached the platform): nothing to fetch
                    rec.failed(info["error"])
                    self._finished(rec)
                    log.warning("%s: run %s has no onboard log", link.entry.name, rec.name)
                    return
                await self.fetch_log(rec)
                return
            except (ConnectionError, OSError, ValueError) as exc:
                log.info("%s: collecting %s: %s (again in %.1f s)", link.entry.name,
                         rec.name, exc, delay)
                await asyncio.sleep(delay)
                delay = min(10.0, delay * 2)

    async def fetch_log(self, rec: RunRecord,
                        progress: Callable[[int, int], Awaitable[None]] | None = None,
                        force: bool = False) -> dict:
        """Fetch ``rec``'s onboard log into flight.fswlog (resuming flight.fswlog.part):
        ``{size, sha256, transferred, already}`` (bytes received now; ``already``: it
        was here, collected, its size and sha256 the platform's, and nothing was
        fetched; ``force`` fetches it anyway). Raises ValueError when the platform has
        none, or its sha256 does not match after 5 attempts."""
        link = self.links[rec.meta["platform"]]
        info = await link.call({"cmd": "log_info", "run": rec.name})
        if not info.get("ok"):
            raise ValueError(info.get("error"))
        rec.check(RunState.COLLECTED)
        size, sha = info["size"], info["sha256"]
        final = rec.folder / "flight.fswlog"
        part = rec.folder / "flight.fswlog.part"
        if not force and await self._have_already(rec, final, size, sha):
            return {"size": size, "sha256": sha, "transferred": 0, "already": True}
        transferred = 0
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
                    transferred += len(r["data"])
                    self.fetched_bytes += len(r["data"])
                    if progress is not None:
                        await progress(have, size)
            got = await asyncio.to_thread(_sha256, part)    # the live frames keep coming
            if got == sha:
                os.replace(part, final)
                got_log = rec.collected(size, sha)
                self._finished(rec)
                log.info("collected %s (%d bytes)", rec.name, size)
                return {**got_log, "transferred": transferred, "already": False}
            log.warning("%s: sha256 mismatch, fetching again", rec.name)
            part.unlink()
        raise ValueError(f"{rec.name}: the log's sha256 did not match after 5 attempts")


    @staticmethod
    async def _have_already(rec: RunRecord, final: Path, size: int, sha: str) -> bool:
        """Whether ``rec`` is collected and flight.fswlog is the platform's log: the
        record's size and sha256 are the platform's, and so are the file's."""
        if rec.state != RunState.COLLECTED or rec.meta.get("log") != {"size": size,
                                                                      "sha256": sha}:
            return False
        try:
            if final.stat().st_size != size:
                return False
        except OSError:
            return False
        return await asyncio.to_thread(_sha256, final) == sha


async def _run_info_from_status(link: PlatformLink, run: str) -> dict:
    """run_info as an older platform daemon (without it) tells it: from its status."""
    status = await link.call({"cmd": "status"})
    if (status.get("run") or {}).get("run") == run:
        return {"ok": True, "running": True}
    last = status.get("last_run") or {}
    return {"ok": True, "running": False, "exit": last if last.get("run") == run else None}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()
