"""What the end-to-end tests of ``flightsw run`` on the GPIO valves share
(tests/e2e/test_gpio_signals.py, tests/e2e/test_watchdog_gpio.py): the shipped
configuration with local ports (:func:`gpio_setup`, each module's ``setup`` fixture),
the run as a process on the stand-in lgpio (:func:`start_run`, :func:`stop`), poses
from a thread (:class:`PoseSender`) and the wait for the valves to open
(:func:`wait_for_open_valve`).

A helper module, not a test module: the tests import it by path (their folder first
on ``sys.path``), as tests/gpio_kit.py is imported; it imports tests/gpio_kit.py the
same way.
"""

from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests/, for gpio_kit

from flightsw.config import default_config_text, load_config  # noqa: E402
from flightsw.wire import pack_pose  # noqa: E402

from gpio_kit import REPO, open_calls, read_log, subprocess_env  # noqa: E402

__all__ = ["HELD", "WAIT_S", "PoseSender", "gpio_setup", "set_key", "start_run", "stop",
           "wait_for_open_valve"]


HELD = (1.752, 0.376, math.pi / 2)   # 30 mm radially outside the start point (1.752, 0.406)
WAIT_S = 20.0                        # generous bounds, only so that nothing hangs


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def set_key(text: str, section: str, key: str, value: str) -> str:
    """``key = value`` in ``[section]`` of a TOML text (the line's comment dropped)."""
    head = re.search(rf"^\[{re.escape(section)}\][^\n]*\n", text, re.M)
    assert head, section
    end = re.search(r"^\[", text[head.end():], re.M)
    stop = head.end() + (end.start() if end else len(text) - head.end())
    body, n = re.subn(rf"^{key} = [^\n]*$", f"{key} = {value}", text[head.end():stop],
                      count=1, flags=re.M)
    assert n == 1, (section, key)
    return text[:head.end()] + body + text[stop:]


def gpio_setup(tmp_path) -> dict:
    """The shipped configuration in ``tmp_path`` with local ports, pose.timeout_s and
    safety.max_consecutive_slips raised (a loaded machine cannot end the run before
    the test does), and the environment of a run on the stand-in lgpio: config,
    pose_port, log (FAKE_LGPIO_LOG) and env."""
    pose_port = free_udp_port()
    text = default_config_text()
    for section, key, value in (
            ("pose", "bind", '"127.0.0.1"'),
            ("pose", "port", str(pose_port)),
            ("pose", "start_timeout_s", "600.0"),
            ("pose", "timeout_s", "2.0"),
            ("telemetry", "host", '"127.0.0.1"'),
            ("telemetry", "port", str(free_udp_port())),
            ("safety", "max_consecutive_slips", "1000000")):
        text = set_key(text, section, key, value)
    path = tmp_path / "platform.toml"
    path.write_text(text)
    cfg = load_config(path)                        # the file is valid, and says so
    assert (cfg.pose.port, cfg.pose.bind, cfg.actuator.kind) == (pose_port, "127.0.0.1",
                                                                 "gpio")
    log = tmp_path / "lgpio.log"
    return {"config": path, "pose_port": pose_port, "log": log,
            "env": subprocess_env(log)}


class PoseSender:
    """Pose packets for body 1 at ~250 Hz to 127.0.0.1:port, from a thread."""

    def __init__(self, port: int, pose=HELD):
        self.port = port
        self.pose = pose
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        x, y, th = self.pose
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            seq = 0
            while not self.stop.is_set():
                seq += 1
                s.sendto(pack_pose(1, seq, time.time(), x, y, th), ("127.0.0.1", self.port))
                self.sent += 1
                self.stop.wait(0.004)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(timeout=5)


def start_run(setup, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "flightsw", "run", "--config", str(setup["config"]),
         "--duration", "60", "--no-log", "--no-realtime", *extra],
        cwd=REPO, env=setup["env"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)


def wait_for_open_valve(proc, log, want=lambda calls: bool(open_calls(calls))):
    """Until the log shows what ``want`` looks for (by default: a valve opened, a
    tx_pwm with a duty > 0); fails if the process exits first."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        calls = read_log(log)
        if want(calls):
            return calls
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"flightsw run exited ({proc.returncode}) before the valves "
                        f"opened:\n{out}\n{err}")
        time.sleep(0.02)
    pytest.fail(f"the valves did not open within {WAIT_S} s: {read_log(log)[-5:]}")


def stop(proc):
    if proc.poll() is None:
        proc.kill()
    try:
        proc.communicate(timeout=WAIT_S)
    except (subprocess.TimeoutExpired, ValueError):
        pass
