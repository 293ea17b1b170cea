"""The clock offset between the ground and a platform, end to end: a real platform
daemon whose capture clock is deliberately offset (FLIGHTSW_CAPTURE_CLOCK_OFFSET_S),
a real ground daemon linked to it over loopback, the `ground` CLI. The measured
offset is within 1 ms of the truth, and it is where it is said to be: `ground
platforms` and `ground status` (text and --json), the clock file (ground.clock_file)
and the run's record (at its start and its end). A platform that cannot be measured
is "unknown", in the CLI and in the daemon's log.

And the flight process's capture clock carries the same offset: a `flightsw run` with
pose.max_age_s set accepts poses stamped on the offset clock and rejects poses stamped
on the plain one as stale (the Bench of daemon_kit plays the relay)."""

from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightsw.wire import pack_pose

from hil.bench.station import Station, wait_for

sys.path.insert(0, str(Path(__file__).resolve().parent))   # tests/e2e, for daemon_kit

from daemon_kit import Bench  # noqa: E402

ENV = "FLIGHTSW_CAPTURE_CLOCK_OFFSET_S"
WITHIN_S = 1e-3                     # the bound on loopback


def station(tmp_path) -> Station:
    """One platform "red" (real time: its runs are `flightsw run` children), the ground's
    configuration with a clock file in the test's folder."""
    st = Station(tmp_path, clock="monotonic", overrides={"pose.start_timeout_s": 0.5})
    text = st.config.read_text()
    st.config.write_text(text.replace("[ground]\n",
                                      f'[ground]\nclock_file = "{tmp_path}/clock.json"\n', 1))
    return st


def measured(st: Station) -> bool:
    c = st.call("platforms")["platforms"][0]["clock"]
    return c["offset_s"] is not None


@pytest.mark.parametrize("truth", [37.25, -1234.5])
def test_the_measured_offset_is_the_injected_one(tmp_path, truth):
    st = station(tmp_path)
    try:
        st.platforms["red"].start(env=dict(os.environ, **{ENV: repr(truth)}))
        st.start_ground()
        wait_for(lambda: measured(st), what="the first clock measurement")

        # ground platforms --json, and its text
        _, out, _ = st.ground("--json", "platforms")
        c = json.loads(out)[0]["clock"]
        assert abs(c["offset_s"] - truth) < WITHIN_S, c
        assert 0.0 <= c["rtt_s"] and c["samples"] == 8 and c["error"] is None
        assert c["warning"] is None and c["drift_ppm"] is None      # one measurement
        _, out, _ = st.ground("platforms")
        got = float(re.search(r"clock ([+-][0-9.]+) s \+-[0-9]+ us", out).group(1))
        assert abs(got - truth) < WITHIN_S and "WARNING" not in out, out

        # ground status --json: the measurement, and the platform's own time on its
        # offset clock (what the health line compares)
        _, out, _ = st.ground("--json", "status", "red")
        r = json.loads(out)
        assert abs(r["clock"]["offset_s"] - truth) < WITHIN_S, r["clock"]
        assert r["health"]["capture_offset_injected_s"] == truth
        assert abs(r["health"]["time_unix"] - time.time() - truth) < 60.0
        _, out, _ = st.ground("status", "red")
        line = [ln for ln in out.splitlines() if ln.startswith("  clock ")]
        assert len(line) == 1 and "8 samples" in line[0], out
        assert abs(float(line[0].split()[1]) - truth) < WITHIN_S

        # the clock file, for the relay
        f = json.loads((tmp_path / "clock.json").read_text())
        assert f["version"] == 1 and set(f["platforms"]) == {"red"}
        e = f["platforms"]["red"]
        assert set(e) == {"offset_s", "rtt_s", "measured_at", "samples", "drift_ppm",
                          "warning"}
        assert abs(e["offset_s"] - truth) < WITHIN_S and e["samples"] == 8
        assert e["warning"] is None and abs(e["measured_at"] - time.time()) < 60.0
        assert sorted(p.name for p in tmp_path.glob("*clock.json*")) == ["clock.json"]

        # a run's record: the clock at its start and at its end (no poses come: it goes
        # SAFE at its 0.5 s start timeout, and its log is collected)
        r = st.call("run", platform="red", controller="pd", duration=1.0, wait=True)
        assert r["ok"], r
        run = r["run"]
        rec = json.loads((st.runs / run / "run.json").read_text())
        assert rec["state"] == "collected", rec
        for when in ("start", "end"):
            c = rec["clock"][when]
            assert abs(c["offset_s"] - truth) < WITHIN_S and c["samples"] == 8, (when, c)
        assert rec["clock"]["end"]["measured_at"] > rec["clock"]["start"]["measured_at"]
    finally:
        st.stop()


def test_an_unmeasured_platform_is_unknown(tmp_path):
    st = station(tmp_path)                 # its daemon never started: nothing answers
    try:
        with open(tmp_path / "ground.log", "ab") as err:
            st.ground_proc = subprocess.Popen(
                [sys.executable, "-m", "ground", "--config", str(st.config), "daemon"],
                stdout=subprocess.DEVNULL, stderr=err)
        wait_for(st._serving, what="the ground daemon's socket")
        _, out, _ = st.ground("--json", "platforms")
        c = json.loads(out)[0]["clock"]
        assert c["offset_s"] is None and c["warning"] == "unknown" and c["samples"] == 0
        _, out, _ = st.ground("platforms")
        assert "WARNING: clock offset unknown" in out, out
        wait_for(lambda: "red: clock offset unknown" in (tmp_path / "ground.log").read_text(),
                 what="the warning in the daemon's log")
        f = json.loads((tmp_path / "clock.json").read_text())
        assert f["version"] == 1 and f["platforms"] == {}        # no entry: unknown
    finally:
        st.stop()


# -- the flight process's capture clock ------------------------------------------------------

class StampedBench(Bench):
    """The Bench, its poses stamped ``stamp_offset_s`` ahead of time.time()."""

    stamp_offset_s = 0.0

    def _send_poses(self):
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k = 0
        while not self.stop.is_set() and not self.stop_poses.is_set():
            k += 1
            tx.sendto(pack_pose(1, k, time.time() + self.stamp_offset_s, 1.752, 0.406 - 0.03,
                                math.pi / 2), ("127.0.0.1", self.pose_port))
            time.sleep(0.002)


def fly(tmp_path, stamp_offset_s: float) -> tuple[int, dict, str]:
    tmp_path.mkdir()
    b = StampedBench(tmp_path, **{"max_age_s = 0.0 ": "max_age_s = 0.5 ",
                                  "start_timeout_s = 10.0": "start_timeout_s = 1.0"})
    b.stamp_offset_s = stamp_offset_s
    try:
        b.start("--duration", "1", "--controller", "pd")
        code, out, err = b.finish()
    finally:
        b.stop.set()
        if b.proc.poll() is None:
            b.proc.kill()
    return code, json.loads(out), err


@pytest.mark.parametrize("truth", [37.25, -20.0])
def test_max_age_judges_against_the_offset_capture_clock(tmp_path, monkeypatch, truth):
    monkeypatch.setenv(ENV, repr(truth))         # the flight process inherits it
    code, s, err = fly(tmp_path / "offset", truth)
    assert code == 0 and s["ended"] and s["faults"] == [], err
    assert s["pose"]["accepted"] > 100 and s["pose"]["stale"] == 0, s["pose"]
    # stamped on the plain clock: every pose 37.25 s (20 s) off, stale; no pose, SAFE
    code, s, err = fly(tmp_path / "plain", 0.0)
    assert s["pose"]["accepted"] == 0 and s["pose"]["stale"] > 100, s["pose"]
    assert s["faults"] and not s["ended"], s


@pytest.mark.parametrize("value", ["abc", "nan", "inf", "1e10", "37.25s"])
def test_a_bad_offset_is_one_line_exit_2(tmp_path, value):
    env = dict(os.environ, **{ENV: value})
    b = Bench(tmp_path)
    p = subprocess.run([sys.executable, "-m", "flightsw", "run", "--config", str(b.cfg),
                        "--no-realtime", "--duration", "1", "--no-log"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 2 and p.stdout == "", (p.stdout, p.stderr)
    assert p.stderr == (f"flightsw: {ENV}: expected seconds, a finite number within +-1e+09, "
                        f"got {value!r}\n"), p.stderr
    # the platform daemon refuses to start with it, the same way
    (tmp_path / "key").write_text("ab" * 32 + "\n")
    (tmp_path / "key").chmod(0o600)
    (tmp_path / "daemon.toml").write_text(
        f'[daemon]\nname = "red"\nlisten = "127.0.0.1"\nport = 1\nkey_file = '
        f'"{tmp_path}/key"\nroot = "{tmp_path}/root"\nrealtime = false\n')
    p = subprocess.run([sys.executable, "-m", "flightsw", "daemon", "--config",
                        str(tmp_path / "daemon.toml")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 2 and p.stderr.startswith(f"flightsw: {ENV}: expected"), p.stderr
    assert p.stderr.count("\n") == 1, p.stderr
