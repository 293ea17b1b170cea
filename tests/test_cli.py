"""The console scripts, as a user calls them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil.cli import main as hil_main


def run(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_hil_run_json_and_outputs(tmp_path):
    p = run("hil", "run", "--scenario", "perturbation", "--controller", "pd", "--duration", "40",
            "--json", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    row = json.loads(p.stdout)
    assert row["scenario"] == "perturbation" and row["controller"] == "pd"
    assert row["ticks"] == 20000
    assert {"steady_max_mm", "steady_rms_mm", "transient_max_mm"} <= set(row)
    assert 0 < row["steady_rms_mm"] <= row["steady_max_mm"] < 20
    assert json.loads((tmp_path / "perturbation-pd.json").read_text()) == row
    assert (tmp_path / "perturbation-pd.csv").stat().st_size > 0
    # and --help names what it writes (it promised a summary.json that never came)
    h = " ".join(run("hil", "run", "--help").stdout.split())
    assert "SCENARIO-CONTROLLER.json (the summary)" in h and "summary.json" not in h


def test_hil_run_table(capsys):
    assert hil_main(["run", "--scenario", "nominal", "--controller", "sac", "--duration", "31"]) == 0
    out = capsys.readouterr().out
    assert "nominal" in out and "SAC" in out and "15500 ticks" in out


def test_hil_run_noise_and_config(tmp_path, capsys):
    from flightsw.config import default_config_text

    cfg = tmp_path / "platform.toml"
    cfg.write_text(default_config_text().replace('position = "sac"', 'position = "pd"'))
    assert hil_main(["run", "--scenario", "nominal", "--config", str(cfg), "--duration", "2",
                     "--noise-m", "0.0001", "--seed", "5", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["controller"] == "pd"


@pytest.mark.parametrize("argv, message", [
    (["run", "--scenario", "nominal", "--duration", "-1"],
     "hil: --duration: expected a number > 0, got -1.0\n"),
    (["run", "--scenario", "nominal", "--noise-m", "-0.1"],
     "hil: --noise-m: expected a number >= 0, got -0.1\n"),
    (["thesis", "--jobs", "0"], "hil: --jobs: expected a number > 0, got 0\n"),
])
def test_hil_bad_arguments(argv, message, capsys):
    assert hil_main(argv) == 2
    assert capsys.readouterr().err == message


def test_flightsw_bench_json():
    p = run("flightsw", "bench", "--json", "--ticks", "20000")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert {"tick_median_us", "tick_p99_us", "alloc_bytes_per_tick", "stages"} <= set(r)
    assert list(r["stages"]) == ["clock", "pose", "estimate", "guidance", "position",
                                 "attitude", "frame", "allocate", "monitor", "valves",
                                 "actuate", "telemetry"]
    assert r["ticks"] == 20000
    assert r["alloc_bytes_per_tick"] == 0          # deterministic, unlike time
    assert 0 < r["tick_median_us"] <= r["tick_p99_us"]


def test_flightsw_bench_rejects_short_runs(capsys):
    from flightsw.cli import main

    assert main(["bench", "--ticks", "100"]) == 2
    assert capsys.readouterr().err == "flightsw: --ticks: expected an integer >= 20000, got 100\n"
    # and --help says so before anyone tries
    p = run("flightsw", "bench", "--help")
    assert p.returncode == 0 and "at least 20000 (default 50000)" in " ".join(p.stdout.split())


def test_versions():
    """Every command says the build's version (git's, through setuptools-scm:
    tests/test_packaging.py checks it against the checkout's commit)."""
    from flightsw import __version__

    for prog, name in (("flightsw", "flightsw"), ("hil", "hil (flightsw)"),
                       ("ground", "ground (flightsw)")):
        p = run(prog, "--version")
        assert p.returncode == 0 and p.stdout == f"{name} {__version__}\n", p.stderr
