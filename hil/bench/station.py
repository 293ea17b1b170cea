"""A ground station and its platforms on one machine, over loopback: real
``flightsw daemon`` and ``ground daemon`` processes, ``hil serve`` standing in for each
platform's hardware, and the ``ground`` CLI as a user runs it. The end-to-end tests
and ``hil bench-ground`` are built on it.

Everything lives in one folder (keys, configurations, the platforms' roots, the runs
directory, each process's log); ports are free ones of 127.0.0.1."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

from flightsw.config import default_config, dumps, with_overrides
from flightsw.service import new_key

__all__ = ["Station", "Platform", "free_port", "wait_for", "readline_within", "checkout_wheel"]


def free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def readline_within(proc: subprocess.Popen, timeout: float) -> str:
    """The next line ``proc`` writes on its stdout, waiting at most ``timeout`` s
    (AssertionError after that, or if it exits first): a process that never speaks
    cannot hang its caller."""
    import select

    deadline = time.monotonic() + timeout
    fd = proc.stdout.fileno()
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"no line from {proc.args[:4]} within {timeout:g} s")
        ready, _, _ = select.select([fd], [], [], min(left, 0.5))
        if ready:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                raise AssertionError(f"{proc.args[:4]} exited ({proc.returncode}) "
                                     f"without a line")
            return line


def wait_for(predicate, timeout=30.0, every=0.05, what="the condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = predicate()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


class Platform:
    """One platform: its daemon (``clock``: "lockstep" for a lockstep ``hil serve``,
    "monotonic" for real time) and the flight configuration the ground runs it with
    (valve frames over UDP to ``hil serve``, ``overrides`` on top)."""

    def __init__(self, station: "Station", name: str, clock: str = "lockstep",
                 overrides: dict | None = None):
        self.name = name
        self.dir = station.dir / name
        self.dir.mkdir(parents=True)
        self.key = self.dir / "key"
        self.key.write_text(new_key().hex() + "\n")
        self.key.chmod(0o600)
        self.port = free_port(socket.SOCK_STREAM)
        self.pose_port = free_port()
        self.board_port = free_port()
        self.root = self.dir / "root"
        self.daemon_cfg = self.dir / "daemon.toml"
        self.daemon_cfg.write_text(
            f'[daemon]\nname = "{name}"\nlisten = "127.0.0.1"\nport = {self.port}\n'
            f'key_file = "{self.key}"\nroot = "{self.root}"\nclock = "{clock}"\n'
            f"realtime = false\n")
        cfg = with_overrides(default_config(), **{
            "pose.bind": "127.0.0.1", "pose.port": self.pose_port,
            "pose.allow": ["127.0.0.1"], "actuator.kind": "udp",
            "actuator.udp.port": self.board_port, "actuator.udp.rate_hz": 500.0,
            "actuator.pwm_hz": 500.0, "actuator.min_on_time_s": 0.0,
            "telemetry.log_dir": str(self.dir / "unused"), **(overrides or {})})
        self.flight_cfg = self.dir / "platform.toml"
        self.flight_cfg.write_text(dumps(cfg))
        self.proc = None
        self.serves: list[subprocess.Popen] = []

    def start(self, env=None):
        with open(self.dir / "daemon.log", "ab") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "flightsw", "daemon", "--config", str(self.daemon_cfg)],
                stdout=subprocess.DEVNULL, stderr=err, env=env)
        wait_for(lambda: _port_open(self.port), what=f"{self.name}'s daemon to listen")
        return self

    def serve(self, scenario="off-nominal", duration=60.0, *extra,
              timing="lockstep") -> subprocess.Popen:
        """``hil serve`` for the next run on this platform (its JSON result on stdout)."""
        p = subprocess.Popen(
            [sys.executable, "-m", "hil", "serve", "--config", str(self.flight_cfg),
             "--platform", f"127.0.0.1:{self.pose_port}", "--transport", "udp",
             "--udp-port", str(self.board_port), "--timing", timing, "--scenario", scenario,
             "--duration", str(duration), "--json", "--start-timeout", "120", *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.serves.append(p)
        readline_within(p, 60.0)          # "hil serve: valves on ..." once it is bound
        return p

    def stop(self):
        for p in self.serves + ([self.proc] if self.proc else []):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


class Station:
    def __init__(self, tmp_path: Path, names=("red",), clock: str = "lockstep",
                 overrides: dict | None = None):
        self.dir = Path(tmp_path)
        tmp_path = self.dir
        self.platforms = {n: Platform(self, n, clock, overrides) for n in names}
        self.telemetry_port = free_port()
        self.socket = tmp_path / "ground.sock"
        self.runs = tmp_path / "runs"
        self.config = tmp_path / "ground.toml"
        text = (f'[ground]\nsocket = "{self.socket}"\nruns_dir = "{self.runs}"\n'
                f"telemetry_port = {self.telemetry_port}\n")
        for p in self.platforms.values():
            text += (f'\n[[platform]]\nname = "{p.name}"\naddress = "127.0.0.1"\n'
                     f'port = {p.port}\nkey_file = "{p.key}"\nconfig = "{p.flight_cfg}"\n')
        self.config.write_text(text)
        self.ground_proc = None

    def start(self):
        for p in self.platforms.values():
            p.start()
        self.start_ground()
        return self

    def start_ground(self):
        with open(self.dir / "ground.log", "ab") as err:
            self.ground_proc = subprocess.Popen(
                [sys.executable, "-m", "ground", "--config", str(self.config), "daemon"],
                stdout=subprocess.DEVNULL, stderr=err)
        wait_for(self._serving, what="the ground daemon's socket")
        wait_for(lambda: all(p["connected"] for p in self.call("platforms")["platforms"]),
                 what="the links to the platforms")

    def _serving(self) -> bool:
        with socket.socket(socket.AF_UNIX) as s:
            try:
                s.connect(str(self.socket))
            except OSError:             # not there yet, or a stale one from a killed daemon
                return False
        return True

    def ground(self, *args, check=True, timeout=300, input=None):
        """The `ground` CLI, ``input`` its stdin (text; None: none); returns (exit
        code, stdout, stderr)."""
        p = subprocess.run([sys.executable, "-m", "ground", "--config", str(self.config), *args],
                           capture_output=True, text=True, timeout=timeout,
                           input="" if input is None else input)
        if check and p.returncode != 0:
            raise AssertionError(f"ground {' '.join(args)}: exit {p.returncode}: {p.stderr}")
        return p.returncode, p.stdout, p.stderr

    def call(self, op: str, **params) -> dict:
        """One request on the daemon's socket, as the CLI makes it; the final answer."""
        with socket.socket(socket.AF_UNIX) as s:
            s.connect(str(self.socket))
            f = s.makefile("rwb")
            f.write((json.dumps({"op": op, **params}) + "\n").encode())
            f.flush()
            for line in f:
                msg = json.loads(line)
                if "progress" not in msg:
                    return msg
        raise AssertionError("no answer")

    def stop(self):
        if self.ground_proc is not None and self.ground_proc.poll() is None:
            self.ground_proc.terminate()
            try:
                self.ground_proc.wait(10)
            except subprocess.TimeoutExpired:
                self.ground_proc.kill()
        for p in self.platforms.values():
            p.stop()


def checkout_wheel(dest: Path, source: Path | None = None, version: str | None = None) -> Path:
    """A wheel built from the checkout (or a copy of it; ``version``: the one to give
    it instead of its git history's, ground.cli.build_wheel)."""
    from ground.cli import build_wheel, find_checkout

    checkout = source or find_checkout(Path.cwd()) or find_checkout(Path(__file__).resolve().parent)
    if checkout is None:
        from flightsw.config import ConfigError

        raise ConfigError("--wheel: expected a wheel, or to be run in a flightsw checkout "
                          "to build one, got neither")
    return build_wheel(checkout, dest, version)
