"""``hil bench-run``: one whole bench run over the wire, in one command.

1. The board's end of the transport is opened (a pseudo-terminal, or a UDP port).
2. A flight configuration for the bench is written: the given one (default: the
   shipped Table 4.1) with the pose input on loopback, the actuator pointed at the
   board, telemetry to a local port. For ideal valves the valve PWM runs at the loop
   rate with no minimum on-time, so the valves follow allocation tick by tick, as in
   the in-process runner; for ``--valves pwm`` the configuration's (or ``--pwm-hz``)
   frequency and minimum on-time apply. In lockstep, frames go out every tick.
3. An unmodified ``flightsw run`` process starts on it (``--clock lockstep`` in
   lockstep), and the shim (:mod:`hil.wire.serve`) flies the scenario against it.
4. When both are done, the flight summary, the flight's onboard log and the shim's
   log (the true state) are in the output folder, and the tracking error is scored
   from the shim's true state.

A real bench replaces only the board's end (``--device /dev/ttyUSB0``) and the
platform's address.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

from flightsw.config import FlightConfig, dumps, with_overrides

from hil.wire.board import Board
from hil.model.scenario import PoseNoise, Scenario
from hil.wire.serve import Shim

__all__ = ["bench_run", "bench_config"]


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def bench_config(base: FlightConfig, *, transport: str, framing: str, board: Board,
                 pose_port: int, telemetry_port: int, timing: str, valves: str,
                 pwm_hz: float | None) -> FlightConfig:
    """The flight configuration of a bench run (see the module docstring)."""
    rate = base.loop.rate_hz
    over = {"pose.bind": "127.0.0.1", "pose.port": pose_port, "pose.allow": ["127.0.0.1"],
            "pose.max_age_s": 0.0, "actuator.kind": transport,
            "telemetry.host": "127.0.0.1", "telemetry.port": telemetry_port}
    if transport == "serial":
        over["actuator.serial.device"] = board.device
        over["actuator.serial.framing"] = framing
        if timing == "lockstep":
            # one frame per tick; a pseudo-terminal ignores the baud, a real port needs it
            over["actuator.serial.baud"] = max(base.actuator.serial.baud, 460800)
            over["actuator.serial.rate_hz"] = rate
    else:
        over["actuator.udp.host"], over["actuator.udp.port"] = board.address
        if timing == "lockstep":
            over["actuator.udp.rate_hz"] = rate
    if valves == "ideal":
        over["actuator.pwm_hz"] = rate
        over["actuator.min_on_time_s"] = 0.0
    elif pwm_hz is not None:
        over["actuator.pwm_hz"] = pwm_hz
    return with_overrides(base, **over)


def bench_run(base: FlightConfig, scenario: Scenario, controller: str, *,
              transport: str = "udp", framing: str = "checked", timing: str = "lockstep",
              valves: str = "ideal", pwm_hz: float | None = None,
              duration_s: float | None = None, out_dir: Path, noise: PoseNoise | None = None,
              seed: int = 0, latency_s: float = 0.0, drop: float = 0.0, dropouts=(),
              dropout_silent: bool = False, device: str | None = None,
              run_id: str | None = None, on_start=None, timeout_s: float | None = None,
              progress=None, ports: tuple[int, int, int] | None = None,
              garbage: float = 0.0, busy_poll: bool = False) -> dict:
    """Run one bench run; returns its summary (the ``--json`` document).

    ``busy_poll`` (lockstep over UDP): both the shim and the flight process spin on
    their sockets instead of sleeping (two cores busy; the round trip without two
    wake-ups). ``ports``: (pose, telemetry, UDP board) ports to use instead of free
    ones picked now; the flight log holds the configuration's text, so two runs whose logs are to
    match byte for byte need the same ports.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = len(base.thrusters.nozzle)
    pose_port, tel_port, board_port = ports if ports else (free_port(), free_port(), 0)
    board = Board(n, transport, framing, device=device, udp_port=board_port,
                  garbage=garbage, seed=seed, busy_poll=busy_poll)
    cfg = bench_config(base, transport=transport, framing=framing, board=board,
                       pose_port=pose_port, telemetry_port=tel_port, timing=timing,
                       valves=valves, pwm_hz=pwm_hz)
    cfg_path = out_dir / "flight.toml"
    cfg_path.write_text(dumps(cfg), encoding="utf-8")
    duration = duration_s if duration_s is not None else scenario.duration(cfg)
    run_id = run_id or f"{scenario.name}-{controller}"
    flight_logs = out_dir / "flight"
    for old in (flight_logs / f"{run_id}.fswlog", out_dir / "shim.fswlog"):
        old.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "flightsw", "run", "--config", str(cfg_path),
           "--controller", controller, "--duration", repr(duration), "--run-id", run_id,
           "--log-dir", str(flight_logs), "--json"]
    if timing == "lockstep":
        cmd += ["--clock", "lockstep", "--no-realtime"] + (["--busy-poll"] if busy_poll else [])
    say = progress or (lambda line: None)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # In real time the flight's run starts at its first pose, a little after the shim
    # starts: the shim flies on until the flight process has ended.
    shim_duration = duration if timing == "lockstep" else duration + 2.0
    shim = Shim(cfg, scenario, board, ("127.0.0.1", pose_port), timing=timing, valves=valves,
                duration_s=shim_duration, latency_s=latency_s, noise=noise, drop=drop,
                dropouts=dropouts, dropout_silent=dropout_silent, seed=seed,
                log=out_dir / "shim.fswlog", alive=lambda: proc.poll() is None)
    if on_start is not None:
        on_start(proc, shim)
    say(f"{scenario.name} {controller}: {timing} over {transport}"
        f"{' (' + framing + ')' if transport == 'serial' else ''}, {valves} valves"
        + (f", board at {board.device}" if board.device else ""))
    try:
        result = shim.run()
        try:
            stdout, stderr = proc.communicate(timeout=timeout_s or 30.0 + duration)
        except subprocess.TimeoutExpired:
            proc.kill()
            stdout, stderr = proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        board.close()
    wall = time.perf_counter() - t0
    try:
        flight = json.loads(stdout)
    except json.JSONDecodeError:
        flight = {"error": (stderr or stdout).strip().splitlines()[-1:] or ["no summary"]}
    m = result.metrics
    flying = result.error_m[(result.t >= 15.0) & (result.t <= duration)]

    def r3(x):
        return None if x != x else round(x, 3)

    summary = {
        "scenario": scenario.name, "controller": controller, "transport": transport,
        "framing": framing if transport == "serial" else "checked", "timing": timing,
        "valves": valves, "pwm_hz": cfg.actuator.pwm_hz,
        "steady_max_mm": r3(m.steady.max_mm), "steady_rms_mm": r3(m.steady.rms_mm),
        "steady_mean_mm": r3(m.steady.mean_mm), "transient_max_mm": r3(m.transient.max_mm),
        "after_transient_max_mm": r3(float(flying.max() * 1000.0)) if flying.size else None,
        "wall_s": round(wall, 3), "ticks": result.ticks, "shim_ended": result.ended,
        "flight_exit": proc.returncode, "flight_state": flight.get("state"),
        "flight_faults": flight.get("faults"), "flight_ticks": flight.get("ticks"),
        "slips": flight.get("slips"), "lateness_p99_us": flight.get("lateness_p99_us"),
        "lateness_max_us": flight.get("lateness_max_us"),
        "frames": result.frames, "bad_frames": result.bad_frames,
        "skipped_bytes": result.skipped_bytes, "injected_bytes": board.injected_bytes,
        "watchdog_trips": result.watchdog_trips,
        "poses_sent": result.poses_sent, "untracked_sent": result.untracked_sent,
        "flight_log": str(flight_logs / f"{run_id}.fswlog"), "shim_log": str(result.log),
        "flight_error": flight.get("error"),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
