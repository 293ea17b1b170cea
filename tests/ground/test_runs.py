"""The ground's run record (ground.runs): each state change it makes, each it refuses,
and run.json byte for byte after each."""

from __future__ import annotations

import json
import struct
import time

import pytest

import ground.runs as runs
from ground.runs import RunRecord, RunState, RunStateError, load_records, new_run_name

REQUESTED = "2026-12-13T00:00:00+00:00"
STARTED = "2026-12-13T00:00:01+00:00"
EXIT = {"run": "red-20261213T000000Z-pd", "exit": 0, "valves_off": True,
        "summary": {"live_frames": 10, "faults": []}}


@pytest.fixture(autouse=True)
def clock(monkeypatch):
    """utc_now answers REQUESTED, then STARTED, then fails the test."""
    stamps = iter([REQUESTED, STARTED])
    monkeypatch.setattr(runs, "utc_now", lambda: next(stamps))


def new(tmp_path, name="red-20261213T000000Z-pd") -> RunRecord:
    return RunRecord.create(tmp_path / name, "[run]\nduration_s = 10.0\n", platform="red",
                            controller="pd", scenario="nominal", duration=10.0, token=12345)


def on_disk(rec: RunRecord) -> str:
    return (rec.folder / "run.json").read_text()


# how each state is reached, through the record's methods only
PATHS = {
    RunState.STARTED: [],
    RunState.RUNNING: [("started", ("0.1.0-abc",))],
    RunState.ENDED: [("started", ("0.1.0-abc",)), ("ended", (EXIT,))],
    RunState.COLLECTED: [("started", ("0.1.0-abc",)), ("ended", (EXIT,)),
                         ("collected", (3, "ab" * 32))],
    RunState.REFUSED: [("refused", ("a run is in progress",))],
    RunState.FAILED: [("ended", (None,)), ("failed", ("no log for run x",))],
}


def in_state(tmp_path, state: RunState) -> RunRecord:
    rec = new(tmp_path)
    for method, args in PATHS[state]:
        getattr(rec, method)(*args)
    assert rec.state is state and json.loads(on_disk(rec))["state"] == state.value
    return rec


# each method, the state it goes to, and what it adds to (or changes in) the record
METHODS = {
    "started": (RunState.RUNNING, ("0.1.0-abc",),
                {"release": "0.1.0-abc", "started_utc": STARTED}),
    "refused": (RunState.REFUSED, ("a run is in progress",), {"error": "a run is in progress"}),
    "ended": (RunState.ENDED, (EXIT,), {"exit": 0, "summary": EXIT["summary"],
                                        "valves_off": True}),
    "failed": (RunState.FAILED, ("no log for run x",), {"error": "no log for run x"}),
    "collected": (RunState.COLLECTED, (7, "cd" * 32), {"log": {"size": 7, "sha256": "cd" * 32}}),
}
ALLOWED = {
    (RunState.STARTED, "started"), (RunState.STARTED, "refused"),
    (RunState.STARTED, "ended"), (RunState.STARTED, "collected"),
    (RunState.RUNNING, "ended"), (RunState.RUNNING, "collected"),
    (RunState.ENDED, "collected"), (RunState.ENDED, "failed"),
    (RunState.COLLECTED, "collected"), (RunState.COLLECTED, "ended"),
}
EVERY = [(s, m) for s in RunState for m in METHODS]


def test_a_new_record_is_started_and_on_disk(tmp_path):
    rec = new(tmp_path)
    assert rec.state is RunState.STARTED and rec.pending and rec.in_flight
    assert (rec.folder / "config.toml").read_text() == "[run]\nduration_s = 10.0\n"
    assert on_disk(rec) == """{
  "run": "red-20261213T000000Z-pd",
  "platform": "red",
  "controller": "pd",
  "scenario": "nominal",
  "duration": 10.0,
  "token": 12345,
  "state": "started",
  "requested_utc": "2026-12-13T00:00:00+00:00",
  "live": {
    "frames": 0,
    "gaps": 0,
    "lost": 0,
    "repeated": 0,
    "last_q": 0,
    "first_q": null
  }
}"""
    assert not (rec.folder / "run.json.tmp").exists()
    with pytest.raises(FileExistsError):
        new(tmp_path)                                 # a folder is never reused


def test_run_json_of_a_run_flown_and_collected(tmp_path):
    rec = new(tmp_path)
    rec.started("0.1.0-abc")
    for q in (1, 2, 3, 5, 5, 6):
        rec.live({"q": q}, b"\x85")
    rec.ended(EXIT)
    rec.collected(3, "ab" * 32)
    assert on_disk(rec) == """{
  "run": "red-20261213T000000Z-pd",
  "platform": "red",
  "controller": "pd",
  "scenario": "nominal",
  "duration": 10.0,
  "token": 12345,
  "state": "collected",
  "requested_utc": "2026-12-13T00:00:00+00:00",
  "live": {
    "frames": 6,
    "gaps": 1,
    "lost": 1,
    "repeated": 1,
    "last_q": 6,
    "first_q": 1,
    "sent": 10,
    "missing": 5
  },
  "release": "0.1.0-abc",
  "started_utc": "2026-12-13T00:00:01+00:00",
  "exit": 0,
  "summary": {
    "live_frames": 10,
    "faults": []
  },
  "valves_off": true,
  "log": {
    "size": 3,
    "sha256": "abababababababababababababababababababababababababababababababab"
  }
}"""
    assert RunRecord.load(rec.folder).meta == rec.meta


@pytest.mark.parametrize("state, method", sorted(ALLOWED))
def test_each_allowed_change(tmp_path, state, method):
    rec = in_state(tmp_path, state)
    before = json.loads(on_disk(rec))
    to, args, changes = METHODS[method]
    if method == "ended":                             # no frame received of the 10 sent
        changes = {**changes, "live": {**before["live"], "sent": 10, "missing": 10}}
    getattr(rec, method)(*args)
    want = {**before, "state": to.value, **changes}
    assert rec.state is to
    assert on_disk(rec) == json.dumps(want, indent=2)     # key order too
    assert rec.meta == want


@pytest.mark.parametrize("state, method", [c for c in EVERY if c not in ALLOWED])
def test_each_refused_change_leaves_the_record_as_it_was(tmp_path, state, method):
    rec = in_state(tmp_path, state)
    disk, meta = on_disk(rec), json.loads(json.dumps(rec.meta))
    to, args, _ = METHODS[method]
    with pytest.raises(RunStateError, match=f"run {rec.name} is {state.value}: "
                                            f"it cannot become {to.value}"):
        getattr(rec, method)(*args)
    assert on_disk(rec) == disk and rec.meta == meta and rec.state is state


def test_the_table_is_what_the_methods_do():
    assert {(s, m) for s, m in EVERY
            if METHODS[m][0] in runs.TRANSITIONS[s]} == ALLOWED


def test_a_start_unconfirmed_stays_started_with_its_reason(tmp_path):
    rec = new(tmp_path)
    before = json.loads(on_disk(rec))
    rec.unconfirmed("red is not reachable (link lost: EOF)")
    assert on_disk(rec) == json.dumps({**before, "error": "red is not reachable (link lost: "
                                                          "EOF)"}, indent=2)
    assert rec.state is RunState.STARTED and rec.pending
    rec.ended(None)                                   # the collector found out: no exit
    assert rec.meta["exit"] is None and rec.meta["summary"] is None
    assert rec.meta["error"] == "red is not reachable (link lost: EOF)"
    assert "sent" not in rec.meta["live"]             # nothing said what was sent


@pytest.mark.parametrize("state", [s for s in RunState if s is not RunState.STARTED])
def test_only_a_started_run_is_left_unconfirmed(tmp_path, state):
    rec = in_state(tmp_path, state)
    disk = on_disk(rec)
    with pytest.raises(RunStateError, match=f"is {state.value}: only a started run"):
        rec.unconfirmed("lost")
    assert on_disk(rec) == disk


@pytest.mark.parametrize("state, pending, in_flight", [
    (RunState.STARTED, True, True), (RunState.RUNNING, True, True),
    (RunState.ENDED, True, False), (RunState.COLLECTED, False, False),
    (RunState.REFUSED, False, False), (RunState.FAILED, False, False)])
def test_which_states_the_collector_follows(tmp_path, state, pending, in_flight):
    rec = in_state(tmp_path, state)
    assert (rec.pending, rec.in_flight) == (pending, in_flight)
    assert (RunRecord.load(rec.folder).pending, RunRecord.load(rec.folder).in_flight) == \
        (pending, in_flight)


def test_a_state_this_version_does_not_know(tmp_path):
    """Loaded as it is, not followed, and changed by nothing."""
    rec = new(tmp_path)
    rec.meta["state"] = "archived"
    rec.save()
    rec = RunRecord.load(rec.folder)
    assert not rec.pending and not rec.in_flight
    with pytest.raises(ValueError):
        rec.state
    for method, (_, args, _) in METHODS.items():
        with pytest.raises(RunStateError, match="is archived: it cannot become"):
            getattr(rec, method)(*args)


def test_the_states_on_disk_are_the_strings_of_docs_interfaces():
    assert [s.value for s in RunState] == ["started", "running", "ended", "collected",
                                           "refused", "failed"]
    assert json.dumps(RunState.ENDED) == '"ended"' and f"{RunState.FAILED}" == "failed"


def test_live_frames_appended_and_counted(tmp_path):
    rec = new(tmp_path)
    raws = [bytes([0x85, q]) * (q + 1) for q in range(8)]
    for q in (3, 4, 4, 7, 2, 8):                      # joined late, a repeat, a gap, late one
        rec.live({"q": q}, raws[q % 8])
    rec.close_live()
    assert rec.meta["live"] == {"frames": 6, "gaps": 1, "lost": 2, "repeated": 2,
                                "last_q": 8, "first_q": 3}
    assert rec.last_frame == {"q": 8}
    data = (rec.folder / "live.bin").read_bytes()
    want = b"".join(struct.pack(">H", len(raws[q % 8])) + raws[q % 8]
                    for q in (3, 4, 4, 7, 2, 8))
    assert data == want
    rec.live({"q": 9}, b"\x85")                       # reopened, appended
    rec.close_live()
    assert (rec.folder / "live.bin").read_bytes() == want + b"\x00\x01\x85"


@pytest.mark.parametrize("summary, sent, missing", [
    ({"live_frames": 10}, 10, 6),       # 6 received, 2 of them repeats: 4 of 10 arrived
    ({"live_frames": 3}, 3, 0),         # never below zero
    ({"live_frames": "10"}, None, None),
    ({}, None, None), (None, None, None)])
def test_live_frames_accounted_against_what_was_sent(tmp_path, summary, sent, missing):
    rec = new(tmp_path)
    for q in (1, 2, 2, 4, 4, 5):
        rec.live({"q": q}, b"\x85")
    rec.ended({"exit": 0, "summary": summary, "valves_off": True})
    rec.close_live()
    assert rec.meta["live"].get("sent") == sent and rec.meta["live"].get("missing") == missing


def test_run_names(tmp_path):
    when = time.struct_time((2026, 12, 13, 1, 2, 3, 6, 347, 0))
    assert new_run_name(tmp_path, "red", "sac", when) == "red-20261213T010203Z-sac"
    (tmp_path / "red-20261213T010203Z-sac").mkdir()
    assert new_run_name(tmp_path, "red", "sac", when) == "red-20261213T010203Z-sac-2"
    (tmp_path / "red-20261213T010203Z-sac-2").mkdir()
    assert new_run_name(tmp_path, "red", "sac", when) == "red-20261213T010203Z-sac-3"
    assert new_run_name(tmp_path, "red", "pd", when) == "red-20261213T010203Z-pd"
    assert new_run_name(tmp_path, "red", "pd").startswith(
        "red-" + time.strftime("%Y%m%d", time.gmtime()))


def test_load_records(tmp_path):
    b = new(tmp_path, "red-20261213T000000Z-pd-2")
    a = RunRecord(tmp_path / "red-20261213T000000Z-pd", dict(b.meta, run="red-20261213T000000Z-pd"))
    a.folder.mkdir()
    a.save()
    (tmp_path / "stray").mkdir()                      # no run.json: not a record
    got = list(load_records(tmp_path))
    assert [r.name for r in got] == ["red-20261213T000000Z-pd", "red-20261213T000000Z-pd-2"]
    assert got[1].meta == b.meta and got[1].last_frame is None
