"""What the unit files must say (the issue's list), read as systemd reads them: a
key may repeat, the last empty assignment resets. `systemd-analyze verify` runs in
tests/e2e/test_ground.py and tests/flightsw/service/test_install_service.py, which
also checks that these files are the package's templates
(flightsw/data/systemd/) rendered by `install-service` for /opt/flightsw/venv."""

from __future__ import annotations

from pathlib import Path

import pytest

from flightsw.service.install import unit_settings

UNITS = Path(__file__).resolve().parents[1] / "systemd"


def directives(name: str) -> dict[str, list[str]]:
    """``{"Section.Key": [values]}`` of a checked-in unit (install-service's own reader)."""
    return unit_settings((UNITS / name).read_text())


def one(d, key):
    assert key in d, f"{key} missing"
    return d[key][-1]


def test_the_platform_unit():
    d = directives("flightsw.service")
    assert one(d, "Service.Type") == "notify"
    assert int(one(d, "Service.WatchdogSec")) > 0
    assert one(d, "Service.Restart") == "on-failure"
    assert one(d, "Service.LimitMEMLOCK") == "infinity"
    # room for every connection the daemon admits, its reserve and a run, many times over
    import dataclasses

    from flightsw.service.daemon import DaemonSection, _RESERVE_FDS

    caps = {f.name: f.default for f in dataclasses.fields(DaemonSection)}
    admitted = caps["max_pending_connections"] + caps["max_connections"] + _RESERVE_FDS
    assert int(one(d, "Service.LimitNOFILE")) >= 64 * admitted
    from flightsw.config import default_config

    assert int(one(d, "Service.LimitRTPRIO")) >= default_config().loop.priority
    exec_start = one(d, "Service.ExecStart").split()
    assert exec_start[1:3] == ["daemon", "--config"]
    post = one(d, "Service.ExecStopPost").split()
    assert post[0].endswith("/flightsw") and post[1] == "valves-off"
    assert one(d, "Service.User") == "flightsw"
    assert "gpio" in one(d, "Service.SupplementaryGroups").split()
    assert "dialout" in one(d, "Service.SupplementaryGroups").split()
    # hardened, yet the GPIO character devices and the serial ports stay reachable
    assert one(d, "Service.NoNewPrivileges") == "yes"
    assert one(d, "Service.ProtectSystem") == "strict"
    assert one(d, "Service.DevicePolicy") == "closed"
    allowed = {v.split()[0] for v in d["Service.DeviceAllow"]}
    assert {"char-gpiochip", "char-ttyUSB", "char-ttyACM", "char-ttyAMA"} <= allowed
    assert "Service.PrivateDevices" not in d                    # it would hide /dev/gpiochip*
    assert "Service.RestrictRealtime" not in d                  # it would forbid SCHED_FIFO
    assert one(d, "Service.CapabilityBoundingSet") == ""
    assert one(d, "Service.Environment").startswith("LG_WD=/run/flightsw")
    assert one(d, "Service.RuntimeDirectory") == "flightsw"


@pytest.mark.parametrize("unit", ["flightsw.service", "ground.service"])
def test_both_units_install_and_restart(unit):
    d = directives(unit)
    assert one(d, "Install.WantedBy") == "multi-user.target"
    assert one(d, "Service.Type") == "notify" and one(d, "Service.NotifyAccess") == "main"
    assert one(d, "Service.Restart") == "on-failure"
    assert one(d, "Service.SystemCallFilter") == "@system-service"
    # no Documentation= pointing at a README no install puts there (the wheel has none:
    # the unit's opening comment says where the manual is)
    assert "Unit.Documentation" not in d
    assert "Installing the services" in (UNITS / unit).read_text().split("[Unit]")[0]


def test_the_ground_unit():
    d = directives("ground.service")
    assert one(d, "Service.ExecStart").split()[1:] == ["--config", "/etc/flightsw/ground.toml",
                                                      "daemon"]
    assert one(d, "Service.User") == "flightsw-ground"
    # the CLI's socket: /run/flightsw-ground/ground.sock, the config's default
    from ground.config import GroundSection
    import dataclasses

    sock = {f.name: f.default for f in dataclasses.fields(GroundSection)}["socket"]
    assert sock == f"/run/{one(d, 'Service.RuntimeDirectory')}/ground.sock"
    runs = {f.name: f.default for f in dataclasses.fields(GroundSection)}["runs_dir"]
    assert runs.startswith(f"/var/lib/{one(d, 'Service.StateDirectory')}/")
    assert one(d, "Service.PrivateDevices") == "yes"
