"""Chapter 4 reproduced by the main job, `hil thesis`, with the shipped defaults.

One end-to-end run of the command (a subprocess, as a user runs it) feeds every
assertion: steady state from 30 s, maximum tracking error, eq. (4.4).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from hil.study import figures

pytestmark = pytest.mark.slow

KEYS = {"scenario", "controller", "steady_max_mm", "steady_rms_mm", "transient_max_mm"}


@pytest.fixture(scope="module")
def thesis(tmp_path_factory):
    out = tmp_path_factory.mktemp("thesis")
    proc = subprocess.run([sys.executable, "-m", "hil", "thesis", "--json", "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    return out, {(r["scenario"], r["controller"]): r for r in rows}, rows, proc.stderr


def steady(results, scenario, controller):
    return results[(scenario, controller)]["steady_max_mm"]


def test_json_document_is_stable(thesis):
    _, results, rows, _ = thesis
    assert len(rows) == 8
    assert [(r["scenario"], r["controller"]) for r in rows] == [
        (s, c) for s in ("nominal", "unknown-mass", "perturbation", "off-nominal")
        for c in ("pd", "sac")]
    for r in rows:
        assert KEYS <= set(r)
        assert r["ticks"] == 90000 and r["duration_s"] == 180.0
        assert r["steady_rms_mm"] <= r["steady_max_mm"]


def test_nominal(thesis):
    _, res, _, _ = thesis
    assert steady(res, "nominal", "pd") <= 2.0
    assert 3.0 <= steady(res, "nominal", "sac") <= 5.0


def test_unknown_mass(thesis):
    _, res, _, _ = thesis
    assert steady(res, "unknown-mass", "pd") > steady(res, "nominal", "pd")
    assert abs(steady(res, "unknown-mass", "sac") - steady(res, "nominal", "sac")) <= 0.5


@pytest.mark.parametrize("scenario", ["perturbation", "off-nominal"])
def test_perturbed(thesis, scenario):
    _, res, _, _ = thesis
    pd, sac = steady(res, scenario, "pd"), steady(res, scenario, "sac")
    assert 8.0 <= pd <= 14.0
    assert sac <= 9.0
    assert sac <= 0.75 * pd          # at least 25 % below PD


def test_off_nominal_is_worst_for_pd(thesis):
    _, res, _, _ = thesis
    assert steady(res, "off-nominal", "pd") >= steady(res, "perturbation", "pd")


def test_outputs_written(thesis):
    out, _, rows, stderr = thesis
    assert json.loads((out / "summary.json").read_text()) == rows
    for line in ("[8/8]",):
        assert line in stderr                       # progress per run
    with open(out / "off-nominal-sac.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        first = next(reader)
        n = 1 + sum(1 for _ in reader)
    assert header[:8] == ["t", "true_x", "true_y", "true_theta", "true_vx", "true_vy",
                          "true_omega", "force_x"]
    assert "sac_kie_trace" in header and "duty_7" in header
    assert n == 90000 // 25
    assert float(first[1]) == pytest.approx(1.752) and float(first[2]) == pytest.approx(0.756)
    if not figures.available():
        pytest.skip("matplotlib not installed: figures not drawn")
    for name in ("nominal", "unknown-mass", "perturbation", "off-nominal", "nominal-transient"):
        png = (out / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


# The closed loop pinned (measured on the shipped configuration when this test was
# written): steady-state max and RMS tracking error (mm), the largest attitude error
# (mrad) and the nozzles' total impulse (N s) of each run. The thesis bands above
# are wide enough that halving a gain, dropping the slope or turning the perturbation
# pass them; these do not. A change that moves one on purpose updates it here, and
# says why in its commit.
# (Issue 12: the Kalman filter became the default estimator. Steady max, RMS and
# impulse moved by less than 2 % (tests/hil/test_estimation.py holds the noise-free
# figures within 2 % of the differentiator's); the largest attitude error, in the
# first second while the platform turns to face the target, is 4.7 % smaller:
# 12.577 -> 11.992 and 14.715 -> 14.152 mrad.)
GOLDEN = {
    ("nominal", "pd"): (1.399, 0.906, 11.992, 8.6039),
    ("nominal", "sac"): (4.423, 4.151, 11.992, 7.8228),
    ("unknown-mass", "pd"): (2.198, 1.435, 14.152, 12.7746),
    ("unknown-mass", "sac"): (4.416, 4.004, 14.152, 12.5722),
    ("perturbation", "pd"): (9.521, 4.416, 11.992, 35.0838),
    ("perturbation", "sac"): (6.691, 3.981, 11.992, 35.0053),
    ("off-nominal", "pd"): (10.335, 4.82, 14.152, 38.9322),
    ("off-nominal", "sac"): (6.751, 3.888, 14.152, 41.1943),
}
GOLDEN_KEYS = ("steady_max_mm", "steady_rms_mm", "attitude_max_mrad", "impulse_ns")


@pytest.mark.parametrize("run", sorted(GOLDEN))
def test_the_closed_loop_is_pinned_to_2_percent(thesis, run):
    _, res, _, _ = thesis
    got = tuple(res[run][k] for k in GOLDEN_KEYS)
    for key, value, want in zip(GOLDEN_KEYS, got, GOLDEN[run]):
        assert value == pytest.approx(want, rel=0.02), (run, key, got)
