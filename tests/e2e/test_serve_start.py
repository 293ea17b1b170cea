"""How `hil serve` starts, and how it says that nothing came (hil.wire.serve, hil.cli).

- The simulator's clock (and with it the scenario) starts at the flight loop's first
  valve frame with the air bearing on (ARMED or later), never at the closed frames of
  a `flightsw valves-off` or of an actuator being made (air bearing off): a valves-off
  run on the bench before the flight must not start a simulation that the flight then
  joins late. Here a real `flightsw valves-off` process sends its burst to the board's
  port (UDP, and the board's pseudo-terminal) before the shim runs, so what the shim
  reads is decided before it starts: no timing in the outcome.
- The start timeout (`--start-timeout S`) expiring with no flight is a failure a script
  can see: exit status 1 and one line (JSON with --json), not exit 0 and a report.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from flightsw.config import default_config, dumps, with_overrides
from flightsw.wire import FrameWriter
from hil.model.scenario import builtin_scenarios
from hil.wire.board import Board
from hil.wire.serve import Shim
from daemon_kit import free_udp_port  # tests/e2e: the one free-port helper

N = 8     # the shipped configuration's nozzles


def valves_off_into(board: Board, tmp_path) -> None:
    """A real `flightsw valves-off` whose actuator is the board's end (its closed frames
    are then queued there: a datagram each, or bytes on the pseudo-terminal)."""
    if board.transport == "udp":
        over = {"actuator.udp.host": board.address[0], "actuator.udp.port": board.address[1]}
    else:
        over = {"actuator.serial.device": board.device, "actuator.serial.framing": "checked"}
    cfg = tmp_path / "platform.toml"
    cfg.write_text(dumps(with_overrides(default_config(), **over)))
    p = subprocess.run([sys.executable, "-m", "flightsw", "valves-off", "--config", str(cfg),
                        "--actuator", board.transport], capture_output=True, text=True,
                       timeout=120)
    assert (p.returncode, p.stdout, p.stderr) == (0, f"valves closed ({board.transport})\n", "")


def shim_for(board: Board) -> Shim:
    """The shim as `hil serve --timing realtime --start-timeout 0.3` makes it."""
    return Shim(default_config(), builtin_scenarios()["nominal"], board,
                ("127.0.0.1", free_udp_port()), timing="realtime", start_timeout_s=0.3,
                start_on_frame=True, until_flight_ends=True)


# the closed frames a valves-off sends: one when the actuator is made, three on close
# (flightsw.io.actuators). On the pseudo-terminal the close's flush of what the port has
# not sent yet (stale commands) races the kernel's handing of the first frame to the
# master side: that one arrives or not (4 or 3 frames; 3 in 3 of 20 tries here).
BURST = {"udp": (4,), "serial": (3, 4)}


@pytest.mark.parametrize("transport", ["udp", "serial"])
def test_a_valves_off_burst_starts_no_clock(tmp_path, transport):
    board = Board(N, transport)
    try:
        valves_off_into(board, tmp_path)
        res = shim_for(board).run()
    finally:
        board.close()
    # every frame of the burst was read, and none started anything (before: the clock
    # started at the first, and the shim then flew 2.5 s of "flight" after the last)
    assert res.frames in BURST[transport] and res.bad_frames == 0
    assert (res.ended, res.ticks, res.poses_sent) == ("no frame from the flight code", 0, 0)
    assert board.latest == [0.0] * (N + 1)           # valves closed, air bearing off


def test_the_first_frame_with_the_air_bearing_on_starts_it(tmp_path):
    """The same burst, then one frame as the flight loop sends it from ARMED (valves
    closed, air bearing on): the clock starts there, and the shim serves until the
    frames have stopped for the board's watchdog plus 0.5 s (2.5 s: 1250 ticks)."""
    board = Board(N, "udp")
    try:
        valves_off_into(board, tmp_path)
        armed = FrameWriter("checked", N)
        armed.fill([0.0] * N, True)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(bytes(armed.buffer), board.address)
        shim = shim_for(board)
        res = shim.run()
    finally:
        board.close()
    assert res.frames == 4 + 1 and res.bad_frames == 0
    assert res.ended == "flight ended"
    # the deadlines t = 0 .. 2.5 s (1251) flown or skipped as slips (a stall over the
    # end skips past it: more), from the frame's time 0 to 2.5 s of silence after it
    assert res.ticks <= 1251 <= res.ticks + shim.loop_stats["slips"]
    assert res.poses_sent == res.ticks
    assert res.valves[0].tolist() == [0.0] * N + [1.0]


def hil_serve(*args):
    return subprocess.run([sys.executable, "-m", "hil", "serve", "--platform",
                           f"127.0.0.1:{free_udp_port()}", "--transport", "udp", *args],
                          capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("timing", ["realtime", "lockstep"])
def test_no_flight_within_the_start_timeout_is_exit_status_1(timing):
    port = free_udp_port()
    p = hil_serve("--udp-port", str(port), "--timing", timing, "--start-timeout", "0.5")
    frame = "valve frame with the air bearing on" if timing == "realtime" else "valve frame"
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert p.stdout.splitlines() == [
        f"hil serve: valves on udp 127.0.0.1:{port} (checked framing); poses to "
        f"{p.args[5]}; {timing}, ideal valves; scenario nominal; waiting for the flight "
        f"code's first valve frame"]
    assert p.stderr.splitlines() == [
        f"hil serve: no flight within --start-timeout 0.5 s: no {frame} came to "
        f"udp 127.0.0.1:{port}"]


def test_no_flight_with_json_is_one_json_object_and_exit_status_1():
    port = free_udp_port()
    p = hil_serve("--udp-port", str(port), "--timing", "realtime", "--start-timeout", "0.5",
                  "--json")
    assert p.returncode == 1, (p.stdout, p.stderr)
    # the waiting line (the sign that the board is bound, read by hil.bench.station),
    # then the error as one JSON object on a line of its own; nothing on stderr
    waiting, error, *rest = p.stdout.splitlines()
    assert waiting.startswith(f"hil serve: valves on udp 127.0.0.1:{port} ") and rest == []
    assert json.loads(error) == {
        "ok": False, "code": "no_flight",
        "error": f"no flight within --start-timeout 0.5 s: no valve frame with the air "
                 f"bearing on came to udp 127.0.0.1:{port}"}
    assert p.stderr == ""
