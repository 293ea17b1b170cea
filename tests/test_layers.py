"""The layers are contracts a machine checks (import-linter, configured in
pyproject.toml under ``[tool.importlinter]``): this test runs it on the checkout, and
runs it again on a copy with one forbidden import added, which it must refuse."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def lint(root: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([str(LINT), "--no-cache", "--config", str(root / "pyproject.toml")],
                          cwd=root, env=env, capture_output=True, text=True, timeout=300)


def copy_of_checkout(dst: Path) -> Path:
    for name in ("flightsw", "hil", "ground"):
        shutil.copytree(REPO / name, dst / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy(REPO / "pyproject.toml", dst / "pyproject.toml")
    return dst


@pytest.fixture(scope="module", autouse=True)
def _have_lint():
    if not LINT.exists():
        pytest.fail(f"{LINT} missing: install the test extras (pip install -e '.[test]')")


def test_the_checkout_keeps_every_contract():
    r = lint(REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout
    # every contract of pyproject.toml was checked, none skipped
    assert r.stdout.count(" KEPT") == 8, r.stdout


@pytest.mark.parametrize("module, line, contracts", [
    # the tick reaching for a socket: impure, and a layer upside down
    ("flightsw/tick/guidance.py", "import flightsw.io.posein",
     {"the tick is pure (no io, host, service)",
      "flightsw layers: cli > service > host > io > tick"}),
    # the flight package (what the Pi installs) reaching for the simulator
    ("flightsw/host/flight.py", "import hil.model.plant", {"flightsw alone (no hil, no ground)"}),
    # the ground station using a module behind flightsw's face
    ("ground/report.py", "import flightsw.tick.safety", {"flightsw used through its faces"}),
    # I/O reaching up into the host
    ("flightsw/io/clock.py", "import flightsw.host.scheduler",
     {"flightsw layers: cli > service > host > io > tick"}),
    # the simulator's model reaching up into its lockstep runner
    ("hil/model/plant.py", "import hil.lockstep.runner",
     {"hil layers: cli > bench > study | wire > lockstep > model"}),
    # a run's record reaching up into the collector that fills it
    ("ground/runs.py", "import ground.collector",
     {"ground: cli > daemon > collector > link | runs > config"}),
])
def test_a_forbidden_import_is_refused(tmp_path, module, line, contracts):
    root = copy_of_checkout(tmp_path)
    path = root / module
    path.write_text(path.read_text() + f"\n{line}  # a layer broken on purpose\n")
    r = lint(root)
    assert r.returncode != 0, r.stdout
    broken = {ln[:-len(" BROKEN")] for ln in r.stdout.splitlines() if ln.endswith(" BROKEN")}
    assert broken == contracts, r.stdout


# What import-linter cannot see: an import by name at run time, and the standard
# library (it checks only imports between the project's own packages).

# The one import by name the project makes: the selftest imports every module of the
# release it checks.
DYNAMIC_ALLOWED = {("flightsw/service/selftest.py", "importlib.import_module")}
# What the tick may take from the standard library: computation only (no sockets,
# files, clocks, threads, processes or signals).
TICK_STDLIB = {"__future__", "array", "dataclasses", "enum", "itertools", "math", "typing"}


def _imports(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module


def test_no_import_by_name_outside_the_selftest():
    found = set()
    for pkg in ("flightsw", "hil", "ground"):
        for path in sorted((REPO / pkg).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            rel = str(path.relative_to(REPO))
            for node in ast.walk(tree):
                if isinstance(node, ast.Call):
                    f = node.func
                    name = (f.id if isinstance(f, ast.Name) else
                            f"{getattr(f.value, 'id', '?')}.{f.attr}"
                            if isinstance(f, ast.Attribute) else "")
                    if name in ("__import__", "importlib.import_module",
                                "importlib.__import__", "import_module"):
                        found.add((rel, name))
                if isinstance(node, ast.Name) and node.id == "TYPE_CHECKING":
                    found.add((rel, "TYPE_CHECKING"))   # (would hide an import)
    assert found == DYNAMIC_ALLOWED


def test_the_tick_uses_no_io_from_the_standard_library():
    bad = []
    for path in sorted((REPO / "flightsw" / "tick").rglob("*.py")):
        for line, mod in _imports(path):
            top = mod.split(".")[0]
            if top in ("flightsw", "numpy"):
                continue
            if top not in TICK_STDLIB:
                bad.append(f"{path.relative_to(REPO)}:{line} imports {mod}")
    assert not bad, "; ".join(bad)
