"""EXP-1..3 (flightsw.io.logexport): a log out as CSV, NPZ, MATLAB .mat and Parquet.

EXP-1 every field of a real flight's log comes back to the bit from npz, mat
(scipy.io.loadmat) and parquet, NaN payloads, infinities, -0.0 and subnormals
included, and from csv through float() (one NaN in text); EXP-2 the units (SI, the
gain length unit in metres) and the configuration are in every format that can hold
them; EXP-3 a missing extra, an existing output, the log itself as output, a bad
format and a damaged log are each one line and exit status 2.
"""

from __future__ import annotations

import binascii
import csv
import json
import math
import struct
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import pyarrow.parquet as pq
import scipy.io

from flightsw.cli import main as flightsw_main
from flightsw.config import default_config, default_config_text
from flightsw.host.flight import Flight
from flightsw.io import Columns, ExportError, export, log_columns, read_log
from flightsw.io.clock import VirtualClock
from flightsw.io.logexport import matlab_names
from flightsw.io.telemetry import LogWriter
from flightsw.tick import UNITS, RecordLayout, si_unit
from flightsw.tick.ports import ActuatorBase, PoseSourceBase
from flightsw.wire import BLOCK_HEADER, LOG_MAGIC

FORMATS = ("csv", "npz", "mat", "parquet")


class Valves(ActuatorBase):
    def write(self, command):
        pass


class CirclePoses(PoseSourceBase):
    """A pose a tick, on a slow arc near the circle's start, stamped in Unix time
    (1.7e9 s: %.10g kept 0.1 s of it)."""

    def __init__(self, clock):
        self.clock = clock
        self.k = 0

    def poll(self, out):
        self.k += 1
        t = self.clock.now()
        out[0] = 1.0
        out[1] = float(self.k)
        out[2] = 1.7e9 + t
        out[3] = 1.752 + 0.01 * math.sin(0.7 * t)
        out[4] = 0.376 + 0.01 * math.cos(0.9 * t)
        out[5] = math.pi / 2 + 0.02 * math.sin(t)
        out[6] = 1.0


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """The onboard log of a 1 s SAC flight on a virtual clock (the real Flight, its
    real LogWriter and header), and what read_log makes of it."""
    folder = tmp_path_factory.mktemp("flight")
    clk = VirtualClock()
    f = Flight(default_config(), duration_s=1.0, clock=clk, actuator=Valves(),
               poses=CirclePoses(clk), log_dir=folder, live=False, realtime=False,
               controller="sac", run_id="export-test", config_text=default_config_text())
    s = f.run()
    assert s["ended"] and s["faults"] == []
    return f.log_path, read_log(f.log_path)


@pytest.fixture(scope="module")
def odd(tmp_path_factory, flown):
    """The flown log's records with every float64 oddity put in: random bit patterns
    (NaNs with payloads and signs, subnormals), +-inf, -0.0, the largest and smallest
    floats."""
    _, log = flown
    data = log.records.copy()
    rng = np.random.default_rng(7)
    bits = rng.integers(0, 2**64, size=data.shape, dtype=np.uint64, endpoint=False)
    rand = bits.view(np.float64)
    data[:, ::3] = rand[:, ::3]                # a third of the values: any bits at all
    special = np.array([np.nan, -np.nan, np.inf, -np.inf, -0.0, 5e-324, -5e-324,
                        np.finfo(np.float64).max, np.finfo(np.float64).tiny])
    data[: len(special), 1] = special
    snan = np.array([0x7FF0000000000001, 0xFFF4000000000ABC], dtype=np.uint64).view(np.float64)
    data[len(special):len(special) + 2, 2] = snan
    path = tmp_path_factory.mktemp("odd") / "odd.fswlog"
    layout = RecordLayout(log.header["n_nozzles"])
    w = LogWriter(path, layout, {"run": "odd", "config": log.header["config"],
                                 "started_utc": None}, block_records=len(data))
    rec = layout.new_buffer()
    view = layout.as_numpy(rec)
    for row in data:
        view[:] = row
        w.append(rec)
    w.close()
    back = read_log(path)
    assert back.records.tobytes() == data.tobytes()     # the log itself kept every bit
    return path, back


def _bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64).tobytes()


def _read_back(fmt, path):
    """{name: array}, units {name: unit}, config text, meta (or None) from a file."""
    if fmt == "npz":
        with np.load(path, allow_pickle=False) as z:
            names = [str(n) for n in z["fields"]]
            cols = {n: z[n] for n in names}
            units = dict(zip(names, (str(u) for u in z["units"])))
            return cols, units, str(z["config"]), json.loads(str(z["meta"]))
    if fmt == "mat":
        d = scipy.io.loadmat(path)
        names = [str(c[0]) for c in d["fields"][:, 0]]
        assert all(d[n].shape == (d[names[0]].shape[0], 1) for n in names)
        cols = {n: d[n][:, 0] for n in names}
        u = d["units"]
        units = {n: str(u[n][0, 0][0]) for n in u.dtype.names}
        return cols, units, str(d["config"][0]), json.loads(str(d["meta"][0]))
    if fmt == "parquet":
        t = pq.read_table(path)
        md = t.schema.metadata
        for f in t.schema:                     # each column carries its unit too
            assert f.metadata[b"unit"].decode() == json.loads(md[b"units"])[f.name]
        cols = {n: t.column(n).to_numpy() for n in t.column_names}
        return (cols, json.loads(md[b"units"]), md[b"config"].decode(),
                json.loads(md[b"meta"]))
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    names, units = rows[0], rows[1]
    table = np.array([[float(x) for x in r] for r in rows[2:]], dtype=np.float64)
    table = table.reshape(len(rows) - 2, len(names))
    return ({n: table[:, i] for i, n in enumerate(names)}, dict(zip(names, units)),
            None, None)


@pytest.mark.parametrize("which", ["flown", "odd"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_every_field_comes_back_to_the_bit(tmp_path, request, which, fmt):
    """EXP-1, EXP-2: through the CLI, each format read back by its own reader."""
    src, log = request.getfixturevalue(which)
    out = tmp_path / f"run.{fmt}"
    assert flightsw_main(["log", "export", str(src), "--format", fmt, "-o", str(out)]) == 0
    cols, units, config, meta = _read_back(fmt, out)
    assert list(cols) == list(log.fields)
    for i, name in enumerate(log.fields):
        want = log.records[:, i]
        got = cols[name]
        assert got.dtype == np.float64 and got.shape == want.shape, name
        if fmt == "csv":                       # text has one NaN: payloads are not kept
            nan = np.isnan(want)
            assert np.array_equal(np.isnan(got), nan), name
            assert _bits(got[~nan]) == _bits(want[~nan]), name
        else:
            assert _bits(got) == _bits(want), name
    g = 0.001                                  # the shipped gain length unit
    assert units == {n: si_unit(u, g) for n, u in zip(log.fields, log.header["units"])}
    assert units["est_x"] == "m" and units["pose_time"] == "s" and units["duty_0"] == "%"
    assert units["sac_ke_xx"] == "N/(0.001 m)" and units["sac_kx_x_vx"] == "N s/(0.001 m)"
    if fmt != "csv":
        assert config == log.header["config"] and "gain_length_unit_m = 0.001" in config
        assert meta["run"] == log.header["run"] and meta["v"] == 1
        assert meta["source"]["records"] == log.records.shape[0]
        assert meta["source"]["complete"] is True


def test_the_flight_log_has_moving_values_and_unix_times(flown):
    """The round trips above are of a log worth it: thousands of distinct floats."""
    _, log = flown
    assert log.records.shape[0] >= 500
    assert len(np.unique(log.column("pose_time"))) >= 500
    assert np.ptp(log.column("sac_ke_xx")) > 0.0 and log.header["controller"] == "sac"


def test_every_unit_of_the_record_is_in_the_units_table():
    """EXP-2: one table says what every unit string means; the gain unit in metres."""
    for f in RecordLayout(8).fields:
        assert f.unit in UNITS, f.name
    assert si_unit("N/unit", 0.001) == "N/(0.001 m)"
    assert si_unit("N s/unit", 1.0) == "N s/(1 m)"
    assert si_unit("m/s", 0.001) == "m/s" and si_unit("N/unit", None) == "N/unit"


def test_log_csv_is_left_as_it_was(tmp_path, flown):
    """``log csv`` keeps its one header row (no units row): scripts read it."""
    src, log = flown
    assert flightsw_main(["log", "csv", str(src), "--out", str(tmp_path / "a.csv")]) == 0
    first, second = (tmp_path / "a.csv").read_text().splitlines()[:2]
    assert first == ",".join(log.fields) and second.split(",")[0] == "0"


def test_the_default_output_is_the_log_with_the_format_suffix(tmp_path, flown):
    """Through a real process: FILE.fswlog -> FILE.mat, one line on stdout."""
    src, log = flown
    (tmp_path / "run.fswlog").write_bytes(src.read_bytes())
    p = subprocess.run([sys.executable, "-m", "flightsw", "log", "export",
                        str(tmp_path / "run.fswlog"), "--format", "mat"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout == (f"{tmp_path / 'run.mat'}: {log.records.shape[0]} records x "
                        f"{len(log.fields)} fields (mat)\n") and p.stderr == ""
    d = scipy.io.loadmat(tmp_path / "run.mat")
    assert _bits(d["t"][:, 0]) == _bits(log.column("t"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.fswlog", "run.mat"]


def _one_line_error(argv, capsys) -> str:
    assert flightsw_main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_an_existing_output_is_kept_without_force(tmp_path, flown, capsys):
    """EXP-3: refused in one line, the file untouched; --force replaces it."""
    src, log = flown
    out = tmp_path / "run.npz"
    out.write_bytes(b"someone's results")
    err = _one_line_error(["log", "export", str(src), "--format", "npz", "-o", str(out)],
                          capsys)
    assert err == f"flightsw: {out}: exists already (--force to overwrite)\n"
    assert out.read_bytes() == b"someone's results"
    assert flightsw_main(["log", "export", str(src), "--format", "npz", "-o", str(out),
                          "--force"]) == 0
    with np.load(out) as z:
        assert _bits(z["est_x"]) == _bits(log.column("est_x"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]     # no temporary left


def test_the_log_itself_is_never_the_output(tmp_path, flown, capsys):
    src, _ = flown
    copy = tmp_path / "a.fswlog"
    copy.write_bytes(src.read_bytes())
    err = _one_line_error(["log", "export", str(copy), "--format", "csv", "-o", str(copy),
                           "--force"], capsys)
    assert "expected an output other than the log itself" in err
    assert copy.read_bytes() == src.read_bytes()


@pytest.mark.parametrize("fmt", ["csv", "mat"])
def test_standard_output_is_refused_not_taken_for_a_file(tmp_path, flown, fmt):
    """EXP-3, through a real process: ``-o -`` is one line and exit status 2, and no
    file named "-" appears (it wrote one, with a temporary beside it)."""
    src, _ = flown
    p = subprocess.run([sys.executable, "-m", "flightsw", "log", "export", str(src),
                        "--format", fmt, "-o", "-"], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert (p.returncode, p.stdout) == (2, ""), p.stderr
    assert p.stderr == ("flightsw: -: expected a file name to write the export to, got '-' "
                        "(standard output; for CSV there: flightsw log csv FILE)\n")
    assert list(tmp_path.iterdir()) == []


def test_a_bad_format_is_one_line(tmp_path, flown, capsys):
    src, _ = flown
    err = _one_line_error(["log", "export", str(src), "--format", "xlsx"], capsys)
    assert err == ("flightsw: --format: expected one of csv, npz, mat, parquet, "
                   "got 'xlsx'\n")
    assert not src.with_suffix(".xlsx").exists()


def test_a_damaged_log_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.fswlog"
    bad.write_bytes(b"not a log at all")
    err = _one_line_error(["log", "export", str(bad), "--format", "npz"], capsys)
    assert err.startswith(f"flightsw: {bad}: expected an onboard log")
    err = _one_line_error(["log", "export", str(tmp_path / "none.fswlog"), "--format", "npz"],
                          capsys)
    assert "FileNotFoundError" in err
    err = _one_line_error(["log", "export", str(bad), "--format", "npz", "-o",
                           str(tmp_path / "no" / "x.npz")], capsys)
    assert err.startswith(f"flightsw: {bad}: ")          # the log is read first
    assert not (tmp_path / "bad.npz").exists()


def test_an_output_folder_that_does_not_exist_is_one_line(tmp_path, flown, capsys):
    src, _ = flown
    out = tmp_path / "no" / "x.csv"
    err = _one_line_error(["log", "export", str(src), "--format", "csv", "-o", str(out)], capsys)
    assert err == (f"flightsw: {out}: expected a file to write the csv export to, got "
                   f"FileNotFoundError: No such file or directory\n")


@pytest.mark.parametrize("fmt, hidden", [("mat", ("scipy", "scipy.io")),
                                         ("parquet", ("pyarrow", "pyarrow.parquet"))])
def test_a_missing_extra_names_the_install_in_one_line(tmp_path, flown, capsys, monkeypatch,
                                                       fmt, hidden):
    """EXP-3: as where the export extra is not installed (the Pi): the import fails."""
    src, _ = flown
    for m in hidden:
        monkeypatch.setitem(sys.modules, m, None)
    out = tmp_path / f"x.{fmt}"
    err = _one_line_error(["log", "export", str(src), "--format", fmt, "-o", str(out)], capsys)
    assert err == (f"flightsw: --format {fmt}: expected {hidden[0]} installed, got none: "
                   f"pip install 'flightsw[export]'\n")
    assert not out.exists()
    # csv and npz need neither
    assert flightsw_main(["log", "export", str(src), "--format", "npz", "-o",
                          str(tmp_path / "x.npz")]) == 0


def test_a_missing_scipy_in_a_real_process(tmp_path, flown):
    """The same with scipy unimportable from the start of a process, and nothing written."""
    src, _ = flown
    code = ("import sys; sys.modules['scipy'] = None\n"
            "from flightsw.cli import main\n"
            f"sys.exit(main(['log', 'export', {str(src)!r}, '--format', 'mat', "
            f"'-o', {str(tmp_path / 'x.mat')!r}]))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert (p.returncode, p.stdout) == (2, "")
    assert p.stderr == ("flightsw: --format mat: expected scipy installed, got none: "
                        "pip install 'flightsw[export]'\n")
    assert list(tmp_path.iterdir()) == []


def test_matlab_names_follow_matlabs_rules():
    names, renamed = matlab_names(["t", "x-y", "x_y", "2x", "end", "config", "é", "a" * 70,
                                   "a" * 64, "_x"])
    assert names == ["t", "x_y", "x_y_2", "f_2x", "end_", "config_2", "f__", "a" * 63,
                     "a" * 61 + "_2", "f__x"]
    assert all(len(n) <= 63 and n[0].isalpha() for n in names)
    assert renamed == {o: n for o, n in zip(["x-y", "x_y", "2x", "end", "config", "é",
                                             "a" * 70, "a" * 64, "_x"], names[1:])}


def _raw_log(fields, rows) -> bytes:
    """An onboard log v1 of any field names (flightsw.wire), one block."""
    header = msgpack.packb({"v": 1, "fields": fields, "record_bytes": 8 * len(fields),
                            "config": "[control]\ngain_length_unit_m = 0.01\n"})
    payload = np.asarray(rows, dtype="<f8").tobytes()
    block = BLOCK_HEADER.pack(b"BLK1", 0, len(rows), binascii.crc32(payload)) + payload
    return LOG_MAGIC + struct.pack("<I", len(header)) + header + block


def test_names_matlab_cannot_take_are_mapped_and_said(tmp_path, capsys):
    """A log whose fields MATLAB could not name (an older or foreign writer): mapped,
    each said on stderr, the original names kept in ``fields``; npz renames only what
    would clash with its metadata."""
    fields = ["t", "x-y", "end", "units", "sac_ke_xx"]
    rows = [[0.0, 1.5, 2.5, 3.5, 4.5], [0.002, -1.0, np.nan, 1e300, 7.0]]
    (tmp_path / "o.fswlog").write_bytes(_raw_log(fields, rows))
    assert flightsw_main(["log", "export", str(tmp_path / "o.fswlog"), "--format", "mat"]) == 0
    out, err = capsys.readouterr()
    assert err == ("flightsw: field 'x-y' saved as 'x_y' (mat names)\n"
                   "flightsw: field 'end' saved as 'end_' (mat names)\n"
                   "flightsw: field 'units' saved as 'units_2' (mat names)\n")
    d = scipy.io.loadmat(tmp_path / "o.mat")
    assert [str(c[0]) for c in d["fields"][:, 0]] == fields
    assert _bits(d["units_2"][:, 0]) == _bits([3.5, 1e300])
    assert _bits(d["end_"][:, 0]) == _bits([2.5, np.nan])
    u = d["units"]                # no units in this header: unknown names have ""
    assert str(u["sac_ke_xx"][0, 0][0]) == "N/(0.01 m)" and u["x_y"][0, 0].size == 0
    assert flightsw_main(["log", "export", str(tmp_path / "o.fswlog"), "--format", "npz"]) == 0
    assert capsys.readouterr().err == "flightsw: field 'units' saved as 'units_2' (npz names)\n"
    with np.load(tmp_path / "o.npz") as z:
        assert _bits(z["x-y"]) == _bits([1.5, -1.0]) and list(z["units"])[0] == "s"


def test_columns_of_other_dtypes_keep_them(tmp_path):
    """The module's own API (hil's series use it): integer and boolean columns stay so."""
    cols = Columns(("k", "ok", "x"), (np.arange(3, dtype=np.int64), np.array([True, False, True]),
                                      np.array([0.1, 0.2, 0.3])), ("count", "1", "m"),
                   "a = 1\n", {"what": "test"})
    for fmt in FORMATS:
        export(cols, fmt, tmp_path / f"c.{fmt}")
    with np.load(tmp_path / "c.npz") as z:
        assert z["k"].dtype == np.int64 and z["ok"].dtype == np.bool_
    t = pq.read_table(tmp_path / "c.parquet")
    assert str(t.schema.field("k").type) == "int64" and str(t.schema.field("ok").type) == "bool"
    assert (tmp_path / "c.csv").read_text() == "k,ok,x\ncount,1,m\n0,1,0.10000000000000001\n" \
        "1,0,0.20000000000000001\n2,1,0.29999999999999999\n"
    with pytest.raises(ExportError, match="exists already"):
        export(cols, "csv", tmp_path / "c.csv")


def test_log_columns_reads_the_log_once_into_contiguous_columns(flown):
    src, log = flown
    cols = log_columns(src)
    assert cols.names == log.fields and cols.records == log.records.shape[0]
    assert all(a.flags.c_contiguous and a.dtype == np.float64 for a in cols.arrays)
    assert cols.config == log.header["config"] and cols.meta["controller"] == "sac"
