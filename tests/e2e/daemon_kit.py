"""What the end-to-end tests of ``flightsw run`` and ``flightsw daemon`` share
(tests/e2e/test_run_udp.py, tests/e2e/test_daemon.py, tests/e2e/test_daemon_faults.py):

- :class:`Bench`: the motion-capture relay, the valves and the ground on loopback for
  one ``flightsw run`` process (pose packets of a platform held 30 mm outside the
  circle's start point; the valves' checked frames and the live frames kept);
- :class:`Daemon`: ``flightsw daemon`` as a process, with its key, configuration and
  root in a test's folder;
- :class:`Client`: a ground in plain blocking sockets, written from the protocol in
  flightsw/service/link.py's docstring (and docs/interfaces.md), not from its code, so
  that it can build the frames a hostile or broken peer would send (:func:`frame`,
  :func:`mac`);
- :func:`snapshot`: every file and link under a root, to compare before and after.

A helper module, not a test module: the tests import it by path (their folder first
on ``sys.path``), as tests/gpio_kit.py is imported.
"""

from __future__ import annotations

import hashlib
import hmac
import math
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

from flightsw.config import default_config_text
from flightsw.service.link import new_key
from flightsw.wire import pack_pose

from hil.bench.station import free_port, wait_for

__all__ = ["Bench", "Client", "Daemon", "frame", "free_udp_port", "mac", "snapshot"]


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Bench:
    """Relay, valves and ground on loopback for one flightsw process."""

    def __init__(self, tmp_path, **edits):
        self.pose_port = free_udp_port()
        self.valves = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.valves.bind(("127.0.0.1", 0))
        self.valves.settimeout(0.05)
        self.ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ground.bind(("127.0.0.1", 0))
        self.ground.settimeout(0.05)
        text = default_config_text()
        repl = {
            'kind = "gpio" ': 'kind = "udp"  ',
            "port = 25000": f"port = {self.pose_port}",
            "port = 25001": f"port = {self.valves.getsockname()[1]}",
            "port = 25002": f"port = {self.ground.getsockname()[1]}",
            'bind = "0.0.0.0"': 'bind = "127.0.0.1"',
            "allow = []": 'allow = ["127.0.0.1"]',
            "start_timeout_s = 10.0": "start_timeout_s = 5.0",
            # a shared CI machine: no SAFE on slips or a late pose unless we cause it
            "max_consecutive_slips = 5": "max_consecutive_slips = 1000000",
            **edits,
        }
        for a, b in repl.items():
            assert a in text, a
            text = text.replace(a, b)
        self.cfg = tmp_path / "platform.toml"
        self.cfg.write_text(text)
        self.logs = tmp_path / "logs"
        self.frames = bytearray()
        self.live = []
        self.stop_poses = threading.Event()
        self.stop = threading.Event()

    def start(self, *args):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "flightsw", "run", "--config", str(self.cfg),
             "--log-dir", str(self.logs), "--no-realtime", "--json", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.threads = [threading.Thread(target=f, daemon=True)
                        for f in (self._send_poses, self._read_valves, self._read_ground)]
        for t in self.threads:
            t.start()

    def _send_poses(self):
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k = 0
        while not self.stop.is_set() and not self.stop_poses.is_set():
            k += 1
            tx.sendto(pack_pose(1, k, time.time(), 1.752, 0.406 - 0.03, math.pi / 2),
                      ("127.0.0.1", self.pose_port))
            time.sleep(0.002)

    def _read_valves(self):
        while not self.stop.is_set():
            try:
                self.frames += self.valves.recv(1024)
            except socket.timeout:
                pass

    def _read_ground(self):
        while not self.stop.is_set():
            try:
                self.live.append(self.ground.recv(1024))
            except socket.timeout:
                pass

    def finish(self, timeout=60):
        try:
            out, err = self.proc.communicate(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            time.sleep(0.2)               # the last frames on loopback
            self.stop.set()
            for t in self.threads:
                t.join(timeout=2)
        return self.proc.returncode, out, err


def mac(key, *parts):
    return hmac.new(key, b"".join(parts), hashlib.sha256).digest()


def frame(seq: int, body: bytes, tag: bytes) -> bytes:
    f = struct.pack(">Q", seq) + body + tag
    return struct.pack(">I", len(f)) + f


class Client:
    """A ground, in plain blocking sockets."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.seq = 1
        self.in_seq = 2
        self.ks = None

    def read_frame(self) -> bytes:
        head = self._exactly(4)
        return self._exactly(struct.unpack(">I", head)[0])

    def _exactly(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            got = self.sock.recv(n - len(out))
            if not got:
                raise EOFError("closed by the platform")
            out += got
        return out

    def handshake(self, key: bytes, platform: str = "red") -> dict:
        f = self.read_frame()
        hello = msgpack.unpackb(f[8:-32])
        self.ns = hello["nonce"]
        nc = os.urandom(32)
        name = platform.encode()
        auth = msgpack.packb({"v": 2, "kind": "auth", "nonce": nc, "platform": platform,
                              "proof": mac(key, b"fsw2 client", self.ns, nc, name)})
        self.sock.sendall(frame(0, auth, mac(key, b"fsw2 auth", auth)))
        self.ks = mac(key, b"fsw2 session", self.ns, nc, name)
        ok = self.read_frame()
        assert ok[:8] == struct.pack(">Q", 1)
        assert hmac.compare_digest(ok[-32:], mac(self.ks, b"P", ok[:8], ok[8:-32]))
        return hello

    def packed(self, payload, seq=None) -> bytes:
        """The frame for ``payload`` at the next sequence (not sent)."""
        body = msgpack.packb(payload, use_bin_type=True)
        s = struct.pack(">Q", self.seq if seq is None else seq)
        return frame(self.seq if seq is None else seq, body, mac(self.ks, b"G", s, body))

    def request(self, payload: dict) -> dict:
        self.sock.sendall(self.packed(payload))
        self.seq += 1
        f = self.read_frame()
        assert f[:8] == struct.pack(">Q", self.in_seq)
        assert hmac.compare_digest(f[-32:], mac(self.ks, b"P", f[:8], f[8:-32]))
        self.in_seq += 1
        return msgpack.unpackb(f[8:-32])

    def closed_by_peer(self, timeout=5.0) -> bool:
        """True once the platform has closed (EOF or reset) without answering."""
        self.sock.settimeout(timeout)
        try:
            return self.sock.recv(1) == b""
        except ConnectionResetError:
            return True
        except socket.timeout:
            return False

    def close(self):
        self.sock.close()


def snapshot(root: Path) -> dict:
    """Every file and link under ``root``: its sha256 or target."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "-> " + os.readlink(p)
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[rel] = "dir"
    return out


class Daemon:
    """``flightsw daemon`` as a process. ``extra``: more daemon.toml lines; ``env``:
    more environment; ``wrap``: a command the daemon's is prefixed with (a resource
    limit, a mount namespace); ``root``: its root (default: tmp_path/root)."""

    def __init__(self, tmp_path: Path, notify: str | None = None, watchdog_usec=None,
                 max_frame=None, extra: str = "", env: dict | None = None,
                 wrap: list | None = None, root: Path | None = None, wait: bool = True):
        self.dir = tmp_path
        self.key = new_key()
        kf = tmp_path / "key"
        kf.write_text(self.key.hex() + "\n")
        kf.chmod(0o600)
        self.root = root or tmp_path / "root"
        self.port = free_port(socket.SOCK_STREAM)
        self.config = tmp_path / "daemon.toml"
        self.config.write_text(
            f'[daemon]\nname = "red"\nlisten = "127.0.0.1"\nport = {self.port}\n'
            f'key_file = "{kf}"\nroot = "{self.root}"\nrealtime = false\n'
            + (f"max_frame_bytes = {max_frame}\n" if max_frame else "") + extra)
        self.env = dict(os.environ)
        if notify:
            self.env["NOTIFY_SOCKET"] = notify
        if watchdog_usec:
            self.env["WATCHDOG_USEC"] = str(watchdog_usec)
        self.env.update(env or {})
        self.stderr = tmp_path / "daemon.log"
        self.argv = (wrap or []) + [sys.executable, "-m", "flightsw", "daemon",
                                    "--config", str(self.config)]
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.DEVNULL,
                                     stderr=open(self.stderr, "ab"), env=self.env)
        if wait:
            wait_for(self._listening, what="the daemon to listen")

    def _listening(self):
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", self.port)) == 0

    def client(self) -> Client:
        c = Client(self.port)
        c.handshake(self.key)
        return c

    def log(self) -> str:
        return self.stderr.read_text()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        # A test that failed mid-run may leave a run child (in a session of its own):
        # nothing of a test outlives it.
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            try:
                argv = Path(f"/proc/{entry.name}/cmdline").read_bytes()
            except OSError:
                continue
            if b"flightsw" in argv and str(self.root).encode() in argv:
                try:
                    os.kill(int(entry.name), signal.SIGKILL)
                except OSError:
                    pass
