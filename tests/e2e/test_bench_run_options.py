"""`hil bench-run` first runs (issue 10): `--max-slips N` sets
safety.max_consecutive_slips for the run (checked as the key is), a real-time run that
ends in `slips` names that option, and a run shorter than 30 s says why it has no
steady-state figure instead of printing `max None mm`.

Each is the command as a user runs it (a subprocess, which starts its own unmodified
`flightsw run` process)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from flightsw.config import default_config_text, load_config


def hil(*args, **kw):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True,
                          text=True, timeout=600, stdin=subprocess.DEVNULL, **kw)


def test_max_slips_is_checked_as_the_key_is(tmp_path):
    for bad in ("0", "1000000001"):
        p = hil("bench-run", "--scenario", "nominal", "--controller", "pd",
                "--max-slips", bad, "--out", str(tmp_path))
        assert p.returncode == 2
        assert p.stderr.splitlines() == [
            f"hil: --max-slips: safety.max_consecutive_slips: expected an integer in "
            f"[1, 1000000000], got {bad}"], p.stderr
    assert not (tmp_path / "flight.toml").exists()       # nothing started


def test_max_slips_reaches_the_flight_and_a_short_run_has_no_none(tmp_path):
    out = tmp_path / "bench"
    p = hil("bench-run", "--scenario", "nominal", "--controller", "pd", "--timing", "lockstep",
            "--duration", "3", "--max-slips", "50", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert load_config(out / "flight.toml").safety.max_consecutive_slips == 50
    assert ("  tracking error (true state): max n/a (steady state starts at 30 s; "
            "run >= 30 s)") in p.stdout.splitlines(), p.stdout
    assert "None" not in p.stdout and "nan" not in p.stdout
    assert "--max-slips" not in p.stderr            # no slips: no advice


def _flight_processes(pid: int) -> list[int]:
    """The `flightsw` children of process ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
                cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
            except OSError:          # gone meanwhile
                continue
            if int(stat.rpartition(")")[2].split()[1]) == pid and b"flightsw" in cmdline:
                out.append(int(entry))
    return out


def test_a_real_time_run_ended_by_slips_names_the_option(tmp_path):
    """The flight process is stopped (SIGSTOP) for 50 ms while it flies: 25 deadlines
    missed at once, and with --max-slips 1 the run ends in `slips`. (A longer pose
    timeout and the longest tick watchdog keep the other faults out of the way: a
    tick the stop caught half-way is back long before 100 ms.)"""
    cfg = tmp_path / "bench.toml"
    text = default_config_text()
    for a, b in (("timeout_s = 0.1 ", "timeout_s = 1.0 "),
                 ("[loop]\n", "[loop]\nwatchdog_s = 0.1\n")):
        assert a in text, a
        text = text.replace(a, b)
    cfg.write_text(text)
    out = tmp_path / "bench"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "bench-run", "--scenario", "nominal", "--controller",
         "pd", "--timing", "realtime", "--duration", "20", "--max-slips", "1", "--config",
         str(cfg), "--out", str(out), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        # the flight's onboard log past three blocks of 250 ticks (1.5 s of its loop;
        # 228 kB each): it is flying, the shim's poses came from its first tick on
        log = out / "flight" / "nominal-pd.fswlog"
        deadline = time.monotonic() + 60
        while proc.poll() is None and not (log.exists()
                                           and log.stat().st_size > 3 * 250 * 114 * 8):
            assert time.monotonic() < deadline, "the flight never wrote its log"
            time.sleep(0.05)
        flights = _flight_processes(proc.pid)
        # (on a loaded machine one late tick of its own may have ended it already: the
        # same fault, the same line)
        if flights:
            os.kill(flights[0], signal.SIGSTOP)
            time.sleep(0.05)
            os.kill(flights[0], signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    s = json.loads(stdout)
    assert s["flight_faults"] == ["slips"], s
    assert proc.returncode == 1
    assert ("hil bench-run: the flight missed 1 deadlines in a row "
            "(safety.max_consecutive_slips); on a loaded machine raise it for the run with "
            "--max-slips N") in stderr.splitlines(), stderr
