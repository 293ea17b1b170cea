"""SIGTERM to ``flightsw daemon`` (every ``systemctl stop`` and ``restart``) with a
ground connected ends it cleanly: exit status 0 and nothing in its log that reads as
a failure (no traceback, no CancelledError), whether the ground's link is idle or a
command of it is still being worked on (a deploy's selftest, in a thread).

Before the fix, a connection still busy 2 s after SIGTERM was left for asyncio.run to
cancel, and Python 3.11's streams logged "Exception in callback ... CancelledError"
with a traceback for it (Python 3.12 and later say nothing)."""

from __future__ import annotations

import hashlib
import io
import signal
import sys
import time
import zipfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from daemon_kit import Daemon  # noqa: E402

from hil.bench.station import wait_for  # noqa: E402

pytestmark = pytest.mark.slow

SELFTEST_S = 4.0        # the stand-in release's selftest: busy past the 2 s grace


def slow_wheel() -> tuple[str, bytes]:
    """A stand-in release whose ``python -m flightsw selftest`` takes SELFTEST_S, then
    passes."""
    name = "flightsw-9.8-py3-none-any.whl"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("flightsw/__init__.py", "__version__ = '9.8'\n")
        z.writestr("flightsw/__main__.py",
                   f"import time\ntime.sleep({SELFTEST_S})\nprint('selftest of 9.8')\n")
        z.writestr("flightsw-9.8.dist-info/WHEEL",
                   "Wheel-Version: 1.0\nRoot-Is-Purelib: true\n")
    return name, buf.getvalue()


def clean_exit(d: Daemon) -> str:
    code = d.proc.wait(120)
    log = d.log()
    assert code == 0, log
    for word in ("Traceback", "CancelledError", "ERROR", "Exception in callback"):
        assert word not in log, log
    return log


def test_sigterm_with_an_idle_ground_link_is_clean(tmp_path):
    d = Daemon(tmp_path)
    try:
        c = d.client()
        assert c.request({"cmd": "ping"})["platform"] == "red"
        d.proc.send_signal(signal.SIGTERM)
        log = clean_exit(d)
        assert "ground connected" in log
        assert c.closed_by_peer()
    finally:
        d.stop()


def test_sigterm_while_a_command_is_busy_is_clean(tmp_path):
    """A deploy_commit in progress (the release's selftest running in the daemon's
    thread) and an idle link: both connections are ended, the busy one by
    cancellation, and the daemon exits 0 once the selftest's thread is done."""
    d = Daemon(tmp_path, extra="qualify = false\n")
    try:
        idle = d.client()
        busy = d.client()
        name, data = slow_wheel()
        up = busy.request({"cmd": "deploy_begin", "name": name, "size": len(data),
                           "sha256": hashlib.sha256(data).hexdigest()})
        assert up["ok"], up
        r = busy.request({"cmd": "deploy_chunk", "upload": up["upload"], "offset": 0,
                          "data": data})
        assert r["ok"] and r["have"] == len(data), r
        busy.sock.sendall(busy.packed({"cmd": "deploy_commit", "upload": up["upload"]}))
        busy.seq += 1
        # the selftest has started: its release folder is being made
        wait_for(lambda: any((d.root / "releases").iterdir()), timeout=30,
                 what="the release being installed")
        time.sleep(0.5)
        d.proc.send_signal(signal.SIGTERM)
        log = clean_exit(d)
        assert "stopping: 1 connections still busy, cancelled" in log
        assert idle.closed_by_peer() and busy.closed_by_peer()
    finally:
        d.stop()
