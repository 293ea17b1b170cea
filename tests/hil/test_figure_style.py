"""The figures of hil and ``ground report`` in one style (ground.figstyle).

- FIG-1 ``--format png|pdf|svg`` (repeatable, or a comma list) on ``hil run``, ``hil
  thesis`` and ``ground report``: a file of that type for each; anything else is one
  line and exit status 2. PDF and SVG carry no date: the same figure, the same bytes.
- FIG-2 every error-against-time panel marks the steady-state window where the
  metrics start it (hil.model.metrics.STEADY_START_S; ground.report's equal), with a
  legend entry.
- FIG-3 the desired circle is drawn over the tracks (a higher zorder), dashed, and
  is in the legend.
- FIG-4 hil's figures and ground report's share the style: sizes, fonts, the PD and
  SAC colours, the desired circle, the steady-state mark.

The runs are real: the in-process lockstep runner flies the nominal scenario for
40 s (10 s of steady state); the ground's run is that PD run's records in a real
onboard log, beside its run.json and config.toml, as the collector leaves them.
"""

from __future__ import annotations

import array
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
from matplotlib.colors import to_hex  # noqa: E402

import flightsw  # noqa: E402
from flightsw.config import ConfigError, load_config  # noqa: E402
from flightsw.io import LogWriter, read_log  # noqa: E402
from flightsw.tick import RecordLayout  # noqa: E402

from ground import figstyle  # noqa: E402
from ground import report as ground_report  # noqa: E402
from hil.lockstep.runner import run_scenario  # noqa: E402
from hil.model import metrics  # noqa: E402
from hil.model.scenario import builtin_scenarios  # noqa: E402
from hil.study import figures  # noqa: E402

DURATION_S = 40.0
SHIPPED = Path(flightsw.__file__).parent / "data" / "platform.toml"


def file_type(data: bytes) -> str:
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"%PDF-"):
        return "pdf"
    if data.startswith(b"<?xml") and b"<svg" in data[:1000]:
        return "svg"
    return f"unknown {data[:16]!r}"


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


@pytest.fixture(scope="module")
def runs(cfg):
    scen = builtin_scenarios()["nominal"]
    return {c: run_scenario(cfg, scen, c, duration_s=DURATION_S) for c in ("pd", "sac")}


@pytest.fixture(scope="module")
def station(tmp_path_factory, runs):
    """A ground station's runs folder holding the PD run, collected: (ground.toml, folder)."""
    root = tmp_path_factory.mktemp("station")
    folder = root / "runs" / "r1"
    folder.mkdir(parents=True)
    res = runs["pd"]
    text = SHIPPED.read_text()
    (folder / "config.toml").write_text(text)
    (folder / "run.json").write_text(json.dumps({
        "run": "r1", "platform": "red", "controller": "pd", "scenario": "nominal",
        "release": "test", "state": "collected", "log": {"sha256": None}, "live": {}}))
    layout = RecordLayout(len(load_config(None).thrusters.nozzle))
    assert tuple(layout.names) == tuple(res.names)
    n = res.record.shape[0]
    w = LogWriter(folder / "flight.fswlog", layout,
                  {"run": "r1", "started_utc": None, "config": text},
                  block_records=250, ring=n // 250 + 2)      # room for all: none dropped
    for row in res.record:
        w.append(array.array("d", row))
    w.close()
    assert w.error is None and w.dropped_records == 0
    ground_toml = root / "ground.toml"
    ground_toml.write_text(f'[ground]\nruns_dir = "{root / "runs"}"\n'
                           f'socket = "{root / "none.sock"}"\n')
    return ground_toml, folder


def hil_figure(runs, cfg):
    traces = [figures.Trace.of(runs[c]) for c in ("pd", "sac")]
    return figures.scenario_figure("nominal", traces, cfg.guidance.center_m,
                                   cfg.guidance.radius_m)


def ground_figure(station):
    _, folder = station
    meta = json.loads((folder / "run.json").read_text())
    return ground_report.report_figure(folder, read_log(folder / "flight.fswlog"), meta)


def transient(runs, cfg):
    return figures.transient_figure("nominal: transient",
                                    [figures.Trace.of(runs[c]) for c in ("pd", "sac")])


def by_gid(artists, gid):
    found = [a for a in artists if a.get_gid() == gid]
    assert len(found) == 1, [a.get_gid() for a in artists]
    return found[0]


def legend_texts(ax) -> list[str]:
    leg = ax.get_legend()
    assert leg is not None
    return [t.get_text() for t in leg.get_texts()]


def span_x(patch) -> tuple[float, float]:
    """The data-x extent of an axvspan (a Rectangle from matplotlib 3.9, a Polygon before)."""
    xy = patch.get_patch_transform().transform(patch.get_path().vertices)
    return float(xy[:, 0].min()), float(xy[:, 0].max())


# -- FIG-1 formats ---------------------------------------------------------------------

def test_the_format_option_is_parsed_and_checked():
    assert figstyle.parse_formats(None) == ("png",)
    assert figstyle.parse_formats(["svg,PDF", "png", "pdf"]) == ("svg", "pdf", "png")
    with pytest.raises(ConfigError, match=r"--format: expected png, pdf, svg .* got 'jpg'"):
        figstyle.parse_formats(["png,jpg"])


def test_hil_run_writes_a_figure_of_each_format(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "hil", "run", "--scenario", "nominal",
                           "--controller", "pd", "--duration", "35", "--out", str(out),
                           "--format", "pdf,svg", "--format", "png"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for fmt in ("png", "pdf", "svg"):
        assert file_type((out / f"nominal-pd.{fmt}").read_bytes()) == fmt


def test_hil_thesis_passes_the_formats_on(tmp_path, monkeypatch):
    """hil thesis --format reaches run_thesis (the eight runs themselves are
    tests/hil/test_thesis.py's: here run_thesis is stood in for, to see what it gets)."""
    import hil.study.thesis as thesis
    from hil.cli import main

    seen = {}

    def fake_run_thesis(cfg, out_dir, **kw):
        seen.update(kw)
        return thesis.ThesisOutcome([], out_dir, [], 0.0)

    monkeypatch.setattr(thesis, "run_thesis", fake_run_thesis)
    assert main(["thesis", "--out", str(tmp_path), "--json", "--format", "svg,pdf"]) == 0
    assert seen["formats"] == ("svg", "pdf")


@pytest.mark.parametrize("argv", [
    ["-m", "hil", "run", "--scenario", "nominal", "--controller", "pd", "--format", "jpg"],
    ["-m", "hil", "thesis", "--format", "png,eps"],
])
def test_another_format_is_one_line_and_status_2(argv):
    proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "--format: expected png, pdf, svg" in proc.stderr


def test_ground_report_writes_a_figure_of_each_format(station):
    ground_toml, folder = station
    proc = subprocess.run([sys.executable, "-m", "ground", "--config", str(ground_toml),
                           "report", "r1", "--format", "svg,pdf", "--format", "png", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["figures"] == [str(folder / f"report.{f}") for f in ("svg", "pdf", "png")]
    assert rep["figure"] == rep["figures"][0]
    for fmt in ("png", "pdf", "svg"):
        assert file_type((folder / f"report.{fmt}").read_bytes()) == fmt
    # the steady state of the same log, from the same 30 s as the figure's mark
    assert rep["steady_max_mm"] == pytest.approx(
        float(runs_steady_max_mm(read_log(folder / "flight.fswlog"))), abs=1e-3)
    bad = subprocess.run([sys.executable, "-m", "ground", "--config", str(ground_toml),
                          "report", "r1", "--format", "tiff"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1
    assert "got 'tiff'" in bad.stderr


def runs_steady_max_mm(log) -> float:
    t = log.column("t")
    return log.column("track_err")[t - t[0] >= metrics.STEADY_START_S - 1e-9].max() * 1000.0


def test_pdf_and_svg_are_the_same_bytes_every_time(tmp_path, runs, cfg):
    a = figstyle.save(hil_figure(runs, cfg), tmp_path / "a", ("pdf", "svg"))
    b = figstyle.save(hil_figure(runs, cfg), tmp_path / "b", ("pdf", "svg"))
    for x, y in zip(a, b):
        assert x.read_bytes() == y.read_bytes(), x.suffix


def test_png_is_at_the_style_s_resolution(tmp_path, runs, cfg):
    fig = hil_figure(runs, cfg)
    w_in, h_in = fig.get_size_inches()
    (png,) = figstyle.save(fig, tmp_path / "f", ("png",))
    data = png.read_bytes()
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (width, height) == (round(w_in * figstyle.PNG_DPI), round(h_in * figstyle.PNG_DPI))
    assert w_in == figstyle.TWO_COLUMNS_IN


# -- FIG-2 the steady-state window -------------------------------------------------------

def test_ground_and_hil_start_the_steady_state_at_the_same_time():
    assert ground_report.STEADY_START_S == metrics.STEADY_START_S
    assert ground_report.TRANSIENT_END_S == metrics.TRANSIENT_END_S


@pytest.mark.parametrize("make", ["hil", "transient", "ground"])
def test_every_error_panel_marks_the_steady_state_where_the_metrics_start_it(
        make, runs, cfg, station):
    fig = {"hil": lambda: hil_figure(runs, cfg), "transient": lambda: transient(runs, cfg),
           "ground": lambda: ground_figure(station)}[make]()
    ax = fig.axes[-1]                                  # the error panel
    assert ax.get_xlabel() == "time [s]"
    start, end = span_x(by_gid(ax.patches, figstyle.STEADY_GID))
    assert start == metrics.STEADY_START_S
    tracks_end = max(float(ln.get_xdata()[-1]) for ln in ax.get_lines()
                     if ln.get_label() in ("PD", "SAC"))
    # to the end of the runs drawn (the transient figure: to the end of its axis)
    assert end == (ax.get_xlim()[1] if make == "transient" else tracks_end)
    line = by_gid(ax.get_lines(), figstyle.STEADY_START_GID)
    assert list(line.get_xdata()) == [metrics.STEADY_START_S] * 2
    assert f"steady state (t ≥ {metrics.STEADY_START_S:g} s)" in legend_texts(ax)
    # the panel shows it: the window's start lies inside the axis
    lo, hi = ax.get_xlim()
    assert lo < metrics.STEADY_START_S < hi
    matplotlib.pyplot.close(fig)


# -- FIG-3 the desired circle over the tracks --------------------------------------------

@pytest.mark.parametrize("make", ["hil", "ground"])
def test_the_desired_circle_is_drawn_over_the_tracks(make, runs, cfg, station):
    fig = hil_figure(runs, cfg) if make == "hil" else ground_figure(station)
    ax = fig.axes[0]
    desired = by_gid(ax.get_lines(), "desired")
    tracks = [ln for ln in ax.get_lines() if ln.get_label() in ("PD", "SAC")]
    assert len(tracks) == (2 if make == "hil" else 1)
    assert all(desired.get_zorder() > tr.get_zorder() for tr in tracks)
    assert desired.get_linestyle() == "--"
    assert all(to_hex(desired.get_color()) != to_hex(tr.get_color()) for tr in tracks)
    assert "desired" in legend_texts(ax)
    # and it is the configured circle, relative to the target
    r = np.hypot(desired.get_xdata(), desired.get_ydata())
    assert np.allclose(r, cfg.guidance.radius_m, rtol=0, atol=1e-12)
    matplotlib.pyplot.close(fig)


# -- FIG-4 one style ------------------------------------------------------------------

def look(fig) -> dict:
    """What the style decides, read off a figure."""
    traj, err = fig.axes[0], fig.axes[-1]
    pd = next(ln for ln in traj.get_lines() if ln.get_label() == "PD")
    desired = by_gid(traj.get_lines(), "desired")
    span = by_gid(err.patches, figstyle.STEADY_GID)
    return {
        "size_in": tuple(fig.get_size_inches()),
        "suptitle_pt": fig._suptitle.get_fontsize(),
        "title_pt": [ax.title.get_fontsize() for ax in fig.axes],
        "label_pt": [ax.xaxis.label.get_fontsize() for ax in fig.axes],
        "legend_pt": [ax.get_legend().get_texts()[0].get_fontsize() for ax in fig.axes],
        "grid": [ax.xaxis.get_gridlines()[0].get_visible() for ax in fig.axes],
        "pd": (to_hex(pd.get_color()), pd.get_linewidth(), pd.get_zorder()),
        "err_pd": next((to_hex(ln.get_color()), ln.get_linewidth())
                       for ln in err.get_lines() if ln.get_label() == "PD"),
        "desired": (to_hex(desired.get_color()), desired.get_linewidth(),
                    desired.get_linestyle(), desired.get_zorder()),
        "span": (to_hex(span.get_facecolor()), span.get_alpha(), span_x(span)[0]),
        "xlabels": [ax.get_xlabel() for ax in fig.axes],
        "ylabels": [ax.get_ylabel() for ax in fig.axes],
    }


def test_hil_and_ground_report_figures_share_the_style(runs, cfg, station):
    h, g = hil_figure(runs, cfg), ground_figure(station)
    a, b = look(h), look(g)
    assert a == b
    # and it is the style's, not matplotlib's defaults (10 pt, tab:blue, 6.4 x 4.8 in)
    assert a["size_in"][0] == figstyle.TWO_COLUMNS_IN
    assert a["label_pt"] == [figstyle.RC["axes.labelsize"]] * 2
    assert a["legend_pt"] == [figstyle.RC["legend.fontsize"]] * 2
    assert a["grid"] == [True, True]
    assert a["pd"][0] == figstyle.CONTROLLER["pd"]["color"].lower()
    sac = next(ln for ln in h.axes[0].get_lines() if ln.get_label() == "SAC")
    assert to_hex(sac.get_color()) == figstyle.CONTROLLER["sac"]["color"].lower()
    assert a["pd"][0] != to_hex(sac.get_color())
    matplotlib.pyplot.close(h)
    matplotlib.pyplot.close(g)


def test_building_a_figure_leaves_matplotlib_s_settings_alone(runs, cfg):
    before = dict(matplotlib.rcParams)
    matplotlib.pyplot.close(hil_figure(runs, cfg))
    assert dict(matplotlib.rcParams) == before
