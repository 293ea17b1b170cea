"""``ground logs export RUN``: a collected run's onboard log out through flightsw's
export (flightsw.io.logexport; its own tests: tests/flightsw/io/test_logexport.py),
read from the runs directory with no daemon; every user error one line, exit 2."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from flightsw.config import default_config, default_config_text
from flightsw.host.flight import Flight
from flightsw.io import read_log
from flightsw.io.clock import VirtualClock
from flightsw.tick.ports import ActuatorBase, PoseSourceBase
from ground.cli import main as ground_main
from ground.runs import RunRecord

RUN = "red-20261217T101500Z-pd"


class Valves(ActuatorBase):
    def write(self, command):
        pass


class Poses(PoseSourceBase):
    """One pose a tick, drifting near the circle's start."""

    def __init__(self, clock):
        self.clock = clock
        self.k = 0

    def poll(self, out):
        self.k += 1
        t = self.clock.now()
        for i, v in enumerate((1.0, float(self.k), 1.7e9 + t, 1.752 + 0.01 * math.sin(t),
                               0.376, math.pi / 2, 1.0)):
            out[i] = v


@pytest.fixture
def station(tmp_path):
    """A ground configuration and a runs directory holding RUN, collected (its log a
    real 0.5 s flight's), and a run whose log is not in yet."""
    runs = tmp_path / "runs"
    runs.mkdir()
    cfg = tmp_path / "ground.toml"
    cfg.write_text(f'[ground]\nsocket = "{tmp_path / "none.sock"}"\nruns_dir = "{runs}"\n')
    clk = VirtualClock()
    f = Flight(default_config(), duration_s=0.5, clock=clk, actuator=Valves(),
               poses=Poses(clk), log_dir=tmp_path / "pi", live=False, realtime=False,
               controller="pd", run_id=RUN, config_text=default_config_text())
    assert f.run()["ended"]
    text = default_config_text()
    rec = RunRecord.create(runs / RUN, text, platform="red", controller="pd", scenario="",
                           duration=0.5, token=7)
    data = f.log_path.read_bytes()
    (runs / RUN / "flight.fswlog").write_bytes(data)
    rec.collected(len(data), hashlib.sha256(data).hexdigest())
    RunRecord.create(runs / "red-pending", text, platform="red", controller="pd",
                     scenario="", duration=0.5, token=8)
    return cfg, runs, read_log(runs / RUN / "flight.fswlog")


def _ground(cfg, *argv, cwd):
    return subprocess.run([sys.executable, "-m", "ground", "--config", str(cfg), *argv],
                          capture_output=True, text=True, timeout=120, cwd=cwd)


def test_a_collected_run_exports_to_the_bit(station, tmp_path):
    """Through a real process, no daemon running: ./RUN.mat by default, loadmat gives
    every field back to the bit, with the units and the configuration."""
    cfg, runs, log = station
    work = tmp_path / "work"
    work.mkdir()
    p = _ground(cfg, "logs", "export", RUN, "--format", "mat", cwd=work)
    assert p.returncode == 0, p.stderr
    assert p.stdout == (f"{RUN}.mat: {log.records.shape[0]} records x {len(log.fields)} "
                        f"fields (mat)\n") and p.stderr == ""
    d = scipy.io.loadmat(work / f"{RUN}.mat")
    for i, name in enumerate(log.fields):
        assert d[name][:, 0].view(np.uint64).tobytes() == \
            log.records[:, i].view(np.uint64).tobytes(), name
    assert str(d["config"][0]) == default_config_text()
    assert str(d["units"]["est_x"][0, 0][0]) == "m"
    assert json.loads(str(d["meta"][0]))["run"] == RUN
    # --json after the command, and -o: the answer as one JSON document
    p = _ground(cfg, "logs", "export", RUN, "--format", "parquet", "-o",
                str(tmp_path / "r.parquet"), "--json", cwd=work)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout) == {"run": RUN, "file": str(tmp_path / "r.parquet"),
                                    "format": "parquet", "records": log.records.shape[0],
                                    "fields": len(log.fields), "renamed": {}}
    # the runs directory is left as it was: nothing written next to the log
    assert sorted(x.name for x in (runs / RUN).iterdir()) == ["config.toml", "flight.fswlog",
                                                              "run.json"]


def test_errors_are_one_line_and_exit_2(station, tmp_path, capsys, monkeypatch):
    cfg, runs, _ = station
    monkeypatch.chdir(tmp_path)
    (tmp_path / f"{RUN}.csv").write_text("mine\n")
    cases = [
        (["--format", "csv"], f"ground: {RUN}.csv: exists already (--force to overwrite)"),
        (["--format", "xlsx"], "ground: --format: expected one of csv, npz, mat, parquet, "
                               "got 'xlsx'"),
    ]
    for extra, want in cases:
        assert ground_main(["--config", str(cfg), "logs", "export", RUN, *extra]) == 2
        out, err = capsys.readouterr()
        assert (out, err) == ("", want + "\n")
    assert (tmp_path / f"{RUN}.csv").read_text() == "mine\n"
    for run, want in [("nope", "ground: run: expected a run on record, got 'nope'"),
                      ("../runs", "ground: run: expected the name of a run on record, got "
                                  "'../runs'"),
                      ("red-pending", "ground: run red-pending: expected its log collected "
                                      "(state started), got none yet")]:
        assert ground_main(["--config", str(cfg), "logs", "export", run, "--format", "npz"]) == 2
        assert capsys.readouterr() == ("", want + "\n")
    monkeypatch.setitem(sys.modules, "scipy", None)
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    assert ground_main(["--config", str(cfg), "logs", "export", RUN, "--format", "mat"]) == 2
    assert capsys.readouterr() == ("", "ground: --format mat: expected scipy installed, got "
                                       "none: pip install 'flightsw[export]'\n")
    assert not Path(tmp_path / f"{RUN}.mat").exists()
    assert ground_main(["--config", str(cfg), "logs", "export", RUN, "--format", "csv",
                        "--force"]) == 0
    lines = (tmp_path / f"{RUN}.csv").read_text().splitlines()
    assert lines[0].startswith("t,pose_fresh,") and lines[1].startswith("s,1,1,s,m,")
