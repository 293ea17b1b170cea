"""``flightsw run`` in its own process, on the GPIO valves (rpi-lgpio's real code on the
stand-in lgpio, tests/fake_lgpio, first on PYTHONPATH), stopped by a signal.

The stand-in appends one line per lgpio call to FAKE_LGPIO_LOG, so what the valves
were told survives the process. Poses are sent over UDP from a thread of the test,
30 mm outside the circle's start point, so that the controller opens valves; once the
log shows a valve opened, the process is signalled:

- SIGTERM, SIGINT: the run ends in SAFE with the "signal" fault, the process exits
  with status 1, and every valve and the air bearing were written low last;
- SIGKILL: nothing in the process can act, and the valves stay as they were. On the
  platform, systemd's ExecStopPost runs ``flightsw valves-off`` (and the serial PWM
  board has its own 2 s watchdog); that command is run here and must write every
  valve and the air bearing low.

The configuration is the shipped one with local ports (tests/e2e/gpio_run_kit.py,
shared with tests/e2e/test_watchdog_gpio.py), and with pose.timeout_s and
safety.max_consecutive_slips raised so that a loaded test machine (no real-time
set-up here) cannot end the run by a pose timeout or slips before the signal.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests/, for gpio_kit
sys.path.insert(0, str(Path(__file__).resolve().parent))       # tests/e2e, for gpio_run_kit

from gpio_kit import (AIR_GPIO, ALL_GPIOS, REPO, VALVE_GPIOS, close_sequence,  # noqa: E402
                      is_low, last_call, open_calls, open_sequence, read_log)
from gpio_run_kit import (WAIT_S, PoseSender, gpio_setup, start_run, stop,  # noqa: E402
                          wait_for_open_valve)


@pytest.fixture
def setup(tmp_path):
    """The run's configuration, ports, lgpio log and environment (gpio_run_kit)."""
    return gpio_setup(tmp_path)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_closes_every_valve(setup, sig):
    proc = start_run(setup)
    try:
        with PoseSender(setup["pose_port"]):
            before = wait_for_open_valve(proc, setup["log"])
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=WAIT_S)
    finally:
        stop(proc)
    assert proc.returncode == 1, (proc.returncode, out, err)   # SAFE by a fault
    assert re.search(r"^run \S+ \(sac\): safe, faults: signal$", out, re.M), out
    assert "Traceback" not in err, err

    calls = read_log(setup["log"])
    assert calls[:len(before)] == before
    assert calls[:len(open_sequence())] == open_sequence(5.0)   # closed before all else
    assert ("gpio_write", AIR_GPIO, 1) in calls                 # the air bearing was on
    opened = open_calls(before)
    assert opened and all(c[1] in VALVE_GPIOS and c[2] == 5.0 for c in opened)
    # the end of the run: close() sent exactly the close sequence, and nothing after it
    # (bar rpi-lgpio's PWM.__del__ at exit) ever opened anything again
    tail = close_sequence()
    ends = [i for i in range(len(calls) - len(tail) + 1) if calls[i:i + len(tail)] == tail]
    assert ends, calls[-30:]
    assert all(is_low(c) for c in calls[ends[0]:])
    for g in VALVE_GPIOS:
        assert last_call(calls, g) == ("gpio_write", g, 0), g
    assert last_call(calls, AIR_GPIO) == ("gpio_write", AIR_GPIO, 0)


def test_sigterm_while_armed(setup):
    """No pose yet (ARMED: air bearing on, valves closed): SIGTERM still ends the run in
    SAFE by the signal, with everything written low."""
    proc = start_run(setup)
    try:
        wait_for_open_valve(proc, setup["log"],
                            want=lambda calls: ("gpio_write", AIR_GPIO, 1) in calls)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=WAIT_S)
    finally:
        stop(proc)
    assert proc.returncode == 1, (proc.returncode, out, err)
    assert re.search(r"^run \S+ \(sac\): safe, faults: signal$", out, re.M), out
    assert "ran 0.0 s" in out
    calls = read_log(setup["log"])
    assert open_calls(calls) == []
    n = len(open_sequence())
    assert calls[:n + 2] == open_sequence(5.0) + [("gpio_write", AIR_GPIO, 1),
                                                  ("gpio_write", AIR_GPIO, 0)]
    assert calls[n + 2:n + 2 + len(close_sequence())] == close_sequence()
    assert all(is_low(c) for c in calls[n + 2:])
    for g in ALL_GPIOS:
        assert last_call(calls, g) == ("gpio_write", g, 0), g


def test_sigkill_leaves_the_valves_then_valves_off_closes_them(setup):
    """SIGKILL: no way out runs, the valves stay as they were told last. systemd's
    ExecStopPost (``flightsw valves-off``) closes them: every valve and the air bearing
    written low."""
    log = setup["log"]
    # PD at 30 mm saturates a valve at 100 %: it stays open, so the state at the kill
    # is known however the kill lands in the PWM period.
    proc = start_run(setup, "--controller", "pd")
    try:
        with PoseSender(setup["pose_port"]):
            wait_for_open_valve(proc, log, want=lambda calls: any(
                last_call(calls, g)[0] == "tx_pwm" and last_call(calls, g)[3] == 100.0
                for g in VALVE_GPIOS if last_call(calls, g)))
            proc.send_signal(signal.SIGKILL)
            proc.communicate(timeout=WAIT_S)
    finally:
        stop(proc)
    assert proc.returncode == -signal.SIGKILL

    killed = read_log(log)
    left_open = [g for g in VALVE_GPIOS if not is_low(last_call(killed, g))]
    assert left_open, killed[-20:]                              # nothing closed them
    assert last_call(killed, AIR_GPIO) == ("gpio_write", AIR_GPIO, 1)   # air still on
    assert not any(killed[i:i + 3] == close_sequence()[:3] for i in range(len(killed)))

    p = subprocess.run([sys.executable, "-m", "flightsw", "valves-off", "--config",
                        str(setup["config"])], cwd=REPO, env=setup["env"],
                       capture_output=True, text=True, timeout=WAIT_S)
    assert p.returncode == 0, p.stderr
    assert p.stdout == "valves closed (gpio)\n"
    calls = read_log(log)
    assert calls[:len(killed)] == killed
    off = calls[len(killed):]
    expected = open_sequence(5.0) + close_sequence()
    assert off[:len(expected)] == expected
    assert all(is_low(c) for c in off[len(expected):])         # PWM.__del__ at exit
    for g in VALVE_GPIOS:
        assert last_call(calls, g) == ("gpio_write", g, 0), g
    assert last_call(calls, AIR_GPIO) == ("gpio_write", AIR_GPIO, 0)
    assert {c[1] for c in off} == set(ALL_GPIOS)
