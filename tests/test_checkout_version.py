"""flightsw.__version__ imported from a git checkout is the checkout's version now, not
the one its editable install wrote into flightsw/_version.py when pip ran (that file
goes stale with every commit, and the stale string went into every log header).

Real processes on a scratch clone of this checkout, with this working tree's flightsw
copied in and committed there: the version names the clone's HEAD, moves with the next
commit, says a dirty tree; without git (a copy of the package, as the Pi unpacks a
release) or without setuptools-scm it is _version.py's. And it costs nothing to a
command that never asks for it (setuptools-scm not even imported)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STALE = "0.0.1+stale"                  # what the clone's "installed" _version.py says

pytest.importorskip("setuptools_scm", reason="the test extra installs setuptools-scm")
pytestmark = pytest.mark.skipif(not (REPO / ".git").exists() or shutil.which("git") is None,
                                reason="needs this checkout's git history and git")


def _git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", "-c", "user.name=test", "-c", "user.email=test@invalid",
                           "-c", "commit.gpgsign=false", *args], cwd=cwd,
                          capture_output=True, text=True, check=True, timeout=120).stdout.strip()


def _python(code: str, path: Path, *extra_path: Path, cwd: Path) -> str:
    """``code`` run by a fresh interpreter with ``path`` first on sys.path; its stdout.
    It must say nothing on stderr."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SETUPTOOLS_SCM")}
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in (*extra_path, path))
    p = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    return p.stdout


VERSION = "import flightsw; print(flightsw.__file__); print(flightsw.__version__)"
CLI = "import sys; from flightsw.cli import main; sys.argv[0] = 'flightsw'; main(['--version'])"


def _version(path: Path, *extra: Path, cwd: Path) -> str:
    where, version = _python(VERSION, path, *extra, cwd=cwd).splitlines()
    assert Path(where).resolve() == (path / "flightsw" / "__init__.py").resolve()
    return version


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """A clone of this checkout, this working tree's flightsw/ and ground/ committed
    over it, and
    a stale flightsw/_version.py (git ignores it) as an editable install leaves."""
    tmp = tmp_path_factory.mktemp("checkout")
    clone = tmp / "x"
    subprocess.run(["git", "clone", "--quiet", str(REPO), str(clone)], check=True,
                   capture_output=True, timeout=300)
    for package in ("flightsw", "ground"):        # ground's CLI: asked for lazily too
        shutil.copytree(REPO / package, clone / package, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__", "_version.py"))
    (clone / "flightsw" / "_version.py").write_text(
        f"__version__ = version = {STALE!r}\n")
    _git(clone, "add", "flightsw", "ground")
    _git(clone, "commit", "--quiet", "--allow-empty", "-m", "the working tree's flightsw")
    assert _git(clone, "status", "--porcelain") == ""
    return clone


def _dev_and_hash(version: str) -> tuple[int, str]:
    m = re.fullmatch(r"\d+\.\d+(?:\.\d+)?\.dev(\d+)\+g([0-9a-f]{7,})", version)
    assert m, version
    return int(m.group(1)), m.group(2)


def test_a_checkout_says_its_head_and_the_next_commit(clone, tmp_path):
    head = _git(clone, "rev-parse", "HEAD")
    count = int(_git(clone, "rev-list", "--count", "HEAD"))
    v1 = _version(clone, cwd=tmp_path)
    dev, node = _dev_and_hash(v1)                  # clean tree: no .dDATE
    assert head.startswith(node) and dev == count, (v1, head, count)
    # the command says the same
    out = _python(CLI, clone, cwd=tmp_path)
    assert out == f"flightsw {v1}\n"

    (clone / "NEXT").write_text("one more commit\n")
    _git(clone, "add", "NEXT")
    _git(clone, "commit", "--quiet", "-m", "next")
    head2 = _git(clone, "rev-parse", "HEAD")
    v2 = _version(clone, cwd=tmp_path)
    dev2, node2 = _dev_and_hash(v2)
    assert head2.startswith(node2) and dev2 == dev + 1 and node2 != node, (v2, head2)

    # uncommitted changes: the date suffix a build of it would carry
    (clone / "NEXT").write_text("changed, not committed\n")
    try:
        dirty = _version(clone, cwd=tmp_path)
        assert re.fullmatch(re.escape(v2) + r"\.d\d{8}", dirty), dirty
    finally:
        _git(clone, "checkout", "--quiet", "--", "NEXT")


def test_without_git_or_setuptools_scm_it_is_the_installed_version(clone, tmp_path):
    # the package copied without .git beside it: as the Pi unpacks a release
    bare = tmp_path / "release"
    shutil.copytree(clone / "flightsw", bare / "flightsw")
    assert _version(bare, cwd=tmp_path) == STALE
    # a checkout, but setuptools-scm does not import (a venv without the test extra)
    block = tmp_path / "block"
    (block / "setuptools_scm").mkdir(parents=True)
    (block / "setuptools_scm" / "__init__.py").write_text("raise ImportError('absent')\n")
    assert _version(clone, block, cwd=tmp_path) == STALE
    # git absent (nothing on PATH but the interpreter): the same, and nothing said
    env_code = ("import os; os.environ['PATH'] = '/nonexistent'; " + VERSION)
    assert _python(env_code, clone, cwd=tmp_path).splitlines()[1] == STALE


def test_the_version_is_asked_for_only_when_used(clone, tmp_path):
    """Importing flightsw, its CLI, io, ground's and hil's CLIs ask nothing of git; the first
    use of __version__ does, once."""
    code = ("import sys, flightsw, flightsw.cli, flightsw.io, ground.cli, hil.cli\n"
            "print('setuptools_scm' in sys.modules, '__version__' in vars(flightsw))\n"
            "v = flightsw.__version__\n"
            "print('setuptools_scm' in sys.modules, vars(flightsw)['__version__'] == v)\n")
    assert _python(code, clone, cwd=tmp_path) == "False False\nTrue True\n"


def test_version_after_the_version_module_was_imported(tmp_path):
    """Something that imports flightsw._version first (a tool listing every module)
    binds that name in flightsw: __version__ must still be computed (a function of
    that name was shadowed: TypeError 'module' object is not callable)."""
    r = subprocess.run([sys.executable, "-c",
                        "import flightsw._version, flightsw; print(flightsw.__version__)"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert r.returncode == 0 and r.stdout.strip().startswith("0."), r.stderr
