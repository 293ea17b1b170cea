"""The ground station's configuration (TOML), validated like the platform's.

    [ground]
    socket = "/run/flightsw-ground/ground.sock"   # the CLI talks to the daemon here
    runs_dir = "/var/lib/flightsw-ground/runs"
    telemetry_bind = "0.0.0.0"
    telemetry_port = 25002                        # every platform's live stream
    telemetry_host = ""                           # what platforms send it to; "": the
                                                  # ground's address on each link

    [[platform]]
    name = "red"
    address = "10.0.0.21"
    port = 7700
    key_file = "/etc/flightsw/red.key"            # 64 hex digits (ground keygen)
    config = "/etc/flightsw/red.toml"             # the flight configuration of its runs
    rigid_body = ""                               # the relay's rigid body ("": the name)
    pose_address = ""                             # its pose packets go here ("": address)
    pose_port = 25000
    body_id = 1                                   # the pose packet's body (pose.body_id)

    [relay]                                       # the motion-capture relay (ground relay)
    source = "natnet"                             # natnet | motioncapture | spot | replay
    time = "arrival"                              # arrival | source (the capture time)
    status_file = "/run/flightsw-ground/relay.json"
    record = ""                                   # append every raw frame here ("": none)
    sign = true                                   # sign with each platform's key_file
    [relay.natnet] [relay.motioncapture] [relay.spot] [relay.replay] [relay.transform]

``ground.clock_file`` is where the ground daemon writes each platform's measured clock
offset (the relay reads it). The relay's sections are its sources' dataclasses
(:class:`NatNetSection`, ...): each source is handed its own.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

from flightsw.schema import (ConfigError, build, choice, flag, integer, number, read_toml,
                             section, sections, text, vector)

__all__ = ["GroundConfig", "PlatformEntry", "load_ground_config", "RelaySection",
           "NatNetSection", "MotionCaptureSection", "SpotSection", "ReplaySection",
           "TransformSection"]


@dataclass(frozen=True, kw_only=True)
class GroundSection:
    socket: str = text(default="/run/flightsw-ground/ground.sock")
    runs_dir: str = text(default="/var/lib/flightsw-ground/runs")
    telemetry_bind: str = text(default="0.0.0.0")
    telemetry_port: int = integer(ge=1, le=65535, default=25002)
    telemetry_host: str = text(default="")
    clock_file: str = text(default="/run/flightsw-ground/clock.json")


@dataclass(frozen=True)
class PlatformEntry:
    name: str = text()
    address: str = text()
    port: int = integer(ge=1, le=65535)
    key_file: str = text()
    config: str = text()
    rigid_body: str = text(default="")
    pose_address: str = text(default="")
    pose_port: int = integer(ge=1, le=65535, default=25000)
    body_id: int = integer(ge=0, le=65535, default=1)

    @property
    def relay_body(self) -> str:
        """The relay's rigid-body name for this platform (its own name if not given)."""
        return self.rigid_body or self.name

    @property
    def pose_host(self) -> str:
        """Where the relay sends its pose packets (its ``address`` if not given)."""
        return self.pose_address or self.address


# The relay's sections (spec: docs/interfaces.md, the relay). Each source is handed its
# own dataclass.

@dataclass(frozen=True, kw_only=True)
class NatNetSection:
    server: str = text(default="127.0.0.1")          # Motive's address
    local: str = text(default="127.0.0.1")           # this machine's, on Motive's network
    command_port: int = integer(ge=1, le=65535, default=1510)
    data_port: int = integer(ge=1, le=65535, default=1511)
    multicast: bool = flag(default=False)
    multicast_group: str = text(default="239.255.42.99")


@dataclass(frozen=True, kw_only=True)
class MotionCaptureSection:
    type: str = text(default="vicon")                # libmotioncapture's system type
    hostname: str = text(default="")
    # libmotioncapture's cfg (a TOML table of strings, numbers, booleans; passed on as
    # strings), as (key, value) pairs in file order: dict(options) is the cfg. Read by
    # load_ground_config (the schema has no free-form table).
    options: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True, kw_only=True)
class SpotSection:
    server: str = text(default="127.0.0.1")
    port: int = integer(ge=1, le=65535, default=2000)
    rate_hz: float = number("Hz", gt=0, le=10000, default=500.0)
    timeout_s: float = number("s", gt=0, le=10, default=0.05)
    lost_after: int = integer(ge=0, le=1000, default=2)   # identical answers in a row: lost


@dataclass(frozen=True, kw_only=True)
class ReplaySection:
    file: str = text(default="")
    speed: float = number(ge=0, le=1000, default=1.0)  # 0: as fast as possible


@dataclass(frozen=True, kw_only=True)
class TransformSection:
    up: str = choice("z", "y", default="z")          # the mocap axis along the table normal
    units: str = choice("m", "mm", default="m")      # the source's position unit
    yaw_deg: float = number("deg", ge=-360, le=360, default=0.0)
    offset_m: tuple[float, float, float] = vector(3, "m", default=(0.0, 0.0, 0.0))
    # A 3x3 rotation (rows) from `ground relay calibrate`, replacing Rz(yaw) @ A; ()
    # if none. Read by load_ground_config (the schema has no matrix).
    matrix: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True, kw_only=True)
class RelaySection:
    source: str = choice("natnet", "motioncapture", "spot", "replay", default="natnet")
    time: str = choice("arrival", "source", default="arrival")
    status_file: str = text(default="/run/flightsw-ground/relay.json")
    record: str = text(default="")
    sign: bool = flag(default=True)
    natnet: NatNetSection = section(default=NatNetSection())
    motioncapture: MotionCaptureSection = section(default=MotionCaptureSection())
    spot: SpotSection = section(default=SpotSection())
    replay: ReplaySection = section(default=ReplaySection())
    transform: TransformSection = section(default=TransformSection())


@dataclass(frozen=True)
class GroundConfig:
    ground: GroundSection = section()
    platform: tuple[PlatformEntry, ...] = sections(default=())
    relay: RelaySection = section(default=RelaySection())

    def find(self, name: str) -> PlatformEntry:
        for p in self.platform:
            if p.name == name:
                return p
        raise ConfigError(f"platform: expected one of {', '.join(p.name for p in self.platform)}, "
                          f"got {name!r}")


def _take_free_form(data: dict, source: str) -> tuple[dict, list[str]]:
    """Take relay.motioncapture.options and relay.transform.matrix out of ``data`` (the
    schema has no free-form table and no matrix), checked: their values and the
    messages of what is wrong in them."""
    out: dict = {}
    errors: list[str] = []
    relay = data.get("relay")
    if not isinstance(relay, dict):
        return out, errors
    mc = relay.get("motioncapture")
    if isinstance(mc, dict) and "options" in mc:
        opts = mc.pop("options")
        if not isinstance(opts, dict) or not all(
                isinstance(v, (str, int, float, bool)) for v in opts.values()):
            errors.append(f"{source}: relay.motioncapture.options: expected a table of "
                          f"strings, numbers or booleans, got {opts!r}")
        else:
            out["options"] = tuple((str(k), str(v).lower() if isinstance(v, bool) else str(v))
                                   for k, v in opts.items())
    tr = relay.get("transform")
    if isinstance(tr, dict) and "matrix" in tr:
        m = tr.pop("matrix")
        rows_ok = (isinstance(m, list) and (len(m) == 0 or (
            len(m) == 3 and all(isinstance(r, list) and len(r) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in r) for r in m))))
        if not rows_ok:
            errors.append(f"{source}: relay.transform.matrix: expected [] or 3 rows of 3 "
                          f"numbers, got {m!r}")
        elif m:
            rows = tuple(tuple(float(v) for v in r) for r in m)
            # A rotation: orthonormal rows (R @ R.T = I) and det +1 (no mirror).
            worst = max(abs(sum(a * b for a, b in zip(rows[i], rows[j])) - (i == j))
                        for i in range(3) for j in range(3))
            (a, b, c), (d, e, f), (g, h, k) = rows
            det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
            if worst > 1e-6 or det <= 0:
                errors.append(f"{source}: relay.transform.matrix: expected a rotation "
                              f"(orthonormal rows within 1e-6, determinant +1), got {m!r}")
            else:
                out["matrix"] = rows
        else:
            out["matrix"] = ()
    return out, errors


def load_ground_config(path: str | Path) -> GroundConfig:
    path = Path(path)
    data = read_toml(path)
    free, free_errors = _take_free_form(data, path.name)
    try:
        cfg = build(GroundConfig, data, source=path.name)
    except ConfigError as e:
        raise ConfigError(*free_errors, *e.errors) from None
    if free_errors:
        raise ConfigError(*free_errors)
    if "options" in free:
        cfg = replace(cfg, relay=replace(cfg.relay, motioncapture=replace(
            cfg.relay.motioncapture, options=free["options"])))
    if "matrix" in free:
        cfg = replace(cfg, relay=replace(cfg.relay, transform=replace(
            cfg.relay.transform, matrix=free["matrix"])))
    if len(cfg.ground.socket.encode()) > 107:          # sun_path holds 108 bytes with its NUL
        raise ConfigError(f"{path.name}: ground.socket: expected a path of at most 107 bytes, "
                          f"got {len(cfg.ground.socket.encode())}")
    names = [p.name for p in cfg.platform]
    for i, p in enumerate(cfg.platform):
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}", p.name):
            raise ConfigError(f"{path.name}: platform[{i}].name: expected letters, digits, "
                              f"'_' and '-' (up to 32), got {p.name!r}")
        if names.index(p.name) != i:
            raise ConfigError(f"{path.name}: platform[{i}].name: expected a name not used by "
                              f"another platform, got {p.name!r}")
    bodies = [p.relay_body for p in cfg.platform]
    for i, p in enumerate(cfg.platform):
        if bodies.index(p.relay_body) != i:     # one rigid body cannot steer two platforms
            raise ConfigError(f"{path.name}: platform[{i}].rigid_body: expected a rigid body "
                              f"no other platform uses, got {p.relay_body!r}")
    return cfg
