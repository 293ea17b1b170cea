"""The build's version (flightsw.__version__, git's through setuptools-scm) and the
release a run flew from, in every onboard log header: a short lockstep flight of a
real ``flightsw run`` against ``hil serve``, read back by ``flightsw log show``; and
what the platform daemon tells its runs (flightsw.service.releases, Releases.env).
`ground releases` and a log collected from a deployed release: tests/e2e/test_ground.py.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

from flightsw import __version__
from flightsw.config import default_config, dumps, with_overrides
from flightsw.io.telemetry import read_log
from flightsw.wire import RELEASE_ENV
from hil.bench.station import free_port, readline_within


def _lockstep_flight(tmp_path, env: dict) -> tuple[dict, dict]:
    """One second of flight over UDP in lockstep; the log's header and `log show`."""
    pose_port, board_port, tel_port = free_port(), free_port(), free_port()
    cfg = with_overrides(default_config(), **{
        "pose.bind": "127.0.0.1", "pose.port": pose_port, "actuator.kind": "udp",
        "actuator.udp.port": board_port, "actuator.udp.rate_hz": 500.0,
        "actuator.pwm_hz": 500.0, "actuator.min_on_time_s": 0.0,
        "telemetry.port": tel_port})
    path = tmp_path / "platform.toml"
    path.write_text(dumps(cfg))
    serve = subprocess.Popen(
        [sys.executable, "-m", "hil", "serve", "--config", str(path), "--platform",
         f"127.0.0.1:{pose_port}", "--transport", "udp", "--udp-port", str(board_port),
         "--scenario", "nominal", "--duration", "1", "--timing", "lockstep", "--json"],
        stdout=subprocess.PIPE, text=True)
    try:
        readline_within(serve, 60.0)               # up: it says where the valves go
        fly = subprocess.run([sys.executable, "-m", "flightsw", "run", "--config", str(path),
                              "--clock", "lockstep", "--duration", "1", "--json",
                              "--controller", "pd", "--run-id", "v", "--log-dir",
                              str(tmp_path / "logs")],
                             capture_output=True, text=True, timeout=120, env=env)
        serve.communicate(timeout=60)
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()
    assert fly.returncode == 0, fly.stderr
    log = tmp_path / "logs" / "v.fswlog"
    show = subprocess.run([sys.executable, "-m", "flightsw", "log", "show", str(log)],
                          capture_output=True, text=True, timeout=60)
    assert show.returncode == 0, show.stderr
    return read_log(log).header, json.loads(show.stdout)


def test_a_logs_header_names_the_build_and_the_release(tmp_path):
    env = dict(os.environ)
    env[RELEASE_ENV] = "0.1.dev7+gabc1234-0123456789ab"    # as the daemon sets it
    header, shown = _lockstep_flight(tmp_path, env)
    assert header["flightsw_version"] == __version__
    assert header["release"] == "0.1.dev7+gabc1234-0123456789ab"
    assert header["clock"] == "lockstep" and "started_utc" not in header
    # flightsw log show prints both
    assert shown["flightsw_version"] == __version__
    assert shown["release"] == "0.1.dev7+gabc1234-0123456789ab"


def test_a_run_started_by_hand_has_no_release(tmp_path, cfg):
    """In-process (a virtual clock, no sockets): without the daemon's variable the
    release is "none", whatever the build."""
    from flightsw.host.flight import Flight
    from flightsw.io.clock import VirtualClock
    from flightsw.tick.ports import ActuatorBase, PoseSourceBase

    class Valves(ActuatorBase):
        counters = [0.0, 0.0, 0.0]

        def write(self, command):
            pass

    class Poses(PoseSourceBase):
        k = 0

        def poll(self, out):
            self.k += 1
            for i, v in enumerate((1.0, float(self.k), clk.now(), 1.752, 0.376,
                                   math.pi / 2, 1.0)):
                out[i] = v

    assert RELEASE_ENV not in os.environ
    clk = VirtualClock()
    f = Flight(cfg, duration_s=0.1, clock=clk, actuator=Valves(), poses=Poses(),
               log_dir=tmp_path, live=False, realtime=False, run_id="by-hand")
    s = f.run()
    assert s["ended"] is True and s["faults"] == [] and s["ticks"] > 0
    header = read_log(tmp_path / "by-hand.fswlog").header
    assert header["release"] == "none" and header["flightsw_version"] == __version__


def test_the_daemon_tells_a_run_its_release(tmp_path, monkeypatch):
    """Releases.env: the release's id in FLIGHTSW_RELEASE beside its packages on the
    path; without a release (the daemon's own install) none, even if the daemon's
    environment had one."""
    from flightsw.service.releases import Releases

    monkeypatch.setenv(RELEASE_ENV, "stale")
    r = Releases(tmp_path)
    rid = "0.1.dev7+gabc1234-0123456789ab"
    env = r.env(rid)
    assert env[RELEASE_ENV] == rid
    assert env["PYTHONPATH"].split(os.pathsep)[0] == str(tmp_path / "releases" / rid / "site")
    assert RELEASE_ENV not in r.env()              # no current release
