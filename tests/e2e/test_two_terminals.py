"""The README's two-terminal recipe (`hil serve` in one, `flightsw run` in the other),
as two real processes, in either order (the flight first: within its
pose.start_timeout_s) and with a wait between them (hil.wire.serve).

The commands are read from README.md (the block under "Two terminals do the same by
hand") and run as written, with three changes a shared test machine needs: free ports
in place of 25000/25001 (in the commands and in platform.toml alike), a 5 s
`run.duration_s` in platform.toml (made with `flightsw config show`, as the README says),
and `safety.max_consecutive_slips` raised (this machine's stalls are not the point).

Before, the simulator counted its duration from its own start and the flight from its
first pose: a simulator started first stopped sending before the flight's end, which
ended in `pose_timeout`; and without `--duration` it served the shipped 180 s whatever
the flight did. Now its clock starts at the flight's first valve frame and it serves
until the flight has ended.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.bench.station import readline_within
from daemon_kit import free_udp_port  # tests/e2e: the one free-port helper

README = Path(__file__).resolve().parents[2] / "README.md"
FLIGHT_S = 5.0


def recipe() -> tuple[list[str], list[str]]:
    """The two commands of the README's recipe, as written there."""
    text = README.read_text(encoding="utf-8")
    at = text.index("hil serve --platform 127.0.0.1:25000")
    serve, flight = text[at:].splitlines()[:2]
    assert flight.startswith("flightsw run "), flight
    return shlex.split(serve), shlex.split(flight)


def udp_bound(port: int) -> bool:
    """Whether some process has a UDP socket bound to ``port`` (from /proc/net/udp,
    without touching the port)."""
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        local = line.split()[1]
        if int(local.rpartition(":")[2], 16) == port:
            return True
    return False


class Recipe:
    def __init__(self, tmp_path: Path):
        self.cwd = tmp_path
        self.pose, self.valves = free_udp_port(), free_udp_port()
        serve, flight = recipe()
        ports = {"127.0.0.1:25000": f"127.0.0.1:{self.pose}", "25001": str(self.valves)}
        self.serve = [sys.executable, "-m", "hil"] + [ports.get(a, a) for a in serve[1:]]
        self.flight = [sys.executable, "-m", "flightsw"] + flight[1:]
        assert "--udp-port" in self.serve and "--actuator" in self.flight
        # platform.toml as the README makes it, then edited as a user would
        text = subprocess.run([sys.executable, "-m", "flightsw", "config", "show"],
                              capture_output=True, text=True, check=True).stdout
        for a, b in {"duration_s = 180.0": f"duration_s = {FLIGHT_S}",
                     "port = 25000": f"port = {self.pose}",
                     "port = 25001": f"port = {self.valves}",
                     "max_consecutive_slips = 5": "max_consecutive_slips = 1000000"}.items():
            assert a in text, a
            text = text.replace(a, b)
        (tmp_path / "platform.toml").write_text(text)
        self.procs: list[subprocess.Popen] = []

    def start(self, cmd):
        p = subprocess.Popen(cmd, cwd=self.cwd, stdin=subprocess.DEVNULL,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        return p

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.fixture
def bench(tmp_path):
    r = Recipe(tmp_path)
    yield r
    r.close()


def flight_ended_normally(flight: subprocess.Popen) -> str:
    out, err = flight.communicate(timeout=120)
    assert flight.returncode == 0, (out, err)
    first = out.splitlines()[0]
    assert first.endswith("safe at the end of the run, faults: none"), out
    assert "pose_timeout" not in out
    assert re.search(rf"ran {FLIGHT_S:.1f} s, ", out), out
    return out


def serve_reported(serve: subprocess.Popen, ended: tuple[str, ...]) -> str:
    out, err = serve.communicate(timeout=60)
    assert serve.returncode == 0, (out, err)
    assert "Traceback" not in err
    last = out.splitlines()[-1]
    m = re.fullmatch(r"hil serve: (.+) after (\d+) ticks; tracking error: max n/a \(steady "
                     r"state starts at 30 s; run >= 30 s\); (\d+) frames \(0 bad\), "
                     r"0 watchdog trips", last)
    assert m, out
    assert m.group(1) in ended, last
    # it flew at least the flight's run, on the simulator's 500 Hz
    assert int(m.group(2)) >= FLIGHT_S * 500 and int(m.group(3)) >= FLIGHT_S * 500
    return last


@pytest.mark.parametrize("duration", [None, "5"], ids=["as-written", "with-duration-5"])
def test_serve_first_then_the_flight_after_a_wait(bench, duration):
    """`hil serve` first (as written, and with the flight's own duration given to it),
    the flight 2 s later: the flight flies its whole run, the simulator stops when the
    flight has ended (before: with `--duration 5` the flight ended in pose_timeout;
    as written the simulator went on for the shipped 180 s)."""
    serve = bench.start(bench.serve + (["--duration", duration] if duration else []))
    first = readline_within(serve, 60)
    assert first.startswith("hil serve: valves on udp 127.0.0.1:") and "waiting" in first
    time.sleep(2.0)              # the user, between two terminals
    flight = bench.start(bench.flight)
    flight_ended_normally(flight)
    serve_reported(serve, ("flight ended",) if duration is None
                   else ("flight ended", "duration"))


def test_the_flight_first_then_serve_within_its_pose_wait(bench):
    """`flightsw run` first (it waits ARMED, up to pose.start_timeout_s = 10 s), then
    `hil serve` as written: the same normal end on both sides."""
    flight = bench.start(bench.flight)
    deadline = time.monotonic() + 30
    while not udp_bound(bench.pose):      # the flight's pose socket: it is ARMED
        assert flight.poll() is None, flight.communicate()
        assert time.monotonic() < deadline, "the flight never bound its pose port"
        time.sleep(0.05)
    time.sleep(1.0)              # the user, between two terminals
    serve = bench.start(bench.serve)
    flight_ended_normally(flight)
    serve_reported(serve, ("flight ended",))


def test_a_capped_simulator_outlasts_a_flight_whose_first_pose_comes_late(bench):
    """`hil serve --duration 5` (the flight's own duration) with the motion capture
    silent for the first second (`--dropout 0:1 --dropout-silent`): the simulator's
    clock starts at the flight's first frame, the flight's run at its first pose, 1 s
    later. The cap is the duration plus FLIGHT_START_MARGIN_S (2 s) from that frame, so
    the simulator still sends poses to the flight's end (6 s) and stops at its cap (7 s,
    before the 2.5 s of silence after the flight that would end it otherwise). Without
    the margin it stopped at 5 s and the flight ended in pose_timeout."""
    serve = bench.start(bench.serve + ["--duration", str(FLIGHT_S), "--dropout", "0:1",
                                       "--dropout-silent"])
    assert "waiting" in readline_within(serve, 60)
    flight = bench.start(bench.flight)
    flight_ended_normally(flight)
    last = serve_reported(serve, ("duration",))
    # 7 s at 500 Hz from the first frame, to the tick (the cap is counted in ticks)
    assert " after 3501 ticks; " in last, last
