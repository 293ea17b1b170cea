"""WD-1 on the GPIO path: ``flightsw run`` in its own process on rpi-lgpio's real code
(the stand-in lgpio of tests/fake_lgpio records every call, one line each, in
FAKE_LGPIO_LOG), poses over real UDP.

On the GPIO path nothing but the flight process itself drives a valve: no board with
a watchdog of its own. So:

- the review's pose (theta = 1e17, which hung the old estimator for ever with four
  valves at 26 %) is refused at the door, counted, and the run flies on and still
  answers SIGTERM with every valve closed;
- a tick that really is stuck (tests/e2e/wedge/sitecustomize.py turns the guidance's
  N-th update into that old endless unwrap loop) is caught by the tick watchdog:
  every valve is written low while the loop is still stuck, and the run ends in SAFE
  with the watchdog fault.

Latencies are printed (they are the machine's, not the code's to promise); what is
asserted is the order of events in the lgpio log and the run's own account.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests/, for gpio_kit
sys.path.insert(0, str(Path(__file__).resolve().parent))       # tests/e2e, for gpio_run_kit

from flightsw.wire import pack_pose  # noqa: E402

from gpio_kit import (AIR_GPIO, REPO, VALVE_GPIOS, close_sequence, is_low,  # noqa: E402
                      last_call, open_calls, read_log)
from gpio_run_kit import PoseSender, gpio_setup, start_run, stop, wait_for_open_valve  # noqa: E402

WEDGE = Path(__file__).resolve().parent / "wedge"


@pytest.fixture
def setup(tmp_path):
    """The run's configuration, ports, lgpio log and environment (gpio_run_kit)."""
    return gpio_setup(tmp_path)


def _ends_closed(calls):
    tail = close_sequence()
    ends = [i for i in range(len(calls) - len(tail) + 1) if calls[i:i + len(tail)] == tail]
    return ends[0] if ends else None


def test_theta_1e17_is_refused_at_the_door_and_the_run_answers_sigterm(setup):
    proc = start_run(setup, "--json")
    try:
        with PoseSender(setup["pose_port"]) as sender:
            wait_for_open_valve(proc, setup["log"])
            # the review's packet, in the stream's own sequence, then the stream goes on
            import socket

            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for _ in range(3):
                    s.sendto(pack_pose(1, sender.sent + 1, time.time(), 1.752, 0.376, 1e17),
                             ("127.0.0.1", setup["pose_port"]))
                    time.sleep(0.01)
            time.sleep(0.5)
            assert proc.poll() is None, "the run ended on the bad pose"
            busy = len(read_log(setup["log"]))
            time.sleep(0.5)
            assert len(read_log(setup["log"])) > busy, "the loop stopped driving the valves"
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=20)
            print(f"SIGTERM answered in {(time.monotonic() - t0) * 1000:.0f} ms")
    finally:
        stop(proc)
    s = json.loads(out)
    assert proc.returncode == 1 and s["faults"] == ["signal"], (s["faults"], err)
    assert s["pose"]["theta_range"] == 3 and s["watchdog"]["tripped"] is False
    calls = read_log(setup["log"])
    assert _ends_closed(calls) is not None
    for g in VALVE_GPIOS:
        assert last_call(calls, g) == ("gpio_write", g, 0), g
    assert last_call(calls, AIR_GPIO) == ("gpio_write", AIR_GPIO, 0)


def test_a_stuck_tick_closes_every_gpio_valve_within_the_watchdog_time(setup):
    env = dict(setup["env"])
    env["PYTHONPATH"] = f"{WEDGE}:{env['PYTHONPATH']}"
    env["FSW_TEST_STUCK_AFTER"] = "600"          # 1.2 s into the run
    setup = {**setup, "env": env}
    proc = start_run(setup, "--json", "--controller", "pd")
    try:
        with PoseSender(setup["pose_port"]):
            # PD 30 mm out saturates a valve: open when the tick gets stuck
            wait_for_open_valve(proc, setup["log"], want=lambda calls: any(
                last_call(calls, g) and last_call(calls, g)[0] == "tx_pwm"
                and last_call(calls, g)[3] == 100.0 for g in VALVE_GPIOS))
            opened = len(read_log(setup["log"]))
            # the valves go low while the process is still stuck in its tick
            deadline = time.monotonic() + 20
            seen = None
            while time.monotonic() < deadline:
                calls = read_log(setup["log"])
                if _ends_closed(calls[opened:]) is not None:
                    seen = time.monotonic()
                    break
                time.sleep(0.001)
            assert seen is not None, "the valves were not closed"
            out, err = proc.communicate(timeout=20)
    finally:
        stop(proc)
    s = json.loads(out)
    wd = s["watchdog"]
    print(f"watchdog: the tick stuck {wd['stuck_s'] * 1000:.1f} ms when it tripped, valves "
          f"closed in {wd['close_s'] * 1000:.2f} ms, stuck in {wd['where']}")
    assert proc.returncode == 1, err
    assert s["faults"] == ["watchdog"] and s["state"] == "safe"
    assert wd["tripped"] is True and wd["stuck_s"] > wd["timeout_s"] == 0.02
    assert "sitecustomize.py" in wd["where"] and "_stuck" in wd["where"]
    assert s["error"] is None and s["cleanup_errors"] == []
    calls = read_log(setup["log"])
    before = calls[:opened]
    assert open_calls(before), "no valve was open before the tick got stuck"
    after = calls[opened:]
    first_close = _ends_closed(after)
    # nothing opened between the valves going low and the end of the process
    assert all(is_low(c) for c in after[first_close:])
    for g in VALVE_GPIOS:
        assert last_call(calls, g) == ("gpio_write", g, 0), g
    assert last_call(calls, AIR_GPIO) == ("gpio_write", AIR_GPIO, 0)
    assert math.isfinite(wd["close_s"])


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("taskset") is None,
                    reason="SCHED_FIFO for the loop needs root; pinning needs taskset")
def test_on_a_single_cpu_the_watchdog_preempts_a_stuck_loop_at_sched_fifo(setup):
    """The review's case: on one CPU a loop stuck at SCHED_FIFO 80 let its watchdog
    thread (then at the normal policy) run only in the kernel's real-time throttling
    window, so a 20 ms watchdog tripped after 950 ms. Its thread runs one priority
    above the loop now."""
    env = dict(setup["env"])
    env["PYTHONPATH"] = f"{WEDGE}:{env['PYTHONPATH']}"
    env["FSW_TEST_STUCK_AFTER"] = "600"
    proc = subprocess.Popen(
        ["taskset", "-c", "0", sys.executable, "-m", "flightsw", "run", "--config",
         str(setup["config"]), "--duration", "60", "--no-log", "--json", "--controller",
         "pd"], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    try:
        with PoseSender(setup["pose_port"]):
            out, err = proc.communicate(timeout=60)
    finally:
        stop(proc)
    s = json.loads(out)
    if not s["realtime"]["sched_fifo"]["ok"]:
        pytest.skip(f"SCHED_FIFO refused here: {s['realtime']['sched_fifo']['detail']}")
    wd = s["watchdog"]
    print(f"one CPU, SCHED_FIFO: tripped after {wd['stuck_s'] * 1000:.1f} ms "
          f"({wd['priority']})")
    assert s["faults"] == ["watchdog"]
    assert wd["priority"] == "SCHED_FIFO 81"
    assert wd["stuck_s"] < 5 * wd["timeout_s"], wd      # the defect: 0.95 s
    calls = read_log(setup["log"])
    for g in VALVE_GPIOS:
        assert last_call(calls, g) == ("gpio_write", g, 0), g
