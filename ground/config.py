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
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from flightsw.schema import ConfigError, build, integer, read_toml, section, sections, text

__all__ = ["GroundConfig", "PlatformEntry", "load_ground_config"]


@dataclass(frozen=True, kw_only=True)
class GroundSection:
    socket: str = text(default="/run/flightsw-ground/ground.sock")
    runs_dir: str = text(default="/var/lib/flightsw-ground/runs")
    telemetry_bind: str = text(default="0.0.0.0")
    telemetry_port: int = integer(ge=1, le=65535, default=25002)
    telemetry_host: str = text(default="")


@dataclass(frozen=True)
class PlatformEntry:
    name: str = text()
    address: str = text()
    port: int = integer(ge=1, le=65535)
    key_file: str = text()
    config: str = text()


@dataclass(frozen=True)
class GroundConfig:
    ground: GroundSection = section()
    platform: tuple[PlatformEntry, ...] = sections(default=())

    def find(self, name: str) -> PlatformEntry:
        for p in self.platform:
            if p.name == name:
                return p
        raise ConfigError(f"platform: expected one of {', '.join(p.name for p in self.platform)}, "
                          f"got {name!r}")


def load_ground_config(path: str | Path) -> GroundConfig:
    path = Path(path)
    cfg = build(GroundConfig, read_toml(path), source=path.name)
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
    return cfg
