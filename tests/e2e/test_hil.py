"""The HIL shim over the wire with an unmodified `flightsw run` process (hil.bench.wire).

Each test starts the shim in this process and the flight code as a subprocess, and
looks at what crossed the wire: the true state the shim scored, the frames its board
decoded, and both onboard logs.

The board's requirements (hil.wire.board): BOARD-1 the flight code's frames decoded in
both framings and both transports; BOARD-2 garbage on the line skipped and counted;
BOARD-3 the board's watchdog zeroing the valves after 2 s of silence.
"""

from __future__ import annotations

import hashlib
import os
import signal
import threading
import time

import numpy as np
import pytest

from flightsw.config import default_config, with_overrides
from flightsw.io.telemetry import read_log
from hil.bench.wire import bench_run
from hil.lockstep.runner import run_scenario
from hil.model.scenario import PoseNoise, builtin_scenarios
from hil.bench.station import readline_within

pytestmark = pytest.mark.slow

OFF = builtin_scenarios()["off-nominal"]


@pytest.fixture(scope="module")
def in_process():
    """The in-process runner's figures for off-nominal, ideal actuators (the baseline)."""
    cfg = default_config()
    return {c: run_scenario(cfg, OFF, c).metrics.steady.max_mm for c in ("pd", "sac")}


@pytest.mark.parametrize("framing, transport", [("spot", "serial"), ("checked", "serial"),
                                               ("checked", "udp")])
def test_the_board_decodes_every_frame_the_flight_code_sends(tmp_path, framing, transport):
    """BOARD-1: every framing over every transport it is used on (SPOT's only over
    serial): one frame at start-up and one a tick, none bad, and what the board took
    is, tick by tick, what the flight code's log says it commanded, to the float32 the
    wire carries."""
    s = bench_run(default_config(), OFF, "sac", transport=transport, framing=framing,
                  timing="lockstep", duration_s=5.0, out_dir=tmp_path)
    assert s["shim_ended"] == "duration" and s["flight_exit"] == 0, s
    assert s["framing"] == framing and s["transport"] == transport
    assert s["ticks"] == s["flight_ticks"] == 2501
    assert s["frames"] == 2502 and s["bad_frames"] == 0 and s["skipped_bytes"] == 0
    flight, shim = read_log(s["flight_log"]), read_log(s["shim_log"])
    sent = flight.records[:, flight.fields.index("valve_0"):flight.fields.index("valve_7") + 1]
    took = shim.records[:, shim.fields.index("valve_0"):shim.fields.index("valve_7") + 1]
    assert np.any(sent > 0.0)
    assert np.array_equal(took, sent.astype(np.float32).astype(np.float64))
    assert np.array_equal(shim.column("air_bearing"), flight.column("air_bearing"))


@pytest.mark.parametrize("transport", ["udp", "serial"])
def test_lockstep_matches_the_in_process_runner(tmp_path, in_process, transport):
    """BOARD-1 over both transports for whole runs (checked framing)."""
    got = {}
    for controller in ("pd", "sac"):
        s = bench_run(default_config(), OFF, controller, transport=transport,
                      timing="lockstep", valves="ideal", out_dir=tmp_path / controller)
        assert s["shim_ended"] == "duration" and s["flight_exit"] == 0, s
        assert s["flight_faults"] == [] and s["flight_state"] == "safe"
        assert s["ticks"] == s["flight_ticks"] == 90001
        assert s["bad_frames"] == 0 and s["watchdog_trips"] == 0
        assert abs(s["steady_max_mm"] - in_process[controller]) <= 0.5, (s, in_process)
        got[controller] = s["steady_max_mm"]
    assert got["sac"] <= 0.75 * got["pd"]


def _sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_the_same_seed_gives_the_same_bytes(tmp_path):
    from hil.bench.wire import free_port

    noise = PoseNoise(position_m=(1e-4, 1e-4), attitude_rad=5e-4, seed=7)
    ports = (free_port(), free_port(), free_port())   # the configuration is in the log
    runs = []
    for k in range(2):
        s = bench_run(default_config(), OFF, "sac", transport="udp", timing="lockstep",
                      duration_s=20.0, noise=noise, out_dir=tmp_path / f"run{k}",
                      run_id="same-seed", ports=ports)
        assert s["shim_ended"] == "duration"
        runs.append(s)
    # Byte for byte, but for what the pose socket saw at the start: the shim sends its
    # first pose again every 50 ms until the flight answers, so a flight slow to start
    # (a loaded machine) counts copies (rx_datagrams, rx_superseded), and stray
    # datagrams on the same ports at the start are counted too (rx_not_allowed,
    # rx_bad_size: seen under load). The socket's counters (rx_*, but rx_accepted) may
    # differ by a constant from 1 s on; every other value
    # of every tick (the estimate, the commands, the valves, the state) is identical.
    a, b = read_log(runs[0]["flight_log"]), read_log(runs[1]["flight_log"])
    fields = list(a.fields)
    assert a.header == b.header and fields == list(b.fields)
    assert a.records.shape == b.records.shape
    wire = [j for j, n in enumerate(fields) if n.startswith("rx_") and n != "rx_accepted"]
    rest = [j for j in range(len(fields)) if j not in wire]
    differ = [fields[j] for j in rest if not np.array_equal(a.records[:, j], b.records[:, j])]
    assert not differ, differ
    later = a.column("t") >= 1.0
    for j in wire:
        d = (a.records[:, j] - b.records[:, j])[later]
        assert np.all(d == d[0]), (fields[j], np.unique(d))
    assert _sha(runs[0]["shim_log"]) == _sha(runs[1]["shim_log"])
    other = bench_run(default_config(), OFF, "sac", transport="udp", timing="lockstep",
                      duration_s=20.0, noise=PoseNoise(position_m=(1e-4, 1e-4),
                                                       attitude_rad=5e-4, seed=8),
                      out_dir=tmp_path / "other", run_id="same-seed", ports=ports)
    assert _sha(other["flight_log"]) != _sha(runs[0]["flight_log"])
    log = read_log(runs[0]["flight_log"])
    assert "started_utc" not in log.header and log.header["clock"] == "lockstep"
    assert np.all(log.column("late") == 0.0)     # simulated time: no wall clock inside


@pytest.mark.parametrize("pwm_hz", [5.0, 50.0])
def test_pwm_valves(tmp_path, pwm_hz):
    s = bench_run(default_config(), OFF, "sac", transport="udp", timing="lockstep",
                  valves="pwm", pwm_hz=pwm_hz, duration_s=60.0, out_dir=tmp_path)
    assert s["shim_ended"] == "duration" and s["flight_exit"] == 0
    assert s["pwm_hz"] == pwm_hz
    assert 0.0 < s["steady_max_mm"] < 100.0
    shim = read_log(s["shim_log"])
    valve = shim.records[:, shim.fields.index("valve_0"):shim.fields.index("valve_7") + 1]
    # the board received duties that change only at PWM period boundaries
    changes = np.nonzero(np.any(np.diff(valve, axis=0) != 0, axis=1))[0] + 1
    period_ticks = round(500.0 / pwm_hz)
    running = changes[changes < len(valve) - 5]
    assert np.all(running % period_ticks == 0)


def test_a_pose_dropout_ends_in_safe_and_the_valves_stay_closed(tmp_path):
    s = bench_run(default_config(), OFF, "sac", transport="udp", timing="lockstep",
                  duration_s=30.0, dropouts=[(10.0, 0.2)], out_dir=tmp_path)
    assert s["flight_faults"] == ["pose_timeout"] and s["flight_exit"] == 1
    assert s["untracked_sent"] >= 50
    flight = read_log(s["flight_log"])
    t = flight.column("t")
    safe_at = t[np.argmax(flight.column("state") == 3.0)]
    # the last tracked pose is at 9.998 s; the 0.1 s timeout runs out after it
    assert safe_at == pytest.approx(9.998 + 0.1 + 0.002, abs=1e-9)
    shim = read_log(s["shim_log"])
    st = shim.column("t")
    first = shim.fields.index("valve_0")
    valves = shim.records[:, first:first + 8]
    assert np.any(valves[st < 10.0] > 0.0)
    assert np.all(valves[st >= safe_at] == 0.0)        # only zero duties from then on
    assert np.all(shim.column("air_bearing")[st >= safe_at] == 0.0)


def test_sigterm_mid_run_leaves_every_valve_closed(tmp_path):
    def kill_later(proc, shim):
        threading.Timer(3.0, lambda: proc.send_signal(signal.SIGTERM)).start()

    s = bench_run(default_config(), OFF, "sac", transport="serial", timing="lockstep",
                  duration_s=180.0, out_dir=tmp_path, on_start=kill_later)
    assert s["flight_faults"] == ["signal"] and s["flight_exit"] == 1
    assert s["shim_ended"] in ("flight ended", f"no answer at tick {s['ticks']}")
    shim = read_log(s["shim_log"])
    first = shim.fields.index("valve_0")
    valves = shim.records[:, first:first + 8]
    assert np.any(valves > 0.0)
    assert np.all(valves[-1] == 0.0) and shim.column("air_bearing")[-1] == 0.0


def test_sigkill_the_board_watchdog_closes_the_valves_after_2_s(tmp_path):
    """BOARD-3: the flight process killed mid-flight, the board's last command stands
    for 2 s of silence, then its watchdog zeroes every valve, once."""
    base = with_overrides(default_config(), **{"safety.max_consecutive_slips": 1_000_000,
                                               "pose.timeout_s": 1.0})
    killed = {}

    def kill_later(proc, shim):
        def kill():
            killed["t"] = time.monotonic()
            proc.kill()
        threading.Timer(4.0, kill).start()

    s = bench_run(base, OFF, "pd", transport="udp", timing="realtime", duration_s=9.0,
                  out_dir=tmp_path, on_start=kill_later)
    assert s["watchdog_trips"] == 1
    shim = read_log(s["shim_log"])
    t = shim.column("t")
    first = shim.fields.index("valve_0")
    open_ = np.any(shim.records[:, first:first + 8] > 0.0, axis=1)
    frames = shim.column("frames")
    last_frame_t = t[np.argmax(frames == frames.max())]
    assert np.any(open_[t < last_frame_t])                     # flying when killed
    trip = t[np.argmax(shim.column("watchdog_trips") > 0)]
    assert trip - last_frame_t == pytest.approx(2.0, abs=0.05)  # 2 s of silence, then off
    assert np.all(~open_[t >= trip])
    # PD off the circle pushes some valve to full: still commanded until the watchdog
    assert np.any(open_[(t > last_frame_t + 0.2) & (t < trip)])


def test_garbage_on_the_serial_line_is_skipped_and_counted(tmp_path):
    """BOARD-2: line noise between the frames (the board's fault injection: random
    bytes, sync patterns among them, in front of one read in five): the board
    resynchronises, counts what it skipped, and the run is as if nothing happened."""
    s = bench_run(default_config(), OFF, "sac", transport="serial", framing="checked",
                  timing="lockstep", duration_s=40.0, out_dir=tmp_path, garbage=0.2, seed=3)
    assert s["shim_ended"] == "duration" and s["flight_exit"] == 0
    assert s["injected_bytes"] > 50_000
    assert s["bad_frames"] > 1000 and s["skipped_bytes"] == s["injected_bytes"]
    assert s["frames"] >= s["ticks"] + 1            # every frame: start-up and each tick
    clean = run_scenario(default_config(), OFF, "sac", duration_s=40.0)
    assert s["steady_max_mm"] == pytest.approx(clean.metrics.steady.max_mm, abs=0.05)


def test_a_second_writer_on_the_line_costs_no_frame(tmp_path):
    """Another process writing garbage to the pseudo-terminal: a tty refuses a
    non-blocking write while another writer holds it, and the flight code tries again
    rather than drop an answer (which would stall the lockstep); the board counts the
    garbage as bad frames (BOARD-2)."""
    stop = threading.Event()

    def inject(proc, shim):
        def run():
            fd = os.open(shim.board.device, os.O_WRONLY | os.O_NOCTTY)
            rng = np.random.default_rng(3)
            try:
                while not stop.is_set():
                    os.write(fd, b"\xa5\x5a" + bytes(rng.integers(0, 256, 23, dtype=np.uint8)))
                    time.sleep(0.01)
            finally:
                os.close(fd)

        threading.Thread(target=run, daemon=True).start()

    try:
        s = bench_run(default_config(), OFF, "sac", transport="serial", framing="checked",
                      timing="lockstep", duration_s=10.0, out_dir=tmp_path, on_start=inject)
    finally:
        stop.set()
    assert s["bad_frames"] > 10
    assert s["shim_ended"] == "duration" and s["flight_faults"] == []


def test_hil_serve_and_flightsw_run_as_two_commands(tmp_path):
    """What a user types in two terminals: `hil serve`, then `flightsw run`."""
    import json
    import subprocess
    import sys

    from flightsw.config import dumps
    from hil.bench.wire import free_port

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
         "--scenario", "perturbation", "--duration", "5", "--timing", "lockstep", "--json",
         "--log", str(tmp_path / "shim.fswlog")], stdout=subprocess.PIPE, text=True)
    try:
        first = readline_within(serve, 60.0)       # it says where the valves are expected
        assert f"udp 127.0.0.1:{board_port}" in first and f"127.0.0.1:{pose_port}" in first
        fly = subprocess.run([sys.executable, "-m", "flightsw", "run", "--config", str(path),
                              "--clock", "lockstep", "--duration", "5", "--no-log", "--json",
                              "--controller", "pd"],
                             capture_output=True, text=True, timeout=120)
        out, _ = serve.communicate(timeout=60)
    finally:
        if serve.poll() is None:
            serve.kill()
    flight = json.loads(fly.stdout)
    assert fly.returncode == 0 and flight["ended"] and flight["clock"] == "lockstep"
    shim = json.loads(out)
    assert shim["ended"] == "duration" and shim["ticks"] == 2501
    assert shim["frames"] >= 2502 and shim["bad_frames"] == 0
    assert read_log(tmp_path / "shim.fswlog").records.shape[0] == 2501
