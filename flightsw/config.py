"""Platform configuration: TOML in, frozen dataclasses out, validated once at start-up.

Every value is in SI units, except the position-controller gains, which act on
lengths in the unit named by ``control.gain_length_unit_m`` (the thesis' gains act on
millimetres: ``gain_length_unit_m = 0.001``).

A configuration file is complete: every key without a documented default must be
present. ``flightsw config show`` prints the shipped defaults (Table 4.1 of the
thesis) as a starting point.

Errors are :class:`ConfigError` (a :class:`ValueError`), and every message names the
key, what was expected and what was found::

    platform.toml: platform.mass_kg: expected a number > 0 (kg), got -17.24

Requirements (checked in tests/test_config.py):

- CFG-1 unknown keys, wrong types, missing values and non-physical values are
  rejected with the key, the expected and the actual value;
- CFG-2 a thruster layout that cannot push the body in every direction (force and
  torque) is rejected;
- CFG-3 the shipped defaults equal Table 4.1 of the thesis.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "FlightConfig",
    "PlatformConfig",
    "TableConfig",
    "NozzleConfig",
    "ThrustersConfig",
    "LoopConfig",
    "EstimatorConfig",
    "GuidanceConfig",
    "PDConfig",
    "AttitudePDConfig",
    "SACConfig",
    "ControlConfig",
    "RunConfig",
    "load_config",
    "load_config_text",
    "default_config",
    "default_config_text",
    "build",
    "with_overrides",
]


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or non-physical."""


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
    return _spec("integer", unit=unit, **kw)


def vector(length: int, unit: str = "", **kw):
    """A fixed-length list of finite numbers, stored as a tuple of floats."""
    return _spec("vector", unit=unit, length=length, **kw)


def choice(*choices: str, **kw):
    return _spec("choice", choices=choices, **kw)


def text(**kw):
    return _spec("text", **kw)


def section(**kw):
    return _spec("table", **kw)


def sections(**kw):
    return _spec("tables", **kw)


def _bounds_text(m: dict) -> str:
    parts = []
    if m["gt"] is not None and m["lt"] is not None:
        parts.append(f"in ({_fmt(m['gt'])}, {_fmt(m['lt'])})")
    elif m["ge"] is not None and m["le"] is not None:
        parts.append(f"in [{_fmt(m['ge'])}, {_fmt(m['le'])}]")
    elif m["gt"] is not None and m["le"] is not None:
        parts.append(f"in ({_fmt(m['gt'])}, {_fmt(m['le'])}]")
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
    return repr(value)


# ----------------------------------------------------------------------------------
# The configuration itself. Field order is the order of the shipped file.


@dataclass(frozen=True)
class PlatformConfig:
    """Physical properties of the platform. The controllers never read these: they
    document the platform and give the simulator its nominal plant."""

    mass_kg: float = number("kg", gt=0)
    inertia_zz_kgm2: float = number("kg m^2", gt=0)
    side_m: float = number("m", gt=0)


@dataclass(frozen=True)
class TableConfig:
    """The granite table, in the table frame (origin top-left corner, x down, y right)."""

    size_m: tuple[float, float] = vector(2, "m, extent along table x and y", gt=0)
    slope_acceleration_mps2: tuple[float, float] = vector(2, "m/s^2")


@dataclass(frozen=True)
class NozzleConfig:
    """One air nozzle, in the body frame (origin at the centre of mass, x = camera)."""

    name: str = text()
    position_m: tuple[float, float] = vector(2, "m")
    # The direction the nozzle pushes the body: opposite to its exhaust.
    direction: tuple[float, float] = vector(2, "unit vector")
    max_thrust_n: float = number("N", gt=0)


@dataclass(frozen=True)
class ThrustersConfig:
    # Duty cycles are clamped to [0, duty_max_percent]; the allocation plans with
    # max_thrust_n * duty_max_percent / 100 per nozzle so that a scaled-down command
    # keeps its direction.
    duty_max_percent: float = number("%", gt=0, le=100)
    nozzle: tuple[NozzleConfig, ...] = sections()


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = number("Hz", gt=0, le=10000)


@dataclass(frozen=True)
class EstimatorConfig:
    # First-order low-pass on the finite-difference velocity and angular rate.
    velocity_cutoff_hz: float = number("Hz", gt=0)


@dataclass(frozen=True)
class GuidanceConfig:
    kind: str = choice("circle")
    center_m: tuple[float, float] = vector(2, "m, table frame")
    radius_m: float = number("m", gt=0)
    period_s: float = number("s", gt=0)
    direction: str = choice("ccw", "cw")
    # "initial-bearing": start on the circle at the bearing of the first pose from
    # the centre (the thesis' runs); "fixed": start at start_phase_deg.
    start: str = choice("initial-bearing", "fixed")
    start_phase_deg: float = number("deg, from table +x", default=0.0)


@dataclass(frozen=True)
class PDConfig:
    """Eq. (4.1): f = kp (r_des - r) + kd (v_des - v), lengths in gain_length_unit_m."""

    kp: float = number("N per gain length unit", ge=0)
    kd: float = number("N per gain length unit per s", ge=0)


@dataclass(frozen=True)
class AttitudePDConfig:
    """Eq. (4.2): tau = kp (theta_des - theta) + kd (omega_des - omega), radians."""

    kp: float = number("N m/rad", ge=0)
    kd: float = number("N m s/rad", ge=0)


@dataclass(frozen=True)
class SACConfig:
    """Simple Adaptive Control, eqs. (3.4)-(3.32), with sigma-modification."""

    settling_time_s: float = number("s", gt=0)
    damping_ratio: float = number("", gt=0)
    alpha_m: float = number("", gt=0)
    gamma_p_e: float = number("", ge=0)
    gamma_p_x: float = number("", ge=0)
    gamma_p_u: float = number("", ge=0)
    gamma_i_e: float = number("", ge=0)
    gamma_i_x: float = number("", ge=0)
    gamma_i_u: float = number("", ge=0)
    sigma_e: float = number("1/s", ge=0)
    sigma_x: float = number("1/s", ge=0)
    sigma_u: float = number("1/s", ge=0)


@dataclass(frozen=True)
class ControlConfig:
    position: str = choice("pd", "sac")
    # The position gains act on lengths in this unit (thesis: millimetres).
    gain_length_unit_m: float = number("m", gt=0)
    pd: PDConfig = section()
    sac: SACConfig = section()
    attitude: AttitudePDConfig = section()


@dataclass(frozen=True)
class RunConfig:
    duration_s: float = number("s", gt=0)


@dataclass(frozen=True)
class FlightConfig:
    schema: int = integer(ge=1, le=1)
    platform: PlatformConfig = section()
    table: TableConfig = section()
    thrusters: ThrustersConfig = section()
    loop: LoopConfig = section()
    estimator: EstimatorConfig = section()
    guidance: GuidanceConfig = section()
    control: ControlConfig = section()
    run: RunConfig = section()

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz


# ----------------------------------------------------------------------------------
# Building dataclasses from TOML data.


def _resolve_hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _section_type(hint: Any) -> Any:
    """The dataclass of a section hint (``X`` or ``X | None``)."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args and dataclasses.is_dataclass(args[0]) else hint


def _element_type(hint: Any) -> Any:
    args = typing.get_args(hint)
    return args[0] if args else None


def build(cls, data: Any, *, key: str = "", source: str = "config"):
    """Build dataclass ``cls`` from TOML data, checking every value.

    ``key`` is the dotted path of ``data`` in the file (for messages), ``source`` the
    file name. Raises :class:`ConfigError`.
    """
    where = f"{source}: {key}" if key else source
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {_got(data)}")
    hints = _resolve_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in data:
        if name not in fields:
            full = f"{key}.{name}" if key else name
            raise ConfigError(
                f"{source}: {full}: unknown key (expected one of: "
                f"{', '.join(fields)}), got {name!r}")
    values = {}
    for name, f in fields.items():
        full = f"{key}.{name}" if key else name
        meta = f.metadata
        if name not in data:
            if f.default is not dataclasses.MISSING:
                continue
            raise ConfigError(f"{source}: {full}: expected {_expected(meta)}, got nothing "
                              f"(the key is missing)")
        values[name] = _convert(hints[name], meta, data[name], full, source)
    return cls(**values)


def _bad(source: str, key: str, meta: dict, value: Any) -> ConfigError:
    return ConfigError(f"{source}: {key}: expected {_expected(meta)}, got {_got(value)}")


def _is_number(value: Any) -> bool:
    # bool is an int subclass; "true" is never a number here.
    return isinstance(value, (int, float)) and not isinstance(value, bool)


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


def _convert(hint: Any, meta: dict, value: Any, key: str, source: str) -> Any:
    kind = meta["kind"]
    if kind == "number":
        if not _is_number(value) or not math.isfinite(value) or not _in_bounds(value, meta):
            raise _bad(source, key, meta, value)
        return float(value)
    if kind == "integer":
        if not isinstance(value, int) or isinstance(value, bool) or not _in_bounds(value, meta):
            raise _bad(source, key, meta, value)
        return value
    if kind == "vector":
        if (not isinstance(value, list) or len(value) != meta["length"]
                or not all(_is_number(v) and math.isfinite(v) and _in_bounds(v, meta)
                           for v in value)):
            raise _bad(source, key, meta, value)
        return tuple(float(v) for v in value)
    if kind == "choice":
        if value not in meta["choices"]:
            raise _bad(source, key, meta, value)
        return value
    if kind == "text":
        if not isinstance(value, str):
            raise _bad(source, key, meta, value)
        return value
    if kind == "table":
        if not isinstance(value, dict):
            raise _bad(source, key, meta, value)
        return build(_section_type(hint), value, key=key, source=source)
    if kind == "tables":
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise _bad(source, key, meta, value)
        elem = _element_type(hint)
        return tuple(build(elem, v, key=f"{key}[{i}]", source=source)
                     for i, v in enumerate(value))
    raise AssertionError(kind)


# ----------------------------------------------------------------------------------
# Checks across values.


def _check(cfg: FlightConfig, source: str) -> None:
    from .allocation import LayoutError, ThrusterLayout  # geometry lives with allocation

    nozzles = cfg.thrusters.nozzle
    if len(nozzles) < 4:
        # Pushing (never pulling) in every direction of (fx, fy, tau) takes n + 1 = 4.
        raise ConfigError(
            f"{source}: thrusters.nozzle: expected at least 4 nozzles (one more than the "
            f"3 degrees of freedom: nozzles only push), got {len(nozzles)}")
    names = [n.name for n in nozzles]
    for i, n in enumerate(nozzles):
        if names.index(n.name) != i:
            raise ConfigError(
                f"{source}: thrusters.nozzle[{i}].name: expected a name not used by "
                f"another nozzle, got {n.name!r}")
        norm = math.hypot(*n.direction)
        if abs(norm - 1.0) > 1e-3:
            raise ConfigError(
                f"{source}: thrusters.nozzle[{i}].direction: expected a unit vector "
                f"(length 1 within 0.001), got {list(n.direction)} (length {norm:.4g})")
    try:
        ThrusterLayout.from_config(cfg.thrusters)
    except LayoutError as exc:
        raise ConfigError(f"{source}: thrusters.nozzle: {exc}") from None


def _from_data(data: dict, source: str) -> FlightConfig:
    cfg = build(FlightConfig, data, source=source)
    _check(cfg, source)
    return cfg


def load_config_text(text_: str, source: str = "config") -> FlightConfig:
    """Parse and validate a configuration given as TOML text."""
    try:
        data = tomllib.loads(text_)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: expected TOML, got a syntax error: {exc}") from None
    return _from_data(data, source)


def load_config(path: str | Path | None = None) -> FlightConfig:
    """Load a configuration file, or the shipped defaults when ``path`` is None."""
    if path is None:
        return default_config()
    path = Path(path)
    try:
        text_ = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: expected a readable file, got: {exc.strerror}") from None
    return load_config_text(text_, source=path.name)


def default_config_text() -> str:
    """The shipped configuration file (Table 4.1 of the thesis), as text."""
    return importlib.resources.files("flightsw").joinpath("data/platform.toml").read_text(
        encoding="utf-8")


_DEFAULT: FlightConfig | None = None


def default_config() -> FlightConfig:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_config_text(default_config_text(), source="platform.toml")
    return _DEFAULT


def with_overrides(cfg: FlightConfig, **dotted: Any) -> FlightConfig:
    """A copy of ``cfg`` with values replaced by dotted key, checked like the file.

    ``with_overrides(cfg, **{"control.position": "pd", "run.duration_s": 20.0})``
    """
    data = as_dict(cfg)
    for key, value in dotted.items():
        node = data
        parts = key.split(".")
        for depth, p in enumerate(parts[:-1]):
            if not isinstance(node.get(p), dict):
                where = ".".join(parts[:depth]) or "the top level"
                tables = [k for k, v in node.items() if isinstance(v, dict)]
                expected = (f"one of the tables of {where}: {', '.join(tables)}" if tables
                            else f"a table, but {where} holds none")
                raise ConfigError(f"override: {key}: unknown key (expected {expected}), "
                                  f"got {p!r}")
            node = node[p]
        node[parts[-1]] = as_dict(value)   # tuples, as the config holds them, become lists
    return _from_data(data, "override")


def as_dict(obj: Any) -> Any:
    """The TOML-shaped data of a configuration (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: as_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [as_dict(v) for v in obj]
    return obj

