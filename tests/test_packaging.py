"""What the wheel requires where: rpi-lgpio (and with it the lgpio C library) only on
the Pi's architectures, so that flightsw installs on any machine and Python the ground
station or a laptop has (lgpio has no wheel for Python 3.13 on aarch64, none at all
for many x86 Pythons); and a GPIO actuator without it is one line, not a traceback.
The requirements are read from the built wheel's METADATA (Requires-Dist, what pip
acts on), not from pyproject.toml; its licence, version and units too."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]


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


# -- the built wheel: licence (PEP 639), version (git), the systemd units -------------

def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True,
                          check=True, timeout=60).stdout.strip()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One wheel of the checkout, built as ``ground deploy`` builds it (a copy of the
    files git knows, given the checkout's history: ground.cli), with the build's
    output kept; and the commits HEAD was at around it (other work may commit)."""
    from ground.cli import copy_source, give_history

    tmp = tmp_path_factory.mktemp("wheel")
    heads = {_git("rev-parse", "HEAD")}
    src = tmp / "src"
    assert copy_source(REPO, src) and give_history(REPO, src)
    heads.add(_git("rev-parse", "HEAD"))
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-v", "-w",
                        str(tmp / "out"), str(src)], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    (wheel,) = (tmp / "out").glob("flightsw-*.whl")
    return wheel, p.stdout + p.stderr, heads


def _metadata(wheel: Path) -> tuple[list[str], dict[str, bytes]]:
    import zipfile

    with zipfile.ZipFile(wheel) as z:
        files = {n: z.read(n) for n in z.namelist()}
    (meta,) = [n for n in files if n.endswith(".dist-info/METADATA")]
    head = files[meta].decode().split("\n\n", 1)[0].splitlines()
    return head, files


def test_the_wheel_says_its_licence_the_pep_639_way(built):
    wheel, log, _ = built
    head, files = _metadata(wheel)
    assert "License-Expression: MIT" in head and "License-File: LICENSE" in head
    assert not [h for h in head if h.startswith("License:")]        # the old free text
    licence = [n for n in files if n.endswith(".dist-info/licenses/LICENSE")]
    assert len(licence) == 1 and files[licence[0]] == (REPO / "LICENSE").read_bytes()
    assert files[licence[0]].startswith(b"MIT License\n\nCopyright (c) 2026 the flightsw authors")
    # setuptools said nothing against the project's metadata
    assert "project.license" not in log and "License classifiers" not in log, log
    assert "SetuptoolsDeprecationWarning" not in log, log


def test_the_wheels_version_is_the_checkouts_commit(built):
    wheel, _, heads = built
    head, files = _metadata(wheel)
    (line,) = [h for h in head if h.startswith("Version: ")]
    version = line.split(": ", 1)[1]
    assert wheel.name.startswith(f"flightsw-{version}-")
    # past a tag or not, a build of a commit names it (0.1.devN+gHASH[.dDATE]); only a
    # clean tree exactly at a tag would not, and that is not the tree under test
    assert "+" in version, version
    local = version.split("+", 1)[1]
    assert any(local.startswith(f"g{h[:7]}") for h in heads), (version, heads)
    assert f"__version__ = version = {version!r}" in files["flightsw/_version.py"].decode()


def test_the_wheel_carries_the_systemd_units(built):
    """The templates flightsw install-service renders, in the wheel as in the source."""
    _, files = _metadata(built[0])
    for unit in ("flightsw.service", "ground.service"):
        name = f"flightsw/data/systemd/{unit}"
        assert files[name] == (REPO / name).read_bytes()
        assert b"ExecStart=@PREFIX@/bin/" in files[name]


# -- the built wheel's requirements, per platform (Requires-Dist: what pip acts on) ---

PLATFORMS = {"x86_64 linux": ("x86_64", "linux"), "aarch64 linux": ("aarch64", "linux"),
             "armv7l linux": ("armv7l", "linux"), "armv6l linux": ("armv6l", "linux"),
             "arm64 darwin": ("arm64", "darwin")}
PI = {"aarch64 linux", "armv7l linux", "armv6l linux"}   # 64-bit, 32-bit Pi 2-5, Zero/1
BASE = {"numpy", "pyserial", "msgpack"}
OFF_THE_PI = {"matplotlib", "scipy", "pyarrow", "tqdm", "distributed", "numba"}  # extras only


def _environment(platform: str, python: str) -> dict[str, str]:
    """The marker environment of a CPython ``python`` on ``platform``."""
    machine, system = PLATFORMS[platform]
    env = dict(default_environment())
    env.update(sys_platform=system, platform_machine=machine, os_name="posix",
               platform_system={"linux": "Linux", "darwin": "Darwin"}[system],
               python_version=python, python_full_version=f"{python}.0",
               implementation_name="cpython", platform_python_implementation="CPython")
    return env


def _requires_dist(wheel: Path) -> list[Requirement]:
    head, _ = _metadata(wheel)
    return [Requirement(h.split(": ", 1)[1]) for h in head if h.startswith("Requires-Dist: ")]


def _required(reqs: list[Requirement], env: dict, extra: str = "") -> set[str]:
    """The distributions pip installs for flightsw (or flightsw[extra]) in ``env``;
    the station extra's flightsw[...] on itself left out."""
    return {canonicalize_name(r.name) for r in reqs
            if (r.marker is None or r.marker.evaluate({**env, "extra": extra}))
            and canonicalize_name(r.name) != "flightsw"}


@pytest.mark.parametrize("python", ["3.11", "3.12", "3.13"])
def test_the_wheel_requires_rpi_lgpio_exactly_on_the_pis_architectures(built, python):
    reqs = _requires_dist(built[0])
    assert reqs, "no Requires-Dist in the wheel's METADATA"
    got = {p: _required(reqs, _environment(p, python)) for p in PLATFORMS}
    want = {p: BASE | ({"rpi-lgpio"} if p in PI else set()) for p in PLATFORMS}
    assert got == want
    for p in PI:                        # nothing the Pi does not need, lgpio's C only there
        assert not got[p] & OFF_THE_PI, (p, got[p])
    assert [p for p in PLATFORMS if got[p] & {"lgpio", "rpi-lgpio"}] == sorted(
        PI, key=list(PLATFORMS).index)


def test_the_wheels_extras_bring_what_the_pi_goes_without(built):
    reqs = _requires_dist(built[0])
    pi, laptop = _environment("aarch64 linux", "3.11"), _environment("x86_64 linux", "3.13")
    for env in (pi, laptop):
        base = _required(reqs, env)
        assert _required(reqs, env, "figures") - base == {"matplotlib"}
        assert _required(reqs, env, "export") - base == {"scipy", "pyarrow"}
        assert _required(reqs, env, "progress") - base == {"tqdm"}
    # flightsw[pi]: rpi-lgpio on any machine asked for it (the extra, no marker)
    assert _required(reqs, laptop, "pi") - _required(reqs, laptop) == {"rpi-lgpio"}
    # flightsw[sweep]: Parquet and a Dask cluster's client and workers
    assert _required(reqs, laptop, "sweep") - _required(reqs, laptop) == {"pyarrow",
                                                                         "distributed"}
    # flightsw[sim]: numba, for the compiled in-process world (hil.model.compiled)
    assert _required(reqs, laptop, "sim") - _required(reqs, laptop) == {"numba"}
    # the station extra is the lot of them
    (station,) = [r for r in reqs if canonicalize_name(r.name) == "flightsw"]
    assert station.extras == {"figures", "export", "progress", "relay", "sweep", "sim"}
    assert station.marker.evaluate({**laptop, "extra": "station"})
    # flightsw[relay]: natnet anywhere, libmotioncapture only where it has wheels
    assert _required(reqs, laptop, "relay") - _required(reqs, laptop) == {"natnet", "motioncapture"}
    assert _required(reqs, pi, "relay") - _required(reqs, pi) == {"natnet"}
