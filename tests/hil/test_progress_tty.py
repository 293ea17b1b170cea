"""Progress of `hil run`, `hil thesis` and `hil bench-run` (hil.study.progress): a bar
on a terminal, nothing of it anywhere else.

PROGRESS-1: with stderr a pipe a run writes no carriage return and no bar (its plain
lines only). PROGRESS-2: with stderr a pseudo-terminal (os.openpty; the command a real
subprocess whose stderr is the pty's slave) tqdm's bar is drawn: ``%|`` and the tick
count. (Before, no command drew a bar.)
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pty_kit import NEVER, read_until

from flightsw.config import default_config_text

pytest.importorskip("tqdm")          # the progress extra


def run_on_pty(args, cwd) -> tuple[int, bytes, bytes]:
    """Run ``python -m hil ARGS`` with stderr on a pseudo-terminal; returns (exit
    status, stdout, every byte the terminal received)."""
    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "hil", *args], cwd=cwd,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    term = bytearray()
    try:
        read_until(master, proc, NEVER, term)          # to the end of the run
        out = proc.stdout.read()
        return proc.wait(timeout=600), out, bytes(term)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def run_on_pipe(args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=cwd, capture_output=True,
                          stdin=subprocess.DEVNULL, timeout=600)


def short_config(tmp_path, seconds: float):
    path = tmp_path / "short.toml"
    path.write_text(default_config_text().replace("duration_s = 180.0",
                                                  f"duration_s = {seconds!r}"))
    return str(path)


RUN = ["run", "--scenario", "nominal", "--controller", "pd", "--duration", "40"]


def test_hil_run_draws_a_bar_on_a_terminal_only(tmp_path):
    """PROGRESS-1, PROGRESS-2 for `hil run` (20,000 ticks)."""
    code, out, term = run_on_pty(RUN, tmp_path)
    assert code == 0, term
    assert b"%|" in term and b"/20.0k [" in term, term[-400:]
    assert b"nominal" in term and b"\r" in term
    assert b"%|" not in out and b"\r" not in out        # the table on stdout is clean
    p = run_on_pipe(RUN, tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stderr == b"", p.stderr                     # nothing at all into the pipe
    assert b"\r" not in p.stdout and b"steady max" in p.stdout


def test_hil_thesis_draws_a_bar_on_a_terminal_only(tmp_path):
    """PROGRESS-1, PROGRESS-2 for `hil thesis` (eight runs of 2 s: 8,000 ticks), its
    per-run lines kept in both cases."""
    args = ["thesis", "--config", short_config(tmp_path, 2.0), "--no-figures", "--jobs", "2",
            "--out", str(tmp_path / "out")]
    code, out, term = run_on_pty(args, tmp_path)
    assert code == 0, term
    assert b"%|" in term and b"/8.00k [" in term, term[-400:]
    assert term.count(b"[") >= 8 and b"[8/8]" in term
    p = run_on_pipe(args, tmp_path)
    assert p.returncode == 0, p.stderr
    assert b"\r" not in p.stderr and b"%|" not in p.stderr
    lines = p.stderr.decode().splitlines()
    assert sum(line.startswith("[") for line in lines) == 8, lines


def test_hil_bench_run_draws_a_bar_on_a_terminal_only(tmp_path):
    """PROGRESS-1, PROGRESS-2 for `hil bench-run` (a flight process in lockstep, 3 s:
    1,501 ticks of the shim)."""
    args = ["bench-run", "--scenario", "nominal", "--controller", "pd", "--timing", "lockstep",
            "--duration", "3", "--out", str(tmp_path / "bench")]
    code, out, term = run_on_pty(args, tmp_path)
    assert code == 0, (out, term)
    assert b"%|" in term and b"/1.50k [" in term, term[-400:]
    p = run_on_pipe(args, tmp_path)
    assert p.returncode == 0, p.stderr
    assert b"\r" not in p.stderr and b"%|" not in p.stderr
    assert p.stderr.decode().splitlines() == ["nominal pd: lockstep over udp, ideal valves"]
