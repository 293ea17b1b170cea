"""``ground relay run`` as a process, fed by hil's Motive emulator (hil.wire.natnet,
Motive's side of the protocol) over unicast loopback: two platforms' pose packets
received on UDP and checked against the table poses the frames were made from (the
spec's transform: Y-up, millimetres, a yaw and an offset), signed with each platform's
key; the capture time converted with the clock file's offset (red) or left as the
ground's (black, no offset: a warning); a lost and an untracked body sent UNTRACKED;
an unknown body counted by name; a gap in the frame numbers counted as drops; the
status file and ``ground relay status --json`` say the same numbers; SIGTERM: exit 0
and the status "stopped"."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightsw.keyfile import new_key
from flightsw.wire import POSE_FLAG_SIGNED, POSE_SIGNED_SIZE, pose_key, pose_tag, unpack_pose

from hil.wire.mocapframe import MocapFrame
from hil.wire.natnet import NatNetServer, RigidBody, pack_frame

pytest.importorskip("natnet")

FRAME = MocapFrame(up="y", units="mm", yaw_deg=30.0, offset_m=(1.0, 2.0, 0.0))
N = 40


def _key(tmp_path: Path, name: str) -> bytes:
    k = new_key()
    f = tmp_path / f"{name}.key"
    f.write_text(k.hex() + "\n")
    f.chmod(0o600)
    return k


def _wait(pred, timeout=20.0, what="it"):
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _table(k: int, which: int) -> tuple[float, float, float]:
    """The table pose of platform ``which`` (0 red, 1 black) in frame ``k``."""
    return (0.5 + 0.01 * k + which, 1.5 - 0.02 * k, -3.0 + 0.15 * k + which)


def test_relay_process_natnet_two_platforms(tmp_path):
    srv = NatNetServer("127.0.0.1", 0, [RigidBody("red", 1), RigidBody("black", 2),
                                         RigidBody("extra", 3)], scale=FRAME.scale)
    rx = {}
    for name in ("red", "black"):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.05)
        rx[name] = s
    keys = {n: _key(tmp_path, n) for n in rx}
    clock = tmp_path / "clock.json"
    clock.write_text(json.dumps({"version": 1, "written_at": time.time(), "platforms": {
        "red": {"offset_s": 37.5, "rtt_s": 0.0001, "measured_at": time.time(), "samples": 8,
                "drift_ppm": None, "warning": None}}}))
    status_file = tmp_path / "relay.json"
    cfg = tmp_path / "ground.toml"
    platforms = "".join(
        f'[[platform]]\nname = "{n}"\naddress = "127.0.0.1"\nport = 7700\n'
        f'key_file = "{tmp_path / (n + ".key")}"\nconfig = "/dev/null"\n'
        f'pose_port = {rx[n].getsockname()[1]}\nbody_id = {i + 1}\n'
        for i, n in enumerate(rx))
    cfg.write_text(
        f'[ground]\nsocket = "{tmp_path / "g.sock"}"\nclock_file = "{clock}"\n'
        f'{platforms}'
        f'[relay]\nsource = "natnet"\nstatus_file = "{status_file}"\nsign = true\n'
        f'[relay.natnet]\nserver = "127.0.0.1"\nlocal = "127.0.0.1"\n'
        f'command_port = {srv.address[1]}\n'
        f'[relay.transform]\nup = "y"\nunits = "mm"\nyaw_deg = 30.0\noffset_m = [1.0, 2.0, 0.0]\n')
    log = tmp_path / "relay.log"
    proc = subprocess.Popen([sys.executable, "-m", "ground", "relay", "run", "-c", str(cfg)],
                            stdout=subprocess.DEVNULL, stderr=open(log, "wb"))
    try:
        assert srv.wait_client(30.0), log.read_text()
        _wait(lambda: status_file.exists() and json.loads(status_file.read_text())["state"]
              == "running", what="the relay to be running")
        sent_at = []
        number = 100
        for k in range(N):
            number += 2 if k == 10 else 1               # frame 10: one number skipped
            bodies = []
            for which, (bid, name) in enumerate(((1, "red"), (2, "black"))):
                if name == "red" and k == 20:
                    continue                            # red lost in frame 20
                p, q = FRAME.to_mocap(*_table(k, which))
                bodies.append(RigidBody(name, bid, p, q, FRAME.body_rotation(_table(k, which)[2]),
                                        tracked=not (name == "black" and k == 30)))
            bodies.append(RigidBody("extra", 3))
            sent_at.append(time.time())
            srv.stream(pack_frame(number, 1000.0 + k / 100, bodies, scale=FRAME.scale))
            time.sleep(0.005)
        got = {n: [] for n in rx}
        end = time.monotonic() + 10
        while time.monotonic() < end and any(len(v) < N for v in got.values()):
            for n, s in rx.items():
                try:
                    got[n].append(s.recv(256))
                except socket.timeout:
                    pass
        for which, n in enumerate(rx):
            pk = pose_key(keys[n])
            assert len(got[n]) == N, (n, len(got[n]), log.read_text())
            counters = []
            for k, data in enumerate(got[n]):
                assert len(data) == POSE_SIGNED_SIZE
                assert pose_tag(pk, data[:64]) == data[64:]
                counters.append(int.from_bytes(data[56:64], "little"))
                f = unpack_pose(data)
                assert f.seq == k + 1 and f.body == which + 1
                assert f.flags & POSE_FLAG_SIGNED
                lost = (n == "red" and k == 20) or (n == "black" and k == 30)
                if lost:
                    assert (f.flags & 1, f.x, f.y, f.theta, f.quality) == (0, 0.0, 0.0, 0.0, 0.0)
                else:
                    x, y, th = _table(k, which)
                    assert f.flags & 1 and f.quality == 1.0
                    # float32 millimetres on the wire: 1e-4 mm resolution or so
                    assert abs(f.x - x) < 1e-5 and abs(f.y - y) < 1e-5, (k, f, x, y)
                    assert abs(math.remainder(f.theta - th, 2 * math.pi)) < 1e-5
                offset = 37.5 if n == "red" else 0.0
                assert abs(f.time - offset - sent_at[k]) < 1.0, (n, k, f.time, sent_at[k])
            assert counters == sorted(set(counters))     # increasing, none repeated
        _wait(lambda: json.loads(status_file.read_text())["latency_us"]["n"] == N
              and time.time() - json.loads(status_file.read_text())["written_at"] < 0.9,
              what="a status of every frame")
        r = subprocess.run([sys.executable, "-m", "ground", "relay", "status", "--json",
                            "-c", str(cfg)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        st = json.loads(r.stdout)
        src = st["source"]
        assert (src["kind"], src["frames"], src["drops"], src["decode_errors"]) == ("natnet", N, 1, 0)
        assert (src["unknown_bodies"], src["unknown_names"]) == (N, ["extra"])
        assert st["latency_us"]["n"] == N
        assert 0 < st["latency_us"]["p50"] <= st["latency_us"]["p99"] <= st["latency_us"]["max"]
        red, black = st["platforms"]["red"], st["platforms"]["black"]
        assert (red["poses_out"], red["untracked_out"], red["lost"], red["send_errors"]) == (N - 1, 1, 1, 0)
        assert (black["poses_out"], black["untracked_out"], black["lost"]) == (N - 1, 1, 0)
        assert red["clock_offset_s"] == 37.5 and red["clock_warning"] is None
        assert black["clock_offset_s"] is None and black["clock_warning"] == "clock offset unknown"
        assert "black: clock offset unknown" in st["warnings"]
        text = subprocess.run([sys.executable, "-m", "ground", "relay", "status", "-c", str(cfg)],
                              capture_output=True, text=True, timeout=60).stdout
        assert f"red          {N - 1} poses, 1 untracked (1 lost)" in text
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0, log.read_text()
        assert json.loads(status_file.read_text())["state"] == "stopped"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        srv.close()
        for s in rx.values():
            s.close()


def test_relay_run_bad_key_is_one_line_exit_2(tmp_path):
    kf = tmp_path / "red.key"
    kf.write_text("00" * 32 + "\n")
    kf.chmod(0o644)                     # readable by others: refused, as the command link does
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\n[[platform]]\nname = "red"\naddress = "127.0.0.1"\nport = 7700\n'
                   f'key_file = "{kf}"\nconfig = "/dev/null"\n'
                   f'[relay]\nstatus_file = "{tmp_path / "s.json"}"\n')
    r = subprocess.run([sys.executable, "-m", "ground", "relay", "run", "-c", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "mode 0600" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "ground", "relay", "status", "-c", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no relay status at" in r.stderr


def test_relay_without_motive_is_ready_connecting_and_stops_on_sigint(tmp_path):
    """No server on the command port: the service is up (READY=1, STATUS=connecting,
    WATCHDOG=1 from its loop), its status says "connecting" and why, and it retries;
    SIGINT: STOPPING=1, exit 0, "stopped"."""
    import socket as _s

    notify = _s.socket(_s.AF_UNIX, _s.SOCK_DGRAM)
    path = tmp_path / "notify"
    notify.bind(str(path))
    notify.settimeout(20)
    port = _s.socket(_s.AF_INET, _s.SOCK_DGRAM)     # a port nobody answers on once closed
    port.bind(("127.0.0.1", 0))
    dead = port.getsockname()[1]
    port.close()
    status_file = tmp_path / "relay.json"
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nclock_file = "{tmp_path / "none.json"}"\n'
                   f'[relay]\nstatus_file = "{status_file}"\nsign = false\n'
                   f'[relay.natnet]\ncommand_port = {dead}\n')
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="400000")
    proc = subprocess.Popen([sys.executable, "-m", "ground", "relay", "run", "-c", str(cfg)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        got = []
        while not any(m.startswith("READY=1") for m in got) or "WATCHDOG=1" not in got:
            got.append(notify.recv(4096).decode())
        ready = next(m for m in got if m.startswith("READY=1"))
        assert "STATUS=connecting: natnet: no answer from Motive at 127.0.0.1:" in ready
        _wait(lambda: status_file.exists() and any(
            w.startswith("natnet: no answer from Motive")
            for w in json.loads(status_file.read_text())["warnings"]), what="the status")
        st = json.loads(status_file.read_text())
        assert st["state"] == "connecting" and st["source"]["frames"] == 0
        assert any(w.startswith("clock offset unknown: no ") for w in st["warnings"])
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0, proc.stderr.read()
        while "STOPPING=1" not in got:
            got.append(notify.recv(4096).decode())
        assert json.loads(status_file.read_text())["state"] == "stopped"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        notify.close()
