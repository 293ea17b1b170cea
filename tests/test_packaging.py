"""What the wheel requires where: rpi-lgpio (and with it the lgpio C library) only on
the Pi's architectures, so that flightsw installs on any machine and Python the ground
station or a laptop has (lgpio has no wheel for Python 3.13 on aarch64, none at all
for many x86 Pythons); and a GPIO actuator without it is one line, not a traceback."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]


def _requires(machine: str, system: str = "linux", python: str = "3.13") -> set[str]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    env = {"sys_platform": system, "platform_machine": machine, "python_version": python,
           "platform_system": {"linux": "Linux", "darwin": "Darwin"}[system],
           "extra": ""}
    out = set()
    for line in project["dependencies"]:
        r = Requirement(line)
        if r.marker is None or r.marker.evaluate(env):
            out.add(r.name)
    return out


@pytest.mark.parametrize("machine, system", [("x86_64", "linux"), ("x86_64", "darwin"),
                                             ("arm64", "darwin"), ("riscv64", "linux")])
def test_off_the_pi_nothing_asks_for_lgpio(machine, system):
    assert "rpi-lgpio" not in _requires(machine, system)
    assert {"numpy", "pyserial", "msgpack"} <= _requires(machine, system)


@pytest.mark.parametrize("machine", ["aarch64", "armv7l", "armv6l"])
def test_on_the_pi_rpi_lgpio_is_required(machine):
    assert "rpi-lgpio" in _requires(machine)


def test_the_pi_extra_asks_for_it_anywhere():
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert [Requirement(r).name for r in extras["pi"]] == ["rpi-lgpio"]


def test_a_gpio_actuator_without_rpi_lgpio_is_one_line(monkeypatch):
    from flightsw.config import ConfigError, default_config
    from flightsw.io.actuators.gpio import GpioValves

    # RPi.GPIO cannot be imported (as on a machine without rpi-lgpio)
    monkeypatch.setitem(sys.modules, "RPi", None)
    monkeypatch.setitem(sys.modules, "RPi.GPIO", None)
    cfg = default_config()
    with pytest.raises(ConfigError) as e:
        GpioValves(cfg.actuator, len(cfg.thrusters.nozzle))
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("actuator.kind: 'gpio' needs rpi-lgpio, which does not import "
                          "here (")
    assert "pip install 'flightsw[pi]'" in msg


def test_valves_off_without_rpi_lgpio_exits_2_with_one_line(tmp_path):
    """The CLI: no traceback, exit status 2, the reason in one line."""
    import subprocess

    site = tmp_path / "site" / "RPi"
    site.mkdir(parents=True)
    # a package RPi whose GPIO fails to import, first on the path: rpi-lgpio absent
    (site / "__init__.py").write_text("")
    (site / "GPIO.py").write_text("raise ImportError('No module named lgpio')\n")
    env = {"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"}
    p = subprocess.run([sys.executable, "-m", "flightsw", "valves-off"], env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.startswith("flightsw: actuator.kind: 'gpio' needs rpi-lgpio"), p.stderr
