"""The configuration language: TOML tables checked against frozen dataclasses, every
problem found reported at once, each message naming the key, what was expected and
what was found.

The flight configuration (:mod:`flightsw.config`), the platform daemon's
(:mod:`flightsw.service.daemon`), the ground station's (:mod:`ground.config`) and the
HIL scenarios (:mod:`hil.model.scenario`) are written in it. It imports nothing but
the standard library, so that any layer (and hil and ground) may use it.

A section (a TOML table) is a frozen dataclass whose fields are declared with the
field kinds below; a table inside it is a field declared ``section()``, an array of
tables one declared ``sections()``::

    @dataclass(frozen=True)
    class Link:
        name: str = text()
        timeout_s: float = number("s", gt=0, le=60, default=5.0)

    @dataclass(frozen=True)
    class Peer:
        host: str = text()
        port: int = integer(ge=1, le=65535)

    @dataclass(frozen=True)
    class File:
        link: Link = section()                          # [link]
        peer: tuple[Peer, ...] = sections(default=())   # [[peer]], any number

    cfg = build(File, read_toml("link.toml"), source="link.toml")

A key whose field has a ``default=`` may be left out; every other key must be
present, and a key the dataclass does not declare is refused. Every kind takes
``default=`` and ``doc=`` (a note kept in the field's metadata, printed nowhere). The
numeric kinds take bounds ``gt``, ``ge``, ``lt``, ``le`` (each one given is held) and
a ``unit``: the message names it, and it is only text (a value is read in the unit
its field is documented in, never converted).

The kinds, what each accepts (and stores), and how its message says what it expected:

- ``number(unit, ...)``: a finite TOML float or integer, not a boolean, within the
  bounds (a float; an integer too large for a float is refused):
  ``a number in [0.1, 1000] (kg)``;
- ``integer(unit, ...)``: a TOML integer (not a boolean, not ``3.0``) within the
  bounds: ``an integer in [1, 65535]``;
- ``vector(length, unit, ...)``: a list of exactly ``length`` finite numbers, each
  within the bounds (a tuple of floats): ``a list of 2 numbers, each in [-1, 1] (m/s^2)``;
- ``integers(length=None, unit, ...)``: a list of integers (exactly ``length`` of
  them if given), each within the bounds (a tuple):
  ``a list of integers, each in [1, 40]``;
- ``choice(*choices)``: one of the given strings: ``one of 'ccw', 'cw'``;
- ``text()``: any string: ``a string``;
- ``texts()``: a list of strings (a tuple): ``a list of strings``;
- ``flag()``: ``true`` or ``false``: ``true or false``;
- ``section()``: a table, built as the field's dataclass (its hint ``X`` or
  ``X | None``): ``a table``;
- ``sections()``: an array of tables, each built as the element dataclass (its hint
  ``tuple[X, ...]``; a tuple): ``an array of tables``.

Bounds read as an interval when both ends are given (``in (0, 10]``), as comparisons
otherwise (``> 0``); a whole float prints as an integer (``1.0`` as ``1``).

Every message is one line, ``<source>: <key>: expected <what>, got <value>``, the key
dotted from the top of the file with list indices (``thrusters.nozzle[3].name``)::

    platform.toml: platform.mass_kg: expected a number in [0.1, 1000] (kg), got -17.24
    g.toml: item[2].name: expected a string, got nothing (the key is missing)
    g.toml: head.x: unknown key (expected one of: root), got 'x'

``<value>`` is the value's repr; a table is "a table", an array of tables "an array
of tables", and an integer Python refuses to print (past 4300 digits) "an integer of
<n> bits". An unknown key is shown bare where TOML could write it bare, quoted as
JSON otherwise (one line, whatever it holds), and the message lists the keys the
table has, in field order.

Errors are collected, never raised at the first: :func:`build` reads all of the data
and raises one :class:`ConfigError` carrying every message, in file order: by the
position of each key in its table, table by table, a missing key after the keys
present in its table (in field order). A value that should be a table and is not is
one error; nothing inside it is looked at.

Checks across values (the flight configuration's: the thruster layout, every rate
against the loop rate, ...) report into the same collection. ``_build`` reports to
an ``_Errors`` and returns, for a table with errors in it, a ``_Partial`` holding its
valid values; reading an invalid one raises ``_Unavailable``, and a check run under
``with _skip():`` is then skipped, so that every error reported is a real one and
none is a consequence of another. ``_reporter(errs, data)`` reports a check's
message at its key's position in ``data``, so that it sorts among the others in file
order. (These underscored helpers are shared with :mod:`flightsw.config`, which
builds and checks in one pass; they are not the language's public face.)

:func:`read_toml` reads a file as TOML data, refusing with a :class:`ConfigError`
naming the file one that is unreadable, not UTF-8, not TOML, holding a number
Python cannot read (an integer past 4300 digits) or nested too deep to read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import re
import tomllib
import typing
from dataclasses import field
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "number",
    "integer",
    "vector",
    "choice",
    "text",
    "texts",
    "integers",
    "flag",
    "section",
    "sections",
    "build",
    "read_toml",
]


class ConfigError(ValueError):
    """Configuration values are missing, unknown, of the wrong type or non-physical.

    ``ConfigError(*messages)``: each message is a full one-line message
    (``<source>: <key>: expected <what>, got <value>``). :attr:`errors` is their list,
    in file order; ``str()`` is them joined by newlines, so the first line is the
    first problem.
    """

    def __init__(self, *errors: str):
        self.errors: list[str] = [str(e) for e in errors]
        super().__init__("\n".join(self.errors))

    def __reduce__(self):
        return (type(self), tuple(self.errors))


# ----------------------------------------------------------------------------------
# Field specifications: what a value must be, said once, used for checking and for
# the error message.


def _spec(kind: str, *, unit: str = "", gt=None, ge=None, le=None, lt=None,
          length: int | None = None, choices: tuple[str, ...] | None = None,
          default: Any = dataclasses.MISSING, doc: str = ""):
    meta = {"kind": kind, "unit": unit, "gt": gt, "ge": ge, "le": le, "lt": lt,
            "length": length, "choices": choices, "doc": doc}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def number(unit: str = "", **kw):
    """A finite real number (TOML float or integer), with optional bounds."""
    return _spec("number", unit=unit, **kw)


def integer(unit: str = "", **kw):
    """An integer (TOML integer, never a float or a boolean), with optional bounds."""
    return _spec("integer", unit=unit, **kw)


def vector(length: int, unit: str = "", **kw):
    """A fixed-length list of finite numbers, stored as a tuple of floats."""
    return _spec("vector", unit=unit, length=length, **kw)


def choice(*choices: str, **kw):
    """One of ``choices`` (strings), stored as it is."""
    return _spec("choice", choices=choices, **kw)


def text(**kw):
    """Any string."""
    return _spec("text", **kw)


def texts(**kw):
    """A list of strings, stored as a tuple."""
    return _spec("texts", **kw)


def integers(length: int | None = None, unit: str = "", **kw):
    """A list of integers (of ``length`` if given), stored as a tuple."""
    return _spec("integers", unit=unit, length=length, **kw)


def flag(**kw):
    """A TOML boolean."""
    return _spec("flag", **kw)


def section(**kw):
    """A table, built as the field's dataclass (hint ``X`` or ``X | None``)."""
    return _spec("table", **kw)


def sections(**kw):
    """An array of tables, each built as the element dataclass (hint
    ``tuple[X, ...]``), stored as a tuple."""
    return _spec("tables", **kw)


def _bounds_text(m: dict) -> str:
    parts = []
    if m["gt"] is not None and m["lt"] is not None:
        parts.append(f"in ({_fmt(m['gt'])}, {_fmt(m['lt'])})")
    elif m["ge"] is not None and m["le"] is not None:
        parts.append(f"in [{_fmt(m['ge'])}, {_fmt(m['le'])}]")
    elif m["gt"] is not None and m["le"] is not None:
        parts.append(f"in ({_fmt(m['gt'])}, {_fmt(m['le'])}]")
    elif m["ge"] is not None and m["lt"] is not None:
        parts.append(f"in [{_fmt(m['ge'])}, {_fmt(m['lt'])})")
    else:
        for key, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            if m[key] is not None:
                parts.append(f"{sym} {_fmt(m[key])}")
    return " ".join(parts)


def _fmt(x: Any) -> str:
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x) if isinstance(x, str) else str(x)


def _expected(m: dict) -> str:
    kind = m["kind"]
    unit = f" ({m['unit']})" if m["unit"] else ""
    bounds = _bounds_text(m)
    if kind == "number":
        return f"a number{' ' + bounds if bounds else ''}{unit}"
    if kind == "integer":
        return f"an integer{' ' + bounds if bounds else ''}{unit}"
    if kind == "vector":
        each = f", each {bounds}" if bounds else ""
        return f"a list of {m['length']} numbers{each}{unit}"
    if kind == "choice":
        return "one of " + ", ".join(repr(c) for c in m["choices"])
    if kind == "text":
        return "a string"
    if kind == "texts":
        return "a list of strings"
    if kind == "integers":
        count = f"{m['length']} " if m["length"] is not None else ""
        each = f", each {bounds}" if bounds else ""
        return f"a list of {count}integers{each}{unit}"
    if kind == "flag":
        return "true or false"
    if kind == "table":
        return "a table"
    if kind == "tables":
        return "an array of tables"
    raise AssertionError(kind)


def _got(value: Any) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return "an array of tables"
    try:
        return repr(value)
    except ValueError:      # an int past sys.get_int_max_str_digits() (4300 digits)
        if isinstance(value, int):
            return f"an integer of {value.bit_length()} bits"
        return f"a {type(value).__name__} holding an integer too long to print"


# ----------------------------------------------------------------------------------
# Building dataclasses from TOML data.


@functools.cache          # a dataclass's hints never change; resolving them is slow
def _resolve_hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _section_type(hint: Any) -> Any:
    """The dataclass of a section hint (``X`` or ``X | None``)."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args and dataclasses.is_dataclass(args[0]) else hint


def _element_type(hint: Any) -> Any:
    args = typing.get_args(hint)
    return args[0] if args else None


class _Errors:
    """The problems found so far, each with its position in the file: a tuple of the
    indices of its keys, table by table (a missing key after the keys present)."""

    def __init__(self, source: str):
        self.source = source
        self.items: list[tuple[tuple, int, str]] = []

    def add(self, pos: tuple, key: str, text_: str) -> None:
        where = f"{self.source}: {key}" if key else self.source
        self.items.append((pos, len(self.items), f"{where}: {text_}"))

    def raise_if_any(self) -> None:
        if self.items:
            raise ConfigError(*(m for _, _, m in sorted(self.items)))


class _Unavailable(Exception):
    """A check across values read a value that was itself invalid (and reported)."""


class _Partial:
    """What could be built of a table with errors in it, for the checks across
    values: its valid values as attributes; reading an invalid one raises
    :class:`_Unavailable` (the check that needs it is skipped)."""

    def __init__(self, cls, values: dict):
        self.__dict__.update(values)
        self.__dict__["_cls"] = cls

    def __getattr__(self, name: str):
        raise _Unavailable(name)


_INVALID = object()   # _convert's "reported, no value"
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def build(cls, data: Any, *, key: str = "", source: str = "config"):
    """Build dataclass ``cls`` from TOML data, checking every value.

    ``key`` is the dotted path of ``data`` in the file (for messages), ``source`` the
    file name. Raises :class:`ConfigError` with every problem found.
    """
    errs = _Errors(source)
    obj = _build(cls, data, key, errs, ())
    errs.raise_if_any()
    return obj


def _build(cls, data: Any, key: str, errs: _Errors, pos: tuple):
    """``cls`` from ``data``; with errors (reported to ``errs``), a :class:`_Partial`,
    or _INVALID if ``data`` is not a table."""
    if not isinstance(data, dict):
        errs.add(pos, key, f"expected a table, got {_got(data)}")
        return _INVALID
    hints = _resolve_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    at = {}
    complete = True
    for i, name in enumerate(data):
        at[name] = i
        if name not in fields:
            complete = False
            # A key TOML could write bare as it is; any other quoted, as TOML quotes it
            # (one line, whatever it holds).
            shown = (name if isinstance(name, str) and _BARE_KEY.fullmatch(name)
                     else json.dumps(name) if isinstance(name, str) else repr(name))
            errs.add(pos + (i,), f"{key}.{shown}" if key else shown,
                     f"unknown key (expected one of: {', '.join(fields)}), got {_got(name)}")
    values = {}
    for j, (name, f) in enumerate(fields.items()):
        full = f"{key}.{name}" if key else name
        meta = f.metadata
        if name not in data:
            if f.default is not dataclasses.MISSING:
                values[name] = f.default
                continue
            complete = False
            errs.add(pos + (len(data), j), full,
                     f"expected {_expected(meta)}, got nothing (the key is missing)")
            continue
        value = _convert(hints[name], meta, data[name], full, errs, pos + (at[name],))
        if value is _INVALID:
            complete = False
            continue
        if isinstance(value, _Partial) or (isinstance(value, tuple)
                                           and any(isinstance(v, _Partial) for v in value)):
            complete = False
        values[name] = value
    return cls(**values) if complete else _Partial(cls, values)

def _is_number(value: Any) -> bool:
    # bool is an int subclass; "true" is never a number here.
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_finite_number(value: Any) -> bool:
    if not _is_number(value):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:       # an int past the range of a float
        return False


def _in_bounds(x: float, meta: dict) -> bool:
    if meta["gt"] is not None and not x > meta["gt"]:
        return False
    if meta["ge"] is not None and not x >= meta["ge"]:
        return False
    if meta["lt"] is not None and not x < meta["lt"]:
        return False
    if meta["le"] is not None and not x <= meta["le"]:
        return False
    return True


def _convert(hint: Any, meta: dict, value: Any, key: str, errs: _Errors, pos: tuple) -> Any:
    """``value`` checked and converted, or _INVALID (the problem reported to ``errs``)."""
    kind = meta["kind"]
    ok = True
    if kind == "number":
        ok = _is_finite_number(value) and _in_bounds(value, meta)
        out = float(value) if ok else None
    elif kind == "integer":
        ok = isinstance(value, int) and not isinstance(value, bool) and _in_bounds(value, meta)
        out = value
    elif kind == "vector":
        ok = (isinstance(value, list) and len(value) == meta["length"]
              and all(_is_finite_number(v) and _in_bounds(v, meta) for v in value))
        out = tuple(float(v) for v in value) if ok else None
    elif kind == "choice":
        ok = isinstance(value, str) and value in meta["choices"]
        out = value
    elif kind == "text":
        ok = isinstance(value, str)
        out = value
    elif kind == "texts":
        ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
        out = tuple(value) if ok else None
    elif kind == "integers":
        ok = (isinstance(value, list)
              and (meta["length"] is None or len(value) == meta["length"])
              and all(isinstance(v, int) and not isinstance(v, bool) and _in_bounds(v, meta)
                      for v in value))
        out = tuple(value) if ok else None
    elif kind == "flag":
        ok = isinstance(value, bool)
        out = value
    elif kind == "table":
        if not isinstance(value, dict):
            ok = False
        else:
            return _build(_section_type(hint), value, key, errs, pos)
    elif kind == "tables":
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            ok = False
        else:
            elem = _element_type(hint)
            return tuple(_build(elem, v, f"{key}[{i}]", errs, pos + (i,))
                         for i, v in enumerate(value))
    else:
        raise AssertionError(kind)
    if not ok:
        errs.add(pos, key, f"expected {_expected(meta)}, got {_got(value)}")
        return _INVALID
    return out


# ----------------------------------------------------------------------------------
# Checks across values: each reads the values it needs from what was built; if one of
# them was invalid (a _Partial raises _Unavailable for it, its own error already
# reported), the check is skipped: every error reported is a real one, and none is a
# consequence of another.

_KEY_PART = re.compile(r"\[(\d+)\]|([^.\[\]]+)")


def _position(data: Any, key: str) -> tuple:
    """Where ``key`` (``"thrusters.nozzle[3].name"``) is in ``data``, as
    :class:`_Errors` orders them: the index of each key (or list item) on the way;
    past the end of the table where a key is missing."""
    pos = []
    node = data
    for m in _KEY_PART.finditer(key):
        index, name = m.groups()
        if name is not None and isinstance(node, dict) and name in node:
            pos.append(list(node).index(name))
            node = node[name]
        elif index is not None and isinstance(node, list) and int(index) < len(node):
            pos.append(int(index))
            node = node[int(index)]
        else:
            pos.append(len(node) if isinstance(node, (dict, list)) else 0)
            break
    return tuple(pos)


def _reporter(errs: _Errors, data: Any):
    def bad(key: str, text_: str) -> None:
        errs.add(_position(data, key), key, text_)
    return bad


def _skip():
    """``with _skip():`` a check that needs a value that was invalid is skipped."""
    return contextlib.suppress(_Unavailable)


# ----------------------------------------------------------------------------------
# Reading TOML files.


def _parse_toml(text_: str, source: str) -> dict:
    try:
        return tomllib.loads(text_)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: expected TOML, got a syntax error: {exc}") from None
    except ValueError as exc:   # tomllib lets int() refuse a number of 4300+ digits
        raise ConfigError(f"{source}: expected TOML, got a value Python cannot read: "
                          f"{exc}") from None
    except RecursionError:      # arrays or tables nested hundreds deep
        raise ConfigError(f"{source}: expected TOML, got values nested too deep to "
                          f"read") from None


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: expected a readable file, got: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path.name}: expected UTF-8 text, got: {exc}") from None


def read_toml(path: str | Path) -> dict:
    """A TOML file as a dict; ConfigError naming the file if unreadable or not TOML.
    (The daemons' own files: ``daemon.toml``, ``ground.toml``.)"""
    path = Path(path)
    return _parse_toml(_read_text(path), path.name)
