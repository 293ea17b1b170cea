"""What the ground shows once a run is over and when a platform goes, through real
processes (a platform daemon, a ground daemon, ``hil serve`` and the ``ground`` CLI on
loopback):

- ``ground watch`` shows the run's own state once it is over (collected, exit 0),
  not its last frame's "running";
- ``ground logs fetch`` of a collected run transfers nothing (the log here is the
  platform's: size and sha256), ``--force`` fetches it again; counted by the ground
  daemon (``fetched_bytes``) and said in the answer;
- progress: into a pipe no carriage return and one final line (GPROG-1), on a
  pseudo-terminal tqdm's bar (GPROG-2), on a terminal without tqdm the final line
  only (GPROG-3); ``ground watch`` into a pipe, lines and no carriage return (GPROG-4);
- a platform daemon killed (SIGKILL) is seen disconnected by the ground without a
  command to it, with the time since; and connected again once it is back.
"""

from __future__ import annotations

import hashlib
import json
import os
import pty
import select
import signal
import subprocess
import sys
import time

import pytest

from hil.bench.station import Station, readline_within, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A station with one run flown (8 s, lockstep) and collected: (station, run, meta)."""
    s = Station(tmp_path_factory.mktemp("fetch"))
    try:
        s.start()                   # (a start that fails half-way stops what it started)
        serve = s.platforms["red"].serve("nominal", 8.0)
        code, out, err = s.ground("--json", "run", "red", "--controller", "pd",
                                  "--duration", "8")
        run = json.loads(out)["run"]
        meta = wait_for(lambda: (m := json.loads((s.runs / run / "run.json").read_text()))
                        ["state"] == "collected" and m, timeout=120, what="collection")
        serve.communicate(timeout=60)
        yield s, run, meta
    finally:
        s.stop()


def fetched(s) -> int:
    return s.call("platforms")["logs"]["fetched_bytes"]


def test_watch_shows_the_run_collected(flown):
    s, run, meta = flown
    assert meta["exit"] == 0
    code, out, _ = s.ground("watch", "red", "--once")
    assert code == 0 and out.startswith(run)
    assert " collected, exit 0 " in out and " running " not in out, out
    r = json.loads(s.ground("--json", "watch", "red", "--once")[1])
    assert (r["run"], r["state"], r["exit"]) == (run, "collected", 0)
    assert r["frame"]["state"] in (2, 3)       # the last frame as it came


def test_watch_into_a_pipe_writes_lines(flown):
    """GPROG-4: a line per reading that changes (here: one, the run is over), no
    carriage return (it wrote \\r and no newline)."""
    s, run, _ = flown
    p = subprocess.Popen([sys.executable, "-m", "ground", "--config", str(s.config),
                          "watch", "red", "--interval", "0.05"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = readline_within(p, 30)
        assert line.startswith(run) and " collected, exit 0 " in line and "\r" not in line
        time.sleep(0.5)                      # ten readings more, all the same
    finally:
        p.terminate()
        out, err = p.communicate(timeout=30)
    assert "\r" not in out and out == "", out


def test_a_collected_log_is_not_fetched_again(flown):
    s, run, meta = flown
    size, sha = meta["log"]["size"], meta["log"]["sha256"]
    log = s.runs / run / "flight.fswlog"
    assert size > 1 << 20 and hashlib.sha256(log.read_bytes()).hexdigest() == sha
    before = fetched(s)
    assert before >= size                   # the collector's own fetch
    code, out, err = s.ground("--json", "logs", "fetch", run)
    r = json.loads(out)
    assert code == 0 and r["transferred"] == 0 and r["already_collected"] is True
    assert r["log"] == {"size": size, "sha256": sha}
    code, out, err = s.ground("logs", "fetch", run)
    assert code == 0 and err == "" and "nothing transferred" in out
    assert fetched(s) == before
    code, out, err = s.ground("--json", "logs", "fetch", run, "--force")
    r = json.loads(out)
    assert code == 0 and r["transferred"] == size and r["already_collected"] is False
    assert fetched(s) == before + size
    assert hashlib.sha256(log.read_bytes()).hexdigest() == sha
    code, out, err = s.ground("--json", "logs", "fetch", run)
    assert json.loads(out)["transferred"] == 0 and fetched(s) == before + size


def lose_the_log(s, run) -> None:
    """The collected log here gone (the record still says collected): the next
    ``logs fetch`` transfers it whole, with its progress."""
    (s.runs / run / "flight.fswlog").unlink()


def test_progress_into_a_pipe_is_one_line(flown):
    """GPROG-1."""
    s, run, meta = flown
    lose_the_log(s, run)
    code, out, err = s.ground("logs", "fetch", run)
    assert "\r" not in err and err == f"fetch: {meta['log']['size']} bytes\n", err
    assert code == 0 and f"({meta['log']['size']} bytes transferred)" in out


def on_a_terminal(s, *args, env=None) -> tuple[int, str]:
    """``ground ARGS`` with stderr a pseudo-terminal: (exit status, what it drew)."""
    master, slave = pty.openpty()
    try:
        p = subprocess.Popen([sys.executable, "-m", "ground", "--config", str(s.config),
                              *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=slave, env=env)
        os.close(slave)
        slave = None
        drawn = bytearray()
        while True:
            ready, _, _ = select.select([master], [], [], 60)
            if not ready:
                p.kill()
                raise AssertionError(f"nothing on the terminal for 60 s: {bytes(drawn)!r}")
            try:
                chunk = os.read(master, 65536)
            except OSError:                 # EIO: the last writer closed it
                break
            if not chunk:
                break
            drawn += chunk
        return p.wait(60), drawn.decode(errors="replace")
    finally:
        if slave is not None:
            os.close(slave)
        os.close(master)


def test_progress_on_a_terminal_is_a_bar(flown):
    """GPROG-2: tqdm's bar (its "%|" and the total)."""
    pytest.importorskip("tqdm")
    s, run, meta = flown
    lose_the_log(s, run)
    code, drawn = on_a_terminal(s, "logs", "fetch", run)
    assert code == 0 and "fetch:" in drawn and "100%|" in drawn, drawn


def test_progress_on_a_terminal_without_tqdm_is_the_final_line(flown, tmp_path):
    """GPROG-3: tqdm not importable (a package of that name that fails first on the
    path): no bar, no error, the final line."""
    s, run, meta = flown
    (tmp_path / "tqdm").mkdir()
    (tmp_path / "tqdm" / "__init__.py").write_text("raise ImportError('no tqdm here')\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path) + os.pathsep
               + os.environ.get("PYTHONPATH", ""))
    lose_the_log(s, run)
    code, drawn = on_a_terminal(s, "logs", "fetch", run, env=env)
    assert code == 0 and "%|" not in drawn, drawn
    assert drawn.replace("\r\n", "\n") == f"fetch: {meta['log']['size']} bytes\n", drawn


def test_a_killed_platform_daemon_is_seen_disconnected(flown):
    """Last (it kills the platform daemon, then starts it again). The ground learns
    without being asked anything for the platform: the end of the link's stream."""
    s, run, _ = flown
    p = s.platforms["red"]

    def link():
        code, out, _ = s.ground("--json", "platforms")
        assert code == 0
        return json.loads(out)[0]

    up = link()
    assert up["state"] == "connected" and up["since"]
    p.proc.send_signal(signal.SIGKILL)
    p.proc.wait(10)
    for _ in range(100):                # bounded: a generous number of looks
        now = link()
        if now["state"] != "connected":
            break
        time.sleep(0.1)
    assert now["state"] == "disconnected" and now["connected"] is False, now
    assert now["since"] >= up["since"]
    assert now["lost"].startswith("the platform "), now    # seen on the link, not a ping
    code, out, _ = s.ground("platforms")
    assert code == 0 and out.split()[2:5] == ["disconnected", "since", now["since"]], out
    p.start()
    back = wait_for(lambda: (x := link())["state"] == "connected" and x, timeout=60,
                    what="the link back")
    assert back["since"] >= now["since"]
