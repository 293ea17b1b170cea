"""The ground station and the platform daemon, end to end on loopback: real daemons,
`hil serve` in lockstep standing in for the hardware, and the `ground` CLI."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flightsw.config import default_config
from ground.cli import _source_files, copy_source
from ground.link import refused_for
from ground.runs import RunRecord
from flightsw.io.telemetry import read_log
from hil.lockstep.runner import run_scenario
from hil.model.scenario import builtin_scenarios

from hil.bench.station import Station, checkout_wheel, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheels(tmp_path_factory):
    """A wheel of the checkout, and one of a copy whose selftest fails."""
    out = tmp_path_factory.mktemp("wheels")
    good = checkout_wheel(out / "good")
    src = Path(__file__).resolve().parents[2]
    broken = out / "broken-src"
    assert copy_source(src, broken)           # what git knows: no sockets, no build/
    st = broken / "flightsw" / "service" / "selftest.py"
    st.write_text(st.read_text().replace('    check("imports", imports)',
                                         '    check("imports", imports)\n'
                                         '    check("broken", lambda: 1 / 0)'))
    # a copy has no history of its own: its version given (the good one's is git's)
    bad = checkout_wheel(out / "bad", broken, version="0.1.0.post1")
    return good, bad


def _version(wheel: Path) -> str:
    return wheel.name.split("-")[1]


@pytest.fixture
def station(tmp_path):
    s = Station(tmp_path).start()
    yield s
    s.stop()


def test_deploy_run_collect_report(station, wheels):
    """GROUND-1: the run's log collected by the ground daemon by itself, its sha256 the
    platform's file's and the one the run record holds."""
    good, _ = wheels
    code, out, err = station.ground("deploy", "red", str(good))
    assert "selftest passed" in out and "upload" in err
    status = json.loads(station.ground("--json", "status", "red")[1])
    assert status["release"].startswith(f"{_version(good)}-") and status["state"] == "idle"
    assert "+g" in _version(good)           # the checkout's commit, from its git history
    serve = station.platforms["red"].serve("off-nominal", 60.0)
    code, out, _ = station.ground("--json", "run", "red", "--controller", "sac",
                                  "--scenario", "off-nominal", "--duration", "60", "--wait")
    r = json.loads(out)
    assert r["state"] == "collected" and r["exit"] == 0
    run = r["run"]
    shim = json.loads(serve.communicate(timeout=60)[0])
    assert shim["ended"] == "duration" and shim["bad_frames"] == 0
    # the log collected by itself, byte for byte the platform's
    ours = station.runs / run / "flight.fswlog"
    theirs = station.platforms["red"].root / "runs" / run / f"{run}.fswlog"
    assert hashlib.sha256(ours.read_bytes()).hexdigest() == \
        hashlib.sha256(theirs.read_bytes()).hexdigest() == r["log"]["sha256"]
    # the report against the in-process runner
    rep = json.loads(station.ground("--json", "report", run)[1])
    clean = run_scenario(default_config(), builtin_scenarios()["off-nominal"], "sac",
                         duration_s=60.0)
    assert abs(rep["steady_max_mm"] - clean.metrics.steady.max_mm) <= 0.5
    assert rep["faults"] == [] and rep["release"] == status["release"]
    # the estimator's counts from the log: every pose taken by the (default) Kalman
    # filter, none refused (the shim sends clean poses)
    assert rep["poses_accepted"] > 29000 and rep["poses_gated"] == rep["poses_invalid"] == 0
    assert "refused by the gate" in station.ground("report", run)[1]
    # what the run record holds
    meta = json.loads((station.runs / run / "run.json").read_text())
    assert meta["scenario"] == "off-nominal" and meta["live"]["frames"] > 2500
    assert meta["live"]["lost"] == 0
    assert (station.runs / run / "config.toml").read_text().count("[pose]") == 1
    runs = json.loads(station.ground("--json", "runs")[1])
    assert [m["run"] for m in runs] == [run]
    # the log says which build flew and from which release
    head = read_log(ours).header
    assert head["flightsw_version"] == _version(good) and head["release"] == status["release"]


def test_a_failed_selftest_is_rolled_back(station, wheels):
    """REL-1 through the ground: a release whose selftest fails leaves current where it
    was, and the earlier release still flies."""
    good, bad = wheels
    station.ground("deploy", "red", str(good))
    code, out, err = station.ground("deploy", "red", str(bad), check=False)
    assert code == 1 and "selftest failed; current unchanged" in err
    rel = json.loads(station.ground("--json", "releases", "red")[1])
    assert [r["version"] for r in rel["releases"]] == [_version(good), "0.1.0.post1"]
    # and the plain listing shows each release's version
    lines = station.ground("releases", "red")[1].splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"* {rel['releases'][0]['id']} ")
    assert f"  version {_version(good)}  selftest passed" in lines[0]
    assert lines[1].endswith("  version 0.1.0.post1  selftest FAILED")
    assert [r["selftest"]["ok"] for r in rel["releases"]] == [True, False]
    assert rel["current"] == rel["releases"][0]["id"]
    # the earlier release still runs
    station.platforms["red"].serve("nominal", 5.0)
    r = json.loads(station.ground("--json", "run", "red", "--controller", "pd",
                                  "--duration", "5", "--wait")[1])
    assert r["exit"] == 0 and r["state"] == "collected"
    meta = json.loads((station.runs / r["run"] / "run.json").read_text())
    assert meta["release"] == rel["releases"][0]["id"]


def test_the_ground_daemon_killed_mid_run(station, wheels):
    """GROUND-2: SIGKILLed mid-run and started again, the ground daemon collects the run
    complete and counts the live frames it missed."""
    station.ground("deploy", "red", str(wheels[0]))
    serve = station.platforms["red"].serve("perturbation", 40.0)
    r = station.call("run", platform="red", controller="pd", scenario="perturbation",
                     duration=40.0)
    assert r["ok"]
    run = r["run"]
    time.sleep(0.5)
    station.ground_proc.kill()                        # SIGKILL, mid-run
    station.ground_proc.wait(30)
    time.sleep(2.0)
    station.start_ground()
    meta = wait_for(lambda: _collected(station, run), timeout=120, what="the log collected")
    assert json.loads(serve.communicate(timeout=60)[0])["ended"] == "duration"
    log = read_log(station.runs / run / "flight.fswlog")
    assert log.complete and log.records.shape[0] == 20001
    assert meta["exit"] == 0 and meta["valves_off"] is True
    # the live frames sent while no ground daemon listened are counted, not hidden
    live = meta["live"]
    assert live["sent"] == meta["summary"]["live_frames"] == 2001
    assert live["missing"] == live["sent"] - (live["frames"] - live["repeated"]) > 0


def test_a_run_that_never_reached_the_platform_ends_failed(station):
    """The link dropped during run_start, before the platform got it: on its next
    start the ground daemon asks the platform, which has no log (code no_log)."""
    station.ground_proc.kill()
    station.ground_proc.wait(30)
    name = "red-20261213T000000Z-pd"
    (station.runs / name).mkdir(parents=True)
    RunRecord(station.runs / name, {
        "run": name, "platform": "red", "controller": "pd", "scenario": "nominal",
        "duration": 10.0, "token": 12345, "state": "started",
        "requested_utc": "2026-12-13T00:00:00+00:00", "error": "connection lost"}).save()
    station.start_ground()
    meta = wait_for(lambda: _in_state(station, name, "failed"), timeout=60,
                    what="the run marked failed")
    assert meta["error"] == f"no log for run {name}"
    assert not (station.runs / name / "flight.fswlog").exists()
    runs = {m["run"]: m for m in json.loads(station.ground("--json", "runs")[1])}
    assert runs[name]["state"] == "failed"


@pytest.mark.parametrize("answer, code, legacy, refused", [
    ({"ok": False, "error": "no log for run x", "code": "no_log"}, "no_log", "no log", True),
    ({"ok": False, "error": "no log for run x"}, "no_log", "no log", True),   # older daemon
    ({"ok": False, "error": "no log for run x", "code": "other"}, "no_log", "no log", False),
    ({"ok": False, "error": "a run is in progress"}, "no_log", "no log", False),
    ({"ok": True, "size": 3, "code": "no_log"}, "no_log", "no log", False),
    ({"ok": False, "error": "unknown command 'run_info'"}, "unknown_command",
     "unknown command", True),
])
def test_refusals_are_recognised_by_code_or_an_older_daemons_text(answer, code, legacy,
                                                                  refused):
    assert refused_for(answer, code, legacy) is refused


def _in_state(station, run, state):
    meta = json.loads((station.runs / run / "run.json").read_text())
    return meta if meta["state"] == state else None


def _collected(station, run):
    return _in_state(station, run, "collected")


def test_abort_closes_the_valves_within_50_ms(station, wheels):
    """DAEMON-6. The shim runs here, in a thread, so that the moment its board sees the
    valves closed can be compared with the moment the command went out."""
    from flightsw.config import load_config
    from hil.wire.board import Board
    from hil.wire.serve import Shim

    station.ground("deploy", "red", str(wheels[0]))
    p = station.platforms["red"]
    cfg = load_config(p.flight_cfg)
    board = Board(8, "udp", udp_port=p.board_port)
    seen = []
    apply = board._apply

    def stamped(frame, now):
        seen.append((time.monotonic(), max(frame.duties)))
        apply(frame, now)

    board._apply = stamped
    shim = Shim(cfg, builtin_scenarios()["off-nominal"], board, ("127.0.0.1", p.pose_port),
                duration_s=120.0)
    result = {}
    t = threading.Thread(target=lambda: result.update(r=shim.run()), daemon=True)
    t.start()
    r = station.call("run", platform="red", controller="pd", duration=120.0)
    assert r["ok"]
    wait_for(lambda: len(seen) > 2000 and any(d > 0 for _, d in seen[-50:]),
             what="the run flying")
    sent = time.monotonic()
    assert station.call("abort", platform="red")["ok"]
    t.join(timeout=60)
    board.close()
    after = [(ts, d) for ts, d in seen if ts >= sent]
    first_zero = next(ts for ts, d in after if d == 0.0)
    print(f"abort: every valve at zero {(first_zero - sent) * 1000:.1f} ms after the command")
    assert first_zero - sent <= 0.050, first_zero - sent
    assert all(d == 0.0 for ts, d in after if ts >= first_zero)
    meta = wait_for(lambda: _collected(station, r["run"]), timeout=60, what="collection")
    assert meta["summary"]["faults"] == ["abort"]


def test_two_platforms_at_once(tmp_path, wheels):
    """GROUND-3: two platforms flying at once; each run's live.bin holds its own frames
    only (its token), and each log is its own run's."""
    s = Station(tmp_path, names=("red", "black")).start()
    try:
        for name in ("red", "black"):
            s.ground("deploy", name, str(wheels[0]))
        s.platforms["red"].serve("nominal", 20.0)
        s.platforms["black"].serve("perturbation", 20.0)
        runs = {}
        for name, ctl in (("red", "sac"), ("black", "pd")):
            r = s.call("run", platform=name, controller=ctl, duration=20.0)
            assert r["ok"]
            runs[name] = r["run"]
        metas = {n: wait_for(lambda run=run: _collected(s, run), timeout=120,
                             what=f"{n}'s log") for n, run in runs.items()}
        for name, run in runs.items():
            m = metas[name]
            assert m["platform"] == name and m["exit"] == 0
            # every live frame of the run, and only its own (its token)
            live = (s.runs / run / "live.bin").read_bytes()
            frames, off = [], 0
            while off < len(live):
                n = int.from_bytes(live[off:off + 2], "big")
                frames.append(live[off + 2:off + 2 + n])
                off += 2 + n
            from flightsw.wire import decode_live

            decoded = [decode_live(f) for f in frames]
            assert {d["r"] for d in decoded} == {m["token"]}
            assert m["live"]["lost"] == 0 and m["live"]["frames"] == len(frames) > 900
            log = read_log(s.runs / run / "flight.fswlog")
            assert log.header["run"] == run and log.header["controller"] == m["controller"]
            assert log.complete and log.records.shape[0] == 10001
        assert metas["red"]["token"] != metas["black"]["token"]
    finally:
        s.stop()


def test_systemd_units_verify(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (.ci/run installs it)")
    bindir = Path(sys.executable).parent
    for unit in ("flightsw.service", "ground.service"):
        text = (Path(__file__).resolve().parents[2] / "systemd" / unit).read_text()
        (tmp_path / unit).write_text(text.replace("/opt/flightsw/venv/bin/", f"{bindir}/"))
    p = subprocess.run([tool, "verify", str(tmp_path / "flightsw.service"),
                        str(tmp_path / "ground.service")], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "Unknown" not in p.stderr and "Ignoring" not in p.stderr, p.stderr


def test_the_wheel_holds_exactly_the_checkouts_modules(wheels):
    """Built from what git knows, not from a stale build/ folder."""
    import zipfile

    src = Path(__file__).resolve().parents[2]
    want = {f for f in _source_files(src) if f.endswith(".py")
            and f.split("/")[0] in ("flightsw", "ground", "hil")}
    with zipfile.ZipFile(wheels[0]) as z:
        have = {n for n in z.namelist() if n.endswith(".py")}
    # and the version file the build writes (setuptools-scm; not in git)
    assert have == want | {"flightsw/_version.py"}


def test_hil_bench_ground(wheels, tmp_path):
    """The command that measures the closing note's figures, on a short run."""
    p = subprocess.run([sys.executable, "-m", "hil", "bench-ground", "--wheel", str(wheels[0]),
                        "--deploys", "2", "--duration", "3", "--json",
                        "--keep", str(tmp_path / "st")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    d = r["deploy"]
    assert d["count"] == 2
    assert 0 < d["upload_s"]["median"] < d["daemon_s"]["median"] <= d["wall_s"]["median"]
    assert 0 < d["selftest_s"]["median"] < d["daemon_s"]["median"]
    assert [x["rate_hz"] for x in r["live"]] == [50.0, 500.0]
    for x, per_s in zip(r["live"], (50, 500)):
        # a 3 s run: about 3 s of frames were sent, and the ground counted what it got.
        # Frames go out in ARMED too, and the simulator starts at the flight's first
        # air-bearing-on frame, so the first pose comes a few ticks into ARMED (seen:
        # 3 at 500 Hz): up to 50 ms of them allowed
        assert 2.5 * per_s < x["sent"] <= 3.05 * per_s + 1
        assert x["received"] + x["lost"] == x["sent"]
        assert x["received"] > 0.9 * x["sent"]
    runs = sorted((tmp_path / "st" / "station" / "runs").iterdir())
    assert len(runs) == 2 and all((f / "flight.fswlog").is_file() for f in runs)
