"""Data out: an onboard log (or a simulation's series) as columns, written as CSV, NPZ,
MATLAB .mat or Parquet, every value to the bit.

One reader and one writer per format, used by ``flightsw log export``, ``ground logs
export`` and ``hil run|thesis --mat``, so that a log and a simulation come out in the
same layout:

- :class:`Columns`: R records of W fields as W one-dimensional numpy arrays (shape
  (R,), each field's dtype kept: float64 for the tick record), one unit string per
  field (flightsw.tick.UNITS; the gain length unit stated in metres, see
  flightsw.tick.si_unit), the configuration's TOML text and ``meta``, the rest of the
  log header (run, release, controller, rate_hz, ..., JSON-like) and where the data
  came from (``source``).
- :func:`log_columns`: a log file read once into :class:`Columns`.
- :func:`export`: :class:`Columns` into one file of a format of :data:`FORMATS`.

What each format holds (R records, fields in the record's order):

- ``csv``: row 1 the field names, row 2 their units, then one row per record; floats
  as ``%.17g``, so that ``float()`` of a cell gives the float64 back to the bit (a
  NaN's payload excepted: text has one NaN). No configuration (it is not a table).
- ``npz`` (``np.load``): one array (R,) per field, named as the field; ``units`` and
  ``fields`` (W strings, in field order), ``config`` (0-d string), ``meta`` (0-d
  string, JSON). A field named like one of those is renamed (and said so).
- ``mat`` (MATLAB ``load('run.mat')``, ``scipy.io.loadmat``; format 5, compressed):
  one variable per field, an R x 1 double; ``config`` a char row (the TOML text);
  ``units`` a struct (variable name -> unit); ``fields`` a W x 1 cell of the original
  names, in order; ``meta`` a char row of JSON (``jsondecode(meta)``). Names follow
  MATLAB's rules (at most 63 characters, letters, digits and underscores, starting
  with a letter, no keyword): any other is mapped (``x-y`` -> ``x_y``) and said so.
  A variable is at most 2 GB (format 5): 268 million records, 6 days at 500 Hz.
- ``parquet`` (``pandas.read_parquet``, pyarrow): one column per field, each with its
  ``unit`` in the field's metadata; the schema's metadata holds ``units`` (JSON
  object: field -> unit), ``config`` (the TOML text) and ``meta`` (JSON).

scipy (mat) and pyarrow (parquet) are the ``export`` extra, imported only when asked
for; missing, :func:`export` raises :class:`ExportError` naming
``pip install 'flightsw[export]'``. Every user error is an :class:`ExportError` with
a one-line message naming what was expected and what was found. A file is written
next to its destination and renamed into place: a failed export leaves nothing, and
an existing file is kept unless ``force``; ``-`` (standard output) is refused, not
taken for a file named "-".

Requirements (tests/flightsw/io/test_logexport.py): EXP-1 every field comes back to
the bit from npz, mat and parquet (NaN payloads included), and from csv through
float(); EXP-2 units and configuration in every format that can hold them; EXP-3 a
missing extra, an existing file, a bad format and ``-`` as the output are one-line
errors.
"""

from __future__ import annotations

import csv
import json
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightsw.io.telemetry import LogData, LogFormatError, read_log
from flightsw.tick.record import RecordLayout, si_unit

__all__ = ["FORMATS", "EXPORT_FORMATS", "Columns", "Exported", "ExportError", "log_columns",
           "export", "export_path", "check_format", "matlab_names", "require_extra"]

FORMATS: tuple[str, ...] = ("csv", "npz", "mat", "parquet")
EXPORT_FORMATS = FORMATS               # (its name in flightsw.io)
SUFFIX = {"csv": ".csv", "npz": ".npz", "mat": ".mat", "parquet": ".parquet"}
EXTRA_HINT = "pip install 'flightsw[export]'"
_NEEDS = {"mat": "scipy", "parquet": "pyarrow"}        # the package each format needs
# What the metadata of npz and mat is called: a field of the same name is renamed.
_META_NAMES = ("config", "units", "fields", "meta")
# MATLAB's iskeyword(): not a variable name.
_MATLAB_KEYWORDS = frozenset(
    "break case catch classdef continue else elseif end for function global if "
    "otherwise parfor persistent return spmd switch try while".split())
_MATLAB_MAX = 63                       # namelengthmax


class ExportError(ValueError):
    """A user error of an export: one line naming what was expected and what was found."""


@dataclass(frozen=True)
class Columns:
    """R records of W fields, column by column.

    names: W distinct non-empty field names, in record order.
    arrays: W numpy arrays, each of shape (R,) (one per field; numeric dtype kept).
    units: W unit strings (flightsw.tick.UNITS), one per field.
    config: the configuration's TOML text ("" when unknown).
    meta: JSON-like: the log header but fields, units and config; ``source``.
    """

    names: tuple[str, ...]
    arrays: tuple[np.ndarray, ...]
    units: tuple[str, ...]
    config: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        w = len(self.names)
        if len(self.arrays) != w or len(self.units) != w:
            raise ValueError(f"Columns: expected {w} arrays and units (one per name), got "
                             f"{len(self.arrays)} and {len(self.units)}")
        if len(set(self.names)) != w or not all(isinstance(n, str) and n for n in self.names):
            raise ValueError("Columns: expected distinct non-empty names")
        rows = {a.shape for a in self.arrays}
        if len(rows) > 1 or any(a.ndim != 1 or a.dtype.kind not in "fiub" for a in self.arrays):
            raise ValueError(f"Columns: expected 1-D numeric arrays of one length, got "
                             f"shapes {sorted(rows)}")

    @property
    def records(self) -> int:
        return int(self.arrays[0].shape[0]) if self.arrays else 0

    @classmethod
    def from_matrix(cls, names, matrix: np.ndarray, units, config: str = "",
                    meta: dict | None = None) -> "Columns":
        """From an (R, W) array: each column copied out contiguous (dtype kept)."""
        m = np.asarray(matrix)
        if m.ndim != 2 or m.shape[1] != len(names):
            raise ValueError(f"Columns.from_matrix: expected (R, {len(names)}), got {m.shape}")
        arrays = tuple(np.ascontiguousarray(m[:, i]) for i in range(m.shape[1]))
        return cls(tuple(names), arrays, tuple(units), config, dict(meta or {}))


@dataclass(frozen=True)
class Exported:
    """What :func:`export` wrote: the file, its format, R and W, and the fields saved
    under another name (original -> saved)."""

    path: Path
    format: str
    records: int
    fields: int
    renamed: dict[str, str]


def _gain_unit_m(config: str) -> float | None:
    """control.gain_length_unit_m of a configuration's text, or None."""
    try:
        g = tomllib.loads(config).get("control", {}).get("gain_length_unit_m")
    except (tomllib.TOMLDecodeError, AttributeError):
        return None
    return float(g) if type(g) in (int, float) and g > 0 else None


def log_columns(log: LogData | str | Path) -> Columns:
    """A log (a file, read once, or a :class:`LogData`) as :class:`Columns`: each field
    a float64 array of its R records, bit for bit; the units from the header (from the
    record layout for a header without them), the gain length unit in metres from the
    header's configuration. A file that cannot be read or is not a log is an
    :class:`ExportError` naming the file and the reason."""
    if not isinstance(log, LogData):
        path = Path(log)
        try:
            log = read_log(path)
        except LogFormatError as exc:          # its message starts with the file's name
            raise ExportError(str(exc).replace("\n", " ")) from None
        except OSError as exc:
            raise ExportError(f"{path}: expected a readable onboard log, got "
                              f"{type(exc).__name__}: {exc.strerror or exc}") from None
        name = path.name
    else:
        name = None
    h = log.header
    config = h.get("config") if isinstance(h.get("config"), str) else ""
    units = h.get("units")
    if units is None:                          # (optional in the header): by name
        known = {f.name: f.unit for f in RecordLayout(int(h.get("n_nozzles", 0))).fields}
        units = [known.get(n, "") for n in log.fields]
    g = _gain_unit_m(config)
    units = tuple(si_unit(u, g) for u in units)
    meta = {k: v for k, v in h.items() if k not in ("fields", "units", "config")}
    meta["source"] = {"log": name, "records": int(log.records.shape[0]), "blocks": log.blocks,
                      "complete": log.complete, "trailing_bytes": log.trailing_bytes,
                      "dropped_records": log.dropped_records}
    return Columns.from_matrix(log.fields, log.records, units, config, meta)


def export_path(source: str | Path, fmt: str) -> Path:
    """The default output of ``source`` in ``fmt``: its name with the format's suffix
    (``run.fswlog`` -> ``run.mat``)."""
    return Path(source).with_suffix(SUFFIX[check_format(fmt)])


def check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ExportError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    return fmt


def require_extra(fmt: str, option: str | None = None) -> None:
    """Raise :class:`ExportError` (naming the install command) if ``fmt`` needs a
    package of the export extra that cannot be imported. Before any work: a caller
    checks this before reading a log or running a simulation. ``option``: what the
    message names (default ``--format FMT``)."""
    check_format(fmt)
    try:
        if fmt == "mat":
            import scipy.io  # noqa: F401  (imported by name: test_layers sees it)
        elif fmt == "parquet":
            import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise ExportError(f"{option or f'--format {fmt}'}: expected {_NEEDS[fmt]} installed, "
                          f"got none: {EXTRA_HINT}") from None


def _legal(names, reserved, rule, longest: int | None = None
           ) -> tuple[list[str], dict[str, str]]:
    """Names made legal by ``rule`` and distinct from each other and from
    ``reserved`` (a numbered suffix, within ``longest`` characters); and which changed
    (original -> new)."""
    used = set(reserved)
    out, renamed = [], {}
    for n in names:
        m = base = rule(n)
        k = 2
        while m in used:
            suffix = f"_{k}"
            m = (base if longest is None else base[:longest - len(suffix)]) + suffix
            k += 1
        used.add(m)
        out.append(m)
        if m != n:
            renamed[n] = m
    return out, renamed


def _matlab_rule(name: str) -> str:
    m = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if not re.match(r"[A-Za-z]", m):
        m = "f_" + m
    if m in _MATLAB_KEYWORDS:
        m += "_"
    return m[:_MATLAB_MAX]


def matlab_names(names) -> tuple[list[str], dict[str, str]]:
    """MATLAB variable names for ``names``: at most 63 characters, letters, digits and
    underscores, starting with a letter, no keyword, none of config/units/fields/meta,
    all distinct (``x-y`` -> ``x_y``, ``2x`` -> ``f_2x``, ``end`` -> ``end_``, a
    second ``x_y`` -> ``x_y_2``). Returns the names and the renamed ones."""
    return _legal(names, _META_NAMES, _matlab_rule, _MATLAB_MAX)


def _meta_json(cols: Columns) -> str:
    return json.dumps(cols.meta, sort_keys=True)


def _write_csv(cols: Columns, f) -> dict[str, str]:
    text = _Text(f)
    w = csv.writer(text, lineterminator="\n")
    w.writerow(cols.names)
    w.writerow(cols.units)
    if cols.arrays and cols.records:
        # %.17g: 17 significant digits give every float64 back (repr's guarantee);
        # integer and boolean fields as integers
        fmt = ["%.17g" if a.dtype.kind == "f" else "%d" for a in cols.arrays]
        if all(a.dtype == np.float64 for a in cols.arrays):
            table = np.column_stack(cols.arrays)
        else:
            table = np.rec.fromarrays(cols.arrays)
        np.savetxt(text, table, delimiter=",", fmt=fmt)
    return {}


class _Text:
    """A binary file as the text writer csv and np.savetxt want (UTF-8, \\n)."""

    def __init__(self, f):
        self.f = f

    def write(self, s: str) -> int:
        return self.f.write(s.encode("utf-8"))


def _write_npz(cols: Columns, f) -> dict[str, str]:
    # np.savez's own parameters cannot name an array either
    names, renamed = _legal(cols.names, _META_NAMES + ("file", "allow_pickle"), lambda n: n)
    arrays = dict(zip(names, cols.arrays))
    np.savez(f, **arrays, units=np.array(cols.units, dtype=str),
             fields=np.array(cols.names, dtype=str), config=np.array(cols.config),
             meta=np.array(_meta_json(cols)))
    return renamed


def _write_mat(cols: Columns, f) -> dict[str, str]:
    import scipy.io

    names, renamed = matlab_names(cols.names)
    data = {n: a.reshape(-1, 1) for n, a in zip(names, cols.arrays)}
    data["config"] = cols.config
    data["units"] = dict(zip(names, cols.units))
    fields = np.empty((len(cols.names), 1), dtype=object)
    fields[:, 0] = list(cols.names)
    data["fields"] = fields
    data["meta"] = _meta_json(cols)
    scipy.io.savemat(f, data, do_compression=True, format="5", oned_as="column",
                     long_field_names=True)     # struct fields up to 63 characters, as the names
    return renamed


def _write_parquet(cols: Columns, f) -> dict[str, str]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema(
        [pa.field(n, pa.from_numpy_dtype(a.dtype), nullable=False, metadata={"unit": u})
         for n, a, u in zip(cols.names, cols.arrays, cols.units)],
        metadata={"units": json.dumps(dict(zip(cols.names, cols.units))),
                  "config": cols.config, "meta": _meta_json(cols)})
    table = pa.Table.from_arrays([pa.array(a) for a in cols.arrays], schema=schema)
    pq.write_table(table, f)
    return {}


_WRITERS = {"csv": _write_csv, "npz": _write_npz, "mat": _write_mat,
            "parquet": _write_parquet}


def export(cols: Columns, fmt: str, out: str | Path, *, force: bool = False,
           source: str | Path | None = None) -> Exported:
    """Write ``cols`` as ``fmt`` into ``out``. The file is written beside ``out`` and
    renamed into place once whole. Raises :class:`ExportError` for a bad format, a
    missing extra, an existing ``out`` without ``force``, ``out`` being ``source`` (the
    log itself), or a file that cannot be written."""
    require_extra(fmt)
    if str(out) == "-":
        # Not standard output: an export is a file written whole and renamed into place
        # (npz, mat and parquet are binary, and not streamed); CSV to a pipe is log csv.
        raise ExportError("-: expected a file name to write the export to, got '-' "
                          "(standard output; for CSV there: flightsw log csv FILE)")
    out = Path(out)
    if source is not None and out.exists() and out.resolve() == Path(source).resolve():
        raise ExportError(f"{out}: expected an output other than the log itself, got the log")
    if out.exists() and not force:
        raise ExportError(f"{out}: exists already (--force to overwrite)")
    if out.is_dir():
        raise ExportError(f"{out}: expected a file to write, got a folder")
    tmp = out.parent / f".{out.name}.{os.getpid()}.tmp"
    try:
        with open(tmp, "wb") as f:
            renamed = _WRITERS[fmt](cols, f)
            f.flush()
            os.fsync(f.fileno())
        if out.exists() and not force:        # appeared meanwhile: still not ours to replace
            raise ExportError(f"{out}: exists already (--force to overwrite)")
        os.replace(tmp, out)
    except OSError as exc:
        raise ExportError(f"{out}: expected a file to write the {fmt} export to, got "
                          f"{type(exc).__name__}: {exc.strerror or exc}") from None
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass
    return Exported(out, fmt, cols.records, len(cols.names), renamed)
