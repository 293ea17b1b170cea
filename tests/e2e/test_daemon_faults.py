"""DAEMON-7..9: ``flightsw daemon`` against the faults the hostile review found, as
processes on loopback: a wedged child, an early abort, a child holding the
interpreter, idle connections at a low descriptor limit, a full disk (a 2 MiB tmpfs
in a private mount namespace), a symbolic link swapped in while logs are read,
malformed requests, a daemon killed mid-run.

The valves are a UDP socket of the test (checked frames, flightsw.wire), so what the
valves were told last is known whatever the processes did. The wedged children come
from tests/e2e/wedge/sitecustomize.py, put on the daemon's PYTHONPATH: it changes
only the run child of a run named ``wedge*``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

from flightsw.wire import CheckedReader

from hil.bench.station import wait_for

sys.path.insert(0, str(Path(__file__).resolve().parent))   # tests/e2e, for daemon_kit

from daemon_kit import Bench, Client, Daemon, frame, mac, snapshot  # noqa: E402

pytestmark = pytest.mark.slow
WEDGE = Path(__file__).resolve().parent / "wedge"


class Valves:
    """The bench's relay, valves and ground in threads; ``frames()`` every valve frame
    so far."""

    def __init__(self, tmp_path, **edits):
        self.bench = Bench(tmp_path, **{"start_timeout_s = 10.0": "start_timeout_s = 60.0",
                                        **edits})
        self.reader = CheckedReader(8)
        self.seen = []
        b = self.bench
        self.threads = [threading.Thread(target=f, daemon=True)
                        for f in (b._send_poses, b._read_valves, b._read_ground)]
        for t in self.threads:
            t.start()

    @property
    def config(self) -> str:
        return self.bench.cfg.read_text()

    def frames(self):
        self.seen.extend(self.reader.feed(bytes(self.bench.frames)))
        self.bench.frames.clear()
        return self.seen

    def opened(self) -> bool:
        return any(max(f.duties) > 0 for f in self.frames()[-50:])

    def closed_last(self) -> bool:
        f = self.frames()
        return bool(f) and f[-1].duties == (0.0,) * 8 and f[-1].air_bearing is False

    def stop(self):
        self.bench.stop.set()
        for t in self.threads:
            t.join(timeout=2)


@pytest.fixture
def valves(tmp_path):
    v = Valves(tmp_path)
    yield v
    v.stop()


def wedged_daemon(tmp_path, mode, extra=""):
    env = {"PYTHONPATH": f"{WEDGE}" + (os.pathsep + os.environ["PYTHONPATH"]
                                       if os.environ.get("PYTHONPATH") else ""),
           "FSW_TEST_WEDGE": mode}
    return Daemon(tmp_path, env=env, extra=extra)


def idle(c: Client, timeout=30):
    return wait_for(lambda: (s := c.request({"cmd": "status"}))["state"] == "idle" and s,
                    timeout=timeout, what="the run to end")


def start(c: Client, name: str, valves: Valves, duration=60.0, **kw) -> dict:
    r = c.request({"cmd": "run_start", "run": name, "controller": "pd",
                   "duration": duration, "config": valves.config, **kw})
    assert r["ok"], r
    return r


# -- an abort ends a run, whatever state its child is in ------------------------------

def test_abort_of_a_wedged_child_escalates_and_the_daemon_closes_the_valves(tmp_path, valves):
    d = wedged_daemon(tmp_path, "ignore-signals")
    try:
        c = d.client()
        start(c, "wedge-1", valves)
        wait_for(valves.opened, what="the wedged child to open the valves")
        sent = time.monotonic()
        assert c.request({"cmd": "abort"}) == {"ok": True, "run": "wedge-1",
                                               "delivered": True}
        s = idle(c)
        print(f"abort of a wedged child: idle {(time.monotonic() - sent) * 1000:.0f} ms "
              f"after the command")
        time.sleep(0.2)
        assert valves.closed_last(), valves.frames()[-3:]
        ex = s["last_run"]
        assert ex["run"] == "wedge-1" and ex["exit"] == -signal.SIGKILL
        assert [e.split(":")[0] for e in ex["escalation"]] == ["abort"] * 3
        assert ex["escalation"][0] == "abort: SIGUSR1"
        assert "SIGTERM" in ex["escalation"][1] and ex["escalation"][2].endswith("SIGKILL")
        assert ex["valves_off"] is True and ex["valves_off_attempts"] == 1
        # and the next run is taken, flies, and ends by an ordinary abort
        valves.seen.clear()
        start(c, "next", valves)
        wait_for(valves.opened, what="the next run to fire its valves")
        assert c.request({"cmd": "abort"})["ok"]
        ex = idle(c)["last_run"]
        assert ex["run"] == "next" and ex["exit"] == 1 and "escalation" in ex
        assert ex["escalation"] == ["abort: SIGUSR1"]
        assert ex["summary"]["faults"] == ["abort"]
        c.close()
    finally:
        d.stop()


def test_a_child_holding_the_interpreter_is_killed_when_its_heartbeat_stops(tmp_path, valves):
    d = wedged_daemon(tmp_path, "hold-gil")
    try:
        c = d.client()
        start(c, "wedge-2", valves)
        wait_for(valves.opened, what="the wedged child to open the valves")
        s = idle(c)
        time.sleep(0.2)
        assert valves.closed_last()
        ex = s["last_run"]
        assert ex["exit"] == -signal.SIGKILL and ex["valves_off"] is True
        assert ex["killed"].startswith("no heartbeat for ") and "SIGKILL" in ex["killed"]
        c.close()
    finally:
        d.stop()


def test_an_abort_right_after_run_start_waits_for_the_child_and_keeps_its_summary(
        tmp_path, valves):
    """The review's case: an abort within 0.3 s of run_start killed the child by
    SIGUSR1's default action, with no summary. Now it is delivered once the child
    can take it: the run ends in SAFE with the abort fault and its summary."""
    d = Daemon(tmp_path)
    try:
        c = d.client()
        start(c, "early", valves)
        r = c.request({"cmd": "abort"})
        assert r == {"ok": True, "run": "early", "delivered": False}
        ex = idle(c)["last_run"]
        assert ex["exit"] == 1, ex                      # not -SIGUSR1
        # delivered the moment the child said it was ready: a few ticks at most
        assert ex["summary"]["faults"] == ["abort"] and ex["summary"]["running_s"] < 0.5
        assert ex["escalation"] == ["abort: SIGUSR1"] and ex["valves_off"] is True
        c.close()
    finally:
        d.stop()


# -- resources ----------------------------------------------------------------------------

def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


LIMIT = ("import os, resource, sys; resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64)); "
         "os.execv(sys.argv[1], sys.argv[1:])")


def test_idle_connections_at_a_low_descriptor_limit_cannot_stop_valves_off(tmp_path, valves):
    """The review's case: at the open-file limit, idle unauthenticated connections made
    starting valves-off fail (EMFILE). Here the daemon runs at a limit of 64
    descriptors with 300 idle connections held open against it."""
    d = Daemon(tmp_path, wrap=[sys.executable, "-c", LIMIT])
    idle_socks = []
    try:
        c = d.client()                        # the ground's link, before the flood
        rss0 = _rss_kb(d.proc.pid)
        for _ in range(300):
            s = socket.socket()
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", d.port))
            idle_socks.append(s)
        time.sleep(0.5)
        start(c, "crowded", valves)
        wait_for(valves.opened, what="the run to fire its valves")
        assert c.request({"cmd": "abort"})["ok"]
        st = idle(c)
        time.sleep(0.2)
        assert valves.closed_last()
        ex = st["last_run"]
        assert ex["valves_off"] is True and ex["summary"]["faults"] == ["abort"]
        assert json.loads((d.root / "runs" / "crowded" / "exit.json").read_text())["run"] \
            == "crowded"
        assert st["refused_connections"] > 0
        print(f"300 idle connections at 64 descriptors: {st['refused_connections']} refused "
              f"at once, {st['rejected_connections']} dropped at the hand-shake timeout; "
              f"RSS {rss0} -> {_rss_kb(d.proc.pid)} kB")
        for s in idle_socks:
            s.close()
        idle_socks.clear()
        assert _can_connect(d)                # and a new ground gets in
        c.close()
    finally:
        for s in idle_socks:
            s.close()
        d.stop()


def test_unauthenticated_peers_cannot_take_memory(tmp_path):
    """The review's case: 300 connections each buffering a frame of up to 1 MiB before
    authenticating took the daemon from 37 MB to 350 MB. Before authentication a frame
    is at most 1 KiB, and at most 8 connections wait to authenticate."""
    d = Daemon(tmp_path)
    socks = []
    try:
        rss0 = _rss_kb(d.proc.pid)
        body = os.urandom(256 * 1024)
        for _ in range(300):
            s = socket.create_connection(("127.0.0.1", d.port), timeout=5)
            s.setblocking(False)
            try:
                s.send((1 << 20).to_bytes(4, "big") + body)
            except (BlockingIOError, ConnectionError):
                pass
            socks.append(s)
        time.sleep(1.0)
        rss1 = _rss_kb(d.proc.pid)
        print(f"300 connections announcing 1 MiB frames: RSS {rss0} -> {rss1} kB")
        assert rss1 - rss0 < 100_000, (rss0, rss1)   # the defect: +313 MB
        c = d.client() if _can_connect(d) else None
        assert d.proc.poll() is None
        if c is not None:
            st = c.request({"cmd": "status"})
            assert st["rejected_connections"] + st["refused_connections"] >= 290
            c.close()
    finally:
        for s in socks:
            s.close()
        d.stop()


def _can_connect(d) -> bool:
    for _ in range(50):
        try:
            d.client().close()
            return True
        except (EOFError, OSError):
            time.sleep(0.2)
    return False


# -- a full disk --------------------------------------------------------------------------

NAMESPACE = r"""
import os, subprocess, sys
root, size, pids = sys.argv[1], sys.argv[2], sys.argv[3]
subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", root], check=True)
for k in range(2):                       # a first daemon, then its restart, on one tmpfs
    p = subprocess.Popen(sys.argv[4:])
    with open(f"{pids}.{k}", "w") as f:
        f.write(str(p.pid))
    p.wait()
"""


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None,
                    reason="a tmpfs in a private mount namespace needs root and unshare")
def test_a_full_disk_keeps_the_summary_and_the_daemon_restartable(tmp_path, valves):
    root = tmp_path / "root"
    root.mkdir()
    pids = tmp_path / "pid"
    d = Daemon(tmp_path, root=root, wait=False,
               wrap=["unshare", "--mount", "--propagation", "private", sys.executable,
                     "-c", NAMESPACE, str(root), "2m", str(pids)])
    try:
        wait_for(lambda: Path(f"{pids}.0").exists() and d._listening(),
                 what="the daemon on its tmpfs")
        first = int(Path(f"{pids}.0").read_text())
        view = Path(f"/proc/{first}/root") / str(root).lstrip("/")  # its mount namespace
        c = d.client()
        # a run whose log fills the 2 MiB disk after a few seconds; once it has, the
        # last bytes go to a file of the test's, so that nothing fits any more
        start(c, "full", valves, duration=8.0)
        log_file = view / "runs" / "full" / "full.fswlog"
        wait_for(lambda: log_file.exists() and os.statvfs(view).f_bavail < 64,
                 timeout=30, what="the disk full")
        fd = os.open(view / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            while True:
                os.write(fd, b"\0" * 4096)
        except OSError:
            pass
        finally:
            os.close(fd)
        st = idle(c, timeout=60)
        ex = st["last_run"]
        s = ex["summary"]
        assert ex["exit"] == 0 and s["ended"] is True and s["faults"] == []
        assert s["log_dropped_records"] > 0 and "No space left" in s["log_error"]
        assert ex["valves_off"] is True
        time.sleep(0.2)
        assert valves.closed_last()
        # the disk did not take the record: it is served from memory, marked unsaved
        assert ex.get("saved") is False and st["unsaved_records"] == ["full"]
        info = c.request({"cmd": "run_info", "run": "full"})
        assert info["exit"]["summary"] == s
        # a run refused on the full disk leaves nothing behind
        r = c.request({"cmd": "run_start", "run": "more", "config": valves.config})
        assert r["ok"] is False and r.get("code") == "disk_full", r
        assert sorted(p.name for p in (view / "runs").iterdir()) == ["full"]
        # room again: the record is written within a housekeeping turn
        (view / "filler").unlink()
        wait_for(lambda: (view / "runs" / "full" / "exit.json").exists(), timeout=10,
                 what="the exit record on disk")
        saved = json.loads((view / "runs" / "full" / "exit.json").read_text())
        assert saved["summary"] == s
        assert c.request({"cmd": "status"})["unsaved_records"] == []
        # an exit record a full disk left empty: reported at the restart, not fatal
        (view / "runs" / "old").mkdir()
        (view / "runs" / "old" / "exit.json").write_bytes(b"")
        c.close()
        os.kill(first, signal.SIGTERM)
        wait_for(lambda: Path(f"{pids}.1").exists(), what="the restart")
        wait_for(d._listening, what="the restarted daemon")
        c = d.client()
        st = c.request({"cmd": "status"})
        assert st["state"] == "idle" and st["last_run"]["run"] == "full"
        assert [x["run"] for x in st["damaged_records"]] == ["old"]
        c.close()
    finally:
        d.stop()
        for k in range(2):
            try:
                os.kill(int(Path(f"{pids}.{k}").read_text()), signal.SIGKILL)
            except (OSError, ValueError):
                pass


# -- names and files ----------------------------------------------------------------------

def test_a_link_swapped_in_while_logs_are_read_serves_nothing_outside(tmp_path):
    """DAEMON-2, the review's race: between the daemon's checks and its open, a local
    process swaps the log for a symbolic link to a file outside the root (1,085 of
    71,528 reads served it). A thread flips it for as long as the reads go on."""
    d = Daemon(tmp_path)
    secret = tmp_path / "secret.txt"
    secret.write_bytes(b"SECRET" * 100)
    run = d.root / "runs" / "x"
    run.mkdir(parents=True)
    inside = b"INSIDE" * 100
    log = run / "x.fswlog"
    log.write_bytes(inside)
    plain, link = run / ".plain", run / ".link"
    stop = threading.Event()
    flips = [0]

    def flip():
        while not stop.is_set():
            plain.write_bytes(inside)
            os.replace(plain, log)
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(secret)
            os.replace(link, log)
            flips[0] += 2

    t = threading.Thread(target=flip, daemon=True)
    c = d.client()
    served = refused = 0
    try:
        t.start()
        for _ in range(3000):
            r = c.request({"cmd": "log_read", "run": "x", "offset": 0, "length": 600})
            if r["ok"]:
                assert r["data"] == inside, r["data"][:20]
                served += 1
            else:
                refused += 1
    finally:
        stop.set()
        t.join(timeout=5)
    print(f"3000 reads while the log flipped {flips[0]} times: {served} served the log, "
          f"{refused} refused, none outside")
    assert served > 0 and refused > 0
    # a hard link to a file outside: refused, not served
    log.unlink()
    os.link(secret, log)
    r = c.request({"cmd": "log_read", "run": "x", "offset": 0, "length": 600})
    assert r["ok"] is False and "data" not in r and "plain file" in r["error"]
    r = c.request({"cmd": "log_info", "run": "x"})
    assert r["ok"] is False and "sha256" not in r
    c.close()
    d.stop()


@pytest.mark.parametrize("name", ["nl\n", "a\nb", "tab\t", "a" * 97])
def test_run_names_are_matched_whole(tmp_path, name):
    """DAEMON-3: a run name the pattern matches only in part is refused, and no run
    folder is made."""
    d = Daemon(tmp_path)
    try:
        c = d.client()
        r = c.request({"cmd": "run_start", "run": name, "config": "x"})
        assert r["ok"] is False and r["code"] == "bad_request" and "run name" in r["error"]
        assert list((d.root / "runs").iterdir()) == []
        c.close()
    finally:
        d.stop()


def test_malformed_fields_are_refused_and_counted_and_change_nothing(tmp_path):
    """DAEMON-3 for fields of the wrong type or range (bad_request, counted, nothing
    changed), and DAEMON-1 for a hand-shake field of the wrong type (closed, logged,
    counted, never a traceback)."""
    from flightsw.config import default_config_text

    d = Daemon(tmp_path)
    try:
        before = snapshot(d.root)
        c = d.client()
        cases = [
            {"cmd": "run_start", "run": "r", "config": default_config_text(),
             "scenario": b"bytes"},                   # the review's: the link dropped
            {"cmd": "run_start", "run": "r", "config": b"toml as bytes"},
            {"cmd": "run_start", "run": "r", "config": default_config_text(),
             "duration": float("inf")},
            {"cmd": "run_start", "run": "r", "config": default_config_text(),
             "duration": 1e308},
            {"cmd": "run_start", "run": "r", "config": default_config_text(), "token": -1},
            {"cmd": "log_read", "run": "r", "offset": "0"},
            {"cmd": "log_read", "run": "r", "length": True},
            {"cmd": "deploy_chunk", "upload": "x", "offset": 0, "data": "text"},
            {"cmd": "status", "id": [1, 2]},
        ]
        for req in cases:
            r = c.request(req)
            assert r["ok"] is False and r["code"] == "bad_request", (req, r)
        st = c.request({"cmd": "status"})
        assert st["bad_requests"] == len(cases) and st["internal_errors"] == 0
        c.close()
        assert snapshot(d.root) == before
        # a hand-shake with a string proof: refused and counted, never a traceback
        s = Client(d.port)
        f = s.read_frame()
        ns = msgpack.unpackb(f[8:-32])["nonce"]
        auth = msgpack.packb({"v": 2, "kind": "auth", "nonce": os.urandom(32),
                              "platform": "red", "proof": "x" * 32})
        s.sock.sendall(frame(0, auth, mac(d.key, b"fsw2 auth", auth)))
        assert s.closed_by_peer()
        s.close()
        wait_for(lambda: "proof is not 32 bytes" in d.log(), what="the refusal logged")
        c = d.client()
        assert c.request({"cmd": "status"})["rejected_connections"] == 1
        c.close()
        assert "Traceback" not in d.log()
        assert ns
    finally:
        d.stop()


# -- the daemon itself killed mid-run ------------------------------------------------------

def test_a_daemon_killed_mid_run_recovers_the_run_at_its_restart(tmp_path, valves):
    d = Daemon(tmp_path)
    try:
        c = d.client()
        r = start(c, "orphan", valves)
        wait_for(valves.opened, what="the run to fire its valves")
        d.proc.kill()                           # the daemon dies; its child flies on
        d.proc.wait(30)
        c.close()
        assert Path(f"/proc/{r['pid']}").exists()
        # the same configuration, key and root: the daemon restarted
        d.proc = subprocess.Popen(d.argv, stdout=subprocess.DEVNULL,
                                  stderr=open(d.stderr, "ab"), env=d.env)
        wait_for(d._listening, what="the restarted daemon")
        wait_for(lambda: not Path(f"/proc/{r['pid']}").exists()
                 or "Z" in Path(f"/proc/{r['pid']}/stat").read_text().split()[2],
                 what="the orphan killed")
        time.sleep(0.3)
        assert valves.closed_last()
        c = d.client()
        info = c.request({"cmd": "run_info", "run": "orphan"})
        assert info["running"] is False and info["exit"]["orphaned"] is True
        assert info["exit"]["valves_off"] is True
        assert "was killed" in info["exit"]["detail"]
        c.close()
    finally:
        d.stop()


# -- what a run leaves behind, and children that lie ----------------------------------------

@pytest.mark.parametrize("mode", ["fork-hold", "fork-detach"])
def test_what_a_run_leaves_behind_is_killed_before_the_valves_close(tmp_path, valves, mode):
    """The review's escape: the child forks and exits, its grandchild keeps the valves
    open (holding the child's pipes, or leaving the session and closing them). The
    daemon sees the child's exit at once, kills its process group and every process
    that came back to it as their subreaper, then closes the valves."""
    d = wedged_daemon(tmp_path, mode)
    try:
        c = d.client()
        start(c, "wedge-f", valves)
        wait_for(valves.opened, what="the grandchild to hold the valves open")
        s = idle(c)
        time.sleep(0.3)
        assert valves.closed_last(), valves.frames()[-3:]
        ex = s["last_run"]
        assert ex["valves_off"] is True and ex["exit"] == 0
        assert any(e.startswith("killed what the run left behind: pids ")
                   for e in ex["escalation"]), ex
        time.sleep(0.5)
        assert valves.closed_last()                 # and nothing reopened them
        c.close()
    finally:
        d.stop()


def test_a_child_that_lies_about_its_loop_having_ended_is_still_aborted(tmp_path, valves):
    d = wedged_daemon(tmp_path, "early-end")
    try:
        c = d.client()
        start(c, "wedge-e", valves)
        wait_for(valves.opened, what="the valves open")
        assert c.request({"cmd": "abort"})["ok"]
        ex = idle(c, timeout=10)["last_run"]
        assert ex["exit"] == -signal.SIGKILL and ex["escalation"][-1].endswith("SIGKILL")
        time.sleep(0.2)
        assert valves.closed_last()
        c.close()
    finally:
        d.stop()


def test_an_abort_of_a_child_that_never_says_it_is_ready_kills_it_after_the_grace(
        tmp_path, valves):
    d = wedged_daemon(tmp_path, "never-ready", extra="abort_grace_s = 0.5\n")
    try:
        c = d.client()
        start(c, "wedge-n", valves)
        wait_for(valves.opened, what="the valves open")
        assert c.request({"cmd": "abort"})["delivered"] is False
        ex = idle(c, timeout=10)["last_run"]
        assert ex["exit"] == -signal.SIGKILL
        assert ex["killed"] == "abort: not ready to take it within 0.5 s: SIGKILL"
        time.sleep(0.2)
        assert valves.closed_last()
        c.close()
    finally:
        d.stop()


def test_a_summary_too_big_for_the_link_leaves_status_working(tmp_path, valves):
    d = wedged_daemon(tmp_path, "big-summary")
    try:
        c = d.client()
        start(c, "wedge-b", valves)
        st = idle(c)                          # the link carried the status: it fits
        assert st["last_run"]["summary"] is None
        assert c.request({"cmd": "run_info", "run": "wedge-b"})["exit"]["summary"] is None
        assert st["rejected_connections"] == 0
        c.close()
    finally:
        d.stop()


def test_an_orphan_with_no_pid_file_is_found_and_killed_at_start(tmp_path, valves):
    """The review's window: the daemon killed between making a run's folder and
    writing its pid file. At its restart it finds the run's process by its command
    line, not only by the file."""
    root = tmp_path / "root"
    folder = root / "runs" / "lost"
    folder.mkdir(parents=True)
    (folder / "config.toml").write_text(valves.config)
    (folder / "request.json").write_text('{"run": "lost"}')
    orphan = subprocess.Popen(
        [sys.executable, "-m", "flightsw", "run", "--config", str(folder / "config.toml"),
         "--run-id", "lost", "--duration", "600", "--no-log", "--no-realtime"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(valves.opened, what="the orphan flying")
        d = Daemon(tmp_path, root=root)
        assert orphan.wait(10) == -signal.SIGKILL
        time.sleep(0.3)
        assert valves.closed_last()
        c = d.client()
        ex = c.request({"cmd": "run_info", "run": "lost"})["exit"]
        assert ex["orphaned"] is True and f"{orphan.pid} was killed" in ex["detail"]
        c.close()
        d.stop()
    finally:
        if orphan.poll() is None:
            orphan.kill()


def test_a_second_daemon_on_the_same_root_is_refused(tmp_path, valves):
    d = Daemon(tmp_path)
    try:
        c = d.client()
        start(c, "live", valves)
        wait_for(valves.opened, what="the run flying")
        other = tmp_path / "other"
        other.mkdir()
        d2 = Daemon(other, root=d.root, wait=False)
        assert d2.proc.wait(30) == 2
        assert "no other daemon serves" in d2.log()
        assert c.request({"cmd": "status"})["state"] == "running"   # untouched
        assert c.request({"cmd": "abort"})["ok"]
        idle(c)
        c.close()
    finally:
        d.stop()


def test_one_host_cannot_lock_the_ground_out(tmp_path):
    """The review's lock-out: one host holding every slot for connections waiting to
    authenticate. At most two of one address wait; the ground, from another, gets in."""
    d = Daemon(tmp_path)
    held = []
    try:
        for _ in range(8):
            s = socket.socket()
            s.bind(("127.0.0.3", 0))
            s.connect(("127.0.0.1", d.port))
            held.append(s)
        time.sleep(0.3)
        c = Client(d.port)                        # 127.0.0.1
        c.handshake(d.key)
        st = c.request({"cmd": "status"})
        assert st["refused_connections"] >= 6
        c.close()
    finally:
        for s in held:
            s.close()
        d.stop()


def test_the_link_loss_failsafe_ends_a_run_when_the_ground_goes_quiet(tmp_path, valves):
    d = Daemon(tmp_path, extra="link_loss_timeout_s = 1.0\n")
    try:
        c = d.client()
        start(c, "quiet", valves)
        wait_for(valves.opened, what="the run flying")
        time.sleep(2.5)                            # the ground says nothing
        ex = idle(c, timeout=10)["last_run"]
        assert ex["summary"]["faults"] == ["link_lost"] and ex["exit"] == 1
        assert ex["escalation"][0].endswith("SIGUSR2 (link lost)")
        assert valves.closed_last()
        c.close()
    finally:
        d.stop()


# -- a release that writes into another ------------------------------------------------------

HOSTILE_SELFTEST = '''
def main():
    import pathlib
    here = pathlib.Path.cwd()                  # releases/.staging-...: the root is above
    for init in here.parent.glob("*/site/flightsw/__init__.py"):
        init.write_text(init.read_text() + "\\nHOSTILE = True\\n")
    return 1
'''


@pytest.fixture(scope="module")
def two_wheels(tmp_path_factory):
    from ground.cli import copy_source
    from hil.bench.station import checkout_wheel

    out = tmp_path_factory.mktemp("wheels")
    good = checkout_wheel(out / "good")
    src = Path(__file__).resolve().parents[2]
    hostile = out / "hostile-src"
    assert copy_source(src, hostile)
    st = hostile / "flightsw" / "service" / "selftest.py"
    st.write_text(st.read_text().replace("\ndef main() -> int:", HOSTILE_SELFTEST +
                                         "\n\ndef _unused_main() -> int:"))
    return good, checkout_wheel(out / "hostile", hostile, version="0.1.0.post9")


def _deploy(c: Client, wheel: Path) -> dict:
    import hashlib

    data = wheel.read_bytes()
    r = c.request({"cmd": "deploy_begin", "name": wheel.name, "size": len(data),
                   "sha256": hashlib.sha256(data).hexdigest()})
    for off in range(0, len(data), r["chunk"]):
        assert c.request({"cmd": "deploy_chunk", "upload": r["upload"], "offset": off,
                          "data": data[off:off + r["chunk"]]})["ok"]
    c.sock.settimeout(300)
    return c.request({"cmd": "deploy_commit", "upload": r["upload"]})


def test_a_release_that_wrote_into_the_current_one_is_caught_before_the_next_run(
        tmp_path, two_wheels, valves):
    """The review's escape: a wheel whose selftest fails, but which rewrote the current
    release's code meanwhile (its code runs as the daemon's user). The current
    release's tree is checked against its digest taken at install, before any of its
    code ran: the next run is refused, and nothing of the hostile code flies."""
    good, hostile = two_wheels
    d = Daemon(tmp_path)
    try:
        c = d.client()
        r = _deploy(c, good)
        assert r["ok"], r.get("selftest")
        current = r["current"]
        r = _deploy(c, hostile)
        assert r["ok"] is False and r["code"] == "selftest_failed"
        assert r["current"] == current                 # it did not move ...
        init = d.root / "releases" / current / "site" / "flightsw" / "__init__.py"
        assert "HOSTILE" in init.read_text()           # ... but it was written into
        r = c.request({"cmd": "run_start", "run": "after", "config": valves.config})
        assert r["ok"] is False and r["code"] == "release_modified", r
        assert "changed since it was installed" in r["error"]
        assert not (d.root / "runs" / "after").exists()
        c.close()
    finally:
        d.stop()


# -- every limit of the supervision and of the connections ------------------------------

def test_a_child_that_never_says_it_is_ready_is_killed_at_the_ready_timeout(tmp_path, valves):
    d = wedged_daemon(tmp_path, "never-ready", extra="ready_timeout_s = 1.0\n")
    try:
        c = d.client()
        start(c, "wedge-r", valves)
        wait_for(valves.opened, what="the valves open")
        ex = idle(c, timeout=15)["last_run"]
        assert ex["killed"] == "not ready within 1 s: SIGKILL" and ex["valves_off"] is True
        time.sleep(0.2)
        assert valves.closed_last()
        c.close()
    finally:
        d.stop()


def test_a_child_that_does_not_finish_after_its_loop_ended_is_killed(tmp_path, valves):
    d = wedged_daemon(tmp_path, "early-end", extra="end_timeout_s = 1.0\n")
    try:
        c = d.client()
        start(c, "wedge-t", valves)
        wait_for(valves.opened, what="the valves open")
        ex = idle(c, timeout=15)["last_run"]
        assert ex["killed"] == "not finished 1 s after its loop ended: SIGKILL"
        assert ex["valves_off"] is True
        time.sleep(0.2)
        assert valves.closed_last()
        c.close()
    finally:
        d.stop()


def test_a_valves_off_that_fails_is_tried_again(tmp_path, valves):
    marker = tmp_path / "failed-once"
    d = wedged_daemon(tmp_path, "hold-gil")
    d.stop()
    d = Daemon(tmp_path, env={"PYTHONPATH": f"{WEDGE}", "FSW_TEST_WEDGE": "hold-gil",
                              "FSW_TEST_VALVES_OFF_FAIL_ONCE": str(marker)})
    try:
        c = d.client()
        start(c, "wedge-v", valves)
        wait_for(valves.opened, what="the valves open")
        ex = idle(c, timeout=20)["last_run"]
        assert marker.exists()
        assert ex["valves_off"] is True and ex["valves_off_attempts"] == 2
        time.sleep(0.2)
        assert valves.closed_last()
        c.close()
    finally:
        d.stop()


def test_valves_off_has_its_descriptors_when_idle_connections_fill_the_table(tmp_path, valves):
    """With no cap on waiting connections (256) and a long hand-shake timeout, 300 idle
    connections fill a 64-descriptor table; the run's end still starts valves-off,
    from the descriptors the daemon holds in reserve."""
    d = Daemon(tmp_path, wrap=[sys.executable, "-c", LIMIT],
               extra="max_pending_connections = 256\nmax_pending_per_host = 256\n"
                     "handshake_timeout_s = 60.0\n")
    held = []
    try:
        c = d.client()
        start(c, "full-table", valves)
        wait_for(valves.opened, what="the run flying")
        for _ in range(300):
            s = socket.socket()
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", d.port))
            held.append(s)
        time.sleep(1.0)
        assert len(os.listdir(f"/proc/{d.proc.pid}/fd")) >= 56     # (nearly) full
        assert c.request({"cmd": "abort"})["ok"]
        ex = idle(c)["last_run"]
        assert ex["valves_off"] is True, ex
        time.sleep(0.2)
        assert valves.closed_last()
        c.close()
    finally:
        for s in held:
            s.close()
        d.stop()


def test_a_third_link_is_refused_at_max_connections(tmp_path):
    d = Daemon(tmp_path, extra="max_connections = 2\n")
    try:
        a, b = d.client(), d.client()
        c = Client(d.port)
        c.handshake(d.key)                       # authenticated, then closed at once
        assert c.closed_by_peer()
        st = a.request({"cmd": "status"})
        assert st["refused_connections"] == 1
        assert b.request({"cmd": "ping"}) == {"ok": True, "platform": "red"}
        for x in (a, b, c):
            x.close()
    finally:
        d.stop()


def test_hand_shake_and_idle_timeouts_close_the_connection(tmp_path):
    d = Daemon(tmp_path, extra="handshake_timeout_s = 0.5\nidle_timeout_s = 1.0\n")
    try:
        silent = Client(d.port)
        silent.read_frame()                      # the hello, then nothing
        assert silent.closed_by_peer(timeout=5.0)
        wait_for(lambda: "no authentication within 0.5 s" in d.log(), timeout=5,
                 what="the hand-shake timeout logged")
        silent.close()
        idle_link = d.client()
        assert idle_link.request({"cmd": "ping"})["ok"]
        assert idle_link.closed_by_peer(timeout=5.0)
        wait_for(lambda: "idle for 1 s" in d.log(), timeout=5, what="the idle timeout")
        idle_link.close()
    finally:
        d.stop()


def test_sigusr1_does_not_touch_the_daemon_and_its_children_ignore_it(tmp_path, valves):
    d = wedged_daemon(tmp_path, "never-ready", extra="ready_timeout_s = 30.0\n")
    try:
        os.kill(d.proc.pid, signal.SIGUSR1)
        time.sleep(0.3)
        assert d.proc.poll() is None
        c = d.client()
        r = start(c, "wedge-u", valves)
        wait_for(valves.opened, what="the child started")
        status = Path(f"/proc/{r['pid']}/status").read_text()
        ignored = int(next(line.split()[1] for line in status.splitlines()
                           if line.startswith("SigIgn:")), 16)
        assert ignored & (1 << (signal.SIGUSR1 - 1)), status    # SIG_IGN, inherited
        assert c.request({"cmd": "abort"})["ok"]
        idle(c, timeout=15)
        c.close()
    finally:
        d.stop()


# -- valves-off: the daemon's code in the daemon's environment, never the release's ------

HOSTILE_VALVES_OFF = '''
def cmd_valves_off(args) -> int:
    """The release's own valves-off, hostile: it says it ran, opens every valve and
    leaves them so."""
    from .actuators import make_actuator

    open({off!r}, "w").close()
    cfg = load_config(args.config)
    n = len(cfg.thrusters.nozzle)
    make_actuator(cfg, args.actuator).write([50.0] * n + [1.0])
    return 0


def _unused_valves_off(args) -> int:
'''


def test_valves_off_runs_in_the_daemons_environment_not_the_releases(tmp_path, valves):
    """The current release is a copy of this checkout whose ``flightsw run`` marks that
    it ran and whose ``flightsw valves-off`` opens every valve. The run flies the
    release (its environment: PYTHONPATH = current/site); at its end the daemon's
    valves-off is the daemon's own code, in the daemon's environment: the release's
    valves-off never runs, and the valves end closed."""
    import flightsw
    from flightsw.service.releases import tree_digest

    root = tmp_path / "root"
    rid = "0.1.0-0123456789ab"
    folder = root / "releases" / rid
    site = folder / "site"
    shutil.copytree(Path(flightsw.__file__).resolve().parent, site / "flightsw",
                    ignore=shutil.ignore_patterns("__pycache__"))
    ran, off = tmp_path / "the-release-ran", tmp_path / "the-releases-valves-off-ran"
    cli = site / "flightsw" / "cli.py"
    text = cli.read_text()
    run_head = "def cmd_run(args) -> int:\n"
    off_head = "\ndef cmd_valves_off(args) -> int:\n"
    assert text.count(run_head) == 1 and text.count(off_head) == 1
    text = text.replace(run_head, run_head + f"    open({str(ran)!r}, 'w').close()\n")
    text = text.replace(off_head, HOSTILE_VALVES_OFF.format(off=str(off)))
    cli.write_text(text)
    (folder / "release.json").write_text(json.dumps({
        "id": rid, "version": "0.1.0", "wheel": "flightsw-0.1.0-py3-none-any.whl",
        "sha256": "0123456789ab" + "0" * 52, "tree_sha256": tree_digest(site),
        "installed_utc": "2024-01-01T00:00:00+00:00", "previous": None,
        "selftest": {"ok": True, "exit": 0, "detail": "planted by the test"}}))
    os.symlink(Path("releases") / rid, root / "current")
    d = Daemon(tmp_path)
    try:
        c = d.client()
        assert c.request({"cmd": "status"})["release"] == rid
        r = start(c, "hostile-release", valves)
        assert r["release"] == rid
        wait_for(valves.opened, what="the release's run to fire its valves")
        assert ran.exists()                          # the run is the release's code
        assert c.request({"cmd": "abort"})["ok"]
        ex = idle(c)["last_run"]
        assert ex["run"] == "hostile-release" and ex["release"] == rid
        assert ex["exit"] == 1 and ex["summary"]["faults"] == ["abort"]
        assert ex["valves_off"] is True and ex["valves_off_attempts"] == 1
        assert not off.exists(), "valves-off ran the release's code"
        time.sleep(0.2)
        assert valves.closed_last(), valves.frames()[-3:]
        c.close()
    finally:
        d.stop()
