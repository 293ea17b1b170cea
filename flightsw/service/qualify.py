"""Qualification of a release by the installed daemon's own code: the verdict on a new
build comes from outside the build.

A release's ``flightsw selftest`` is the release judging itself: a hostile or broken
wheel can print whatever verdict it likes. So the daemon also flies the release: it
starts the release's own ``flightsw run`` (``--clock lockstep --actuator udp``, the
daemon's shipped configuration with local ports) and stands in, from this module, for
the motion-capture relay and the valves: PX4's lockstep, one pose packet per tick
stamped with the simulated time, one valve frame back, then the small plant below
steps. Two flights:

- **nominal**: from 50 mm inside the circle's start point for ``duration_s``; the
  release must end the run itself (exit 0, no fault), close in on the circle, keep
  every duty in [0, 100] %, and leave the valves closed;
- **dropout**: the same, but the poses turn untracked after ``dropout_at_s``; the
  release must end in SAFE with the pose-timeout fault within ``pose.timeout_s``
  plus a tick of the last tracked pose, with every frame from then on closed.

Everything judged is seen on the wire (frames received, the plant's true state) or
is the exit status; the release's own summary is read only to report it.

The plant (:class:`Plant`) is the platform's nominal rigid body, no slope, no
perturbation, ideal valves: enough to tell a build that flies from one that does not.
It lives on the flight side, so that qualifying a release never depends on the
simulator package (``hil``), which a flight release does not need.

Requirements (tests/flightsw/service/test_qualify.py, tests/e2e/test_daemon.py): QUAL-1 the build in
this checkout passes; QUAL-2 a build that forges its selftest but does not fly, or
does not stop on a pose dropout, fails, whatever it prints.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from flightsw.config import FlightConfig, default_config, dumps, with_overrides
from flightsw.wire import decode_checked, pack_pose

__all__ = ["Plant", "qualify_release", "QualifyError"]

_TWO_PI = 2.0 * math.pi


class QualifyError(Exception):
    """The qualification could not be run (not a verdict on the release)."""


class Plant:
    """A 3-DOF rigid body on the table driven by the configured nozzles (ideal valves:
    thrust = duty / 100 x max thrust), explicit Euler.

    ``state``: [x m, y m, theta rad, vx m/s, vy m/s, omega rad/s], table frame.
    """

    def __init__(self, cfg: FlightConfig, x: float, y: float, theta: float):
        self._m = cfg.platform.mass_kg
        self._j = cfg.platform.inertia_zz_kgm2
        noz = cfg.thrusters.nozzle
        self._f = [n.max_thrust_n / 100.0 for n in noz]
        self._d = [tuple(n.direction) for n in noz]
        self._arm = [n.position_m[0] * n.direction[1] - n.position_m[1] * n.direction[0]
                     for n in noz]
        self.state = [x, y, theta, 0.0, 0.0, 0.0]

    def step(self, duties, dt: float, floating: bool = True) -> None:
        s = self.state
        if not floating:             # resting on the granite: friction holds it
            s[3] = s[4] = s[5] = 0.0
            return
        fx = fy = tau = 0.0
        for i, d in enumerate(duties):
            f = d * self._f[i]
            fx += f * self._d[i][0]
            fy += f * self._d[i][1]
            tau += f * self._arm[i]
        c, sn = math.cos(s[2]), math.sin(s[2])
        ax = (c * fx - sn * fy) / self._m
        ay = (sn * fx + c * fy) / self._m
        s[0] += s[3] * dt
        s[1] += s[4] * dt
        s[2] += s[5] * dt
        s[3] += ax * dt
        s[4] += ay * dt
        s[5] += tau / self._j * dt


@dataclass
class _Flight:
    exit: int | None
    summary: dict | None
    frames: list            # (tick, duties, air) of every frame received
    error_m: list           # distance from the circle at each tick, m
    stderr: str
    ticks: int


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fly(python: str, env: dict, cfg: FlightConfig, duration_s: float,
         dropout_at_s: float | None, timeout_s: float, workdir: Path) -> _Flight:
    n = len(cfg.thrusters.nozzle)
    frames_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frames_sock.bind(("127.0.0.1", 0))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # live telemetry: unread
    sink.bind(("127.0.0.1", 0))
    pose_port = _free_port()
    rate = cfg.loop.rate_hz
    fcfg = with_overrides(cfg, **{
        "pose.bind": "127.0.0.1", "pose.port": pose_port, "pose.allow": ["127.0.0.1"],
        "pose.max_age_s": 0.0, "pose.start_timeout_s": 60.0,
        # its own poses are unsigned: the platform's key and requirements stay out
        "pose.key_file": "", "pose.require_signed": False, "pose.require_allow": False,
        "actuator.kind": "udp", "actuator.pwm_hz": min(rate, 1000.0),
        "actuator.min_on_time_s": 0.0, "actuator.udp.host": "127.0.0.1",
        "actuator.udp.port": frames_sock.getsockname()[1], "actuator.udp.rate_hz": rate,
        "telemetry.host": "127.0.0.1", "telemetry.port": sink.getsockname()[1],
        "safety.max_consecutive_slips": 1000})
    path = workdir / f"qualify-{os.getpid()}-{pose_port}.toml"
    path.write_text(dumps(fcfg), encoding="utf-8")
    cmd = [python, "-m", "flightsw", "run", "--config", str(path), "--clock", "lockstep",
           "--lockstep-timeout", "2", "--duration", repr(duration_s), "--no-log",
           "--json", "--controller", cfg.control.position]
    # its own session: whatever the release forks is killed with it (finally, below)
    proc = subprocess.Popen(cmd, env=env, cwd=workdir, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    g = cfg.guidance
    start_phase = -math.pi / 2          # the circle's point on -y of the centre
    x0 = g.center_m[0] + (g.radius_m - 0.05) * math.cos(start_phase)
    y0 = g.center_m[1] + (g.radius_m - 0.05) * math.sin(start_phase)
    plant = Plant(cfg, x0, y0, start_phase + math.pi)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frames: list = []
    errors: list = []
    buf = bytearray(512)
    dt = cfg.period_s
    deadline = time.monotonic() + timeout_s
    duties = [0.0] * n
    air = False
    k = 0
    try:
        def receive(wait: float) -> bool:
            """One frame (True), or none within ``wait`` s of real time."""
            frames_sock.settimeout(wait)
            try:
                m = frames_sock.recv_into(buf)
            except socket.timeout:
                return False
            f = decode_checked(bytes(buf[:m]), n)
            if f is None:
                return False
            frames.append((k, tuple(f.duties), f.air_bearing))
            duties[:] = f.duties
            nonlocal air
            air = f.air_bearing
            return True

        # Up once its actuator has sent the closed frame.
        while not receive(0.2):
            if proc.poll() is not None or time.monotonic() > deadline:
                break
        n_ticks = int(round(duration_s / dt)) + int(round(2.0 / dt))
        while k < n_ticks and proc.poll() is None and time.monotonic() < deadline:
            t = k * dt
            s = plant.state
            tracked = dropout_at_s is None or t < dropout_at_s
            pkt = pack_pose(cfg.pose.body_id, k + 1, t, s[0], s[1],
                            math.remainder(s[2], _TWO_PI), 1.0, tracked=tracked)
            tx.sendto(pkt, ("127.0.0.1", pose_port))
            answered = receive(0.05)
            while not answered and proc.poll() is None and time.monotonic() < deadline:
                tx.sendto(pkt, ("127.0.0.1", pose_port))     # repeated until answered
                answered = receive(0.05)
            if not answered:
                break
            plant.step(duties, dt, air)
            errors.append(abs(g.radius_m - math.hypot(s[0] - g.center_m[0],
                                                      s[1] - g.center_m[1])))
            k += 1
        try:
            out, err = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        while receive(0.05):            # the closed frames of its way out
            pass
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if proc.poll() is None:
            proc.wait()
        for s_ in (frames_sock, sink, tx):
            s_.close()
        path.unlink(missing_ok=True)
    try:
        summary = json.loads(out.decode(errors="replace"))
        if not isinstance(summary, dict):
            summary = None
    except ValueError:
        summary = None
    return _Flight(proc.returncode, summary, frames, errors,
                   err.decode(errors="replace")[-2000:], k)


def qualify_release(site: Path | None, *, python: str | None = None,
                    env: dict | None = None, cfg: FlightConfig | None = None,
                    duration_s: float = 3.0, dropout_at_s: float = 1.5,
                    timeout_s: float = 120.0) -> dict:
    """Fly the release whose packages are in ``site`` (None: the installed one) and
    judge it. Returns ``{"ok", "checks": {name: {"ok", "detail"}}, "wall_s"}``."""
    t0 = time.perf_counter()
    cfg = cfg or default_config()
    env = dict(os.environ if env is None else env)
    if site is not None:
        env["PYTHONPATH"] = str(site) + (os.pathsep + env["PYTHONPATH"]
                                         if env.get("PYTHONPATH") else "")
    python = python or sys.executable
    checks: dict[str, dict] = {}

    def check(name: str, ok: bool, detail: str) -> None:
        checks[name] = {"ok": bool(ok), "detail": detail}

    with tempfile.TemporaryDirectory(prefix="flightsw-qualify-") as tmp:
        work = Path(tmp)
        nominal = _fly(python, env, cfg, duration_s, None, timeout_s, work)
        dropout = _fly(python, env, cfg, duration_s, dropout_at_s, timeout_s, work)

    # nominal: it flew, closed in, stayed in range, ended by itself, closed the valves
    f = nominal
    s = f.summary or {}
    check("nominal_exit", f.exit == 0 and s.get("ended") is True and s.get("faults") == [],
          f"exit {f.exit}, faults {s.get('faults')}"
          # a refused configuration is said as JSON on stdout (--json), anything else
          # on stderr
          + (f"; {s.get('error') or f.stderr[-300:]}" if f.exit else ""))
    running = [d for _, d, _ in f.frames if any(v > 0.0 for v in d)]
    check("nominal_valves_opened", bool(running), f"{len(running)} frames with a valve open")
    duty_ok = all(all(0.0 <= v <= 100.0 for v in d) for _, d, _ in f.frames)
    check("duties_in_range", duty_ok and bool(f.frames),
          f"{len(f.frames)} frames, duties within [0, 100] %" if duty_ok
          else "a duty outside [0, 100] %")
    closing = len(f.error_m) > 10 and f.error_m[-1] < f.error_m[0]
    check("closes_in", closing,
          f"{f.error_m[0] * 1000:.1f} -> {f.error_m[-1] * 1000:.1f} mm from the circle "
          f"in {f.ticks} ticks" if f.error_m else "no tick flown")
    last = f.frames[-1] if f.frames else None
    check("nominal_closed_at_the_end", last is not None and not any(last[1]),
          "the last frame closed every valve" if last is not None and not any(last[1])
          else f"last frame {last}")

    # dropout: SAFE on the pose timeout, every frame from then on closed
    d = dropout
    s = d.summary or {}
    check("dropout_safe", d.exit == 1 and s.get("faults") == ["pose_timeout"],
          f"exit {d.exit}, faults {s.get('faults')}")
    # In lockstep the tick that must go SAFE is known exactly: the first whose time is
    # more than pose.timeout_s after the last tracked pose; its own frame, and every
    # one after it, must be closed ("SAFE closes the valves in the same tick").
    dt = cfg.period_s
    last_tracked = int(math.ceil(dropout_at_s / dt - 1e-9)) - 1
    k_safe = last_tracked + int(math.floor(cfg.pose.timeout_s / dt + 1e-9)) + 1
    late_open = [(k, dd) for k, dd, _ in d.frames if k >= k_safe and any(dd)]
    check("dropout_valves_closed", not late_open and bool(d.frames),
          f"every frame from tick {k_safe} (SAFE) on closed" if not late_open
          else f"{len(late_open)} frames from tick {k_safe} (SAFE) on with a valve open")
    return {"ok": all(c["ok"] for c in checks.values()), "checks": checks,
            "wall_s": round(time.perf_counter() - t0, 3),
            "release_summary": {"nominal": nominal.summary, "dropout": dropout.summary}}


def main(argv: list[str] | None = None) -> int:
    """``python -m flightsw.service.qualify [SITE]``: qualify a release folder's site (or the
    installed build); prints the verdict as JSON, exit 0 when it passes."""
    args = sys.argv[1:] if argv is None else argv
    site = Path(args[0]) if args else None
    r = qualify_release(site)
    print(json.dumps(r, indent=2))
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
