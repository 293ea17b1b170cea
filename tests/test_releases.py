"""Releases on the platform (flightsw.releases), with small hand-made wheels whose
``python -m flightsw selftest`` passes or fails as the test says."""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile

import pytest

from flightsw.releases import ReleaseError, Releases


def wheel(tmp_path, version="1.0", selftest_exit=0, purelib=True, extra=None,
          marker="") -> tuple:
    """A wheel of a stand-in ``flightsw`` package; (path, name, sha256)."""
    name = f"flightsw-{version}-py3-none-any.whl"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("flightsw/__init__.py", f"__version__ = {version!r}\nMARK = {marker!r}\n")
        z.writestr("flightsw/__main__.py",
                   f"import os, sys\nprint('selftest of {version}')\n"
                   f"sys.exit(int(os.environ.get('FAKE_SELFTEST_EXIT', {selftest_exit})))\n")
        z.writestr(f"flightsw-{version}.dist-info/WHEEL",
                   f"Wheel-Version: 1.0\nRoot-Is-Purelib: {'true' if purelib else 'false'}\n")
        for member, data in (extra or {}).items():
            z.writestr(member, data)
    data = buf.getvalue()
    path = tmp_path / f"upload-{version}-{selftest_exit}-{len(data)}.whl"
    path.write_bytes(data)
    return path, name, hashlib.sha256(data).hexdigest()


@pytest.fixture
def rel(tmp_path):
    return Releases(tmp_path / "root")


def test_install_selftests_and_switches(rel, tmp_path):
    w, name, sha = wheel(tmp_path, "1.0")
    r = rel.install(w, name, sha)
    assert r["id"] == f"1.0-{sha[:12]}" and r["selftest"]["ok"] is True
    assert r["selftest"]["detail"] == "selftest of 1.0" and r["previous"] is None
    assert rel.current() == r["id"]
    site = rel.site()
    assert (site / "flightsw" / "__init__.py").is_file()
    assert rel.env()["PYTHONPATH"].split(os.pathsep)[0] == str(site)
    assert json.loads((rel.dir / r["id"] / "release.json").read_text())["sha256"] == sha


def test_a_failed_selftest_leaves_current_where_it_was(rel, tmp_path):
    good = rel.install(*wheel(tmp_path, "1.0"))
    bad = rel.install(*wheel(tmp_path, "2.0", selftest_exit=1))
    assert bad["selftest"]["ok"] is False and bad["selftest"]["exit"] == 1
    assert rel.current() == good["id"]
    assert [(r["id"], r["current"]) for r in rel.list()] == [(good["id"], True),
                                                             (bad["id"], False)]


def test_rollback_goes_to_the_previous_good_release(rel, tmp_path):
    with pytest.raises(ReleaseError, match="no earlier release"):
        rel.rollback()
    a = rel.install(*wheel(tmp_path, "1.0"))
    with pytest.raises(ReleaseError, match="no earlier release"):
        rel.rollback()
    rel.install(*wheel(tmp_path, "1.5", selftest_exit=3))        # never a target
    b = rel.install(*wheel(tmp_path, "2.0"))
    assert rel.current() == b["id"]
    assert rel.rollback() == a["id"] and rel.current() == a["id"]


def test_the_same_build_again_replaces_it_whole(rel, tmp_path):
    w, name, sha = wheel(tmp_path, "1.0")
    first = rel.install(w, name, sha)
    (rel.site() / "stale.py").write_text("left over")
    again = rel.install(w, name, sha)
    assert again["id"] == first["id"] and rel.current() == first["id"]
    assert not (rel.site() / "stale.py").exists()
    assert [p.name for p in rel.dir.iterdir()] == [first["id"]]   # no staging left


def test_a_wrong_sha256_installs_nothing(rel, tmp_path):
    w, name, sha = wheel(tmp_path, "1.0")
    with pytest.raises(ReleaseError, match="does not match"):
        rel.install(w, name, "0" * 64)
    assert list(rel.dir.iterdir()) == [] and rel.current() is None


@pytest.mark.parametrize("kind,why", [
    ("platlib", "not a pure-Python wheel"),
    ("escape", "escapes the release"),
    ("absolute", "escapes the release"),
    ("name", "not a wheel file name")])
def test_bad_wheels_are_refused_and_leave_nothing(rel, tmp_path, kind, why):
    rel.install(*wheel(tmp_path, "1.0"))
    before = sorted(p.name for p in rel.dir.iterdir())
    extra = {"escape": {"../../evil.py": "x"}, "absolute": {"/tmp/evil.py": "x"}}.get(kind)
    w, name, sha = wheel(tmp_path, "2.0", purelib=kind != "platlib", extra=extra)
    if kind == "name":
        name = "evil.zip"
    with pytest.raises(ReleaseError, match=why):
        rel.install(w, name, sha)
    assert sorted(p.name for p in rel.dir.iterdir()) == before
    assert not (tmp_path / "evil.py").exists()
    assert rel.current() == before[0]


def test_a_build_that_stops_passing_is_left(rel, tmp_path, monkeypatch):
    """Deployed again, the same build now fails its selftest (something changed under
    it, a dependency say): current moves off it, to the previous good release."""
    a = rel.install(*wheel(tmp_path, "1.0"))
    w, name, sha = wheel(tmp_path, "2.0")
    b = rel.install(w, name, sha)
    assert rel.current() == b["id"]
    monkeypatch.setenv("FAKE_SELFTEST_EXIT", "4")
    again = rel.install(w, name, sha)
    assert again["id"] == b["id"] and again["selftest"]["exit"] == 4
    assert rel.current() == a["id"]
    assert [r["selftest"]["ok"] for r in rel.list()] == [True, False]
