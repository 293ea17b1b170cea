"""Releases on the platform: builds installed side by side, one of them ``current``.

Layout under the daemon's root::

    releases/<id>/site/       the wheel's packages (a pure-Python wheel, unpacked)
    releases/<id>/release.json  {id, version, wheel, sha256, installed_utc, selftest}
    current -> releases/<id>  a symbolic link, switched atomically (rename)
    releases/.staging-*, .old-*  an install in progress, a release being replaced or
                              removed; left by a crash, removed by the next Releases
                              or install (never one of a live install of this process)

A release runs on the daemon's interpreter, whose site-packages hold the
dependencies (numpy, pyserial, msgpack, rpi-lgpio): ``PYTHONPATH=current/site``. A
release id is ``<version>-<first 12 hex digits of its sha256>``.

Deploying: the wheel's bytes are checked against the sha256 the ground sent; its zip
central directory is checked against the limits below before a byte is unpacked; it is
unpacked member by member into a new directory, and ``python -m flightsw selftest``
runs from there. Only if it passes does ``current`` move to it; otherwise it stays
where it was, and the new release is kept, marked failed, for the record. Then old
releases are pruned.

Limits (``Releases`` constructor parameters, defaults in brackets), each checked from
the central directory before anything is written:

    max_members       members in the wheel [4096]; its central directory may be at
                      most 4 KiB a member
    max_total_bytes   declared uncompressed size of all members together [64 MiB]
    max_member_bytes  declared uncompressed size of any one member [16 MiB]

and member names are relative, without '..', empty or '.' components, backslashes or
NUL, each component at most 255 bytes (UTF-8), each name once (a file is not also a
folder); members are regular files or folders (no symbolic links, devices, FIFOs or
sockets by their Unix mode bits), stored or deflated, not encrypted. Unpacking counts
the bytes each member actually produces and stops at the first one past its declared
size. A refused wheel leaves nothing behind and ``current`` where it was.

Pruning, after each install: of the releases whose selftest failed the newest
``keep_failed`` [2] are kept, of the good ones the newest ``keep_good`` [5]; the
current release and the one ``rollback()`` would go to are never removed (they count
towards the quota of their kind, and are kept beyond it). The install's record says
what went: ``pruned: [ids]``.

Requirements (tests/flightsw/service/test_releases.py): REL-1 a failed selftest never moves
``current``; REL-2 a wrong sha256, a platform wheel or a member escaping the release
installs nothing; REL-3 the same build deployed again replaces itself whole, and
leaves ``current`` if it now fails; REL-4 rollback goes to the previous release that
passed; REL-5 a wheel past a limit, or with a bad member name or type, is refused from
its central directory before anything is unpacked, and leaves nothing; REL-6 a member
unpacking to more than it declared is refused, by name; REL-7 pruning keeps the newest
``keep_failed`` failed and ``keep_good`` good releases, never current or the rollback
target; REL-8 what a crash left mid-install is removed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import itertools
import json
import logging
import os
import re
import shutil
import signal
import stat
import struct
import subprocess
import sys
import threading
import zipfile
import zlib
from pathlib import Path

from flightsw.wire import RELEASE_ENV

__all__ = ["Releases", "ReleaseError"]

log = logging.getLogger("flightsw.releases")   # (the name operators grep the journal for)

_WHEEL = re.compile(r"^(?P<name>[A-Za-z0-9_.]+)-(?P<version>[A-Za-z0-9_.+!]+)-[^-]+-[^-]+-[^-]+\.whl$")

NAME_MAX = 255                  # bytes in one component of a member's name
CD_BYTES_PER_MEMBER = 4096      # the central directory may hold this much a member
_CHUNK = 1 << 16
_EOCD = struct.Struct("<4s4H2LH")              # end of central directory, 22 bytes
_EOCD64_LOCATOR = struct.Struct("<4sLQL")      # 20 bytes
_EOCD64 = struct.Struct("<4sQ2H2L4Q")          # 56 bytes
_LOCAL = struct.Struct("<4s2B4HL2L2H")         # local file header, 30 bytes
_KINDS = {stat.S_IFLNK: "a symbolic link", stat.S_IFCHR: "a character device",
          stat.S_IFBLK: "a block device", stat.S_IFIFO: "a FIFO",
          stat.S_IFSOCK: "a socket"}

# Staging and old folders of installs in progress in this process (by name: the
# names carry the pid and a number unique in the process), which a clean-up spares.
_LIVE: set[str] = set()
_LIVE_LOCK = threading.Lock()
_SEQ = itertools.count()
_ROOT_LOCKS: dict[str, threading.RLock] = {}


class ReleaseError(Exception):
    pass


def _size(n: int) -> str:
    if n and n % (1 << 20) == 0:
        return f"{n >> 20} MiB"
    if n and n < 1 << 20 and n % 1024 == 0:
        return f"{n >> 10} KiB"
    if n >= 1 << 20:
        return f"{n / (1 << 20):.1f} MiB ({n} bytes)"
    return f"{n} bytes"


def _bad_name(name: str) -> str | None:
    """Why ``name`` (a member's name as stored) cannot be unpacked, or None."""
    if not name:
        return "expected member names, got an empty one"
    if "\x00" in name:
        return f"expected member names without NUL, got {name!r}"
    if "\\" in name:
        return f"expected member names without backslashes, got {name!r}"
    if name.startswith("/"):
        return f"expected relative member names, got {name!r} (escapes the release)"
    parts = (name[:-1] if name.endswith("/") else name).split("/")
    if ".." in parts:
        return f"expected member names without '..', got {name!r} (escapes the release)"
    if "" in parts or "." in parts:
        return f"expected member names without empty or '.' components, got {name!r}"
    for part in parts:
        n = len(part.encode("utf-8", "surrogateescape"))
        if n > NAME_MAX:
            return (f"expected member name components of at most {NAME_MAX} bytes, "
                    f"got {n} bytes in {name!r}")
    return None


def _central_directory(f) -> tuple[int, int, int]:
    """(offset, size, declared number of entries) of the central directory of the zip
    open in ``f``, found where zipfile finds it. ValueError if there is none."""
    f.seek(0, 2)
    filesize = f.tell()
    if filesize < _EOCD.size:
        raise ValueError(f"{filesize} bytes, too few for a zip")
    f.seek(filesize - _EOCD.size)
    data = f.read(_EOCD.size)
    if data[:4] == b"PK\x05\x06" and data[-2:] == b"\0\0":
        eocd = filesize - _EOCD.size
    else:                                     # an archive comment after it
        base = max(filesize - (1 << 16) - _EOCD.size, 0)
        f.seek(base)
        data = f.read()
        i = data.rfind(b"PK\x05\x06")
        if i < 0 or len(data) - i < _EOCD.size:
            raise ValueError("no end of central directory record")
        eocd, data = base + i, data[i:i + _EOCD.size]
    _, _, _, _, entries, size, _, _ = _EOCD.unpack(data)
    end = eocd
    if eocd >= _EOCD64_LOCATOR.size + _EOCD64.size:
        f.seek(eocd - _EOCD64_LOCATOR.size)
        locator = _EOCD64_LOCATOR.unpack(f.read(_EOCD64_LOCATOR.size))
        if locator[0] == b"PK\x06\x07":
            f.seek(eocd - _EOCD64_LOCATOR.size - _EOCD64.size)
            rec = _EOCD64.unpack(f.read(_EOCD64.size))
            if rec[0] == b"PK\x06\x06":
                entries, size = rec[7], rec[8]
                end = eocd - _EOCD64_LOCATOR.size - _EOCD64.size
    if end - size < 0:
        raise ValueError(f"a central directory of {size} bytes before byte {end}")
    return end - size, size, entries


def _count_entries(f, offset: int, size: int, stop: int) -> int:
    """Entries in the central directory, walked as zipfile will walk it but without
    keeping any; counting stops past ``stop``."""
    pos = n = 0
    while pos < size and n <= stop:
        f.seek(offset + pos)
        head = f.read(46)
        if len(head) < 46 or head[:4] != b"PK\x01\x02":
            raise ValueError(f"no central directory entry at byte {offset + pos}")
        n += 1
        name_len, extra_len, comment_len = struct.unpack_from("<3H", head, 28)
        pos += 46 + name_len + extra_len + comment_len
    return n


def _remove_tree(path: Path) -> None:
    """Remove a folder, tolerating it (or parts of it) vanishing meanwhile."""
    for _ in range(3):
        try:
            shutil.rmtree(path)
            return
        except FileNotFoundError:
            if not os.path.lexists(path):
                return
    shutil.rmtree(path)


class Releases:
    def __init__(self, root: Path, python: str | None = None, *,
                 max_members: int = 4096, max_total_bytes: int = 64 << 20,
                 max_member_bytes: int = 16 << 20, keep_failed: int = 2,
                 keep_good: int = 5, qualify=None):
        for key, value, low in (("max_members", max_members, 1),
                                ("max_total_bytes", max_total_bytes, 1),
                                ("max_member_bytes", max_member_bytes, 1),
                                ("keep_failed", keep_failed, 0),
                                ("keep_good", keep_good, 0)):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"Releases: expected {key} to be an integer of at "
                                 f"least {low}, got {value!r}")
        self.max_members = max_members
        self.max_total_bytes = max_total_bytes
        self.max_member_bytes = max_member_bytes
        self.keep_failed = keep_failed
        self.keep_good = keep_good
        # The installer's own verdict on a release, beside the release's selftest:
        # ``qualify(site) -> {"ok", ...}`` (the daemon: flightsw.service.qualify), or None.
        self.qualify = qualify
        self._trees: dict[str, str] = {}     # release id -> tree digest, as installed
        self.root = Path(root)
        self.dir = self.root / "releases"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.current_link = self.root / "current"
        self.python = python or sys.executable
        with _LIVE_LOCK:        # one lock for a root, however many Releases of it
            self._lock = _ROOT_LOCKS.setdefault(os.path.realpath(self.root),
                                                threading.RLock())
        self.clean()

    def current(self) -> str | None:
        try:
            return Path(os.readlink(self.current_link)).name
        except OSError:
            return None

    def site(self, release: str | None = None) -> Path | None:
        rel = release or self.current()
        return self.dir / rel / "site" if rel else None

    def env(self, release: str | None = None) -> dict:
        """The environment a process of ``release`` (default: current) runs in: its
        packages first on the path, and its id in ``FLIGHTSW_RELEASE`` (a run writes it
        into its log header; none without a release)."""
        env = dict(os.environ)
        env.pop(RELEASE_ENV, None)
        site = self.site(release)
        if site is not None:
            env["PYTHONPATH"] = str(site) + (os.pathsep + env["PYTHONPATH"]
                                             if env.get("PYTHONPATH") else "")
            env[RELEASE_ENV] = site.parent.name
        return env

    def list(self) -> list[dict]:
        out = []
        cur = self.current()
        for d in sorted(self.dir.iterdir()):
            if d.name.startswith("."):                # staging, or being replaced
                continue
            meta = d / "release.json"
            if meta.is_file():
                try:
                    info = json.loads(meta.read_text())
                    if not isinstance(info, dict) or not isinstance(info.get("selftest"),
                                                                    dict):
                        raise ValueError("not a release record")
                except (OSError, ValueError) as exc:
                    # a record a power loss left empty: listed as failed, never flown
                    log.warning("releases: %s: damaged record (%s)", d.name, exc)
                    info = {"id": d.name, "damaged": str(exc),
                            "selftest": {"ok": False, "detail": "damaged release record"}}
                info["current"] = d.name == cur
                out.append(info)
        out.sort(key=lambda r: r.get("installed_utc", ""))
        return out

    def clean(self) -> list[str]:
        """Remove ``.staging-*`` and ``.old-*`` folders that no install of this process
        is using (what a crash mid-install left); their names."""
        removed = []
        for d in sorted(self.dir.iterdir()):
            if not d.name.startswith((".staging-", ".old-")):
                continue
            with _LIVE_LOCK:
                if d.name in _LIVE:
                    continue
            try:
                if d.is_dir() and not d.is_symlink():
                    _remove_tree(d)
                else:
                    d.unlink(missing_ok=True)
            except OSError as exc:
                log.warning("releases: cannot remove %s: %s", d, exc)
                continue
            removed.append(d.name)
        if removed:
            log.info("releases: removed %s, left by an interrupted install",
                     ", ".join(removed))
        return removed

    def _claim(self, kind: str, rid: str) -> Path:
        """A fresh name for a staging or old folder, marked live until released."""
        path = self.dir / f".{kind}-{rid}-{os.getpid()}-{next(_SEQ)}"
        with _LIVE_LOCK:
            _LIVE.add(path.name)
        return path

    @staticmethod
    def _release(path: Path) -> None:
        with _LIVE_LOCK:
            _LIVE.discard(path.name)

    # -- checking and unpacking a wheel ----------------------------------------------

    def _check(self, f, name: str) -> list[zipfile.ZipInfo]:
        """The members of the wheel open in ``f``, checked against the limits and the
        name and type rules from its central directory alone."""
        def refuse(why: str):
            return ReleaseError(f"wheel: {why} ({name})")

        try:
            offset, size, declared = _central_directory(f)
        except ValueError as exc:
            raise refuse(f"expected a zip archive, got {exc}") from None
        if declared > self.max_members:
            raise refuse(f"expected at most {self.max_members} members, got {declared}")
        cap = self.max_members * CD_BYTES_PER_MEMBER
        if size > cap:
            raise refuse(f"expected a central directory of at most {_size(cap)}, "
                         f"got {_size(size)}")
        try:
            n = _count_entries(f, offset, size, self.max_members)
        except ValueError as exc:
            raise refuse(f"expected a zip archive, got {exc}") from None
        if n > self.max_members:
            raise refuse(f"expected at most {self.max_members} members, "
                         f"got more than {self.max_members}")
        try:
            infos = zipfile.ZipFile(f).infolist()    # does not close f
        except (zipfile.BadZipFile, NotImplementedError, ValueError, EOFError) as exc:
            raise refuse(f"expected a zip archive, got {exc}") from None
        if len(infos) > self.max_members:
            raise refuse(f"expected at most {self.max_members} members, got {len(infos)}")
        total = sum(i.file_size for i in infos)
        if total > self.max_total_bytes:
            raise refuse(f"expected at most {_size(self.max_total_bytes)} uncompressed, "
                         f"got {_size(total)}")
        seen: set[str] = set()
        folders: set[str] = set()
        files = []
        for info in infos:
            member = info.orig_filename       # zipfile's filename is cut at a NUL
            why = _bad_name(member)
            if why:
                raise refuse(why)
            kind = stat.S_IFMT(info.external_attr >> 16)
            if kind not in (0, stat.S_IFREG, stat.S_IFDIR):
                raise refuse(f"expected regular files and folders, got "
                             f"{_KINDS.get(kind, f'file type {kind:#o}')} {member!r}")
            if info.flag_bits & 0x41:
                raise refuse(f"expected unencrypted members, got {member!r} encrypted")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise refuse(f"expected members stored or deflated, got compression "
                             f"method {info.compress_type} for {member!r}")
            if info.file_size > self.max_member_bytes:
                raise refuse(f"expected at most {_size(self.max_member_bytes)} a member, "
                             f"got {_size(info.file_size)} in {member!r}")
            key = member.rstrip("/")
            if key in seen:
                raise refuse(f"expected each member once, got {key!r} twice")
            seen.add(key)
            parts = key.split("/")
            folders.update("/".join(parts[:i]) for i in range(1, len(parts)))
            if not member.endswith("/"):
                files.append(key)
        for key in files:
            if key in folders:
                raise refuse(f"expected {key!r} to be a file or a folder, got both")
        return infos

    def _copy_member(self, f, info: zipfile.ZipInfo, out, name: str) -> int:
        """Unpack one checked member from the wheel open in ``f`` into ``out``,
        counting what it produces; ReleaseError, naming it, when that is more (or less)
        than its central directory declared, or its CRC-32 is wrong."""
        member = info.orig_filename

        def refuse(why: str):
            return ReleaseError(f"wheel: expected member {member!r} {why} ({name})")

        f.seek(info.header_offset)
        head = f.read(_LOCAL.size)
        if len(head) < _LOCAL.size or head[:4] != b"PK\x03\x04":
            raise refuse(f"to have its local header at byte {info.header_offset}, "
                         f"got none there")
        fields = _LOCAL.unpack(head)
        raw = f.read(fields[10])
        local = raw.decode("utf-8" if fields[3] & 0x800 else "cp437", "replace")
        if local != member:
            raise refuse(f"to have a local header of that name, got {local!r}")
        f.seek(info.header_offset + _LOCAL.size + fields[10] + fields[11])
        left = info.compress_size
        inflate = zlib.decompressobj(-15) if info.compress_type == zipfile.ZIP_DEFLATED \
            else None
        written = crc = 0
        while True:
            if inflate is not None and inflate.unconsumed_tail:
                data = inflate.unconsumed_tail
            elif left:
                data = f.read(min(_CHUNK, left))
                if not data:
                    raise refuse(f"to have {info.compress_size} bytes of data, "
                                 f"got {info.compress_size - left} (truncated)")
                left -= len(data)
            else:
                data = b""
            if inflate is not None:
                try:
                    chunk = inflate.decompress(data, _CHUNK)
                except zlib.error as exc:
                    raise refuse(f"to be deflate data, got {exc}") from None
            else:
                chunk = data
            if written + len(chunk) > info.file_size:
                raise refuse(f"to unpack to its declared {info.file_size} bytes, got more")
            out.write(chunk)
            crc = zlib.crc32(chunk, crc)
            written += len(chunk)
            if inflate is None:
                if not left:
                    break
            elif inflate.eof:
                break
            elif not data and not chunk:
                raise refuse(f"to be whole deflate data, got it cut short after "
                             f"{written} bytes")
        if written != info.file_size:
            raise refuse(f"to unpack to its declared {info.file_size} bytes, got {written}")
        if crc != info.CRC:
            raise refuse(f"to have CRC-32 {info.CRC:08x}, got {crc:08x}")
        return written

    def _extract(self, f, infos: list[zipfile.ZipInfo], site: Path, name: str) -> int:
        """Unpack checked members into ``site``, one by one; the bytes written."""
        total = 0
        for info in infos:
            member = info.orig_filename
            dest = site.joinpath(*member.rstrip("/").split("/"))
            if member.endswith("/"):
                dest.mkdir(parents=True, exist_ok=True)
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            with open(dest, "xb") as out:
                total += self._copy_member(f, info, out, name)
        return total

    # -- installing --------------------------------------------------------------------

    def install(self, wheel: Path, name: str, sha256: str) -> dict:
        """Check, unpack and selftest ``wheel``; switch ``current`` to it if it passes;
        prune. Returns the release's record (``selftest.ok`` says which way it went,
        ``pruned`` which releases were removed).

        The wheel is checked from its zip central directory before anything is
        written. It is unpacked and selftested in a staging folder and only then
        renamed into place, so that ``current`` never points at a half-written
        release, even when the same build is deployed again over itself. One install
        (or rollback) of a root at a time in this process: others wait."""
        import time

        t0 = time.perf_counter()
        m = _WHEEL.match(name)
        if not m:
            raise ReleaseError(f"{name!r} is not a wheel file name")
        with self._lock, open(wheel, "rb") as f:
            self.clean()
            h = hashlib.sha256()
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
            digest = h.hexdigest()
            if digest != sha256:
                raise ReleaseError(f"sha256 {digest[:16]}... does not match {sha256[:16]}...")
            rid = f"{m['version']}-{digest[:12]}"
            infos = self._check(f, name)
            meta = [i for i in infos if i.orig_filename.endswith(".dist-info/WHEEL")]
            if not meta:
                raise ReleaseError(f"wheel: not a pure-Python wheel: expected a "
                                   f".dist-info/WHEEL member, got none ({name})")
            buf = io.BytesIO()
            self._copy_member(f, meta[0], buf, name)
            if b"Root-Is-Purelib: true" not in buf.getvalue():
                found = re.search(rb"^Root-Is-Purelib:.*$", buf.getvalue(), re.M)
                found = repr(found[0].decode("utf-8", "replace").strip()) if found \
                    else "no Root-Is-Purelib line"
                raise ReleaseError(
                    f"wheel: not a pure-Python wheel: expected 'Root-Is-Purelib: true' "
                    f"in {meta[0].orig_filename!r}, got {found} ({name})")
            staging = self._claim("staging", rid)
            try:
                site = staging / "site"
                site.mkdir(parents=True)
                self._extract(f, infos, site, name)
                tree = tree_digest(site)            # before any of its code runs
                shutil.copyfile(wheel, staging / name)
                t1 = time.perf_counter()
                test = self.selftest(staging)
                t2 = time.perf_counter()
                test["seconds"] = round(t2 - t1, 3)
                # The release's word is not enough: the installer flies it too.
                test["release_ok"] = test["ok"]
                if self.qualify is not None:
                    q = self.qualify(site)
                    test["qualification"] = q
                    test["ok"] = bool(test["ok"] and q.get("ok"))
                    if not q.get("ok"):
                        failed = [k for k, c in q.get("checks", {}).items() if not c["ok"]]
                        test["detail"] = (f"the installer's own flight of the release "
                                          f"failed: {', '.join(failed) or q.get('error')}; "
                                          + str(test.get("detail", "")))[:2000]
                record = {"id": rid, "version": m["version"], "wheel": name,
                          "sha256": digest, "tree_sha256": tree,
                          "installed_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(),
                          "selftest": test, "previous": self.current(),
                          "unpack_seconds": round(t1 - t0, 3)}
                _write_synced(staging / "release.json", json.dumps(record, indent=2))
                target = self.dir / rid
                if target.exists():           # the same build again: replace it whole
                    old = self._claim("old", rid)
                    try:
                        os.rename(target, old)
                        try:
                            os.rename(staging, target)
                        except BaseException:
                            os.rename(old, target)    # the old one back, whole
                            raise
                        try:
                            _remove_tree(old)
                        except OSError as exc:        # a later clean() has another go
                            log.warning("releases: cannot delete %s: %s", old, exc)
                    finally:
                        self._release(old)
                else:
                    os.rename(staging, target)
            except BaseException:
                if os.path.lexists(staging):
                    _remove_tree(staging)
                raise
            finally:
                self._release(staging)
            self._trees[rid] = tree
            if test["ok"]:
                self.switch(rid)
            elif self.current() == rid:
                # the same build, failing now where it passed before: off it
                good = [r["id"] for r in self.list()
                        if r["selftest"]["ok"] and r["id"] != rid]
                if good:
                    self.switch(good[-1])
                else:
                    self.current_link.unlink()
            record["pruned"] = self.prune()
        return record

    def prune(self) -> list[str]:
        """Remove all but the newest ``keep_failed`` failed and ``keep_good`` good
        releases, never the current one or the one ``rollback()`` would go to; the ids
        removed, oldest first. A release vanishing meanwhile is passed over; a failure
        to remove one is logged, never raised."""
        with self._lock:
            try:
                releases = self.list()
            except (OSError, ValueError) as exc:
                log.warning("releases: not pruning, cannot list them: %s", exc)
                return []
            keep = {self.current(), self._rollback_target(releases)}
            doomed = set()
            for ok, quota in ((False, self.keep_failed), (True, self.keep_good)):
                ids = [r["id"] for r in releases if bool(r["selftest"].get("ok")) is ok]
                kept = sum(1 for i in ids if i in keep)
                for rid in reversed(ids):
                    if rid in keep:
                        continue
                    if kept < quota:
                        kept += 1
                    else:
                        doomed.add(rid)
            pruned = []
            for r in releases:
                if r["id"] in doomed and self._remove(r["id"]):
                    pruned.append(r["id"])
            if pruned:
                log.info("releases: pruned %s", ", ".join(pruned))
            return pruned

    def _remove(self, rid: str) -> bool:
        """Move a release out of the listing at once (a rename), then delete it."""
        old = self._claim("old", rid)
        try:
            try:
                os.rename(self.dir / rid, old)
            except FileNotFoundError:
                return False                  # gone already
            except OSError as exc:
                log.warning("releases: cannot prune %s: %s", rid, exc)
                return False
            try:
                _remove_tree(old)
            except OSError as exc:            # a later clean() has another go
                log.warning("releases: cannot delete %s: %s", old, exc)
            return True
        finally:
            self._release(old)

    def selftest(self, release: str | Path, timeout: float = 300.0) -> dict:
        """``python -m flightsw selftest`` of a release (an id, or a folder)."""
        folder = release if isinstance(release, Path) else self.dir / release
        env = dict(os.environ)
        env["PYTHONPATH"] = str(folder / "site") + (os.pathsep + env["PYTHONPATH"]
                                                    if env.get("PYTHONPATH") else "")
        # Its own session: whatever it forks is killed with it, answer or not.
        p = subprocess.Popen([self.python, "-m", "flightsw", "selftest"], env=env,
                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=folder,
                             start_new_session=True)
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            kill_group(p)
            p.communicate()
            return {"ok": False, "exit": None, "detail": f"no answer in {timeout:g} s"}
        finally:
            kill_group(p)
        detail = (out.strip() or err.strip())[-2000:]
        return {"ok": p.returncode == 0, "exit": p.returncode, "detail": detail}

    # -- the tree of a release: what was installed is what runs ----------------------

    def tree_digest(self, release: str | Path) -> str:
        """sha256 over every file of a release's ``site`` (relative path, mode, size,
        content), in order: taken at install, before any of its code has run."""
        folder = (release if isinstance(release, Path) else self.dir / release) / "site"
        return tree_digest(folder)

    def verify(self, release: str) -> str | None:
        """None if ``release`` is as it was installed; else what differs (a release's
        code runs as the daemon's user, and could have written into another)."""
        want = self._trees.get(release)
        if want is None:
            try:
                want = json.loads((self.dir / release / "release.json").read_text()).get(
                    "tree_sha256")
            except (OSError, ValueError):
                want = None
            if want is None:
                return None              # installed before the digest was kept: trusted
            self._trees[release] = want
        got = self.tree_digest(release)
        if got != want:
            return (f"release {release} changed since it was installed (tree sha256 "
                    f"{got[:12]}..., installed {want[:12]}...)")
        return None

    def switch(self, release: str) -> None:
        """Point ``current`` at ``release``, atomically."""
        with self._lock:
            if not (self.dir / release / "release.json").is_file() and \
                    not (self.dir / release / "site").is_dir():
                raise ReleaseError(f"no release {release!r}")
            tmp = self.root / ".current.tmp"
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            os.symlink(Path("releases") / release, tmp)
            os.replace(tmp, self.current_link)

    def _rollback_target(self, releases: list[dict] | None = None) -> str | None:
        cur = self.current()
        ids = [r["id"] for r in (self.list() if releases is None else releases)
               if r["selftest"]["ok"]]
        if cur not in ids or ids.index(cur) == 0:
            older = [i for i in ids if i != cur]
            return older[-1] if older else None
        return ids[ids.index(cur) - 1]

    def rollback(self) -> str:
        """Back to the release installed before current that passed its selftest."""
        with self._lock:
            target = self._rollback_target()
            if target is None:
                raise ReleaseError("no earlier release that passed its selftest")
            self.switch(target)
            return target


def _write_synced(path: Path, text: str) -> None:
    """``path`` holds ``text`` on the disk, not only in the page cache (a power loss
    right after a deploy must not leave an empty record)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        data = text.encode()
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def tree_digest(folder: Path) -> str:
    """sha256 over every file under ``folder``: relative path, mode, size, contents."""
    h = hashlib.sha256()
    base = str(folder)
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames.sort()
        for fn in sorted(filenames):
            path = os.path.join(dirpath, fn)
            st = os.lstat(path)
            h.update(os.path.relpath(path, base).encode() + b"\0")
            h.update(f"{st.st_mode:o} {st.st_size}\0".encode())
            if stat.S_ISREG(st.st_mode):
                with open(path, "rb") as f:
                    for block in iter(lambda: f.read(1 << 20), b""):
                        h.update(block)
    return h.hexdigest()


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the process group ``proc`` leads (``start_new_session``): what it forked
    goes with it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
