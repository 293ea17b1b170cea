"""The ground's collector (ground.collector) against a scripted platform link: live
frames routed by token, logs fetched in chunks, resumed, fetched again on a sha256
mismatch, runs with no log marked failed, older platform daemons understood."""

from __future__ import annotations

import asyncio
import hashlib
import json
from types import SimpleNamespace

import pytest

from flightsw.wire import LiveFrame
from ground.collector import CHUNK, Collector, LiveReceiver
from ground.runs import RunRecord, RunState, RunStateError

RUN = "red-20261213T000000Z-pd"
EXIT = {"run": RUN, "exit": 0, "valves_off": True, "summary": {"live_frames": 3}}


class FakePlatform:
    """A platform link's ``call``, scripted: ``polls`` run_info answers of a run still
    running, then its exit; ``log`` (None: no log); ``bad_reads`` log_reads whose data
    is damaged; ``drops`` calls that fail as a lost link; ``legacy``: an older daemon
    (no run_info, no error codes)."""

    def __init__(self, log: bytes | None = b"", polls: int = 0, bad_reads: int = 0,
                 drops: int = 0, legacy: bool = False, exit=EXIT):
        self.entry = SimpleNamespace(name="red")
        self.log, self.polls, self.bad_reads, self.drops = log, polls, bad_reads, drops
        self.legacy, self.exit = legacy, exit
        self.calls: list[dict] = []

    async def measure_clock(self):
        """The clock at a run's end: not measurable here (as with an older daemon)."""
        return None

    async def call(self, req: dict, timeout: float = 30.0) -> dict:
        self.calls.append(req)
        if self.drops:
            self.drops -= 1
            raise ConnectionError("red is not reachable (link lost: EOF)")
        cmd = req["cmd"]
        if cmd == "run_info" and self.legacy:
            return {"ok": False, "error": "unknown command 'run_info'"}
        if cmd in ("run_info", "status"):
            running = self.polls > 0
            self.polls -= running
            if cmd == "status":
                return {"ok": True, "run": {"run": RUN} if running else None,
                        "last_run": None if running else self.exit}
            return {"ok": True, "running": running, "exit": None if running else self.exit}
        if self.log is None:
            return {"ok": False, "error": f"no log for run {req['run']}",
                    **({} if self.legacy else {"code": "no_log"})}
        if cmd == "log_info":
            return {"ok": True, "run": req["run"], "size": len(self.log),
                    "sha256": hashlib.sha256(self.log).hexdigest()}
        if cmd == "log_read":
            data = self.log[req["offset"]:req["offset"] + req["length"]]
            if self.bad_reads:
                self.bad_reads -= 1
                data = bytes(len(data))
            return {"ok": True, "run": req["run"], "offset": req["offset"], "data": data}
        raise AssertionError(req)

    def reads(self) -> list[tuple[int, int]]:
        return [(c["offset"], c["length"]) for c in self.calls if c["cmd"] == "log_read"]


def record(tmp_path, state: RunState = RunState.RUNNING, token: int = 12345) -> RunRecord:
    rec = RunRecord.create(tmp_path / RUN, "", platform="red", controller="pd",
                           scenario="", duration=10.0, token=token)
    if state is RunState.RUNNING:
        rec.started("0.1.0-abc")
    elif state is RunState.REFUSED:
        rec.refused("a run is in progress")
    return rec


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


async def follow_to_the_end(collector: Collector, rec: RunRecord) -> None:
    collector.follow(rec)
    await collector.done(rec)


def on_disk(rec: RunRecord) -> dict:
    return json.loads((rec.folder / "run.json").read_text())


def frame(token: int, q: int) -> bytes:
    f = LiveFrame(2, token=token)
    f.buffer[7:11] = q.to_bytes(4, "big")
    return bytes(f.buffer)


# -- live telemetry ------------------------------------------------------------------------

def test_live_frames_are_routed_by_token_and_strays_counted(tmp_path):
    rec = record(tmp_path)
    live = LiveReceiver({rec.meta["token"]: rec})
    for data in (b"", b"\x85garbage", bytes(149)):
        live.datagram_received(data, ("10.0.0.21", 25002))
    live.datagram_received(frame(999, 1), ("10.0.0.21", 25002))       # no run of ours
    for q in (1, 2, 4):
        live.datagram_received(frame(12345, q), ("10.0.0.21", 25002))
    rec.close_live()
    assert (live.malformed, live.unknown) == (3, 1)
    assert rec.meta["live"] == {"frames": 3, "gaps": 1, "lost": 1, "repeated": 0,
                                "last_q": 4, "first_q": 1}
    assert rec.last_frame["q"] == 4 and rec.last_frame["r"] == 12345
    raw = frame(12345, 1)
    assert (rec.folder / "live.bin").read_bytes()[:2 + len(raw)] == \
        len(raw).to_bytes(2, "big") + raw


def test_a_collected_run_receives_no_more_frames(tmp_path):
    rec = record(tmp_path)
    collector = Collector({"red": FakePlatform(log=b"abc")})
    run(follow_to_the_end(collector, rec))
    collector.live.datagram_received(frame(12345, 9), ("127.0.0.1", 1))
    assert collector.live.unknown == 1 and collector.runs_by_token == {}
    assert rec.meta["live"]["frames"] == 0


# -- logs ---------------------------------------------------------------------------------------

def test_a_run_is_collected_when_it_ends(tmp_path):
    log = bytes(range(256)) * (CHUNK // 256) + b"tail"
    p = FakePlatform(log=log, polls=1)
    rec = record(tmp_path)
    collector = Collector({"red": p})
    run(follow_to_the_end(collector, rec))
    assert [c["cmd"] for c in p.calls] == ["run_info", "run_info", "log_info", "log_info",
                                           "log_read", "log_read"]
    assert p.reads() == [(0, CHUNK), (CHUNK, 4)]
    assert (rec.folder / "flight.fswlog").read_bytes() == log
    assert not (rec.folder / "flight.fswlog.part").exists()
    meta = on_disk(rec)
    assert meta == rec.meta and meta["state"] == "collected"
    assert meta["log"] == {"size": len(log), "sha256": hashlib.sha256(log).hexdigest()}
    assert (meta["exit"], meta["valves_off"], meta["summary"]) == (0, True, EXIT["summary"])
    assert meta["live"]["sent"] == 3 and meta["live"]["missing"] == 3
    assert collector.runs_by_token == {}


@pytest.mark.parametrize("legacy", [False, True])
def test_a_run_with_no_log_ends_failed(tmp_path, legacy):
    """By the platform's code, or an older daemon's text; that daemon has no run_info
    either, and its status says how the run ended."""
    p = FakePlatform(log=None, legacy=legacy, exit=None)
    rec = record(tmp_path, RunState.STARTED)
    collector = Collector({"red": p})
    run(follow_to_the_end(collector, rec))
    meta = on_disk(rec)
    assert meta["state"] == "failed" and meta["error"] == f"no log for run {RUN}"
    assert meta["exit"] is None and meta["summary"] is None
    assert collector.runs_by_token == {}
    assert [c["cmd"] for c in p.calls] == (["run_info", "status", "log_info"] if legacy
                                           else ["run_info", "log_info"])


def test_an_older_daemon_says_through_its_status_when_the_run_ends(tmp_path):
    p = FakePlatform(log=b"abc", legacy=True, polls=1)
    rec = record(tmp_path)
    run(follow_to_the_end(Collector({"red": p}), rec))
    assert [c["cmd"] for c in p.calls][:4] == ["run_info", "status", "run_info", "status"]
    assert rec.meta["state"] == "collected" and rec.meta["exit"] == 0


def test_a_lost_link_is_waited_out(tmp_path):
    p = FakePlatform(log=b"abc", drops=1)
    rec = record(tmp_path)
    run(follow_to_the_end(Collector({"red": p}), rec))
    assert rec.meta["state"] == "collected"
    assert [c["cmd"] for c in p.calls][:2] == ["run_info", "run_info"]


def test_a_run_of_a_platform_no_longer_configured_is_left_alone(tmp_path):
    rec = record(tmp_path)
    before = on_disk(rec)
    collector = Collector({})
    run(follow_to_the_end(collector, rec))
    assert on_disk(rec) == before and rec.meta["state"] == "running"
    assert collector.runs_by_token == {12345: rec}    # its frames still counted


def test_a_fetch_resumes_what_it_has(tmp_path):
    log = b"0123456789" * 10
    p = FakePlatform(log=log)
    rec = record(tmp_path, RunState.STARTED)
    rec.ended(EXIT)
    (rec.folder / "flight.fswlog.part").write_bytes(log[:42])
    seen = []

    async def progress(have, total):
        seen.append((have, total))

    collector = Collector({"red": p})
    got = run(collector.fetch_log(rec, progress))
    assert rec.meta["log"] == {"size": 100, "sha256": hashlib.sha256(log).hexdigest()}
    assert got == {**rec.meta["log"], "transferred": 58, "already": False}
    assert p.reads() == [(42, 58)] and seen == [(100, 100)] and collector.fetched_bytes == 58
    assert (rec.folder / "flight.fswlog").read_bytes() == log


def test_a_log_collected_already_is_not_fetched_again(tmp_path):
    """``ground logs fetch`` of a collected run: its log here, the platform's size and
    sha256 on record and in the file, is not transferred again (it re-downloaded
    16.6 MB); ``force`` fetches it anyway; a file here that differs is fetched."""
    log = bytes(range(256)) * 3
    p = FakePlatform(log=log)
    rec = record(tmp_path, RunState.STARTED)
    rec.ended(EXIT)
    collector = Collector({"red": p})
    first = run(collector.fetch_log(rec))
    assert first["transferred"] == 768 and first["already"] is False
    again = run(collector.fetch_log(rec))
    assert again == {**rec.meta["log"], "transferred": 0, "already": True}
    assert p.reads() == [(0, 768)] and collector.fetched_bytes == 768
    forced = run(collector.fetch_log(rec, force=True))
    assert forced["transferred"] == 768 and forced["already"] is False
    assert p.reads() == [(0, 768), (0, 768)] and collector.fetched_bytes == 2 * 768
    (rec.folder / "flight.fswlog").write_bytes(bytes(768))      # same size, not the log
    damaged = run(collector.fetch_log(rec))
    assert damaged["transferred"] == 768 and len(p.reads()) == 3
    assert (rec.folder / "flight.fswlog").read_bytes() == log
    p.log = log + b"more"                  # the platform's log is not what was collected
    assert run(collector.fetch_log(rec))["transferred"] == 772


def test_a_part_longer_than_the_log_is_fetched_again(tmp_path):
    p = FakePlatform(log=b"abc")
    rec = record(tmp_path, RunState.STARTED)
    rec.ended(EXIT)
    (rec.folder / "flight.fswlog.part").write_bytes(b"abcdef")
    run(Collector({"red": p}).fetch_log(rec))
    assert p.reads() == [(0, 3)] and (rec.folder / "flight.fswlog").read_bytes() == b"abc"


def test_a_sha256_mismatch_is_fetched_again(tmp_path):
    p = FakePlatform(log=b"abc", bad_reads=1)
    rec = record(tmp_path, RunState.STARTED)
    rec.ended(EXIT)
    run(Collector({"red": p}).fetch_log(rec))
    assert p.reads() == [(0, 3), (0, 3)] and rec.meta["state"] == "collected"


def test_five_mismatches_give_up_and_change_nothing(tmp_path):
    p = FakePlatform(log=b"abc", bad_reads=5)
    rec = record(tmp_path, RunState.STARTED)
    rec.ended(EXIT)
    before = on_disk(rec)
    with pytest.raises(ValueError, match=f"{RUN}: the log's sha256 did not match after 5 "):
        run(Collector({"red": p}).fetch_log(rec))
    assert len(p.reads()) == 5 and on_disk(rec) == before
    assert not (rec.folder / "flight.fswlog").exists()
    assert not (rec.folder / "flight.fswlog.part").exists()


def test_a_run_refused_has_no_log_to_fetch(tmp_path):
    """``ground logs fetch`` of it: the platform's reason, as before the record knew;
    and a platform that somehow has one is not believed, nothing written."""
    rec = record(tmp_path, RunState.REFUSED)
    with pytest.raises(ValueError, match=f"^no log for run {RUN}$"):
        run(Collector({"red": FakePlatform(log=None)}).fetch_log(rec))
    p = FakePlatform(log=b"abc")
    with pytest.raises(RunStateError, match="is refused: it cannot become collected"):
        run(Collector({"red": p}).fetch_log(rec))
    assert p.reads() == [] and rec.meta["state"] == "refused"
    assert not (rec.folder / "flight.fswlog.part").exists()


def test_fetched_by_hand_before_the_collector_saw_the_end(tmp_path):
    """The collector then records the exit and fetches the log again."""
    p = FakePlatform(log=b"abc")
    rec = record(tmp_path)
    collector = Collector({"red": p})
    run(collector.fetch_log(rec))
    assert rec.meta["state"] == "collected" and "exit" not in rec.meta
    run(follow_to_the_end(collector, rec))
    assert rec.meta["state"] == "collected" and rec.meta["exit"] == 0
    assert p.reads() == [(0, 3), (0, 3)]
