"""`flightsw run` shows its state on a terminal, and only there (flightsw.host.status).

STATUS-1: with stderr a pseudo-terminal (os.openpty; the run a real process whose stderr
is the slave) the run shows "waiting for poses on ADDRESS:PORT" while ARMED, then
"flying t / duration s, error e mm" as it flies (rewritten in place), then erases the
line; the summary follows on stdout. STATUS-2: with stderr a pipe, no status line and
no carriage return at all. (Before, `flightsw run` printed nothing while it waited or
flew.)

The test plays the relay (pose packets of a platform held 30 mm off the circle's
start point, from 127.0.0.1) and the valves (a UDP socket that takes the frames)."""

from __future__ import annotations

import math
import os
import re
import select
import socket
import subprocess
import sys
import threading
import time

from flightsw.config import default_config_text
from flightsw.wire import pack_pose


def free_udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def flight_config(tmp_path, pose_port: int, valves_port: int):
    text = default_config_text()
    for a, b in {'kind = "gpio" ': 'kind = "udp"  ', "port = 25000": f"port = {pose_port}",
                 "port = 25001": f"port = {valves_port}", 'bind = "0.0.0.0"': 'bind = "127.0.0.1"',
                 "allow = []": 'allow = ["127.0.0.1"]',
                 # a shared machine: no SAFE on its stalls
                 "max_consecutive_slips = 5": "max_consecutive_slips = 1000000"}.items():
        assert a in text, a
        text = text.replace(a, b)
    path = tmp_path / "platform.toml"
    path.write_text(text)
    return path


class Relay:
    """Pose packets at 500 Hz to ``port`` once ``go`` is set, until ``stop``."""

    def __init__(self, port: int):
        self.port = port
        self.go = threading.Event()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k = 0
        self.go.wait()
        while not self.stop.is_set():
            k += 1
            tx.sendto(pack_pose(1, k, time.time(), 1.752, 0.406 - 0.03, math.pi / 2),
                      ("127.0.0.1", self.port))
            time.sleep(0.002)
        tx.close()


def start_flight(cfg, stderr):
    return subprocess.Popen([sys.executable, "-m", "flightsw", "run", "--config", str(cfg),
                             "--duration", "2", "--no-log", "--controller", "pd"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=stderr)


def test_on_a_terminal_the_run_shows_its_state(tmp_path):
    """STATUS-1 (with the real-time set-up asked for: the status thread keeps ordinary
    scheduling, wherever the set-up is refused or not)."""
    pose_port, valves = free_udp().getsockname()[1], free_udp()
    relay = Relay(pose_port)
    master, slave = os.openpty()
    proc = start_flight(flight_config(tmp_path, pose_port, valves.getsockname()[1]), slave)
    os.close(slave)
    term = bytearray()
    try:
        while True:
            ready, _, _ = select.select([master], [], [], 1.0)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:            # EIO: the run has closed its end
                    break
                if not chunk:
                    break
                term += chunk
                # the poses come once the run says it waits for them
                if b"waiting for poses on 127.0.0.1:%d" % pose_port in term:
                    relay.go.set()
            elif proc.poll() is not None:
                break
        summary = proc.stdout.read().decode()
        assert proc.wait(timeout=60) == 0, (summary, term)
    finally:
        relay.go.set()
        relay.stop.set()
        os.close(master)
        valves.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = term.decode("ascii", "replace")
    lines = [x for x in re.split(r"\r\x1b\[K", text)]
    waiting = [x for x in lines if x.startswith(f"waiting for poses on 127.0.0.1:{pose_port} "
                                                f"(ARMED, ")]
    flying = [re.fullmatch(r"flying (\d+\.\d) / 2 s, error (\d+\.\d) mm", x) for x in lines]
    flying = [(float(m.group(1)), float(m.group(2))) for m in flying if m]
    assert waiting, text[-600:]
    assert len(flying) >= 3, text[-600:]             # 2 s at four lines a second
    times = [t for t, _ in flying]
    assert times == sorted(times) and 0.0 <= times[0] and times[-1] <= 2.0
    assert all(0.0 <= e <= 100.0 for _, e in flying)   # held 30 mm off the circle
    assert text.index("waiting") < text.index("flying")
    assert text.endswith("\r\x1b[K")                 # erased: the summary starts clean
    assert summary.startswith("run ") and "faults: none" in summary
    assert "\r" not in summary


def test_into_a_pipe_the_run_is_quiet(tmp_path):
    """STATUS-2."""
    pose_port, valves = free_udp().getsockname()[1], free_udp()
    relay = Relay(pose_port)
    relay.go.set()
    proc = start_flight(flight_config(tmp_path, pose_port, valves.getsockname()[1]),
                        subprocess.PIPE)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        relay.stop.set()
        valves.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert b"\r" not in err and b"waiting for poses" not in err and b"flying" not in err
    assert b"\x1b[" not in err
    assert out.startswith(b"run ") and b"faults: none" in out
