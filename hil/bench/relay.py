"""``hil bench relay``: the ground relay's latency on loopback, a benchmark (not a test).

A Motive emulator (:mod:`hil.wire.natnet`, NatNet 3.1 unicast) streams two rigid
bodies ("red" id 1, "black" id 2, moving on circles) at ``rate_hz`` to a real
``ground relay run`` process, configured (a temporary ground configuration: two
platforms, signed packets, ``time = "source"``, Y-up millimetres with a yaw and an
offset) to send each platform's pose packets to a UDP receiver of the bench. Figures:

- **relay latency per frame**: the relay's own figure (its status file's
  ``latency_us``: a frame's arrival -> its last packet sent; p50/p99 over its last
  4096 frames, max over all);
- **chain**: the emulator's send of a frame -> each pose packet's receipt, on this
  host's clock (``time.perf_counter_ns`` in this process: emulator and receivers are
  threads of it), matched by the packet's time (the frame's timestamp);
- **direct**: the same for a pose packet sent straight to the receivers (what
  ``hil serve`` does without the relay), at the same rate, as a baseline;
- **added**: chain minus direct, percentile by percentile.

Frames are packed before the stream starts, so that the emulator only sends on its
deadlines (absolute, ``time.perf_counter``). Microseconds throughout.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from flightsw.keyfile import new_key
from flightsw.wire import pack_pose, pose_key, sign_pose, unpack_pose

from hil.wire.mocapframe import MocapFrame
from hil.wire.natnet import NatNetServer, RigidBody, pack_frame

__all__ = ["bench_relay", "format_relay_bench"]

NAMES = ("red", "black")
FRAME = MocapFrame(up="y", units="mm", yaw_deg=30.0, offset_m=(1.0, 2.0, 0.0))


def _pose(k: int, which: int, period: float) -> tuple[float, float, float]:
    """Body ``which``'s table pose (x m, y m, theta rad) in frame k: a circle each."""
    a = 2 * math.pi * 0.1 * k * period + which * math.pi
    return (2.0 + 0.8 * math.cos(a), 1.5 + 0.8 * math.sin(a), math.remainder(a + 1.0, 2 * math.pi))


def _stats(us) -> dict:
    if len(us) == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(us, dtype=float)
    return {"p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1), "n": int(a.size)}


class _Receivers:
    """The platforms' pose ports: a thread records (perf_counter_ns, which, bytes)."""

    def __init__(self):
        self.socks = []
        for _ in NAMES:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.socks.append(s)
        self.ports = [s.getsockname()[1] for s in self.socks]
        self.got: list[tuple[int, int, bytes]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="bench-rx", daemon=True)
        self._thread.start()

    def _run(self):
        index = {s.fileno(): i for i, s in enumerate(self.socks)}
        while not self._stop:
            ready, _, _ = select.select(self.socks, [], [], 0.05)
            for s in ready:
                while True:
                    try:
                        data = s.recv(256)
                    except BlockingIOError:
                        break
                    self.got.append((time.perf_counter_ns(), index[s.fileno()], data))

    def take(self) -> list:
        got, self.got = self.got, []
        return got

    def close(self):
        self._stop = True
        self._thread.join(1.0)
        for s in self.socks:
            s.close()


def _pace(n: int, period: float, send) -> None:
    """``send(k)`` for k in 0..n-1 on absolute deadlines ``period`` apart."""
    start = time.perf_counter() + 0.05
    for k in range(n):
        deadline = start + k * period
        left = deadline - time.perf_counter()
        if left > 0:
            time.sleep(left)
        send(k)


def _ground_config(folder: Path, ports, command_port: int) -> Path:
    platforms = ""
    for i, name in enumerate(NAMES):
        key = folder / f"{name}.key"
        key.write_text(new_key().hex() + "\n")
        key.chmod(0o600)
        platforms += (f'[[platform]]\nname = "{name}"\naddress = "127.0.0.1"\nport = 7700\n'
                      f'key_file = "{key}"\nconfig = "/dev/null"\nrigid_body = "{name}"\n'
                      f'pose_address = "127.0.0.1"\npose_port = {ports[i]}\nbody_id = {i + 1}\n')
    f = FRAME
    cfg = folder / "ground.toml"
    cfg.write_text(
        f'[ground]\nsocket = "{folder / "ground.sock"}"\nclock_file = "{folder / "clock.json"}"\n'
        f'{platforms}'
        f'[relay]\nsource = "natnet"\ntime = "source"\nstatus_file = "{folder / "relay.json"}"\n'
        f'sign = true\n'
        f'[relay.natnet]\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
        f'command_port = {command_port}\n'
        f'[relay.transform]\nup = "{f.up}"\nunits = "{f.units}"\nyaw_deg = {f.yaw_deg}\n'
        f'offset_m = [{", ".join(str(v) for v in f.offset_m)}]\n')
    return cfg


def _status(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _wait(predicate, timeout: float, what: str, proc=None, log: Path | None = None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            tail = log.read_text()[-2000:] if log is not None and log.exists() else ""
            raise RuntimeError(f"ground relay run exited ({proc.returncode}) before {what}: "
                               f"{tail.strip()}")
        time.sleep(0.02)
    raise RuntimeError(f"timed out ({timeout:g} s) waiting for {what}")


def _latencies(got, sent_ns, period: float, n: int):
    """Per platform: the receipt - send (us) of each packet matched to its frame."""
    lat = {name: [] for name in NAMES}
    seen = {name: set() for name in NAMES}
    for t_ns, which, data in got:
        f = unpack_pose(data)
        if f is None:
            continue
        k = int(round(f.time / period))
        if not 0 <= k < n or sent_ns[k] == 0 or k in seen[NAMES[which]]:
            continue
        seen[NAMES[which]].add(k)
        lat[NAMES[which]].append((t_ns - sent_ns[k]) / 1e3)
    return lat


def bench_relay(duration_s: float = 8.0, rate_hz: float = 500.0, folder: Path | None = None,
                progress=lambda line: None) -> dict:
    """Run the benchmark; the figures as a dict (see the module docstring)."""
    period = 1.0 / rate_hz
    n = int(round(duration_s * rate_hz))
    own = folder is None
    folder = Path(tempfile.mkdtemp(prefix="hil-bench-relay-")) if own else Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rx = _Receivers()
    bodies = [RigidBody(name, i + 1) for i, name in enumerate(NAMES)]
    srv = NatNetServer("127.0.0.1", 0, bodies, scale=FRAME.scale, rate_hz=rate_hz)
    proc = None
    log = folder / "relay.log"
    try:
        progress(f"packing {n} frames of 2 rigid bodies")
        frames = []
        for k in range(n):
            for which, b in enumerate(bodies):
                x, y, th = _pose(k, which, period)
                b.position, b.quaternion = FRAME.to_mocap(x, y, th)
                b.rotation = FRAME.body_rotation(th)
            frames.append(pack_frame(k + 1, k * period, bodies, FRAME.scale))
        cfg = _ground_config(folder, rx.ports, srv.address[1])
        status_file = folder / "relay.json"
        progress("starting ground relay run")
        proc = subprocess.Popen([sys.executable, "-m", "ground", "relay", "run", "-c", str(cfg)],
                                stdout=subprocess.DEVNULL, stderr=open(log, "wb"),
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        _wait(lambda: srv.wait_client(0.05), 60.0, "its NAT_CONNECT", proc, log)
        _wait(lambda: (_status(status_file) or {}).get("state") == "running", 30.0,
              "its status 'running'", proc, log)
        _wait(lambda: srv.counters["requests"] >= 1, 10.0, "its model definitions request",
              proc, log)
        time.sleep(0.5)
        progress(f"streaming {n} frames at {rate_hz:g} Hz through the relay")
        sent_ns = [0] * n

        def send_frame(k):
            if srv.stream(frames[k]):
                sent_ns[k] = srv.sent_ns

        _pace(n, period, send_frame)
        time.sleep(0.5)
        chain = _latencies(rx.take(), sent_ns, period, n)
        _wait(lambda: ((_status(status_file) or {}).get("source") or {}).get("frames", 0) >= n,
              5.0, "the status of every frame", proc, log)
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        status = _status(status_file) or {}
        progress(f"streaming {n} pose packets a platform at {rate_hz:g} Hz directly")
        keys = [pose_key(new_key()) for _ in NAMES]
        direct_ns = {name: [0] * n for name in NAMES}
        packets = [[sign_pose(pack_pose(w + 1, k + 1, k * period, *_pose(k, w, period), 1.0,
                                        tracked=True), keys[w], k + 1) for w in range(2)]
                   for k in range(n)]
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def send_direct(k):
            for w, name in enumerate(NAMES):
                direct_ns[name][k] = time.perf_counter_ns()
                out.sendto(packets[k][w], ("127.0.0.1", rx.ports[w]))

        _pace(n, period, send_direct)
        time.sleep(0.3)
        got = rx.take()
        out.close()
        direct = {name: [] for name in NAMES}
        for w, name in enumerate(NAMES):
            mine = [(t, w, d) for t, which, d in got if which == w]
            direct[name] = _latencies(mine, direct_ns[name], period, n)[name]
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)
        srv.close()
        rx.close()
    all_chain = chain["red"] + chain["black"]
    all_direct = direct["red"] + direct["black"]
    c, d = _stats(all_chain), _stats(all_direct)
    added = {q: (round(c[q] - d[q], 1) if c[q] is not None and d[q] is not None else None)
             for q in ("p50", "p99", "max")}
    src = status.get("source") or {}
    plats = status.get("platforms") or {}
    return {
        "rate_hz": rate_hz, "duration_s": duration_s, "frames_sent": sum(1 for t in sent_ns if t),
        "rigid_bodies": len(NAMES), "natnet": "3.1 unicast, loopback",
        "relay_latency_us": status.get("latency_us"),
        "relay_frames": src.get("frames"), "relay_decode_errors": src.get("decode_errors"),
        "relay_drops": src.get("drops"),
        "poses_out": {k: v.get("poses_out") for k, v in plats.items()},
        "chain_us": c, "chain_us_per_platform": {k: _stats(v) for k, v in chain.items()},
        "direct_us": d, "added_us": added,
        "received": {k: len(v) for k, v in chain.items()},
        "folder": None if own else str(folder),
    }


def _us(v) -> str:
    return "n/a" if v is None else f"{v:.0f} us"


def format_relay_bench(r: dict) -> str:
    lat = r["relay_latency_us"] or {}
    c, d, a = r["chain_us"], r["direct_us"], r["added_us"]
    lines = [
        f"ground relay on loopback: NatNet {r['natnet']}, {r['rigid_bodies']} rigid bodies -> "
        f"2 platforms, {r['rate_hz']:g} Hz, {r['frames_sent']} frames",
        f"  relay latency per frame (its status: arrival -> last packet sent): "
        f"p50 {_us(lat.get('p50'))}, p99 {_us(lat.get('p99'))}, max {_us(lat.get('max'))} "
        f"(n {lat.get('n')})",
        f"  chain (frame sent -> pose packet received): p50 {_us(c['p50'])}, "
        f"p99 {_us(c['p99'])}, max {_us(c['max'])} (n {c['n']})",
        f"  direct pose packet (sent -> received):      p50 {_us(d['p50'])}, "
        f"p99 {_us(d['p99'])}, max {_us(d['max'])} (n {d['n']})",
        f"  added by the relay:                          p50 {_us(a['p50'])}, "
        f"p99 {_us(a['p99'])}, max {_us(a['max'])}",
        f"  relay: {r['relay_frames']} frames in, {r['relay_decode_errors']} decode errors, "
        f"{r['relay_drops']} drops; poses out {r['poses_out']}; received {r['received']}",
    ]
    return "\n".join(lines)
