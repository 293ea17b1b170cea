"""Releases on the platform (flightsw.service.releases), with small hand-made wheels whose
``python -m flightsw selftest`` passes or fails as the test says."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import stat
import struct
import warnings
import zipfile
import zlib

import pytest

from flightsw.service.releases import ReleaseError, Releases, _bad_name


def wheel(tmp_path, version="1.0", selftest_exit=0, purelib=True, extra=None,
          marker="", compression=zipfile.ZIP_DEFLATED, edit=None) -> tuple:
    """A wheel of a stand-in ``flightsw`` package; (path, name, sha256). ``extra``:
    more members, by name or ZipInfo; ``edit``: a function of the zip's bytes."""
    name = f"flightsw-{version}-py3-none-any.whl"
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", compression) as z:
        warnings.simplefilter("ignore")               # duplicate names, on purpose
        z.writestr("flightsw/__init__.py", f"__version__ = {version!r}\nMARK = {marker!r}\n")
        z.writestr("flightsw/__main__.py",
                   f"import os, sys\nprint('selftest of {version}')\n"
                   f"sys.exit(int(os.environ.get('FAKE_SELFTEST_EXIT', {selftest_exit})))\n")
        z.writestr(f"flightsw-{version}.dist-info/WHEEL",
                   f"Wheel-Version: 1.0\nRoot-Is-Purelib: {'true' if purelib else 'false'}\n")
        for member, data in (extra or {}).items():
            z.writestr(member, data)
    data = buf.getvalue()
    if edit is not None:
        data = edit(data)
    path = tmp_path / f"upload-{hashlib.sha256(data).hexdigest()[:16]}.whl"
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
    """REL-1."""
    good = rel.install(*wheel(tmp_path, "1.0"))
    bad = rel.install(*wheel(tmp_path, "2.0", selftest_exit=1))
    assert bad["selftest"]["ok"] is False and bad["selftest"]["exit"] == 1
    assert rel.current() == good["id"]
    assert [(r["id"], r["current"]) for r in rel.list()] == [(good["id"], True),
                                                             (bad["id"], False)]


def test_rollback_goes_to_the_previous_good_release(rel, tmp_path):
    """REL-4: past a release that failed its selftest, to the one before that passed."""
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
    """REL-3: a file added to the release since is gone, and no staging is left."""
    w, name, sha = wheel(tmp_path, "1.0")
    first = rel.install(w, name, sha)
    (rel.site() / "stale.py").write_text("left over")
    again = rel.install(w, name, sha)
    assert again["id"] == first["id"] and rel.current() == first["id"]
    assert not (rel.site() / "stale.py").exists()
    assert [p.name for p in rel.dir.iterdir()] == [first["id"]]   # no staging left


def test_a_wrong_sha256_installs_nothing(rel, tmp_path):
    """REL-2: a wrong sha256."""
    w, name, sha = wheel(tmp_path, "1.0")
    with pytest.raises(ReleaseError, match="does not match"):
        rel.install(w, name, "0" * 64)
    assert list(rel.dir.iterdir()) == [] and rel.current() is None


@pytest.mark.parametrize("kind,why", [
    ("platlib", r"^wheel: not a pure-Python wheel: expected 'Root-Is-Purelib: true' in "
                r"'flightsw-2.0.dist-info/WHEEL', got 'Root-Is-Purelib: false' "
                r"\(flightsw-2.0-py3-none-any.whl\)$"),
    ("escape", "escapes the release"),
    ("absolute", "escapes the release"),
    ("name", "not a wheel file name")])
def test_bad_wheels_are_refused_and_leave_nothing(rel, tmp_path, kind, why):
    """REL-2: a platform wheel, members escaping the release, a name that is not a
    wheel's."""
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
    """REL-3: deployed again, the same build now fails its selftest (something changed
    under it, a dependency say): current moves off it, to the previous good release."""
    a = rel.install(*wheel(tmp_path, "1.0"))
    w, name, sha = wheel(tmp_path, "2.0")
    b = rel.install(w, name, sha)
    assert rel.current() == b["id"]
    monkeypatch.setenv("FAKE_SELFTEST_EXIT", "4")
    again = rel.install(w, name, sha)
    assert again["id"] == b["id"] and again["selftest"]["exit"] == 4
    assert rel.current() == a["id"]
    assert [r["selftest"]["ok"] for r in rel.list()] == [True, False]


# -- a hostile wheel: limits and name rules, checked before anything is unpacked ------

W2 = "flightsw-2.0-py3-none-any.whl"
_LH = {"flags": (6, "<H"), "method": (8, "<H"), "crc": (14, "<L"),
       "compress_size": (18, "<L"), "file_size": (22, "<L")}
_CD = {"flags": (8, "<H"), "method": (10, "<H"), "crc": (16, "<L"),
       "compress_size": (20, "<L"), "file_size": (24, "<L"), "external_attr": (38, "<L")}


def patch(data: bytes, member: str, **fields) -> bytes:
    """The zip ``data`` with ``member``'s fields changed alike in its local header and
    its central directory entry (external_attr: the central directory only)."""
    buf = bytearray(data)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        local = z.getinfo(member).header_offset
    end = data.rindex(b"PK\x05\x06")
    count, _, pos = struct.unpack_from("<HLL", data, end + 10)
    for _ in range(count):
        n, e, c = struct.unpack_from("<3H", data, pos + 28)
        if data[pos + 46:pos + 46 + n] == member.encode():
            break
        pos += 46 + n + e + c
    else:
        raise AssertionError(f"no {member!r} in the central directory")
    for key, value in fields.items():
        if key in _LH:
            struct.pack_into(_LH[key][1], buf, local + _LH[key][0], value)
        struct.pack_into(_CD[key][1], buf, pos + _CD[key][0], value)
    return bytes(buf)


def zip64_end(data: bytes, count: int | None = None) -> bytes:
    """The zip ``data`` ended the zip64 way: a zip64 end record (saying ``count``
    members, default the true number) and its locator, then an end record deferring
    to them."""
    end = len(data) - 22
    _, _, _, _, n, size, offset, _ = struct.unpack("<4s4H2LH", data[end:])
    n = n if count is None else count
    return (data[:end]
            + struct.pack("<4sQ2H2L4Q", b"PK\x06\x06", 44, 45, 45, 0, 0, n, n, size, offset)
            + struct.pack("<4sLQL", b"PK\x06\x07", 0, end, 1)
            + struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 0xFFFF, 0xFFFF,
                          0xFFFFFFFF, 0xFFFFFFFF, 0))


def declared_total(path) -> int:
    with zipfile.ZipFile(path) as z:
        return sum(i.file_size for i in z.infolist())


def on_disk(rel) -> list[str]:
    return sorted(str(p.relative_to(rel.root)) for p in rel.root.rglob("*"))


def passing(rel, monkeypatch, outcomes=None):
    """``rel.selftest`` stubbed: it passes, or answers ``outcomes`` in turn; no
    subprocess."""
    answers = iter(outcomes) if outcomes is not None else None

    def selftest(folder, timeout=300.0):
        ok = True if answers is None else next(answers)
        return {"ok": ok, "exit": 0 if ok else 1, "detail": "stub"}
    monkeypatch.setattr(rel, "selftest", selftest)
    return rel


@pytest.fixture
def make(tmp_path, monkeypatch):
    """Releases with these limits, a stub selftest and one good release (1.0)."""
    def make(**limits):
        rel = passing(Releases(tmp_path / "root", **limits), monkeypatch)
        rel.install(*wheel(tmp_path, "1.0"))
        return rel
    return make


def refused(rel, w, message):
    """Installing ``w`` fails with exactly ``message``, changing nothing on disk."""
    before, cur = on_disk(rel), rel.current()
    with pytest.raises(ReleaseError) as e:
        rel.install(*w)
    assert str(e.value) == message
    assert on_disk(rel) == before and rel.current() == cur
    assert not (rel.root.parent / "evil.py").exists()


def _bomb_member() -> tuple[bytes, int]:
    """Raw deflate data of 16 MiB of zeros, made from one compressed MiB repeated
    (each ends in a full flush, so they chain), and its CRC-32: ~17 KiB."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    mib = c.compress(bytes(1 << 20)) + c.flush(zlib.Z_FULL_FLUSH)
    return mib * 16 + c.flush(), zlib.crc32(bytes(16 << 20))


def test_a_zip_bomb_is_refused_from_its_central_directory(rel, tmp_path, monkeypatch):
    """REL-5: 25 members of 16 MiB each (at the per-member limit), 400 MiB in all from
    a ~400 KiB wheel, with the default limits: refused before a byte is unpacked."""
    raw, crc = _bomb_member()
    assert len(zlib.decompressobj(-15).decompress(raw)) == 16 << 20   # a real bomb
    members = [f"flightsw/bomb/{i:02d}.bin" for i in range(25)]

    def arm(data):
        for m in members:
            data = patch(data, m, method=zipfile.ZIP_DEFLATED, file_size=16 << 20, crc=crc)
        return data
    w = wheel(tmp_path, "6.6.6", extra={m: raw for m in members},
              compression=zipfile.ZIP_STORED, edit=arm)
    assert w[0].stat().st_size < 450 << 10
    total = declared_total(w[0])
    assert total - (400 << 20) < 300                   # the three small members
    calls = []
    monkeypatch.setattr(Releases, "_copy_member", lambda *a: calls.append(a))
    monkeypatch.setattr(Releases, "_extract", lambda *a: calls.append(a))
    refused(rel, w, f"wheel: expected at most 64 MiB uncompressed, got 400.0 MiB "
                    f"({total} bytes) (flightsw-6.6.6-py3-none-any.whl)")
    assert calls == [] and list(rel.dir.iterdir()) == []


def test_the_limits_are_refused_past_them_and_taken_at_them(make, tmp_path):
    rel = make(max_members=7, max_total_bytes=4096, max_member_bytes=1024)
    base = declared_total(wheel(tmp_path, "2.0")[0])         # three members

    def padded(total):                  # four more members, `total` bytes in all
        sizes = [1024, 1024, 1024, total - base - 3072]
        return {f"pad{i}.py": "x" * n for i, n in enumerate(sizes)}
    refused(rel, wheel(tmp_path, "2.0", extra={f"{i}.py": "" for i in range(5)}),
            f"wheel: expected at most 7 members, got 8 ({W2})")
    refused(rel, wheel(tmp_path, "2.0", extra=padded(4097)),
            f"wheel: expected at most 4 KiB uncompressed, got 4097 bytes ({W2})")
    refused(rel, wheel(tmp_path, "2.0", extra={"flightsw/big.py": "x" * 1025}),
            f"wheel: expected at most 1 KiB a member, got 1025 bytes in "
            f"'flightsw/big.py' ({W2})")
    ok = rel.install(*wheel(tmp_path, "2.0", extra=padded(4096)))    # 7 members
    assert ok["selftest"]["ok"] and rel.current() == ok["id"]
    assert declared_total(rel.dir / ok["id"] / W2) == 4096
    assert (rel.site() / "pad0.py").read_bytes() == b"x" * 1024


def test_the_member_count_is_walked_not_taken_from_the_end_record(make, tmp_path):
    """An end record claiming fewer members than the central directory holds, or a
    zip64 end record claiming many: counted either way."""
    rel = make(max_members=4)
    extra = {"a.py": "", "b.py": ""}
    lie = wheel(tmp_path, "2.0", extra=extra, edit=lambda d: d[:-14] + struct.pack(
        "<HH", 3, 3) + d[-10:])
    with zipfile.ZipFile(lie[0]) as z:
        assert len(z.infolist()) == 5            # what zipfile would have read
    refused(rel, lie, f"wheel: expected at most 4 members, got more than 4 ({W2})")
    refused(rel, wheel(tmp_path, "2.0", edit=lambda d: zip64_end(d, 5000)),
            f"wheel: expected at most 4 members, got 5000 ({W2})")
    ok = rel.install(*wheel(tmp_path, "2.0", extra={"a.py": "a"}, edit=zip64_end))
    assert (rel.site() / "a.py").read_text() == "a"


def test_a_bloated_central_directory_is_refused(make, tmp_path):
    rel = make(max_members=4)                            # 16 KiB of central directory
    fat = zipfile.ZipInfo("flightsw/fat.py")
    fat.extra = struct.pack("<HH", 0xCAFE, 20000) + bytes(20000)
    w = wheel(tmp_path, "2.0", extra={fat: "x"})
    with zipfile.ZipFile(w[0]) as z:
        size = sum(46 + len(i.filename) + len(i.extra) for i in z.infolist())
    refused(rel, w, f"wheel: expected a central directory of at most 16 KiB, "
                    f"got {size} bytes ({W2})")


@pytest.mark.parametrize("member,why", [
    ("/tmp/evil.py", "expected relative member names, got '/tmp/evil.py' "
                     "(escapes the release)"),
    ("flightsw/../../evil.py", "expected member names without '..', got "
                               "'flightsw/../../evil.py' (escapes the release)"),
    ("..", "expected member names without '..', got '..' (escapes the release)"),
    ("flightsw\\..\\..\\evil.py", "expected member names without backslashes, got "
                                  "'flightsw\\\\..\\\\..\\\\evil.py'"),
    ("flightsw/evil\x01.py", "expected member names without NUL, got "
                             "'flightsw/evil\\x00.py'"),
    ("flightsw//evil.py", "expected member names without empty or '.' components, "
                          "got 'flightsw//evil.py'"),
    ("./flightsw/evil.py", "expected member names without empty or '.' components, "
                           "got './flightsw/evil.py'"),
    ("flightsw/" + "é" * 128, "expected member name components of at most 255 bytes, "
                              "got 256 bytes in 'flightsw/" + "é" * 128 + "'"),
    ("flightsw/__init__.py", "expected each member once, got 'flightsw/__init__.py' "
                             "twice"),
    ("flightsw/__init__.py/", "expected each member once, got 'flightsw/__init__.py' "
                              "twice"),
    ("flightsw/__init__.py/evil.py", "expected 'flightsw/__init__.py' to be a file or "
                                     "a folder, got both"),
])
def test_bad_member_names_are_refused(make, tmp_path, member, why):
    rel = make()
    nul = (lambda d: d.replace(b"evil\x01.py", b"evil\x00.py")) if "\x01" in member \
        else None                                 # zipfile cannot write a NUL itself
    refused(rel, wheel(tmp_path, "2.0", extra={member: "x"}, edit=nul),
            f"wheel: {why} ({W2})")


def test_an_empty_member_name_is_refused():
    """zipfile cannot write one, but reads one."""
    assert _bad_name("") == "expected member names, got an empty one"
    assert _bad_name("flightsw/a/") is None


def test_a_255_byte_name_component_is_taken(make, tmp_path):
    rel = make()
    name = "a" * 252 + ".py"
    rel.install(*wheel(tmp_path, "2.0", extra={f"flightsw/{name}": "ok"}))
    assert (rel.site() / "flightsw" / name).read_text() == "ok"


@pytest.mark.parametrize("mode,what", [
    (stat.S_IFLNK | 0o777, "a symbolic link"),
    (stat.S_IFCHR | 0o644, "a character device"),
    (stat.S_IFBLK | 0o644, "a block device"),
    (stat.S_IFIFO | 0o644, "a FIFO"),
    (stat.S_IFSOCK | 0o644, "a socket"),
    (0o160000 | 0o644, "file type 0o160000"),
])
def test_links_and_devices_are_refused(make, tmp_path, mode, what):
    rel = make()
    info = zipfile.ZipInfo("flightsw/evil.py")
    info.external_attr = mode << 16
    refused(rel, wheel(tmp_path, "2.0", extra={info: "/etc/passwd"}),
            f"wheel: expected regular files and folders, got {what} "
            f"'flightsw/evil.py' ({W2})")


def test_other_compression_and_encryption_are_refused(make, tmp_path):
    rel = make()
    info = zipfile.ZipInfo("flightsw/evil.py")
    info.compress_type = zipfile.ZIP_BZIP2
    refused(rel, wheel(tmp_path, "2.0", extra={info: "x"}),
            f"wheel: expected members stored or deflated, got compression method 12 "
            f"for 'flightsw/evil.py' ({W2})")
    refused(rel, wheel(tmp_path, "2.0", extra={"flightsw/evil.py": "x"},
                       edit=lambda d: patch(d, "flightsw/evil.py", flags=1)),
            f"wheel: expected unencrypted members, got 'flightsw/evil.py' encrypted "
            f"({W2})")


def test_what_is_not_a_zip_is_refused(make, tmp_path):
    rel = make()
    data = b"PK\x03\x04 not really" * 10
    (tmp_path / "junk.whl").write_bytes(data)
    refused(rel, (tmp_path / "junk.whl", W2, hashlib.sha256(data).hexdigest()),
            f"wheel: expected a zip archive, got no end of central directory record "
            f"({W2})")


def test_a_wheel_without_its_wheel_file_is_refused(make, tmp_path):
    rel = make()
    refused(rel, wheel(tmp_path, "2.0", edit=lambda d: d.replace(b"info/WHEEL",
                                                                 b"info/WHEEX")),
            f"wheel: not a pure-Python wheel: expected a .dist-info/WHEEL member, got "
            f"none ({W2})")


@pytest.mark.parametrize("compression", [zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED])
def test_a_member_unpacking_past_its_declared_size_is_refused(make, tmp_path,
                                                             monkeypatch, compression):
    """REL-6: 1000 bytes declared as 100, in the local header and the central
    directory alike; unpacking stops before byte 101, naming the member."""
    rel = make()
    written = []
    real = Releases._copy_member

    def spy(self, f, info, out, name):
        try:
            return real(self, f, info, out, name)
        finally:
            written.append((info.filename, out.tell()))
    monkeypatch.setattr(Releases, "_copy_member", spy)
    w = wheel(tmp_path, "2.0", extra={"flightsw/big.py": "x" * 1000},
              compression=compression,
              edit=lambda d: patch(d, "flightsw/big.py", file_size=100))
    refused(rel, w, f"wheel: expected member 'flightsw/big.py' to unpack to its "
                    f"declared 100 bytes, got more ({W2})")
    big = [n for m, n in written if m == "flightsw/big.py"]
    assert len(big) == 1 and big[0] <= 100           # never wrote past what it declared


@pytest.mark.parametrize("fields,why", [
    ({"file_size": 2000}, "to unpack to its declared 2000 bytes, got 1000"),
    ({"crc": 0x12345678}, f"to have CRC-32 12345678, got {zlib.crc32(b'x' * 1000):08x}"),
])
def test_a_member_short_of_its_declared_size_or_crc_is_refused(make, tmp_path, fields,
                                                               why):
    rel = make()
    w = wheel(tmp_path, "2.0", extra={"flightsw/big.py": "x" * 1000},
              edit=lambda d: patch(d, "flightsw/big.py", **fields))
    refused(rel, w, f"wheel: expected member 'flightsw/big.py' {why} ({W2})")


def test_the_limits_must_be_sensible(tmp_path):
    with pytest.raises(ValueError) as e:
        Releases(tmp_path / "root", keep_good=-1)
    assert str(e.value) == "Releases: expected keep_good to be an integer of at " \
                           "least 0, got -1"
    with pytest.raises(ValueError) as e:
        Releases(tmp_path / "root", max_members=0)
    assert str(e.value) == "Releases: expected max_members to be an integer of at " \
                           "least 1, got 0"


# -- pruning ---------------------------------------------------------------------------

def test_pruning_keeps_the_newest_failed_and_good_releases(tmp_path, monkeypatch):
    """REL-7, with the defaults (2 failed, 5 good)."""
    plan = "G1 F1 G2 F2 G3 G4 F3 G5 G6 F4 G7".split()
    rel = passing(Releases(tmp_path / "root"), monkeypatch, [p[0] == "G" for p in plan])
    ids, pruned = {}, []
    for i, p in enumerate(plan):
        r = rel.install(*wheel(tmp_path, f"1.{i}"))
        ids[r["id"]] = p
        pruned.append([ids[x] for x in r["pruned"]])
    assert pruned == [[]] * 6 + [["F1"], [], ["G1"], ["F2"], ["G2"]]
    assert [ids[r["id"]] for r in rel.list()] == "G3 G4 F3 G5 G6 F4 G7".split()
    assert sorted(p.name for p in rel.dir.iterdir()) == sorted(
        r["id"] for r in rel.list())                 # nothing else left behind
    assert ids[rel.current()] == "G7" and ids[rel.rollback()] == "G6"


def test_pruning_never_removes_current_or_the_rollback_target(tmp_path, monkeypatch):
    rel = passing(Releases(tmp_path / "root", keep_good=1, keep_failed=0), monkeypatch,
                  [True, True, True, False])
    g1 = rel.install(*wheel(tmp_path, "1.0"))
    assert g1["pruned"] == []
    g2 = rel.install(*wheel(tmp_path, "2.0"))
    assert g2["pruned"] == []                        # g1: rollback's target
    g3 = rel.install(*wheel(tmp_path, "3.0"))
    assert g3["pruned"] == [g1["id"]]
    assert rel.rollback() == g2["id"]                # now g3 is rollback's target
    f1 = rel.install(*wheel(tmp_path, "4.0"))
    assert f1["selftest"]["ok"] is False and f1["pruned"] == [f1["id"]]
    assert [r["id"] for r in rel.list()] == [g2["id"], g3["id"]]
    assert rel.current() == g2["id"] and sorted(p.name for p in rel.dir.iterdir()) == \
        sorted([g2["id"], g3["id"]])


def test_pruning_keeps_a_failed_current_release(tmp_path, monkeypatch):
    rel = passing(Releases(tmp_path / "root", keep_failed=1), monkeypatch,
                  [False, False, False])
    f1 = rel.install(*wheel(tmp_path, "1.0"))
    rel.switch(f1["id"])
    f2 = rel.install(*wheel(tmp_path, "2.0"))
    assert f2["pruned"] == [f2["id"]] and rel.current() == f1["id"]
    assert [r["id"] for r in rel.list()] == [f1["id"]]


def test_pruning_passes_over_a_release_vanishing_meanwhile(tmp_path, monkeypatch):
    rel = passing(Releases(tmp_path / "root", keep_good=1), monkeypatch)
    a, b = (rel.install(*wheel(tmp_path, v)) for v in ("1.0", "2.0"))
    real = Releases.list

    def racing(self):
        out = real(self)
        shutil.rmtree(self.dir / a["id"], ignore_errors=True)   # someone else's doing
        return out
    monkeypatch.setattr(Releases, "list", racing)
    c = rel.install(*wheel(tmp_path, "3.0"))
    assert c["pruned"] == [] and rel.current() == c["id"]
    assert sorted(p.name for p in rel.dir.iterdir()) == sorted([b["id"], c["id"]])


# -- what a crash left -----------------------------------------------------------------

def crash_leftovers(rel) -> list:
    out = []
    for name in (".staging-1.0-0123456789ab-4242-0", ".old-1.0-0123456789ab-4242-1"):
        (rel.dir / name / "site" / "flightsw").mkdir(parents=True)
        (rel.dir / name / "site" / "flightsw" / "x.py").write_bytes(b"x" * 4096)
        out.append(name)
    return out


def test_leftover_staging_folders_are_removed(tmp_path, monkeypatch):
    """REL-8: when Releases starts, and when an install starts."""
    rel = passing(Releases(tmp_path / "root"), monkeypatch)
    a = rel.install(*wheel(tmp_path, "1.0"))
    crash_leftovers(rel)
    assert passing(Releases(tmp_path / "root"), monkeypatch).list()[0]["id"] == a["id"]
    assert sorted(p.name for p in rel.dir.iterdir()) == [a["id"]]
    crash_leftovers(rel)
    b = rel.install(*wheel(tmp_path, "2.0"))
    assert sorted(p.name for p in rel.dir.iterdir()) == sorted([a["id"], b["id"]])


def test_a_live_install_keeps_its_staging_folder(tmp_path, monkeypatch):
    """Another Releases of the same root, started mid-install (during the selftest),
    spares that install's staging folder and removes only the crash's."""
    rel = Releases(tmp_path / "root")
    seen = {}

    def selftest(folder, timeout=300.0):
        leftovers = crash_leftovers(rel)
        Releases(tmp_path / "root")
        seen["staging"] = (folder / "site" / "flightsw" / "__init__.py").is_file()
        seen["leftovers"] = [n for n in leftovers if (rel.dir / n).exists()]
        return {"ok": True, "exit": 0, "detail": "stub"}
    monkeypatch.setattr(rel, "selftest", selftest)
    r = rel.install(*wheel(tmp_path, "1.0"))
    assert seen == {"staging": True, "leftovers": []}
    assert rel.current() == r["id"] and [p.name for p in rel.dir.iterdir()] == [r["id"]]


# -- a local header that names another file ------------------------------------------

def local_name(data: bytes, member: str, name: str) -> bytes:
    """The zip ``data`` with ``member``'s local file header naming ``name`` (of the
    same length) instead; its central directory entry unchanged."""
    assert len(name.encode()) == len(member.encode())
    buf = bytearray(data)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        at = z.getinfo(member).header_offset
    n = struct.unpack_from("<H", buf, at + 26)[0]
    assert bytes(buf[at + 30:at + 30 + n]) == member.encode()
    buf[at + 30:at + 30 + n] = name.encode()
    return bytes(buf)


@pytest.mark.parametrize("local", ["flightsw/evil1.py", "../../../evil0.py"])
def test_a_member_whose_local_header_names_another_file_is_refused(make, tmp_path, local):
    """An unzip that goes by the local headers would write ``local``: the central
    directory says "flightsw/evil0.py". The two must agree, or nothing is installed."""
    rel = make()
    w = wheel(tmp_path, "2.0", extra={"flightsw/evil0.py": "x = 1\n"},
              edit=lambda d: local_name(d, "flightsw/evil0.py", local))
    refused(rel, w, f"wheel: expected member 'flightsw/evil0.py' to have a local header "
                    f"of that name, got {local!r} ({W2})")
    assert not (rel.root.parent / "evil0.py").exists()
    assert list(tmp_path.rglob("evil*")) == []


def test_a_non_ascii_name_alike_in_both_headers_is_taken(make, tmp_path):
    """The local name is read as UTF-8 when its flag says so (zipfile sets it for a
    non-ASCII name), as cp437 otherwise: a name that agrees is taken."""
    rel = make()
    w = wheel(tmp_path, "2.0", extra={"flightsw/données_π.py": "x = 1\n"})
    r = rel.install(*w)
    assert r["selftest"]["ok"] is True and rel.current() == r["id"]
    assert (rel.site() / "flightsw" / "données_π.py").read_text() == "x = 1\n"


# -- the verdict: the release's selftest AND the installer's own flight ----------------

@pytest.mark.parametrize("selftest_ok, qualified", [(True, True), (True, False),
                                                    (False, True), (False, False)])
def test_a_release_is_good_only_if_its_selftest_and_its_qualification_pass(
        tmp_path, monkeypatch, selftest_ok, qualified):
    """The release's word (its selftest) is not enough, nor is the installer's flight
    alone: ``selftest.ok`` is the AND of the two, and only then does current move."""
    sites = []
    verdicts = iter([True, qualified])

    def qualify(site):
        sites.append((site.name, (site / "flightsw" / "__init__.py").is_file()))
        qualified = next(verdicts)
        checks = {"nominal_exit": {"ok": True, "detail": ""},
                  "closes_in": {"ok": qualified, "detail": ""},
                  "dropout_safe": {"ok": qualified, "detail": ""}}
        return {"ok": qualified, "checks": checks}

    rel = passing(Releases(tmp_path / "root", qualify=qualify), monkeypatch,
                  [True, selftest_ok])
    first = rel.install(*wheel(tmp_path, "1.0", marker="first"))     # both pass
    assert first["selftest"]["ok"] is True and rel.current() == first["id"]
    r = rel.install(*wheel(tmp_path, "2.0"))
    good = selftest_ok and qualified
    t = r["selftest"]
    assert (t["ok"], t["release_ok"], t["qualification"]["ok"]) == (good, selftest_ok,
                                                                    qualified)
    assert sites == [("site", True), ("site", True)]     # the unpacked release, flown
    assert rel.current() == (r["id"] if good else first["id"])
    assert [x["selftest"]["ok"] for x in rel.list()] == [True, good]
    on_file = json.loads((rel.dir / r["id"] / "release.json").read_text())["selftest"]
    assert on_file["ok"] is good and on_file["release_ok"] is selftest_ok
    if qualified:
        assert t["detail"] == "stub"
    else:
        assert t["detail"] == ("the installer's own flight of the release failed: "
                               "closes_in, dropout_safe; stub")
    if good:
        assert rel.rollback() == first["id"]
    else:                                           # never a rollback target either
        with pytest.raises(ReleaseError, match="no earlier release"):
            rel.rollback()
