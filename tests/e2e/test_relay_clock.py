"""The clock offset used end to end, from measurement to a pose judged by its age: a
real platform daemon whose capture clock is offset by 37.25 s, a real ground daemon
measuring it over the command link into its clock file, a real `ground relay run`
(relay.time = "arrival") stamping each frame of hil's Motive emulator with its
arrival converted to the platform's clock by that file, and a `flightsw run` on the
same offset clock (the daemon's runs inherit it) with pose.max_age_s = 0.05 s.

Converted, the poses are fresh and flown; without the clock file (the relay says
"clock offset unknown" and sends its own clock) every one is 37 s off and refused as
stale: max_age_s works without NTP, and only because of the measured offset."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightsw.io import read_log
from hil.bench.station import Station, wait_for
from hil.wire.natnet import NatNetServer, RigidBody

sys.path.insert(0, str(Path(__file__).resolve().parent))   # tests/e2e, for daemon_kit

from daemon_kit import Bench  # noqa: E402

pytest.importorskip("natnet")

ENV = "FLIGHTSW_CAPTURE_CLOCK_OFFSET_S"
TRUTH = 37.25


class RelayedBench(Bench):
    """The Bench, its poses from hil's Motive emulator (the platform's rigid body "red"
    at rest at (1.752, 0.376), attitude pi/2, z up, metres) through a real relay."""

    def __init__(self, tmp_path, clock_file: Path, **edits):
        super().__init__(tmp_path, **edits)
        self.srv = NatNetServer("127.0.0.1", 0, [RigidBody(
            "red", 1, (1.752, 0.406 - 0.03, 0.0),
            (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)))])
        self.ground_cfg = tmp_path / "ground.toml"
        self.status_file = tmp_path / "relay.json"
        self.ground_cfg.write_text(
            f'[ground]\nclock_file = "{clock_file}"\n'
            f'[[platform]]\nname = "red"\naddress = "127.0.0.1"\nport = 7700\n'
            f'key_file = ""\nconfig = ""\npose_port = {self.pose_port}\nbody_id = 1\n'
            f'[relay]\nsource = "natnet"\ntime = "arrival"\nsign = false\n'
            f'status_file = "{self.status_file}"\n'
            f'[relay.natnet]\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
            f'command_port = {self.srv.address[1]}\n')
        env = {k: v for k, v in os.environ.items() if k != ENV}    # the ground's own clock
        self.relay = subprocess.Popen(
            [sys.executable, "-m", "ground", "relay", "run", "-c", str(self.ground_cfg)],
            stdout=subprocess.DEVNULL, stderr=open(tmp_path / "relay.log", "wb"), env=env)
        assert self.srv.wait_client(30.0), (tmp_path / "relay.log").read_text()
        # the first status (written at start) says whether the offset is known
        wait_for(lambda: self.status_file.exists(), what="the relay's status file")

    def _send_poses(self):
        k = 0
        while not self.stop.is_set() and not self.stop_poses.is_set():
            k += 1
            self.srv.send_frame(0.002 * k)
            time.sleep(0.002)

    def close(self):
        self.relay.terminate()
        self.relay.wait(10)
        self.srv.close()
        return json.loads(self.status_file.read_text())


def fly(folder: Path, clock_file: Path):
    folder.mkdir()
    b = RelayedBench(folder, clock_file, **{"max_age_s = 0.0 ": "max_age_s = 0.05",
                                            "start_timeout_s = 10.0": "start_timeout_s = 2.0"})
    try:
        b.start("--duration", "2", "--controller", "pd")
        code, out, err = b.finish()
    finally:
        b.stop.set()
        if b.proc.poll() is None:
            b.proc.kill()
        status = b.close()
    return code, json.loads(out), err, status


def test_relay_times_on_the_platform_clock_make_max_age_work(tmp_path, monkeypatch):
    st = Station(tmp_path / "station", clock="monotonic")
    clock_file = tmp_path / "clock.json"
    text = st.config.read_text()
    st.config.write_text(text.replace("[ground]\n", f'[ground]\nclock_file = "{clock_file}"\n', 1))
    try:
        st.platforms["red"].start(env=dict(os.environ, **{ENV: repr(TRUTH)}))
        st.start_ground()
        wait_for(lambda: clock_file.exists() and "red" in json.loads(
            clock_file.read_text())["platforms"], what="the ground's clock file")
        measured = json.loads(clock_file.read_text())["platforms"]["red"]["offset_s"]
        assert abs(measured - TRUTH) < 1e-3

        monkeypatch.setenv(ENV, repr(TRUTH))        # the flight's clock: the platform's
        code, s, err, status = fly(tmp_path / "converted", clock_file)
        assert code == 0 and s["ended"] and s["faults"] == [], err
        assert s["pose"]["accepted"] > 500, s["pose"]
        # stale: only what queued up while the flight process was starting (its socket
        # bound, its loop not yet draining it); from its first accepted pose on, none.
        # How many queued is the start-up's time (50 at 500 Hz is 100 ms; a loaded CI
        # machine once took 102 ms): bounded by a second's worth, not timed
        log = read_log(next((tmp_path / "converted" / "logs").glob("*.fswlog")))
        stale, accepted = log.column("rx_stale"), log.column("rx_accepted")
        first = int(np.argmax(accepted > 0))
        assert stale[-1] == stale[first] == s["pose"]["stale"] < 500, s["pose"]
        red = status["platforms"]["red"]
        assert abs(red["clock_offset_s"] - TRUTH) < 1e-3 and red["clock_warning"] is None
        assert red["poses_out"] > 500

        # the same without the measurement: the relay's own clock, every pose stale
        code, s, err, status = fly(tmp_path / "unconverted", tmp_path / "no-clock.json")
        assert s["pose"]["accepted"] == 0 and s["pose"]["stale"] > 500, s["pose"]
        assert s["faults"] and not s["ended"], s
        assert status["platforms"]["red"]["clock_offset_s"] is None
        assert status["platforms"]["red"]["clock_warning"] is not None
        assert any("red" in w for w in status["warnings"]), status["warnings"]
    finally:
        st.stop()
