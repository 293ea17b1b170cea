"""`flightsw daemon` as a process, attacked and commanded over real TCP on loopback.

The client (Client, tests/e2e/daemon_kit.py) is written from the protocol in
flightsw/service/link.py's docstring (and docs/interfaces.md), not from its code, so
that it can build the frames a hostile or broken peer would send: forged tags, a
wrong key, replays within and across connections, truncated, oversized and non-map
frames. Each must close the connection and change nothing on the platform: the whole
tree under the daemon's root is compared byte for byte before and after."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

from flightsw.service.link import new_key
from flightsw.wire import CheckedReader

from hil.bench.station import wait_for

sys.path.insert(0, str(Path(__file__).resolve().parent))   # tests/e2e, for daemon_kit

from daemon_kit import Bench, Client, Daemon, frame, snapshot  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path)
    # two logs of earlier runs, a secret beside the root, and a run folder that is a
    # link to somewhere else
    for name, size in (("a", 1000), ("b", 600_000)):
        (d.root / "runs" / name).mkdir(parents=True)
        (d.root / "runs" / name / f"{name}.fswlog").write_bytes(os.urandom(size))
    (tmp_path / "secret.txt").write_text("the lab's wifi password")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "evil.fswlog").write_text("not yours")
    (d.root / "runs" / "evil").symlink_to(outside)
    yield d
    d.stop()


def rejected(d: Daemon) -> int:
    c = d.client()
    try:
        return c.request({"cmd": "status"})["rejected_connections"]
    finally:
        c.close()


# -- every way of breaking the protocol: closed, logged, nothing changed ---------------

def _forged_tag(d):
    c = d.client()
    f = bytearray(c.packed({"cmd": "log_delete", "run": "a"}))
    f[-1] ^= 0x01
    c.sock.sendall(bytes(f))
    return c, "bad tag"


def _wrong_key(d):
    c = Client(d.port)
    c.handshake_error = None
    wrong = new_key()
    try:
        c.handshake(wrong)            # the platform answers nothing, closes
    except EOFError:
        pass
    return c, "authentication frame with a bad tag"


def _replay_in_connection(d):
    c = d.client()
    good = c.packed({"cmd": "log_delete", "run": "a"})
    c.sock.sendall(good)
    c.seq += 1
    assert msgpack.unpackb(c.read_frame()[8:-32])["deleted"] == "a"
    # the run's log comes back (a new run of that name, say); the same bytes again
    (d.root / "runs" / "a").mkdir()
    (d.root / "runs" / "a" / "a.fswlog").write_bytes(b"new")
    d.before = snapshot(d.root)
    c.sock.sendall(good)
    return c, "sequence 1, expected 2"


def _replay_across_connections(d):
    c1 = d.client()
    captured = c1.packed({"cmd": "log_delete", "run": "a"})
    c1.close()                                     # never sent on its own connection
    c2 = d.client()
    c2.sock.sendall(captured)                      # sequence 1 is right here; the key not
    return c2, "bad tag"


def _truncated(d):
    c = d.client()
    f = c.packed({"cmd": "log_delete", "run": "a"})
    c.sock.sendall(f[:-5])
    c.sock.shutdown(socket.SHUT_WR)
    return c, "truncated frame"


def _oversized(d):
    c = d.client()
    c.sock.sendall(struct.pack(">I", (1 << 20) + 1))   # announced; no body follows
    return c, "frame of 1048577 bytes announced, at most 1048576"


def _not_a_map(d):
    c = d.client()
    c.sock.sendall(c.packed(["log_delete", "a"]))
    return c, "payload is a list, expected a map"


def _command_before_authentication(d):
    c = Client(d.port)
    c.read_frame()                                  # the hello
    body = msgpack.packb({"cmd": "log_delete", "run": "a"})
    c.sock.sendall(frame(1, body, bytes(32)))
    return c, "authentication frame with a bad tag"


def _garbage(d):
    c = Client(d.port)
    c.read_frame()
    c.sock.sendall(b"GET / HTTP/1.1\r\nHost: red\r\n\r\n")
    return c, "frame of"


ATTACKS = {f.__name__[1:]: f for f in (
    _forged_tag, _wrong_key, _replay_in_connection, _replay_across_connections, _truncated,
    _oversized, _not_a_map, _command_before_authentication, _garbage)}


@pytest.mark.parametrize("attack", ATTACKS)
def test_protocol_violations_close_the_connection_and_change_nothing(daemon, attack):
    """DAEMON-1: closed, logged, counted (rejected_connections), nothing under the root
    changed; against the real daemon, the link's LINK-1 (a wrong key, a command before
    authentication), LINK-2 (a forged tag, replays within and across connections) and
    LINK-3 (truncated, oversized, not a map, not a frame at all)."""
    before_count = rejected(daemon)
    daemon.before = snapshot(daemon.root)
    c, why = ATTACKS[attack](daemon)
    assert c.closed_by_peer(), "the platform kept the connection open"
    c.close()
    wait_for(lambda: why in daemon.log(), timeout=10, what=f"{why!r} in the daemon's log")
    assert snapshot(daemon.root) == daemon.before
    assert (daemon.root / "runs" / "a" / "a.fswlog").exists()
    assert rejected(daemon) == before_count + 1
    assert daemon.proc.poll() is None


# -- commands that are well formed but refused: an error, the link stays up -------------

@pytest.mark.parametrize("name", ["../../secret.txt", "..", ".", "/etc/passwd",
                                  "a/../../secret.txt", "evil", "", "a\0", "x" * 200, 7, None])
def test_log_names_cannot_leave_the_log_directory(daemon, name):
    """DAEMON-2: no name, a link out of runs/ included, reads, lists or deletes anything
    outside runs/ (the race with a link swapped in: tests/e2e/test_daemon_faults.py)."""
    before = snapshot(daemon.root)
    c = daemon.client()
    for cmd in ("log_info", "log_read", "log_delete", "run_info"):
        r = c.request({"cmd": cmd, "run": name, "offset": 0, "length": 1000})
        assert r["ok"] is False and "data" not in r and "sha256" not in r, (cmd, r)
    assert c.request({"cmd": "status"})["ok"] is True          # the link is still up
    c.close()
    assert snapshot(daemon.root) == before
    assert (daemon.dir / "secret.txt").read_text() == "the lab's wifi password"
    assert (daemon.dir / "outside" / "evil.fswlog").exists()


def test_logs_list_read_in_chunks_and_delete(daemon):
    c = daemon.client()
    logs = {x["run"]: x for x in c.request({"cmd": "logs"})["logs"]}
    assert set(logs) == {"a", "b"}                  # not the link that points outside
    assert logs["b"]["size"] == 600_000
    info = c.request({"cmd": "log_info", "run": "b"})
    data, off = b"", 0
    while off < info["size"]:
        r = c.request({"cmd": "log_read", "run": "b", "offset": off, "length": 256 * 1024})
        assert r["offset"] == off and 0 < len(r["data"]) <= 256 * 1024
        data += r["data"]
        off += len(r["data"])
    assert hashlib.sha256(data).hexdigest() == info["sha256"]
    assert data == (daemon.root / "runs" / "b" / "b.fswlog").read_bytes()
    # resumable: any offset; past the end, nothing
    r = c.request({"cmd": "log_read", "run": "b", "offset": 599_990, "length": 100})
    assert r["data"] == data[599_990:]
    assert c.request({"cmd": "log_read", "run": "b", "offset": 10**7})["data"] == b""
    r = c.request({"cmd": "log_read", "run": "b", "offset": 0, "length": 256 * 1024 + 1})
    assert r["ok"] is False and "length" in r["error"]
    r = c.request({"cmd": "log_read", "run": "b", "offset": -1})
    assert r["ok"] is False
    assert c.request({"cmd": "log_delete", "run": "a"}) == {"deleted": "a", "ok": True}
    assert not (daemon.root / "runs" / "a").exists()
    assert [x["run"] for x in c.request({"cmd": "logs"})["logs"]] == ["b"]
    c.close()


def test_requests_that_are_refused_change_nothing(daemon):
    """DAEMON-3: each refusal is an answer with its reason, the link stays up, and the
    tree under the root is unchanged byte for byte."""
    c = daemon.client()
    before = snapshot(daemon.root)
    r = c.request({"cmd": "reboot"})
    assert r == {"ok": False, "error": "unknown command 'reboot'", "code": "unknown_command"}
    for cmd in ("log_info", "log_read"):          # a run that never flew: its code
        r = c.request({"cmd": cmd, "run": "never-flew", "offset": 0, "length": 10})
        assert r == {"ok": False, "error": "no log for run never-flew", "code": "no_log"}
    from flightsw.config import default_config_text

    bad = default_config_text().replace("rate_hz = 500.0 ", "rate_hz = -5.0 ", 1)
    r = c.request({"cmd": "run_start", "run": "r1", "config": bad})
    assert r["ok"] is False and "loop.rate_hz" in r["error"] and "-5" in r["error"], r
    r = c.request({"cmd": "run_start", "run": "r1", "config": "[[[", "controller": "pd"})
    assert r["ok"] is False and "TOML" in r["error"]
    r = c.request({"cmd": "run_start", "run": "../r1", "config": ""})
    assert r["ok"] is False and "run name" in r["error"]
    r = c.request({"cmd": "run_start", "run": "a", "config": ""})
    assert r["ok"] is False and "exists" in r["error"]

    r = c.request({"cmd": "run_start", "run": "r1", "config": default_config_text(),
                   "controller": "lqr"})
    assert r["ok"] is False and "controller" in r["error"]
    r = c.request({"cmd": "run_start", "run": "r1", "config": default_config_text(),
                   "duration": -1.0})
    assert r["ok"] is False and "duration" in r["error"]
    # a deploy with a wrong offset, more bytes than announced, a wrong sha256
    wheel = b"PK\x03\x04" + os.urandom(1000)
    r = c.request({"cmd": "deploy_begin", "name": "../x.whl", "size": 10, "sha256": "0" * 64})
    assert r["ok"] is False
    up = c.request({"cmd": "deploy_begin", "name": "flightsw-9.9-py3-none-any.whl",
                    "size": len(wheel), "sha256": "0" * 64})["upload"]
    r = c.request({"cmd": "deploy_chunk", "upload": up, "offset": 5, "data": wheel})
    assert r["ok"] is False and r["have"] == 0
    r = c.request({"cmd": "deploy_chunk", "upload": up, "offset": 0, "data": wheel + b"x"})
    assert r["ok"] is False and "more bytes" in r["error"]
    assert c.request({"cmd": "deploy_chunk", "upload": up, "offset": 0,
                      "data": wheel})["have"] == len(wheel)
    r = c.request({"cmd": "deploy_commit", "upload": up})
    assert r["ok"] is False and "sha256" in r["error"]
    r = c.request({"cmd": "deploy_commit", "upload": up})
    assert r["ok"] is False and "unknown upload" in r["error"]
    s = c.request({"cmd": "status"})
    assert s["state"] == "idle" and s["release"] is None and s["run"] is None
    assert c.request({"cmd": "releases"})["releases"] == []
    c.close()
    assert snapshot(daemon.root) == before


def test_status_reports_health(daemon):
    c = daemon.client()
    s = c.request({"cmd": "status"})
    c.close()
    assert s["platform"] == "red" and s["state"] == "idle"
    h = s["health"]
    assert abs(h["time_unix"] - time.time()) < 60
    assert h["disk_free_bytes"] > 0 and h["disk_total_bytes"] >= h["disk_free_bytes"]
    assert len(h["load"]) == 3
    assert h["cpu_temp_c"] is None or 0 < h["cpu_temp_c"] < 120


# -- a run that crashes: the daemon lives on and closes every valve ----------------------

def test_a_killed_run_leaves_the_daemon_up_and_every_valve_closed(daemon, tmp_path):
    """DAEMON-4: the run child SIGKILLed mid-flight; the daemon closes every valve,
    records the exit and takes the next command."""
    bench = Bench(tmp_path, **{"start_timeout_s = 10.0": "start_timeout_s = 30.0"})
    threads = [threading.Thread(target=f, daemon=True)
               for f in (bench._send_poses, bench._read_valves, bench._read_ground)]
    for t in threads:
        t.start()
    try:
        c = daemon.client()
        r = c.request({"cmd": "run_start", "run": "crash", "controller": "pd",
                       "duration": 60.0, "config": bench.cfg.read_text(), "token": 77})
        assert r["ok"], r
        reader = CheckedReader(8)
        flying = []

        def pushing():
            flying.extend(reader.feed(bytes(bench.frames)))
            bench.frames.clear()
            return any(max(f.duties) > 0 for f in flying[-50:])
        wait_for(pushing, timeout=30, what="the run to fire its valves")
        os.kill(r["pid"], signal.SIGKILL)                   # the loop dies mid-tick
        s = wait_for(lambda: (x := c.request({"cmd": "status"}))["state"] == "idle" and x,
                     timeout=30, what="the daemon to see the run end")
        time.sleep(0.3)
        after = reader.feed(bytes(bench.frames))
        assert after, "no frame after the kill: nobody closed the valves"
        assert after[-1].duties == (0.0,) * 8 and after[-1].air_bearing is False
        assert s["last_run"]["run"] == "crash" and s["last_run"]["exit"] == -signal.SIGKILL
        assert s["last_run"]["valves_off"] is True
        ex = json.loads((daemon.root / "runs" / "crash" / "exit.json").read_text())
        assert ex["exit"] == -9 and ex["valves_off"] is True
        assert c.request({"cmd": "run_info", "run": "crash"}) == {
            "ok": True, "run": "crash", "running": False, "exit": ex}
        # and the platform takes the next command
        assert c.request({"cmd": "logs"})["ok"]
        c.close()
    finally:
        bench.stop.set()
        for t in threads:
            t.join(timeout=2)


# -- sd_notify -------------------------------------------------------------------------

def test_ready_watchdog_and_stopping_over_notify_socket(tmp_path):
    """DAEMON-5: READY (with its status), WATCHDOG every 0.1 s, STOPPING at SIGTERM."""
    sock_path = tmp_path / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(sock_path))
    s.settimeout(10)
    d = Daemon(tmp_path, notify=str(sock_path), watchdog_usec=200_000)
    try:
        got = []
        t0 = time.monotonic()
        while sum(m == "WATCHDOG=1" for m in got) < 4:
            got.append(s.recv(4096).decode())
        elapsed = time.monotonic() - t0
        assert got[0].startswith("READY=1\nSTATUS=listening on port ")
        assert got[0].endswith(str(d.port))
        assert elapsed < 5                  # pings every 0.1 s, not one per WatchdogSec
        d.proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in got:
            got.append(s.recv(4096).decode())
        assert d.proc.wait(10) == 0
    finally:
        d.stop()
        s.close()


def test_the_daemon_refuses_a_key_others_can_read(tmp_path):
    """LINK-4 at the daemon's start: exit status 2 and a line that says what to do."""
    kf = tmp_path / "key"
    kf.write_text(new_key().hex())
    kf.chmod(0o644)
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f'[daemon]\nname = "red"\nlisten = "127.0.0.1"\nport = 1\n'
                   f'key_file = "{kf}"\nroot = "{tmp_path}"\n')
    p = subprocess.run([sys.executable, "-m", "flightsw", "daemon", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1] == (
        f"flightsw: daemon.key_file: {kf}: expected mode 0600 or stricter (the key readable by its owner only), got 0644; "
        f"chmod 600 {kf}")
    cfg.write_text(cfg.read_text() + "colour = 3\n")
    p = subprocess.run([sys.executable, "-m", "flightsw", "daemon", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "colour" in p.stderr
