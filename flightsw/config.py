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
    "PoseConfig",
    "PoseLimits",
    "CAPTURE_TIME_MAX_S",
    "GpioConfig",
    "SerialConfig",
    "UdpActuatorConfig",
    "ActuatorConfig",
    "TelemetryConfig",
    "SafetyConfig",
    "load_config",
    "load_config_text",
    "default_config",
    "default_config_text",
    "read_toml",
    "build",
    "with_overrides",
    "dumps",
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


def texts(**kw):
    """A list of strings, stored as a tuple."""
    return _spec("texts", **kw)


def integers(length: int | None = None, unit: str = "", **kw):
    """A list of integers (of ``length`` if given), stored as a tuple."""
    return _spec("integers", unit=unit, length=length, **kw)


def flag(**kw):
    return _spec("flag", **kw)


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
    # Spin for the last part of each wait instead of sleeping (0: never; a Pi has few
    # cores, so spinning is off by default).
    busy_wait_us: float = number("us", ge=0, le=1000)
    # Real-time set-up, each step skipped with a warning where not permitted:
    priority: int = integer(ge=0, le=99, doc="SCHED_FIFO priority, 0: do not ask")
    cpu: int = integer(ge=-1, le=1023, doc="CPU to pin the loop to, -1: any")
    lock_memory: bool = flag()
    # A tick still running after this long is stuck: a watchdog thread closes every
    # valve and the run ends in SAFE with the "watchdog" fault (flightsw.watchdog).
    watchdog_s: float = number("s", ge=0.002, le=10.0, default=0.02)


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
class PoseConfig:
    """Pose input over UDP (the ground relay's pose packets, flightsw.wire)."""

    bind: str = text()
    port: int = integer(ge=1, le=65535)
    body_id: int = integer(ge=0, le=65535)
    # Senders allowed to send poses: "a.b.c.d" or "a.b.c.d:port"; empty: anyone.
    allow: tuple[str, ...] = texts()
    # A pose captured longer ago than this (capture time against this host's clock in
    # the same time base) is stale and rejected; 0: no age check (clocks not synced).
    max_age_s: float = number("s", ge=0)
    min_quality: float = number("", ge=0, le=1)
    # No accepted pose for this long while running: SAFE.
    timeout_s: float = number("s", gt=0)
    # No accepted pose for this long after arming: SAFE.
    start_timeout_s: float = number("s", gt=0)
    # Plausibility, checked on every packet before it is used (flightsw.posein): a
    # position further than this outside the table's extent is rejected ...
    table_margin_m: float = number("m", ge=0, le=100, default=0.5)
    # ... so is an attitude beyond +-this (relays send (-pi, pi]; unwrapped ones
    # count turns) ...
    max_abs_theta_rad: float = number("rad", gt=0, le=1e4, default=100.0)
    # ... a capture time less than min_time_step_s after the last accepted one (a
    # rate no motion capture has; a step of 1e-300 s would make any rate "infinite")
    # or more than max_time_step_s after it ...
    min_time_step_s: float = number("s", gt=0, le=0.1, default=1e-4)
    max_time_step_s: float = number("s", gt=0, le=3600, default=1.0)
    # ... and a sequence number this far past the last accepted one. A sender that
    # restarts (or a clock that steps) is followed again after a few consistent
    # packets, so one implausible packet never locks the real sender out.
    max_sequence_gap: int = integer(ge=1, le=1 << 31, default=1000)


@dataclass(frozen=True)
class GpioConfig:
    """rpi-lgpio (the RPi.GPIO API): one output per valve, board pin numbers."""

    pins: tuple[int, ...] = integers(ge=1, le=40)
    air_bearing_pin: int = integer(ge=0, le=40, doc="0: no air-bearing valve on the GPIO")


@dataclass(frozen=True)
class SerialConfig:
    """A PWM board on a serial port (pyserial)."""

    device: str = text()
    baud: int = integer(gt=0)
    framing: str = choice("spot", "checked")
    rate_hz: float = number("Hz, frames per second", gt=0)


@dataclass(frozen=True)
class UdpActuatorConfig:
    """Checked valve frames over UDP (the HIL shim)."""

    host: str = text()
    port: int = integer(ge=1, le=65535)
    rate_hz: float = number("Hz, frames per second", gt=0)


@dataclass(frozen=True)
class ActuatorConfig:
    kind: str = choice("gpio", "serial", "udp")
    # Valve PWM period (GPIO PWM frequency; the board's period for serial and UDP):
    # duties are held for a period, and an on-time shorter than min_on_time_s is not
    # fired but carried into the next period.
    pwm_hz: float = number("Hz", gt=0, le=1000)
    min_on_time_s: float = number("s", ge=0)
    gpio: GpioConfig = section()
    serial: SerialConfig = section()
    udp: UdpActuatorConfig = section()


@dataclass(frozen=True)
class TelemetryConfig:
    host: str = text(doc="the ground station")
    port: int = integer(ge=1, le=65535)
    rate_hz: float = number("Hz", gt=0)
    log_dir: str = text()
    # Records per log block; at most 256, so that the loop's bookkeeping of a block
    # stays within CPython's cached small integers (no allocation per tick).
    block_records: int = integer(ge=1, le=256)


@dataclass(frozen=True)
class SafetyConfig:
    # The estimated position must stay this far inside the table edges.
    geofence_margin_m: float = number("m", ge=0)
    max_consecutive_slips: int = integer(ge=1)
    air_bearing_in_safe: bool = flag()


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
    pose: PoseConfig = section()
    actuator: ActuatorConfig = section()
    telemetry: TelemetryConfig = section()
    safety: SafetyConfig = section()

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def pose_limits(self) -> "PoseLimits":
        return PoseLimits.of(self.pose, self.table.size_m)


# Capture times are seconds on the relay's clock (CLOCK_REALTIME: about 1.8e9 today)
# or the simulator's (from 0): anything outside [0, 1e10] s (year 2286) is no clock.
CAPTURE_TIME_MAX_S = 1e10


@dataclass(frozen=True)
class PoseLimits:
    """What a plausible pose is: position (m, table frame) within the table's extent
    and ``pose.table_margin_m``, ``|theta| <= theta_max`` (rad), a capture time (s) in
    ``[0, time_max]`` and from ``time_step_min`` to ``time_step_max`` after the last
    accepted one, a sequence number at most ``sequence_gap_max`` past it. Without a table size the
    position is not bounded (a pose source tested on its own)."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    theta_max: float
    time_max: float
    time_step_min: float
    time_step_max: float
    sequence_gap_max: float

    @classmethod
    def of(cls, pose: PoseConfig, table_size_m=None) -> "PoseLimits":
        if table_size_m is None:
            inf = float("inf")
            x0, x1, y0, y1 = -inf, inf, -inf, inf
        else:
            m = pose.table_margin_m
            x0, x1, y0, y1 = -m, table_size_m[0] + m, -m, table_size_m[1] + m
        return cls(x0, x1, y0, y1, pose.max_abs_theta_rad, CAPTURE_TIME_MAX_S,
                   pose.min_time_step_s, pose.max_time_step_s, float(pose.max_sequence_gap))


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
    if kind == "texts":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise _bad(source, key, meta, value)
        return tuple(value)
    if kind == "integers":
        if (not isinstance(value, list)
                or (meta["length"] is not None and len(value) != meta["length"])
                or not all(isinstance(v, int) and not isinstance(v, bool) and _in_bounds(v, meta)
                           for v in value)):
            raise _bad(source, key, meta, value)
        return tuple(value)
    if kind == "flag":
        if not isinstance(value, bool):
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
    _check_io(cfg, source)


# Raspberry Pi header pins that are GPIOs (board numbering, 40-pin header).
GPIO_BOARD_PINS = (3, 5, 7, 8, 10, 11, 12, 13, 15, 16, 18, 19, 21, 22, 23, 24, 26, 29, 31,
                   32, 33, 35, 36, 37, 38, 40)


def parse_allow(entry: str) -> tuple[bytes, int | None]:
    """``"a.b.c.d"`` or ``"a.b.c.d:port"`` -> (4 address bytes, port or None).
    Raises ValueError."""
    host, _, port = entry.partition(":")
    parts = host.split(".")
    if len(parts) != 4 or not all(p.isdigit() and int(p) <= 255 for p in parts):
        raise ValueError(entry)
    if port and not (port.isdigit() and 1 <= int(port) <= 65535):
        raise ValueError(entry)
    return bytes(int(p) for p in parts), (int(port) if port else None)


def _check_gpio(g, n: int, source: str) -> None:
    if len(g.pins) != n:
        raise ConfigError(f"{source}: actuator.gpio.pins: expected {n} pins (one per nozzle), "
                          f"got {len(g.pins)}")
    for i, pin in enumerate(g.pins):
        if pin not in GPIO_BOARD_PINS:
            raise ConfigError(f"{source}: actuator.gpio.pins[{i}]: expected a GPIO pin of the "
                              f"40-pin header (board numbering), got {pin}")
        if pin in g.pins[:i]:
            raise ConfigError(f"{source}: actuator.gpio.pins[{i}]: expected a pin not used "
                              f"by another valve, got {pin}")
    if g.air_bearing_pin and (g.air_bearing_pin not in GPIO_BOARD_PINS
                              or g.air_bearing_pin in g.pins):
        raise ConfigError(f"{source}: actuator.gpio.air_bearing_pin: expected 0 or a GPIO pin "
                          f"not used by a valve, got {g.air_bearing_pin}")


def _check_io(cfg: FlightConfig, source: str) -> None:
    n = len(cfg.thrusters.nozzle)
    rate = cfg.loop.rate_hz
    act = cfg.actuator
    period = 1.0 / act.pwm_hz
    if act.min_on_time_s >= period:
        raise ConfigError(f"{source}: actuator.min_on_time_s: expected less than the PWM "
                          f"period ({period:g} s), got {act.min_on_time_s:g}")
    ser = act.serial
    if act.kind == "gpio":       # only the back-end in use is held to its hardware
        _check_gpio(act.gpio, n, source)
    if act.kind == "serial":
        if ser.framing == "spot" and n != 8:
            raise ConfigError(f"{source}: actuator.serial.framing: expected 'checked' for "
                              f"{n} nozzles (the spot framing carries 8), got 'spot'")
        from .wire import SPOT_FRAME_SIZE, checked_frame_size

        size = SPOT_FRAME_SIZE if ser.framing == "spot" else checked_frame_size(n)
        line_max = ser.baud / (10.0 * size)      # 8N1: 10 bits per byte
        if ser.rate_hz > line_max:
            raise ConfigError(f"{source}: actuator.serial.rate_hz: expected at most "
                              f"{line_max:.0f} (what {ser.baud} baud carries in {size}-byte "
                              f"frames), got {ser.rate_hz:g}")
    for key, value in (("actuator.serial.rate_hz", ser.rate_hz),
                       ("actuator.udp.rate_hz", act.udp.rate_hz),
                       ("telemetry.rate_hz", cfg.telemetry.rate_hz)):
        if value > rate:
            raise ConfigError(f"{source}: {key}: expected at most the loop rate "
                              f"({rate:g} Hz), got {value:g}")
    for i, entry in enumerate(cfg.pose.allow):
        try:
            parse_allow(entry)
        except ValueError:
            raise ConfigError(f"{source}: pose.allow[{i}]: expected an IPv4 address, "
                              f"optionally with :port, got {entry!r}") from None
    if cfg.pose.timeout_s < 1.0 / rate:
        raise ConfigError(f"{source}: pose.timeout_s: expected at least one tick "
                          f"({1.0 / rate:g} s), got {cfg.pose.timeout_s:g}")
    # The circle must fit inside the geofence, or every run would end in SAFE.
    m = cfg.safety.geofence_margin_m
    (cx, cy), r = cfg.guidance.center_m, cfg.guidance.radius_m
    sx, sy = cfg.table.size_m
    if 2 * m >= min(sx, sy):
        raise ConfigError(f"{source}: safety.geofence_margin_m: expected less than half the "
                          f"table ({min(sx, sy) / 2:g} m), got {m:g}")
    if cx - r < m or cy - r < m or cx + r > sx - m or cy + r > sy - m:
        raise ConfigError(
            f"{source}: guidance.radius_m: expected a circle inside the geofence (table "
            f"{sx:g} x {sy:g} m less {m:g} m), got radius {r:g} m about ({cx:g}, {cy:g})")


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


def read_toml(path: str | Path) -> dict:
    """A TOML file as a dict; ConfigError naming the file if unreadable or not TOML.
    (The daemons' own files: ``daemon.toml``, ``ground.toml``.)"""
    path = Path(path)
    try:
        text_ = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: expected a readable file, got: {exc.strerror}") from None
    try:
        return tomllib.loads(text_)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path.name}: expected TOML, got a syntax error: {exc}") from None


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


def dumps(cfg: FlightConfig) -> str:
    """A configuration as TOML text that :func:`load_config_text` reads back equal
    (for generated configurations: the HIL bench, tests). Comments are not kept."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        raise TypeError(type(v))

    def table(path: str, d: dict) -> None:
        plain = {k: v for k, v in d.items() if not isinstance(v, dict)
                 and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        if path:
            lines.append(f"\n[{path}]")
        for k, v in plain.items():
            lines.append(f"{k} = {scalar(v)}")
        for k, v in d.items():
            sub = f"{path}.{k}" if path else k
            if isinstance(v, dict):
                table(sub, v)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    lines.append(f"\n[[{sub}]]")
                    for ik, iv in item.items():
                        lines.append(f"{ik} = {scalar(iv)}")

    table("", as_dict(cfg))
    return "\n".join(lines) + "\n"


def as_dict(obj: Any) -> Any:
    """The TOML-shaped data of a configuration (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: as_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [as_dict(v) for v in obj]
    return obj

