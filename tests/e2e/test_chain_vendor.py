"""The whole chain in lockstep, every part a real process: `hil serve --mocap natnet`
(a Motive emulator, NatNet 3.1 unicast, Y-up millimetres with a yaw and an offset) or
`--mocap spot` (SPOT's server) -> `ground relay run` (the natnet library or SPOT's
requests; `time = "source"`; signed packets) -> `flightsw run --clock lockstep`
(signatures required) -> valve frames -> the simulated plant.

Off-nominal SAC, 180 s: the steady-state maximum is within 0.5 mm of the in-process
runner's (the direct run), every tick's pose was accepted by the flight."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from daemon_kit import free_udp_port  # tests/e2e

from flightsw.config import default_config, dumps, with_overrides
from flightsw.io import read_log
from flightsw.keyfile import new_key
from hil.bench.station import readline_within
from hil.lockstep.runner import run_scenario
from hil.model.scenario import builtin_scenarios

pytestmark = pytest.mark.slow
pytest.importorskip("natnet")

DURATION = "180"
FRAME = "up=y,units=mm,yaw_deg=30,offset_m=1:2:0"


@pytest.fixture(scope="module")
def direct():
    return run_scenario(default_config(), builtin_scenarios()["off-nominal"],
                        "sac").metrics.steady.max_mm


def chain(tmp_path, kind: str, duration: str = DURATION, hil_args=()):
    """One run through the chain; (flight's --json, shim's --json, relay status, the
    flight's CompletedProcess)."""
    key = tmp_path / "platform.key"
    key.write_text(new_key().hex() + "\n")
    key.chmod(0o600)
    pose, board, tel = free_udp_port(), free_udp_port(), free_udp_port()
    cfg = with_overrides(default_config(), **{
        "pose.bind": "127.0.0.1", "pose.port": pose, "pose.key_file": str(key),
        "pose.require_signed": True, "actuator.kind": "udp", "actuator.udp.port": board,
        "actuator.udp.rate_hz": 500.0, "actuator.pwm_hz": 500.0,
        "actuator.min_on_time_s": 0.0, "telemetry.port": tel,
        # four processes on CI's two cores: a tick descheduled for 20 ms (the default
        # watchdog) ended a run in SAFE with the watchdog fault once; the chain, not
        # the watchdog, is under test here (tests/flightsw/host: the watchdog's own)
        "loop.watchdog_s": 0.1})
    flight_cfg = tmp_path / "platform.toml"
    flight_cfg.write_text(dumps(cfg))
    procs = []
    try:
        serve = subprocess.Popen(
            [sys.executable, "-m", "hil", "serve", "--config", str(flight_cfg), "--mocap", kind,
             "--mocap-port", "0", *(["--mocap-frame", FRAME] if kind == "natnet" else []),
             "--transport", "udp", "--udp-port", str(board), "--scenario", "off-nominal",
             "--duration", duration, "--timing", "lockstep", "--json",
             "--start-timeout", "120", *hil_args], stdout=subprocess.PIPE, text=True)
        procs.append(serve)
        first = readline_within(serve, 60.0)
        port = int(re.search(r"(?:\(Motive\)|SPOT mocap) on 127\.0\.0\.1:(\d+);",
                             first).group(1))
        source = (f'[relay.natnet]\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
                  f'command_port = {port}\n'
                  f'[relay.transform]\nup = "y"\nunits = "mm"\nyaw_deg = 30.0\n'
                  f'offset_m = [1.0, 2.0, 0.0]\n' if kind == "natnet" else
                  # SPOT's client asks as often as it may: in lockstep every answer with
                  # a new time is one tick, so the polling rate is the run's pace
                  f'[relay.spot]\nserver = "127.0.0.1"\nport = {port}\nrate_hz = 5000.0\n'
                  f'timeout_s = 0.05\n')
        ground = tmp_path / "ground.toml"
        ground.write_text(
            f'[ground]\nsocket = "{tmp_path / "g.sock"}"\n'
            f'clock_file = "{tmp_path / "clock.json"}"\n'
            f'[[platform]]\nname = "platform"\naddress = "127.0.0.1"\nport = 7700\n'
            f'key_file = "{key}"\nconfig = "/dev/null"\n'
            f'rigid_body = "{"platform" if kind == "natnet" else "red"}"\n'
            f'pose_port = {pose}\nbody_id = {cfg.pose.body_id}\n'
            f'[relay]\nsource = "{kind}"\ntime = "source"\n'
            f'status_file = "{tmp_path / "relay.json"}"\nsign = true\n{source}')
        relay = subprocess.Popen([sys.executable, "-m", "ground", "relay", "run", "-c",
                                  str(ground)], stderr=open(tmp_path / "relay.log", "wb"))
        procs.append(relay)
        fly = subprocess.run([sys.executable, "-m", "flightsw", "run", "--config",
                              str(flight_cfg), "--clock", "lockstep", "--duration", duration,
                              "--no-log", "--json", "--controller", "sac"],
                             capture_output=True, text=True, timeout=1200)
        out, _ = serve.communicate(timeout=120)
        relay.terminate()
        relay.wait(30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    status = json.loads((tmp_path / "relay.json").read_text())
    return json.loads(fly.stdout), json.loads(out[out.index("{"):]), status, fly


@pytest.mark.parametrize("kind", ["natnet", "spot"])
def test_off_nominal_sac_through_the_whole_chain(tmp_path, direct, kind):
    flight, shim, status, fly = chain(tmp_path, kind)
    assert fly.returncode == 0 and flight["ended"] and flight["faults"] == [], fly.stdout
    assert (shim["ended"], shim["ticks"]) == ("duration", 90001)
    assert abs(shim["steady_max_mm"] - direct) <= 0.5, (shim, direct)
    # every tick had its pose, signed and verified, none refused (SPOT: the plant at
    # rest on the first tick repeats its values once, which relay.spot.lost_after = 2
    # lets through)
    assert flight["pose_missing_ticks"] == 0
    e = flight["estimator"]
    assert e["kind"] == "kalman" and e["gated"] == e["invalid"] == e["repeated"] == 0
    assert e["accepted"] == flight["pose"]["accepted"]
    assert sum(flight["pose"][k] for k in flight["pose"]
               if k not in ("datagrams", "accepted")) == 0, flight["pose"]
    assert flight["pose"]["bad_tag"] == flight["pose"]["unsigned"] == 0
    assert status["platforms"]["platform"]["poses_out"] >= 90001
    assert status["source"]["decode_errors"] == 0


def test_dropouts_an_unknown_body_and_a_body_lost_mid_run(tmp_path):
    """Motive's frames say the body is untracked for 40 ms at 5 s (a dropout shorter
    than pose.timeout_s: flown through), carry a rigid body no platform maps, and from
    20 s on lack the platform's body altogether (lost): the relay counts each and
    sends UNTRACKED packets, never the last pose; the flight refuses them as
    untracked and goes SAFE by its own pose timeout, 0.1 s after the last tracked
    pose; every valve frame from then on is closed."""
    flight, shim, status, fly = chain(
        tmp_path, "natnet", duration="30",
        hil_args=["--extra-body", "ghost", "--dropout", "5:0.04", "--lose-at", "20",
                  "--log", str(tmp_path / "shim.fswlog")])
    assert fly.returncode == 1 and flight["faults"] == ["pose_timeout"], fly.stdout
    relay = status["platforms"]["platform"]
    assert status["source"]["unknown_names"] == ["ghost"]
    assert status["source"]["unknown_bodies"] == status["source"]["relayed"] > 10000
    assert relay["lost"] >= 50                  # 20 s .. SAFE + the shim's last frames
    assert relay["untracked_out"] >= 20 + relay["lost"]    # the dropout's 20 frames too
    # one packet a frame, tracked or not
    assert relay["poses_out"] + relay["untracked_out"] == status["source"]["relayed"]
    assert flight["pose"]["untracked"] >= 20 + 50
    assert flight["pose"]["accepted"] == flight["pose"]["datagrams"] - flight["pose"]["untracked"]
    log = read_log(tmp_path / "shim.fswlog")
    t = log.column("t")
    valves = log.records[:, log.fields.index("valve_0"):log.fields.index("valve_7") + 1]
    assert np.any(valves[(t > 5.04) & (t < 20.0)] > 0.0)     # it flew on after the dropout
    closed = np.all(valves == 0.0, axis=1) & (log.column("air_bearing") == 0.0)
    first_closed = t[np.argmax(closed & (t >= 20.0))]
    # the last tracked pose is at 19.998 s: SAFE 0.1 s later, the closed frame a tick on
    assert 20.098 <= first_closed <= 20.104, first_closed
    assert np.all(closed[t >= first_closed])
