"""`flightsw run` as a process, over loopback: poses in over UDP, checked valve frames
out over UDP, live telemetry out, the onboard log on disk.

The test plays the motion-capture relay (it sends pose packets of a platform held
30 mm outside the circle's start point) and the valves (it reads the frames): the
Bench of tests/e2e/daemon_kit.py, which the daemon's tests fly their runs on too."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightsw.config import default_config_text
from flightsw.io.telemetry import read_log
from flightsw.wire import CheckedReader, decode_live

sys.path.insert(0, str(Path(__file__).resolve().parent))   # tests/e2e, for daemon_kit

from daemon_kit import Bench  # noqa: E402


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path)
    yield b
    b.stop.set()
    if getattr(b, "proc", None) is not None and b.proc.poll() is None:
        b.proc.kill()


def test_a_run_end_to_end(bench):
    bench.start("--duration", "3", "--controller", "pd", "--run-id", "e2e-run")
    code, out, err = bench.finish()
    assert code == 0, err
    s = json.loads(out)
    assert s["ended"] and s["faults"] == [] and s["state"] == "safe"
    assert s["running_s"] == pytest.approx(3.0, abs=0.01)
    assert s["pose_filtering"] == "kernel"
    assert s["pose"]["accepted"] > 500 and s["pose"]["not_allowed"] == 0
    # the valves: checked frames, decoded without a bad one, opened, then closed
    reader = CheckedReader(8)
    frames = reader.feed(bytes(bench.frames))
    assert reader.bad_frames == 0 and len(frames) >= 1000
    assert frames[0].duties == (0.0,) * 8                    # closed at start-up
    assert any(max(f.duties) > 0 for f in frames)            # the PD pushed
    assert all(f.duties == (0.0,) * 8 for f in frames[-3:])  # closed at the end
    assert frames[-1].air_bearing is False
    seqs = [f.seq for f in frames]
    assert seqs == list(range(len(frames)))                  # nothing lost on loopback
    # the live stream
    live = [decode_live(b) for b in bench.live]
    assert all(d is not None for d in live) and len(live) >= 100
    assert [d["q"] for d in live] == list(range(1, len(live) + 1))
    assert {d["state"] for d in live} >= {2.0}
    # the onboard log: every tick, readable, the same run
    log = read_log(bench.logs / "e2e-run.fswlog")
    assert log.complete
    assert log.records.shape[0] == s["ticks"]
    assert log.header["run"] == "e2e-run" and "[control.pd]" in log.header["config"]
    state = log.column("state")
    running = state == 2.0
    # 3 s at 500 Hz: every deadline either ran (logged) or was skipped (a slip)
    slips = log.column("slips")
    skipped = slips[np.flatnonzero(running)[-1] + 1] - slips[np.flatnonzero(running)[0]]
    assert state[-1] == 3.0 and np.sum(running) + skipped == pytest.approx(1500, abs=1)
    assert np.all(log.column("est_x")[running][10:] == pytest.approx(1.752))


def test_poses_stop_safe_within_a_tick_of_the_timeout(bench):
    bench.start("--duration", "60")
    time.sleep(1.5)
    bench.stop_poses.set()
    code, out, err = bench.finish()
    assert code == 1, err
    s = json.loads(out)
    assert s["faults"] == ["pose_timeout"] and not s["ended"]
    log = read_log(next(bench.logs.glob("*.fswlog")))
    t = log.column("t")
    accepted = log.column("pose_accepted")
    last_pose = t[np.argmax(accepted == accepted.max())]
    i_safe = int(np.argmax(log.column("state") == 3.0))
    # SAFE on the first tick that ran more than the timeout after the last pose: the
    # tick after the timeout (0.102 s), or, if the loaded machine skipped deadlines
    # there, the first one after them (the skipped ones are counted as slips).
    assert t[i_safe] - last_pose > 0.1
    assert t[i_safe - 1] - last_pose <= 0.1 + 1e-9
    slips = log.column("slips")
    skipped = slips[i_safe] - slips[i_safe - 1]
    assert t[i_safe] - t[i_safe - 1] == pytest.approx(0.002 * (1 + skipped))
    first = log.fields.index("valve_0")
    assert np.all(log.records[log.column("state") == 3.0, first:first + 8] == 0.0)
    frames = CheckedReader(8).feed(bytes(bench.frames))
    assert all(f.duties == (0.0,) * 8 for f in frames[-3:])


def test_sigterm_ends_in_safe_with_valves_closed(bench):
    bench.start("--duration", "60")
    time.sleep(1.5)
    bench.proc.send_signal(signal.SIGTERM)
    code, out, err = bench.finish()
    assert code == 1
    s = json.loads(out)
    assert s["faults"] == ["signal"]
    frames = CheckedReader(8).feed(bytes(bench.frames))
    assert any(max(f.duties) > 0 for f in frames)
    assert all(f.duties == (0.0,) * 8 and not f.air_bearing for f in frames[-3:])
    assert read_log(next(bench.logs.glob("*.fswlog"))).complete


def test_a_bad_configuration_is_refused_before_anything_moves(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(default_config_text().replace("mass_kg = 17.24", "mass_kg = -1.0"))
    p = subprocess.run([sys.executable, "-m", "flightsw", "run", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr == ("flightsw: bad.toml: platform.mass_kg: expected a number in "
                        "[0.1, 1000] (kg), got -1.0\n")
