"""The runs the ground daemon started: one record a run, one folder a record, in the
runs directory (``ground.runs_dir``; docs/interfaces.md)::

    <run>/run.json        the record: platform, controller, scenario, duration, token,
                          release, state, live counts, the log's size and sha256 once
                          collected, the platform's clock offset at the start and
                          end (``clock``); rewritten atomically
    <run>/config.toml     the flight configuration the run was started with
    <run>/live.bin        every live frame received: u16 big-endian length, frame
    <run>/flight.fswlog   the onboard log, once collected (ground.collector)

A record changes state only through its methods, and only along these (any other
change is refused with :class:`RunStateError`, the record left as it was)::

    from        to
    started     running (started()), refused (refused()), ended (ended()), collected
    running     ended (ended()), collected (collected())
    ended       collected (collected()), failed (failed(): no onboard log)
    collected   collected, ended
    refused     -  (final)
    failed      -  (final)

- ``started`` is the state a record is created in: run_start asked of the platform.
  ``started()`` is the platform's yes. A run_start that got no answer leaves the
  record ``started`` (:meth:`RunRecord.unconfirmed`): the collector finds out what
  became of it, ``ended()`` straight from ``started``.
- ``collected()`` from ``started`` or ``running``: ``ground logs fetch`` of a run
  that ended before the collector saw it end; the collector then records the exit
  (``ended()`` from ``collected``) and fetches the log again, which an older platform
  daemon may have served mid-run. From ``collected``: fetched again by hand.
- ``pending`` (started, running, ended): not final, followed by the collector, again
  after a restart.

The value of a state in run.json is the enum's value (``"started"``, ...).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import struct
import time
from collections.abc import Iterator
from enum import StrEnum
from pathlib import Path

__all__ = ["RunState", "RunStateError", "RunRecord", "new_run_name", "load_records"]


class RunState(StrEnum):
    STARTED = "started"         # run_start asked of the platform, its yes not yet heard
    RUNNING = "running"         # the platform said yes
    ENDED = "ended"             # over on the platform; its log not yet in
    COLLECTED = "collected"     # the onboard log here, its sha256 the platform's
    REFUSED = "refused"         # final: the platform said no (``error``)
    FAILED = "failed"           # final: it ended with no onboard log (``error``)


_S = RunState
TRANSITIONS: dict[RunState, frozenset[RunState]] = {
    _S.STARTED: frozenset({_S.RUNNING, _S.REFUSED, _S.ENDED, _S.COLLECTED}),
    _S.RUNNING: frozenset({_S.ENDED, _S.COLLECTED}),
    _S.ENDED: frozenset({_S.COLLECTED, _S.FAILED}),
    _S.COLLECTED: frozenset({_S.COLLECTED, _S.ENDED}),
    _S.REFUSED: frozenset(),
    _S.FAILED: frozenset(),
}
PENDING = frozenset({_S.STARTED, _S.RUNNING, _S.ENDED})   # followed by the collector
IN_FLIGHT = frozenset({_S.STARTED, _S.RUNNING})           # live frames still coming


class RunStateError(ValueError):
    """A state change the record does not make (from where it is)."""


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat()


def new_run_name(runs_dir: Path, platform: str, controller: str,
                 when: time.struct_time | None = None) -> str:
    """``<platform>-<UTC yyyymmddThhmmssZ>-<controller>``, ``-2``, ``-3``, ... after
    it when that folder exists already."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", when or time.gmtime())
    base = f"{platform}-{stamp}-{controller}"
    name, k = base, 1
    while (runs_dir / name).exists():
        k += 1
        name = f"{base}-{k}"
    return name


def load_records(runs_dir: Path) -> Iterator["RunRecord"]:
    """Every record of the runs directory, by name."""
    for folder in sorted(runs_dir.iterdir()):
        if (folder / "run.json").is_file():
            yield RunRecord.load(folder)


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

    # -- persistence ----------------------------------------------------------------

    @classmethod
    def create(cls, folder: Path, config_text: str, *, platform: str, controller: str,
               scenario: str, duration: float, token: int) -> "RunRecord":
        """A new run's folder, its flight configuration and its record (``started``)."""
        folder.mkdir()
        (folder / "config.toml").write_text(config_text)
        rec = cls(folder, {"run": folder.name, "platform": platform, "controller": controller,
                           "scenario": scenario, "duration": duration, "token": token,
                           "state": RunState.STARTED.value, "requested_utc": utc_now()})
        rec.save()
        return rec

    @classmethod
    def load(cls, folder: Path) -> "RunRecord":
        return cls(folder, json.loads((folder / "run.json").read_text()))

    def save(self) -> None:
        tmp = self.folder / "run.json.tmp"
        tmp.write_text(json.dumps(self.meta, indent=2))
        os.replace(tmp, self.folder / "run.json")

    # -- state ------------------------------------------------------------------------

    @property
    def state(self) -> RunState:
        return RunState(self.meta["state"])

    @property
    def pending(self) -> bool:
        """Not final: the collector follows it (a state unknown here is not followed)."""
        return self.meta["state"] in PENDING

    @property
    def in_flight(self) -> bool:
        return self.meta["state"] in IN_FLIGHT

    def check(self, to: RunState) -> None:
        """Raise :class:`RunStateError` unless the record may go to ``to``."""
        now = self.meta["state"]
        if to not in TRANSITIONS.get(now, ()):
            raise RunStateError(f"run {self.name} is {now}: it cannot become {to}")

    def _become(self, to: RunState) -> None:
        self.check(to)
        self.meta["state"] = to.value

    def unconfirmed(self, error: str) -> None:
        """run_start got no answer (the link lost): still ``started``, the reason on
        record; the collector finds out whether the platform got it."""
        if self.meta["state"] != RunState.STARTED:
            raise RunStateError(f"run {self.name} is {self.meta['state']}: only a "
                                f"started run is left unconfirmed")
        self.meta["error"] = error
        self.save()

    def refused(self, error: str | None) -> None:
        """The platform said no to run_start."""
        self._become(RunState.REFUSED)
        self.meta["error"] = error
        self.save()

    def started(self, release: str | None) -> None:
        """The platform said yes to run_start: ``running``, under ``release``."""
        self._become(RunState.RUNNING)
        self.meta["release"] = release
        self.meta["started_utc"] = utc_now()
        self.save()

    def ended(self, exit_record: dict | None) -> None:
        """Over on the platform; ``exit_record`` is its run_info's ``exit`` (None when
        it has none). The live frames are accounted against what it says it sent."""
        self._become(RunState.ENDED)
        ended = exit_record or {}
        self.meta["exit"] = ended.get("exit")
        self.meta["summary"] = ended.get("summary")
        self.meta["valves_off"] = ended.get("valves_off")
        self.account_live()
        self.save()

    def failed(self, error: str) -> None:
        """It ended with no onboard log: nothing to collect."""
        self._become(RunState.FAILED)
        self.meta["error"] = error
        self.close_live()
        self.save()

    def collected(self, size: int, sha256: str) -> dict:
        """Its onboard log is in (flight.fswlog), its sha256 the platform's."""
        self._become(RunState.COLLECTED)
        self.meta["log"] = {"size": size, "sha256": sha256}
        self.close_live()
        self.save()
        return self.meta["log"]

    def note_clock(self, when: str, entry: dict) -> None:
        """The platform's clock offset as the ground measured it (``when``: "start",
        the latest at run_start's yes; "end", one measured when the run was seen over),
        under ``clock`` in the record: ground.link's PlatformLink.clock_entry."""
        if when not in ("start", "end"):
            raise ValueError(f"when: expected 'start' or 'end', got {when!r}")
        self.meta.setdefault("clock", {"start": None, "end": None})[when] = entry
        self.save()

    # -- live telemetry ---------------------------------------------------------------

    def live(self, frame: dict, raw: bytes) -> None:
        """A live frame of this run (decoded, and as received): appended to live.bin,
        its sequence number counted (gaps, frames lost in them, repeats)."""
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
