"""``hil run --mat FILE`` and ``hil thesis --mat DIR``: a simulation's series, every
tick, as MATLAB .mat through flightsw's one export (flightsw.io.logexport, the layout
of ``flightsw log export --format mat``): every record field, the plant's true state,
its forces and the tracking error back to the bit, with units and the configuration;
scipy missing: one line before anything is simulated."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import scipy.io

import hil.study.thesis as thesis
from flightsw.config import default_config, load_config_text
from flightsw.tick import RecordLayout, si_unit
from hil.cli import main as hil_main
from hil.lockstep.runner import TRUE_STATE_NAMES, run_scenario
from hil.model.scenario import builtin_scenarios
from hil.study.results import csv_columns


def _bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64).tobytes()


def _check_mat(path, res, cfg):
    """The .mat at ``path`` holds ``res`` to the bit, in flightsw's export layout."""
    d = scipy.io.loadmat(path)
    names = [str(c[0]) for c in d["fields"][:, 0]]
    assert names == csv_columns(res) and names[0] == "t"
    n = len(res.t)
    assert all(d[name].shape == (n, 1) and d[name].dtype == np.float64 for name in names)
    assert _bits(d["t"][:, 0]) == _bits(res.t)
    for i, s in enumerate(TRUE_STATE_NAMES):
        assert _bits(d[f"true_{s}"][:, 0]) == _bits(res.true[:, i]), s
    for i, s in enumerate(("x", "y", "tau")):
        assert _bits(d[f"force_{s}"][:, 0]) == _bits(res.force[:, i]), s
    assert _bits(d["error_m"][:, 0]) == _bits(res.error_m)
    for i, name in enumerate(res.names):
        assert _bits(d[name][:, 0]) == _bits(res.record[:, i]), name
    units = {k: str(d["units"][k][0, 0][0]) for k in d["units"].dtype.names}
    layout = {f.name: si_unit(f.unit, 0.001) for f in RecordLayout(8).fields}
    assert {k: units[k] for k in res.names} == {k: layout[k] for k in res.names}
    assert (units["true_theta"], units["force_tau"], units["error_m"]) == ("rad", "N m", "m")
    assert units["sac_ke_xx"] == "N/(0.001 m)"
    assert load_config_text(str(d["config"][0])) == cfg
    return json.loads(str(d["meta"][0]))


def test_hil_run_mat_writes_every_tick_to_the_bit(tmp_path):
    """A real process; the same run in-process (deterministic) is the reference."""
    out = tmp_path / "sub" / "nominal.mat"
    p = subprocess.run([sys.executable, "-m", "hil", "run", "--scenario", "nominal",
                        "--controller", "sac", "--duration", "1", "--mat", str(out), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    cfg = default_config()
    res = run_scenario(cfg, builtin_scenarios()["nominal"], "sac", duration_s=1.0)
    assert len(res.t) == 500
    meta = _check_mat(out, res, cfg)
    assert (meta["source"], meta["scenario"], meta["controller"]) == ("hil", "nominal", "sac")
    assert meta["summary"] == json.loads(p.stdout) | {"wall_s": meta["summary"]["wall_s"]}


def test_hil_thesis_mat_writes_one_file_per_run(tmp_path, monkeypatch, capsys):
    """The eight runs, each shortened to 0.2 s (the command's plumbing, not the science:
    tests/hil/test_thesis.py flies them in full), one process."""
    real = thesis.run_scenario
    kept = {}

    def short(cfg, scen, controller, **kw):
        res = real(cfg, scen, controller, duration_s=0.2, **kw)
        kept[(scen.name, controller)] = res
        return res

    monkeypatch.setattr(thesis, "run_scenario", short)
    assert hil_main(["thesis", "--jobs", "1", "--no-figures", "--out", str(tmp_path / "out"),
                     "--mat", str(tmp_path / "mat"), "--json"]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in (tmp_path / "mat").iterdir()) == sorted(
        f"{s}-{c}.mat" for s, c in thesis.RUNS)
    cfg = default_config()
    for (s, c), res in kept.items():
        meta = _check_mat(tmp_path / "mat" / f"{s}-{c}.mat", res, cfg)
        assert (meta["scenario"], meta["controller"]) == (s, c)


def test_without_scipy_nothing_is_simulated(tmp_path, monkeypatch, capsys):
    import hil.lockstep.runner as runner

    def never(*a, **kw):
        raise AssertionError("simulated although the .mat could not be written")

    monkeypatch.setattr(runner, "run_scenario", never)
    monkeypatch.setattr(thesis, "run_scenario", never)
    monkeypatch.setitem(sys.modules, "scipy", None)
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    want = "hil: --mat: expected scipy installed, got none: pip install 'flightsw[export]'\n"
    assert hil_main(["run", "--scenario", "nominal", "--controller", "pd", "--mat",
                     str(tmp_path / "x.mat")]) == 2
    assert capsys.readouterr() == ("", want)
    assert hil_main(["thesis", "--jobs", "1", "--no-figures", "--out", str(tmp_path / "o"),
                     "--mat", str(tmp_path / "m")]) == 2
    assert capsys.readouterr() == ("", want)
    assert list(tmp_path.iterdir()) == []


def _never(monkeypatch):
    import hil.lockstep.runner as runner

    def never(*a, **kw):
        raise AssertionError("simulated although the .mat was not to be written")

    monkeypatch.setattr(runner, "run_scenario", never)
    monkeypatch.setattr(thesis, "run_scenario", never)


def test_an_existing_mat_is_kept_without_force(tmp_path, monkeypatch, capsys):
    """As flightsw log export: one line, exit 2, before anything is simulated, the file
    as it was (before: replaced silently)."""
    _never(monkeypatch)
    old = tmp_path / "x.mat"
    old.write_bytes(b"someone's work")
    assert hil_main(["run", "--scenario", "nominal", "--controller", "pd", "--mat",
                     str(old)]) == 2
    assert capsys.readouterr() == ("", f"hil: --mat: {old}: exists already (--force to "
                                       f"overwrite)\n")
    mat = tmp_path / "mat"
    mat.mkdir()
    for name in ("nominal-pd.mat", "off-nominal-sac.mat"):
        (mat / name).write_bytes(name.encode())
    assert hil_main(["thesis", "--jobs", "1", "--no-figures", "--out", str(tmp_path / "o"),
                     "--mat", str(mat), "--json"]) == 2
    assert json.loads(capsys.readouterr().out) == {
        "ok": False, "code": "config",
        "error": f"--mat: {mat / 'nominal-pd.mat'}: exists already (2 of the 8 runs' files "
                 f"are there; --force to overwrite)"}
    assert hil_main(["thesis", "--no-figures", "--mat", str(old)]) == 2    # not a folder
    assert capsys.readouterr().err == f"hil: --mat: expected a folder, got a file: {old}\n"
    assert old.read_bytes() == b"someone's work"
    assert {p.name: p.read_bytes() for p in mat.iterdir()} == {
        "nominal-pd.mat": b"nominal-pd.mat", "off-nominal-sac.mat": b"off-nominal-sac.mat"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mat", "x.mat"]


def test_force_overwrites(tmp_path, monkeypatch, capsys):
    cfg = default_config()
    old = tmp_path / "x.mat"
    old.write_bytes(b"old")
    assert hil_main(["run", "--scenario", "nominal", "--controller", "pd", "--duration", "0.2",
                     "--mat", str(old), "--force", "--json"]) == 0
    capsys.readouterr()
    _check_mat(old, run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=0.2),
               cfg)

    real = thesis.run_scenario
    kept = {}

    def short(cfg, scen, controller, **kw):
        kept[(scen.name, controller)] = res = real(cfg, scen, controller, duration_s=0.2, **kw)
        return res

    monkeypatch.setattr(thesis, "run_scenario", short)
    mat = tmp_path / "mat"
    mat.mkdir()
    (mat / "nominal-pd.mat").write_bytes(b"old")
    assert hil_main(["thesis", "--jobs", "1", "--no-figures", "--out", str(tmp_path / "o"),
                     "--mat", str(mat), "--force", "--json"]) == 0
    capsys.readouterr()
    assert len(kept) == 8
    for (s, c), res in kept.items():
        _check_mat(mat / f"{s}-{c}.mat", res, cfg)
