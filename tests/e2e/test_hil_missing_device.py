"""`hil serve` and `hil bench-run` with a serial device (`--device`) that cannot be
opened: one line naming the option, the device and the reason, in flightsw's words for
the same failure (tests/e2e/test_missing_hardware.py), exit status 2, and with --json
one JSON object on stdout and nothing on stderr (both were a pyserial traceback and
exit status 1). Nothing is started: no flight process, no flight configuration
written. Each is the command as a user runs it (a process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from daemon_kit import free_udp_port  # tests/e2e: the one free-port helper

REASONS = {
    "absent": "no such device (is the PWM board plugged in? ls /dev/ttyUSB* /dev/ttyACM*)",
    "directory": "a directory, not a serial port",
    "plain file": "not a serial port (a terminal device is expected)",
}


def device(tmp_path, kind: str) -> str:
    path = tmp_path / "ttyUSB0"
    if kind == "directory":
        path.mkdir()
    elif kind == "plain file":
        path.write_bytes(b"")
    return str(path)


def command(name: str, dev: str, out) -> list[str]:
    if name == "serve":
        return ["serve", "--platform", f"127.0.0.1:{free_udp_port()}", "--transport", "serial",
                "--device", dev, "--timing", "realtime", "--start-timeout", "30"]
    return ["bench-run", "--scenario", "nominal", "--controller", "pd", "--transport",
            "serial", "--device", dev, "--duration", "1", "--out", str(out)]


def hil(*args):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("kind", REASONS)
@pytest.mark.parametrize("name", ["serve", "bench-run"])
def test_a_device_that_cannot_be_opened_is_one_line_and_exit_status_2(tmp_path, name, kind):
    dev = device(tmp_path, kind)
    out = tmp_path / "bench"
    p = hil(*command(name, dev, out))
    assert (p.returncode, p.stdout) == (2, ""), p.stderr
    assert p.stderr.splitlines() == [f"hil: --device: cannot open {dev!r}: {REASONS[kind]}"]
    assert not (out / "flight.toml").exists()          # no flight was started
    if kind == "plain file":
        assert os.path.getsize(dev) == 0                # nothing written to it


@pytest.mark.parametrize("name", ["serve", "bench-run"])
def test_with_json_it_is_one_json_object(tmp_path, name):
    dev = device(tmp_path, "absent")
    p = hil(*command(name, dev, tmp_path / "bench"), "--json")
    assert p.returncode == 2 and p.stderr == "", p.stderr
    assert p.stdout.count("\n") == 1
    assert json.loads(p.stdout) == {"ok": False, "code": "config",
                                    "error": f"--device: cannot open {dev!r}: "
                                             f"{REASONS['absent']}"}
