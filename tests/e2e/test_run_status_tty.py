"""`flightsw run` shows its state on a terminal, and only there (flightsw.host.status).

STATUS-1: with stderr a pseudo-terminal (os.openpty; the run a real process whose stderr
is the slave) the run shows "waiting for poses on ADDRESS:PORT" while ARMED, then
"flying t / duration s, error e mm" as it flies (rewritten in place), then erases the
line; the summary follows on stdout. STATUS-2: with stderr a pipe, no status line and
no carriage return at all. (Before, `flightsw run` printed nothing while it waited or
flew.) STATUS-3: a terminal that stops reading while the run flies (the pty filled
and nobody reading it, or output stopped by XOFF: Ctrl-S) never holds the run's end
up: it ends, its log closed and whole, its summary printed (it blocked for good on the
line's erase, the log still open). STATUS-5: while the loop runs SCHED_FIFO (the
real-time set-up, where permitted: skipped where refused), the status thread runs
SCHED_OTHER (it is started before the set-up; started after, it inherits SCHED_FIFO).

The test plays the relay (pose packets of a platform held 30 mm off the circle's
start point, from 127.0.0.1) and the valves (a UDP socket that takes the frames)."""

from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time

import pytest

from pty_kit import NEVER, read_until

from flightsw.config import default_config_text
from flightsw.io import read_log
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


def start_flight(cfg, stderr, *more):
    return subprocess.Popen([sys.executable, "-m", "flightsw", "run", "--config", str(cfg),
                             "--duration", "2", "--controller", "pd",
                             *(more or ("--no-log",))],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=stderr)


def fill(slave_name: str) -> int:
    """Write into the terminal through a non-blocking description of our own until it
    takes nothing more (nobody reads it); the bytes it took."""
    fd = os.open(slave_name, os.O_WRONLY | os.O_NONBLOCK | os.O_NOCTTY)
    n = 0
    try:
        while True:
            try:
                n += os.write(fd, b"." * 256)
            except BlockingIOError:
                return n
    finally:
        os.close(fd)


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
        # the poses come once the run says it waits for them; then read to its end
        if read_until(master, proc, b"waiting for poses on 127.0.0.1:%d" % pose_port, term):
            relay.go.set()
        read_until(master, proc, NEVER, term)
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


@pytest.mark.parametrize("how", ["full", "xoff"])
def test_a_terminal_that_stops_reading_never_holds_the_run_up(tmp_path, how):
    """STATUS-3: lines go out while it is read; once it flies the terminal stops
    reading (its buffer filled and left unread, or XOFF sent as Ctrl-S does); the run
    still ends with exit status 0, its summary printed and its log closed and whole.
    (--no-realtime: a warning of the set-up would go to the same stopped terminal.)"""
    pose_port, valves = free_udp().getsockname()[1], free_udp()
    relay = Relay(pose_port)
    relay.go.set()
    master, slave = os.openpty()
    name = os.ttyname(slave)
    logs = tmp_path / "logs"
    logs.mkdir()
    proc = start_flight(flight_config(tmp_path, pose_port, valves.getsockname()[1]), slave,
                        "--no-realtime", "--log-dir", str(logs), "--json")
    os.close(slave)
    term = bytearray()
    try:
        assert read_until(master, proc, b"flying", term), term   # lines went out
        if how == "full":
            assert fill(name) > 0
        else:
            os.write(master, b"\x13")        # XOFF (^S): the terminal's output stopped
        # nobody reads it from here on: the run must end by itself
        try:
            out, _ = proc.communicate(timeout=60)      # a hang guard, not a measured time
        except subprocess.TimeoutExpired:
            pytest.fail(f"flightsw run never ended on a terminal that stopped reading ({how})")
    finally:
        relay.stop.set()
        valves.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    assert proc.returncode == 0
    s = json.loads(out)
    assert s["ended"] and s["faults"] == [] and s["cleanup_errors"] == []
    log = read_log(s["log"])                  # closed: every record, the last block too
    assert log.records.shape[0] == s["ticks"] > 0
    assert s["log_dropped_records"] == 0


def test_the_status_thread_keeps_ordinary_scheduling_while_the_loop_runs_fifo(tmp_path):
    """STATUS-5: read per thread (sched_getscheduler of each task) while it flies with
    the real-time set-up; the status thread is found by its name (flightsw-status)."""
    pose_port, valves = free_udp().getsockname()[1], free_udp()
    relay = Relay(pose_port)
    relay.go.set()
    master, slave = os.openpty()
    proc = start_flight(flight_config(tmp_path, pose_port, valves.getsockname()[1]), slave,
                        "--no-log", "--json")
    os.close(slave)
    term = bytearray()
    seen = {}
    try:
        assert read_until(master, proc, b"flying", term), term
        for tid in os.listdir(f"/proc/{proc.pid}/task"):
            try:
                with open(f"/proc/{proc.pid}/task/{tid}/comm") as f:
                    comm = f.read().strip()
                seen[int(tid)] = (comm, os.sched_getscheduler(int(tid)),
                                  os.sched_getparam(int(tid)).sched_priority)
            except (FileNotFoundError, ProcessLookupError):
                pass                          # a thread that just ended
        read_until(master, proc, NEVER, term)      # read on to the run's end
        out, _ = proc.communicate(timeout=60)
    finally:
        relay.stop.set()
        valves.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    assert proc.returncode == 0
    s = json.loads(out)
    fifo = s["realtime"]["sched_fifo"]
    if not fifo["ok"]:
        pytest.skip(f"SCHED_FIFO refused here: {fifo['detail']}")
    prio = int(fifo["detail"].split()[-1])             # "priority 80"
    assert seen[proc.pid][1:] == (os.SCHED_FIFO, prio), seen     # the loop (main thread)
    status = [v for v in seen.values() if v[0] == "flightsw-status"]
    assert status == [("flightsw-status", os.SCHED_OTHER, 0)], seen
