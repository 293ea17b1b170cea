"""First runs of `hil run` / `hil thesis` (issue 10): a scenario file's long name keeps
its own column, and a figure a run cannot have (the steady state starts at 30 s; no
thesis figure for a scenario of one's own) is said in words, never `None`, `nan`, a
bare `-` or a traceback.

Each command runs as a user runs it: a subprocess, its stdout and stderr read."""

from __future__ import annotations

import json
import subprocess
import sys

from flightsw.config import default_config_text

SCENARIO_FILE = """\
[[scenario]]
name = "heavy-and-noisy"
base = "nominal"
description = "heavier, and noisy poses"
mass_kg = 26.37
pose_noise = { position_m = [0.001, 0.001], attitude_rad = 0.001 }
"""


def hil(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True,
                          text=True, timeout=600, cwd=cwd)


def table_row(stdout: str, scenario: str) -> str:
    lines = stdout.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("scenario"))
    assert set(lines[head + 1]) == {"-"}
    row = next(line for line in lines[head + 2:] if line.startswith(scenario))
    return lines[head], row


def test_a_scenario_file_with_a_long_name_keeps_its_columns(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(SCENARIO_FILE)
    p = hil("run", "--scenario", str(f), "--controller", "sac", "--duration", "31")
    assert p.returncode == 0, p.stderr
    head, row = table_row(p.stdout, "heavy-and-noisy")
    # the name, then at least two spaces, then the controller, under its header
    assert row.startswith("heavy-and-noisy  SAC")
    assert row.index("SAC") == head.index("controller")
    # every figure right-aligned under its header's end, as wide as the header line
    fields = row.split()
    assert fields[:2] == ["heavy-and-noisy", "SAC"]
    steady = float(fields[2])
    assert 0.0 < steady < 50.0 and fields[3] == "mm"
    assert row.index(" mm", row.index("SAC")) + 3 == head.index("steady max") + len("steady max")
    # no thesis figure for a scenario of one's own: said so, not "- mm"
    assert row.endswith("n/a (not in chapter 4)")
    assert "- mm" not in p.stdout


def test_a_run_shorter_than_30_s_says_why_it_has_no_steady_figure(tmp_path):
    p = hil("run", "--scenario", "nominal", "--controller", "pd", "--duration", "10")
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    head, row = table_row(p.stdout, "nominal")
    assert row.split()[:4] == ["nominal", "PD", "n/a", "n/a"]
    assert float(row.split()[4]) == 350.0            # the transient is there: 0 to 15 s
    assert "thesis (steady)" in head and row.endswith("1-2 mm")
    assert "n/a: steady state starts at 30 s; run >= 30 s" in p.stdout.splitlines()
    # the JSON has null there (as the summary's docstring promises)
    j = hil("run", "--scenario", "nominal", "--controller", "pd", "--duration", "10", "--json")
    row = json.loads(j.stdout)
    assert row["steady_max_mm"] is None and row["steady_rms_mm"] is None
    assert row["transient_max_mm"] == 350.0


def test_thesis_with_runs_shorter_than_30_s(tmp_path):
    """Every line of `hil thesis` (its progress on stderr, its table) says n/a where a
    2 s run has no steady state; before, its progress line raised a TypeError."""
    cfg = tmp_path / "short.toml"
    text = default_config_text()
    assert "duration_s = 180.0" in text
    cfg.write_text(text.replace("duration_s = 180.0", "duration_s = 2.0"))
    p = hil("thesis", "--config", str(cfg), "--out", str(tmp_path / "out"), "--no-figures",
            "--jobs", "2")
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    progress = [line for line in p.stderr.splitlines() if line.startswith("[")]
    assert len(progress) == 8
    assert all("steady n/a (steady state starts at 30 s; run >= 30 s)" in line
               for line in progress), progress
    rows = [line for line in p.stdout.splitlines()
            if line.split()[:1] and line.split()[0] in ("nominal", "unknown-mass",
                                                        "perturbation", "off-nominal")]
    assert len(rows) == 8
    assert all(r.split()[2:4] == ["n/a", "n/a"] for r in rows), rows
    assert "None" not in p.stdout + p.stderr and "nan" not in p.stdout + p.stderr
