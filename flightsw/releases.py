"""Releases on the platform: builds installed side by side, one of them ``current``.

Layout under the daemon's root::

    releases/<id>/site/       the wheel's packages (a pure-Python wheel, unpacked)
    releases/<id>/release.json  {id, version, wheel, sha256, installed_utc, selftest}
    current -> releases/<id>  a symbolic link, switched atomically (rename)

A release runs on the daemon's interpreter, whose site-packages hold the
dependencies (numpy, pyserial, msgpack, rpi-lgpio): ``PYTHONPATH=current/site``. A
release id is ``<version>-<first 12 hex digits of its sha256>``.

Deploying: the wheel's bytes are checked against the sha256 the ground sent, unpacked
into a new directory, and ``python -m flightsw selftest`` runs from there. Only if it
passes does ``current`` move to it; otherwise it stays where it was, and the new
release is kept, marked failed, for the record.

Requirements (tests/test_releases.py): REL-1 a failed selftest never moves
``current``; REL-2 a wrong sha256, a platform wheel or a member escaping the release
installs nothing; REL-3 the same build deployed again replaces itself whole, and
leaves ``current`` if it now fails; REL-4 rollback goes to the previous release that
passed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

__all__ = ["Releases", "ReleaseError"]

_WHEEL = re.compile(r"^(?P<name>[A-Za-z0-9_.]+)-(?P<version>[A-Za-z0-9_.+!]+)-[^-]+-[^-]+-[^-]+\.whl$")


class ReleaseError(Exception):
    pass


class Releases:
    def __init__(self, root: Path, python: str | None = None):
        self.root = Path(root)
        self.dir = self.root / "releases"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.current_link = self.root / "current"
        self.python = python or sys.executable

    def current(self) -> str | None:
        try:
            return Path(os.readlink(self.current_link)).name
        except OSError:
            return None

    def site(self, release: str | None = None) -> Path | None:
        rel = release or self.current()
        return self.dir / rel / "site" if rel else None

    def env(self, release: str | None = None) -> dict:
        """The environment a process of ``release`` (default: current) runs in."""
        env = dict(os.environ)
        site = self.site(release)
        if site is not None:
            env["PYTHONPATH"] = str(site) + (os.pathsep + env["PYTHONPATH"]
                                             if env.get("PYTHONPATH") else "")
        return env

    def list(self) -> list[dict]:
        out = []
        cur = self.current()
        for d in sorted(self.dir.iterdir()):
            if d.name.startswith("."):                # staging, or being replaced
                continue
            meta = d / "release.json"
            if meta.is_file():
                info = json.loads(meta.read_text())
                info["current"] = d.name == cur
                out.append(info)
        out.sort(key=lambda r: r.get("installed_utc", ""))
        return out

    def install(self, wheel: Path, name: str, sha256: str) -> dict:
        """Check, unpack and selftest ``wheel``; switch ``current`` to it if it passes.
        Returns the release's record (``selftest.ok`` says which way it went).

        It is unpacked and selftested in a staging folder and only then renamed into
        place, so that ``current`` never points at a half-written release, even when
        the same build is deployed again over itself."""
        import time

        t0 = time.perf_counter()
        m = _WHEEL.match(name)
        if not m:
            raise ReleaseError(f"{name!r} is not a wheel file name")
        digest = hashlib.sha256(wheel.read_bytes()).hexdigest()
        if digest != sha256:
            raise ReleaseError(f"sha256 {digest[:16]}... does not match {sha256[:16]}...")
        rid = f"{m['version']}-{digest[:12]}"
        staging = self.dir / f".staging-{rid}-{os.getpid()}"
        if staging.exists():
            shutil.rmtree(staging)
        site = staging / "site"
        site.mkdir(parents=True)
        try:
            with zipfile.ZipFile(wheel) as z:
                meta = [n for n in z.namelist() if n.endswith(".dist-info/WHEEL")]
                if not meta or b"Root-Is-Purelib: true" not in z.read(meta[0]):
                    raise ReleaseError("not a pure-Python wheel")
                for info in z.infolist():
                    dest = (site / info.filename).resolve()
                    if not str(dest).startswith(str(site.resolve()) + os.sep):
                        raise ReleaseError(f"wheel member {info.filename!r} escapes the release")
                z.extractall(site)
            shutil.copyfile(wheel, staging / name)
            t1 = time.perf_counter()
            test = self.selftest(staging)
            t2 = time.perf_counter()
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        test["seconds"] = round(t2 - t1, 3)
        record = {"id": rid, "version": m["version"], "wheel": name, "sha256": digest,
                  "installed_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(),
                  "selftest": test, "previous": self.current(),
                  "unpack_seconds": round(t1 - t0, 3)}
        (staging / "release.json").write_text(json.dumps(record, indent=2))
        target = self.dir / rid
        if target.exists():                   # the same build again: replace it whole
            old = self.dir / f".old-{rid}-{os.getpid()}"
            os.rename(target, old)
            os.rename(staging, target)
            shutil.rmtree(old)
        else:
            os.rename(staging, target)
        if test["ok"]:
            self.switch(rid)
        elif self.current() == rid:
            # the same build, failing now where it passed before: off it
            good = [r["id"] for r in self.list() if r["selftest"]["ok"] and r["id"] != rid]
            if good:
                self.switch(good[-1])
            else:
                self.current_link.unlink()
        return record

    def selftest(self, release: str | Path, timeout: float = 300.0) -> dict:
        """``python -m flightsw selftest`` of a release (an id, or a folder)."""
        folder = release if isinstance(release, Path) else self.dir / release
        env = dict(os.environ)
        env["PYTHONPATH"] = str(folder / "site") + (os.pathsep + env["PYTHONPATH"]
                                                    if env.get("PYTHONPATH") else "")
        try:
            p = subprocess.run([self.python, "-m", "flightsw", "selftest"],
                               env=env, capture_output=True, text=True,
                               timeout=timeout, cwd=folder)
        except subprocess.TimeoutExpired:
            return {"ok": False, "exit": None, "detail": f"no answer in {timeout:g} s"}
        detail = (p.stdout.strip() or p.stderr.strip())[-2000:]
        return {"ok": p.returncode == 0, "exit": p.returncode, "detail": detail}

    def switch(self, release: str) -> None:
        """Point ``current`` at ``release``, atomically."""
        if not (self.dir / release / "release.json").is_file() and \
                not (self.dir / release / "site").is_dir():
            raise ReleaseError(f"no release {release!r}")
        tmp = self.root / ".current.tmp"
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(Path("releases") / release, tmp)
        os.replace(tmp, self.current_link)

    def rollback(self) -> str:
        """Back to the release installed before current that passed its selftest."""
        cur = self.current()
        good = [r for r in self.list() if r["selftest"]["ok"]]
        ids = [r["id"] for r in good]
        if cur not in ids or ids.index(cur) == 0:
            older = [r for r in good if r["id"] != cur]
            if not older:
                raise ReleaseError("no earlier release that passed its selftest")
            target = older[-1]["id"]
        else:
            target = ids[ids.index(cur) - 1]
        self.switch(target)
        return target
