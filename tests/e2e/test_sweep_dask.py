"""SWP-5, SWP-6 (hil/study/sweep/run.py): a sweep on a real Dask cluster started here
(``dask scheduler`` and two ``dask worker`` processes on loopback, no nanny), trial by
trial the local pool's results; a worker SIGKILLed mid-sweep, the sweep completes with
every trial exactly once; ``hil sweep`` as a user runs it, a process."""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import time

import pytest

from flightsw.config import default_config
from hil.study.sweep import ResultStore, parse_sweep, run_sweep, trial_key
from hil.study.sweep.cluster import LoopbackCluster

pytest.importorskip("distributed")
pytestmark = pytest.mark.slow

SPEC = """
[sweep]
name = "dask"
scenario = "perturbation"
trials = 2
group = 1
duration_s = 35.0
[[sweep.parameter]]
key = "scenario.perturbation.period_s"
values = [7.0, 10.0]
[[sweep.parameter]]
key = "scenario.mass_kg"
values = [17.24, 30.0]
"""
METRICS = ("steady_max_mm", "steady_rms_mm", "transient_max_mm", "impulse_ns",
           "force_saturated_s", "torque_saturated_s", "faults")


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    run_sweep(parse_sweep(SPEC), default_config(), out, jobs=2)
    return {r["trial_key"]: r for r in ResultStore(out).table().to_pylist()}


@pytest.fixture
def cluster(tmp_path):
    with LoopbackCluster(2, log=tmp_path / "cluster.log") as c:
        yield c


def _expected_keys():
    spec = parse_sweep(SPEC)
    return {trial_key(p.key, c, s) for p in spec.points(default_config())
            for c in ("pd", "sac") for s in (0, 1)}


def test_on_the_cluster_the_trials_are_the_local_pools(tmp_path, cluster, local):
    """SWP-5, through the command (a process), as a user runs it."""
    path = tmp_path / "s.toml"
    path.write_text(SPEC)
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "hil", "sweep", str(path), "--out", str(out),
                        "--scheduler", cluster.address, "--json", "--no-report"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    summ = json.loads(p.stdout)
    assert (summ["trials"], summ["flown"], summ["failed_tasks"]) == (16, 16, {})
    assert summ["where"] == f"dask {cluster.address}"
    rows = {r["trial_key"]: r for r in ResultStore(out).table().to_pylist()}
    assert set(rows) == set(local) == _expected_keys()
    for k, r in rows.items():
        for m in METRICS:
            assert r[m] == local[k][m], (k, m)


def test_a_worker_killed_mid_sweep_and_every_trial_once(tmp_path, cluster, local):
    """SWP-6: SIGKILL one worker once two tasks are recorded; the scheduler gives its
    task to the other; every trial on record once, each equal to the local pool's."""
    path = tmp_path / "s.toml"
    path.write_text(SPEC)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "sweep", str(path), "--out", str(out),
                             "--scheduler", cluster.address, "--json", "--no-report"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # two tasks back (the progress lines on stderr: "[n/16] point ..."), then the kill
    seen, early = 0, []
    deadline = time.monotonic() + 300
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stderr, selectors.EVENT_READ)
        while seen < 2:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            if sel.select(timeout=0.5):
                line = proc.stderr.readline()
                early.append(line)
                seen += line.startswith("[")
    victim = cluster.worker_pids()[0]
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, "".join(early) + stderr[-3000:]
    summ = json.loads(stdout)
    assert summ["failed_tasks"] == {} and summ["flown"] == 16
    keys = ResultStore(out).table().column("trial_key").to_pylist()
    assert len(keys) == 16 and set(keys) == _expected_keys()
    assert cluster.workers[0].wait(10) == -signal.SIGKILL
    rows = {r["trial_key"]: r for r in ResultStore(out).table().to_pylist()}
    for k, r in rows.items():
        assert r["steady_max_mm"] == local[k]["steady_max_mm"], k
