"""Scenarios: what the simulated world is, as opposed to what the flight code believes.

A scenario gives the true plant (mass, inertia, slope, thrust error), the initial
state, the perturbation and the pose noise. The four of chapter 4 ship with the
package (``hil/data/scenarios.toml``): ``nominal``, ``unknown-mass``,
``perturbation``, ``off-nominal``. A scenario file has the same form: one or more
``[[scenario]]`` tables, each with a ``name`` and optionally a ``base`` (a scenario
of the same file or a shipped one) whose values it inherits.

Values a scenario leaves unset (None) come from the flight configuration: the
platform's nominal mass and inertia, the table's slope, the run's duration.

Errors are :class:`flightsw.schema.ConfigError`, naming the key, the expected and the
actual value, exactly as for the flight configuration.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from flightsw.config import FlightConfig
from flightsw.schema import ConfigError, build, integer, number, section, text, vector

from hil.model.fan import FanSpec

__all__ = ["Scenario", "PerturbationSpec", "PoseNoise", "builtin_scenarios", "load_scenarios",
           "get_scenario", "derive_scenario", "scenario_data", "SCENARIO_NAMES"]

SCENARIO_NAMES = ("nominal", "unknown-mass", "perturbation", "off-nominal")


@dataclass(frozen=True)
class PerturbationSpec:
    """Eq. (4.3): ``bias + amplitude sin(2 pi (t - start) / period + phase)`` N."""

    amplitude_n: float = number("N", ge=0)
    bias_n: float = number("N")
    period_s: float = number("s", gt=0)
    direction_deg: float = number("deg, counter-clockwise from table +x")
    phase_deg: float = number("deg", default=0.0)
    start_s: float = number("s", ge=0, default=0.0)


@dataclass(frozen=True)
class PoseNoise:
    """Gaussian noise added to each pose the flight code receives, per axis."""

    position_m: tuple[float, float] = vector(2, "m, standard deviation along x and y", ge=0)
    attitude_rad: float = number("rad, standard deviation", ge=0)
    seed: int = integer(ge=0, default=0)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str = text()
    description: str = text(default="")
    base: str = text(default="")   # the scenario this one inherits from ("": none)
    duration_s: float | None = number("s", gt=0, default=None)
    mass_kg: float | None = number("kg", gt=0, default=None)
    inertia_zz_kgm2: float | None = number("kg m^2", gt=0, default=None)
    slope_acceleration_mps2: tuple[float, float] | None = vector(2, "m/s^2", default=None)
    # True thrust / configured thrust, every nozzle (1: the nozzles are as configured).
    thrust_scale: float = number("", gt=0, default=1.0)
    initial_position_m: tuple[float, float] = vector(2, "m, table frame")
    initial_attitude_deg: float = number("deg")
    initial_velocity_mps: tuple[float, float] = vector(2, "m/s", default=(0.0, 0.0))
    initial_rate_dps: float = number("deg/s", default=0.0)
    perturbation: PerturbationSpec | None = section(default=None)
    # chapter 5's fan (hil.model.fan): a [fan] table, its keys defaulting to the
    # thesis' set-up and this project's calibration
    fan: FanSpec | None = section(default=None)
    pose_noise: PoseNoise | None = section(default=None)

    # Resolved against a flight configuration.
    def mass(self, cfg: FlightConfig) -> float:
        return self.mass_kg if self.mass_kg is not None else cfg.platform.mass_kg

    def inertia(self, cfg: FlightConfig) -> float:
        return (self.inertia_zz_kgm2 if self.inertia_zz_kgm2 is not None
                else cfg.platform.inertia_zz_kgm2)

    def slope(self, cfg: FlightConfig) -> tuple[float, float]:
        return (self.slope_acceleration_mps2 if self.slope_acceleration_mps2 is not None
                else cfg.table.slope_acceleration_mps2)

    def duration(self, cfg: FlightConfig) -> float:
        return self.duration_s if self.duration_s is not None else cfg.run.duration_s

    @property
    def initial_attitude_rad(self) -> float:
        return math.radians(self.initial_attitude_deg)


def _parse(text_: str, source: str, known: dict[str, dict]
           ) -> tuple[dict[str, Scenario], dict[str, dict]]:
    """Scenarios of a file, and the merged TOML data of each (for later ``base``s).

    ``known`` holds the merged data of scenarios a ``base`` may name besides those of
    this file (the shipped ones)."""
    try:
        data = tomllib.loads(text_)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: expected TOML, got a syntax error: {exc}") from None
    extra = set(data) - {"scenario"}
    if extra:
        key = sorted(extra)[0]
        raise ConfigError(f"{source}: {key}: unknown key (expected one of: scenario), "
                          f"got {key!r}")
    items = data.get("scenario")
    if not isinstance(items, list) or not items or not all(isinstance(i, dict) for i in items):
        got = "nothing (no [[scenario]] table)" if items is None else _short(items)
        raise ConfigError(f"{source}: scenario: expected an array of tables "
                          f"([[scenario]]), got {got}")
    raw = dict(known)
    out: dict[str, Scenario] = {}
    for i, item in enumerate(items):
        key = f"scenario[{i}]"
        name = item.get("name")
        if not isinstance(name, str) or not name:
            got = "nothing (the key is missing)" if name is None else repr(name)
            raise ConfigError(f"{source}: {key}.name: expected a non-empty string, got {got}")
        if name in out:
            raise ConfigError(f"{source}: {key}.name: expected a name not used by an earlier "
                              f"scenario of the file, got {name!r}")
        base = item.get("base", "")
        if base and base not in raw:
            raise ConfigError(f"{source}: {key}.base: expected the name of a scenario "
                              f"defined before it ({', '.join(raw)}), got {base!r}")
        merged = _merge(raw[base], item) if base else dict(item)
        if "description" not in item:
            merged.pop("description", None)   # a description is not inherited
        out[name] = build(Scenario, merged, key=key, source=source)
        raw[name] = merged
    return out, raw


def _merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``; tables (perturbation, pose_noise) merge key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _short(value) -> str:
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


_BUILTIN: tuple[dict[str, Scenario], dict[str, dict]] | None = None


def _builtin() -> tuple[dict[str, Scenario], dict[str, dict]]:
    global _BUILTIN
    if _BUILTIN is None:
        text_ = importlib.resources.files("hil").joinpath("data/scenarios.toml").read_text(
            encoding="utf-8")
        _BUILTIN = _parse(text_, "scenarios.toml", {})
    return _BUILTIN


def builtin_scenarios() -> dict[str, Scenario]:
    """The shipped scenarios by name: chapter 4's four, then chapter 5's fan ones."""
    return dict(_builtin()[0])


def _parse_file(path: str | Path) -> tuple[dict[str, Scenario], dict[str, dict]]:
    """A file's scenarios and their merged data (:func:`_parse`)."""
    path = Path(path)
    try:
        text_ = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: expected a readable file, got: {exc.strerror}") from None
    return _parse(text_, path.name, _builtin()[1])


def load_scenarios(path: str | Path) -> dict[str, Scenario]:
    """The scenarios of a file (their ``base`` may name a shipped scenario)."""
    return _parse_file(path)[0]


def get_scenario(spec: str) -> Scenario:
    """A scenario by shipped name, or from a file: ``FILE`` (its only or first
    scenario) or ``FILE:NAME``."""
    shipped = builtin_scenarios()
    if spec in shipped:
        return shipped[spec]
    path, name = spec, ""
    if not Path(spec).exists() and ":" in spec:
        path, _, name = spec.rpartition(":")
    if not Path(path).exists():
        raise ConfigError(f"scenario: expected one of {', '.join(shipped)} or a scenario "
                          f"file, got {spec!r}")
    found = load_scenarios(path)
    if name:
        if name not in found:
            raise ConfigError(f"{Path(path).name}: scenario: expected one of "
                              f"{', '.join(found)}, got {name!r}")
        return found[name]
    return next(iter(found.values()))


def derive_scenario(base: str, changes: dict, *, name: str, source: str = "sweep",
                    known: dict[str, dict] | None = None) -> Scenario:
    """A scenario ``name``: ``base`` (a shipped scenario, or one of ``known``: the
    merged data :func:`load_scenarios` keeps) with ``changes`` (nested tables, e.g.
    ``{"mass_kg": 35, "perturbation": {"period_s": 7}}``) on top, checked as a file's
    scenario is (ConfigError naming the key)."""
    raw = dict(_builtin()[1])
    raw.update(known or {})
    if base not in raw:
        raise ConfigError(f"{source}: scenario: expected one of {', '.join(raw)}, got "
                          f"{base!r}")
    merged = _merge(raw[base], {**changes, "name": name})
    return build(Scenario, merged, key="scenario", source=source)


def scenario_data(path: str | Path | None = None) -> dict[str, dict]:
    """The merged TOML data of every scenario a sweep may start from: the shipped ones,
    and a file's (by name) when given."""
    if path is None:
        return dict(_builtin()[1])
    return _parse_file(path)[1]
