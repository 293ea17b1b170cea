"""Fuzz: every command of the platform daemon (flightsw.service.daemon: REQUESTS, check_request,
PlatformDaemon._answer), in-process, ``fuzz_n`` requests per command (``--fuzz N``),
and as many unknown commands.

One test case per command: ``fuzz_n`` requests of that command, and besides them
(three in ten of the calls) the commands that give it something to act on
(deploy_begin before deploy_chunk, run_start before abort, ...). Each request is made
by ``random.Random(SEED * 1_000_003 + i)`` from the case's own stream, so a case
reproduces whole; it is a valid one (fields as REQUESTS takes them, aimed at what
exists: the logs, the live uploads, the run in progress), or one with fields replaced
by values of every msgpack type (nil, bools, ints up to 2^64 - 1 and down to -2^63,
floats with inf, nan, -0.0, bytes up to past a chunk, str with NUL, newline, '..',
'/', names of 96 and 97 characters, nested lists and maps, ext, timestamps), fields
missing, extra fields, an ``id`` of any type; passed through msgpack as the link
delivers it. Run names aim at: logs a, b, c (c longer than a chunk); ``evil``, a
symbolic link to a folder outside the root holding evil.fswlog; ``linked``, whose
log is a symbolic link to a secret outside; ``hard``, whose log is a hard link to a
file outside; ``fifo``, whose log is a FIFO; ``nolog``, a run with its exit record
and no log; ``damaged``, an empty exit record; runs this test started; and now and
then run b itself swapped for a symbolic link to a folder outside (and back).

Stubbed, and why: ``asyncio.create_subprocess_exec`` (the only way cmd_run_start can
start a process: ``flightsw run``; valves-off is never reached from a command; the
stub records the command and returns a FakeProc that never runs: no flight), the
daemon's ``_supervise`` (it would watch that FakeProc on the clock and then run
valves-off; the test plays the supervisor: it marks the run ready or its loop ended
through Run.on_status, and ends it with the daemon's own _keep_exit), the FakeProc's
``send_signal`` (cmd_abort's only effect on a process, through _signal: recorded,
never sent), and ``daemon.releases.install`` (records its calls and does what the
real one does first, the sha256 check; no wheel is unpacked or selftested).

Asserted: _answer never raises; every answer is a dict with a bool ``ok``, packs into
msgpack as Link.send will (use_bin_type), and a refusal has a non-empty ``error``
string; a request check_request refuses is answered "bad_request" and counted once,
an unknown command "unknown_command" and not counted, any other request is never
answered either; ``internal_errors`` stays 0; nothing outside the daemon's root
changes (the folder beside it, with the secret, is compared byte for byte before and
after); log_read returns only bytes of a, b or c, exactly the slice asked for, and
log_info their exact size and sha256, logs exactly them; log_delete deletes only
those, never through a link; run_info gives each record as written; run_start
starts (in the stub) exactly the valid requests when no run is in progress, writes
its folder whole (config.toml, request.json as documented) and leaves nothing of a
refused one; abort signals only a run in progress, SIGUSR1 once, and only when the
run is ready and its loop not ended; rollback flips between the two good releases;
install is only ever called for an upload whose bytes are exactly the chunks the
daemon accepted and whose size is what deploy_begin announced, with its name and
sha256 (a wrong sha256 is refused, by the stub as by install); deploy_chunk's
bookkeeping matches a model of the uploads (offsets, sizes, the oldest of three
dropped).

Found (xfail, see BUGS): a run_start whose configuration nests arrays or tables
deeply (``a = [[[...]]]``, 3000 deep, 6 KB) makes tomllib raise RecursionError,
which flightsw/schema.py ``_parse_toml`` does not turn into a ConfigError: the
command answers "internal" and counts an internal error. And (a test of its own,
test_an_answer_always_fits_the_link) a run whose child printed a summary with an
integer past 64 bits leaves answers (status, run_info) the link cannot send.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import json
import math
import os
import random
import re
import shutil
import signal
import time
import tomllib
from pathlib import Path

import msgpack
import pytest

from flightsw.service import daemon as daemon_module
from flightsw.config import default_config_text
from flightsw.service.daemon import (CHUNK, REQUESTS, BadRequest, PlatformDaemon, Run, check_request,
                             load_daemon_config)
from flightsw.service.link import Link, new_key
from flightsw.service.releases import ReleaseError

SEED = 20240615
UNKNOWN = "(unknown)"
COMMANDS = sorted(REQUESTS) + [UNKNOWN]
LOGS = {"a": 1000, "b": 70_000, "c": CHUNK + 5000}
PLANTED = ("evil", "linked", "hard", "fifo", "nolog", "damaged")
POOL = [f"r{k}" for k in range(24)]               # names of runs the test starts
RELEASES = ("0.1.0-aaaaaaaaaaaa", "0.1.0-bbbbbbbbbbbb")
FAKE_PID = (1 << 22) + 4242       # above PID_MAX_LIMIT: no process can have it
HELPERS = {
    "abort": ["run_start", "status"],
    "deploy_begin": ["deploy_chunk", "deploy_commit"],
    "deploy_chunk": ["deploy_begin", "deploy_begin", "deploy_commit"],
    "deploy_commit": ["deploy_begin", "deploy_chunk", "deploy_chunk", "deploy_chunk"],
    "log_delete": ["logs", "run_start", "abort"],
    "log_info": ["log_delete", "run_start"],
    "log_read": ["log_delete", "run_start"],
    "logs": ["log_delete", "run_start"],
    "rollback": ["run_start", "abort"],
    "run_info": ["run_start", "abort"],
    "run_start": ["abort", "status"],
    "status": ["run_start", "abort"],
}
BUGS = {
    "unsendable": "flightsw/service/daemon.py: _finish_run keeps the child's JSON summary as it is "
                  "(exit.json, last_run); an integer in it past 64 bits (JSON has no limit) "
                  "makes every later status, and run_info of that run, an answer msgpack "
                  "cannot pack: Link.send raises OverflowError, which _serve_client (line "
                  "600) does not catch, so the connection dies without an answer",
    "deep-config": "flightsw/schema.py _parse_toml catches TOMLDecodeError and "
                   "ValueError but not the RecursionError tomllib raises on a deeply nested "
                   "array or inline table, so daemon.cmd_run_start lets it out to _answer: "
                   "answered 'internal', internal_errors counted (should be a ConfigError, "
                   "refused like any bad configuration)",
}


# -- what the daemon acts on: a root, a folder beside it, the stubs -----------------------

class FakeProc:
    """What cmd_run_start gets instead of a child: it never runs. send_signal records."""

    def __init__(self, bench, name: str):
        self.pid = FAKE_PID
        self.returncode = None
        self.bench = bench
        self.name = name
        self.serial = len(bench.spawns)         # run names come back; runs do not

    def send_signal(self, sig: int) -> None:
        self.bench.signals.append((self.serial, sig))


class Upload:
    """An upload as deploy_begin announced it (size, sha256, name), the bytes the test
    means to send (``blob``), the bytes the daemon took (``sent``)."""

    def __init__(self, size: int, sha: str, name: str, blob: bytes, selftest_ok: bool):
        self.size, self.sha, self.name, self.blob = size, sha, name, blob
        self.selftest_ok = selftest_ok
        self.sent = bytearray()


class Bench:
    def __init__(self, base: Path, monkeypatch):
        self.base = base
        self.root = base / "root"
        self.runs = self.root / "runs"
        self.outside = base / "outside"
        rng = random.Random(SEED)
        self.outside.mkdir()
        (self.outside / "secret.txt").write_text("the lab's wifi password\n")
        (self.outside / "evil.fswlog").write_bytes(b"not yours " * 50)
        (self.outside / "b.fswlog").write_bytes(b"not b " * 50)
        (self.outside / "hardlinked.fswlog").write_bytes(b"hard " * 50)
        self.logs = {n: rng.randbytes(size) for n, size in LOGS.items()}
        self.exits: dict[str, object] = {}         # run -> its record, as run_info gives it
        self.runs.mkdir(parents=True)
        for n in self.logs:
            self.restore(n)
        self.exits["a"] = {"run": "a", "exit": 0, "ended_unix": 1.0, "summary": {"x": 1.5}}
        (self.runs / "a" / "exit.json").write_text(json.dumps(self.exits["a"]))
        (self.runs / "evil").symlink_to(self.outside)
        (self.runs / "linked").mkdir()
        (self.runs / "linked" / "linked.fswlog").symlink_to(self.outside / "secret.txt")
        (self.runs / "hard").mkdir()
        os.link(self.outside / "hardlinked.fswlog", self.runs / "hard" / "hard.fswlog")
        (self.runs / "fifo").mkdir()
        os.mkfifo(self.runs / "fifo" / "fifo.fswlog")
        (self.runs / "nolog").mkdir()
        self.exits["nolog"] = {"run": "nolog", "exit": 1, "ended_unix": 2.0, "summary": None}
        (self.runs / "nolog" / "exit.json").write_text(json.dumps(self.exits["nolog"]))
        (self.runs / "damaged").mkdir()
        (self.runs / "damaged" / "exit.json").write_bytes(b"")
        for i, rid in enumerate(RELEASES):
            d = self.root / "releases" / rid
            d.mkdir(parents=True)
            (d / "release.json").write_text(json.dumps(
                {"id": rid, "selftest": {"ok": True}, "installed_utc": f"2024-01-0{i + 1}"}))
        os.symlink(Path("releases") / RELEASES[1], self.root / "current")
        self.current = RELEASES[1]
        kf = base / "key"
        kf.write_text(new_key().hex() + "\n")
        kf.chmod(0o600)
        (base / "daemon.toml").write_text(
            f'[daemon]\nname = "red"\nlisten = "127.0.0.1"\nport = 1\nkey_file = "{kf}"\n'
            f'root = "{self.root}"\nrealtime = false\nqualify = false\n'
            f"release_max_bytes = {1 << 20}\n")
        self.swapped = False
        self.before = snapshot(base, skip=self.root)
        self._sigusr1 = signal.getsignal(signal.SIGUSR1)
        self.daemon = PlatformDaemon(load_daemon_config(base / "daemon.toml"))
        d = self.daemon
        self.spawns: list[tuple] = []
        self.signals: list[tuple[int, int]] = []     # (FakeProc.serial, signal)
        self.supervised: list[str] = []
        self.installs: list[dict] = []
        self.violations: list[str] = []
        self.uploads: dict[str, Upload] = {}
        self.kept: list[str] = []          # ended runs whose folders stay, oldest first
        self.spawn_failed: list[bool] = []
        fork = random.Random(SEED + 1)

        async def spawn(*argv, **kw):
            # the stand-in for the child: recorded, never started; one in ten refused as
            # a full process table would (cmd_run_start must then leave nothing behind)
            self.spawns.append((argv, kw))
            if list(argv[1:4]) != ["-m", "flightsw", "run"]:
                self.violations.append(f"a process other than a run: {argv}")
                raise OSError(errno.EPERM, "not in this test")
            self.spawn_failed.append(fork.random() < 0.1)
            if self.spawn_failed[-1]:
                raise OSError(errno.EAGAIN, "stub: fork refused")
            return FakeProc(self, argv[argv.index("--run-id") + 1])

        async def supervise(run):
            self.supervised.append(run.name)

        def install(path, name, sha256):
            data = Path(path).read_bytes()
            up = self.uploads.get(Path(path).stem)
            self.installs.append({"upload": Path(path).stem, "size": len(data)})
            if up is None:
                self.violations.append(f"install of {path}: not an upload the daemon "
                                       f"announced and still holds")
            elif (len(data) != up.size or data != bytes(up.sent) or name != up.name
                  or sha256 != up.sha):
                self.violations.append(f"install of {path}: {len(data)} bytes of "
                                       f"{up.size} announced, the chunks sent "
                                       f"{'matched' if data == bytes(up.sent) else 'differ'}")
            digest = hashlib.sha256(data).hexdigest()
            if digest != sha256:           # what the real install does before anything
                raise ReleaseError(f"sha256 {digest[:16]}... does not match {sha256[:16]}...")
            return {"id": f"0.2.0-{digest[:12]}", "selftest": {"ok": up.selftest_ok if up
                                                               else False}, "pruned": []}

        monkeypatch.setattr(daemon_module.asyncio, "create_subprocess_exec", spawn)
        monkeypatch.setattr(d, "_supervise", supervise)
        monkeypatch.setattr(d.releases, "install", install)
        self.fds = len(os.listdir("/proc/self/fd"))

    def restore(self, name: str) -> None:
        """A log of the test's, put (back) in place."""
        (self.runs / name).mkdir()
        (self.runs / name / f"{name}.fswlog").write_bytes(self.logs[name])
        if name in self.exits:
            (self.runs / name / "exit.json").write_text(json.dumps(self.exits[name]))

    def swap_b(self) -> None:
        """Run b swapped for a symbolic link to a folder outside (a race won), or back."""
        b = self.runs / "b"
        if not self.swapped and b.is_dir() and not b.is_symlink():
            os.rename(b, self.base / "b.real")
            b.symlink_to(self.outside)
            self.swapped = True
        elif self.swapped:
            b.unlink()
            os.rename(self.base / "b.real", b)
            self.swapped = False

    def readable(self) -> set[str]:
        """The runs whose logs may be served."""
        return {n for n in self.logs if not (n == "b" and self.swapped)}

    def end_run(self, rng: random.Random) -> None:
        """The supervisor's part: the run ends, its record kept by the daemon's own code."""
        d = self.daemon
        run = d.run
        asyncio.get_running_loop().remove_reader(run.status_fd)
        os.close(run.status_fd)
        info = {"run": run.name, "exit": rng.choice([0, 1, -9]), "ended_unix": 3.0,
                "valves_off": True}
        d._keep_exit(run.name, info)
        self.exits[run.name] = info
        d.run = None
        self.kept.append(run.name)
        if rng.random() < 0.7 or len(self.kept) > 6:     # a folder cleared: its name free
            gone = self.kept.pop(-1 if self.kept[-1] == run.name and len(self.kept) <= 6
                                else 0)
            shutil.rmtree(self.runs / gone)
            self.exits.pop(gone)

    def close(self) -> None:
        d = self.daemon
        if d.run is not None:          # a case that failed half-way
            try:
                os.close(d.run.status_fd)
            except OSError:
                pass
        d._reserve.release()
        os.close(d._runs_fd)
        signal.signal(signal.SIGUSR1, self._sigusr1)
        if self.swapped:
            self.swap_b()


def snapshot(top: Path, skip: Path) -> dict:
    """Every file, folder and link under ``top`` but ``skip``: sha256, "dir", target."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(top):
        if Path(dirpath) == skip or skip in Path(dirpath).parents:
            continue
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            if p == skip:
                continue
            st = os.lstat(p)
            if p.is_symlink():
                out[str(p)] = "-> " + os.readlink(p)
            elif p.is_file():
                out[str(p)] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_mode,
                               st.st_nlink)
            else:
                out[str(p)] = ("dir", st.st_mode)
    return out


@pytest.fixture
def bench(tmp_path, monkeypatch):
    b = Bench(tmp_path, monkeypatch)
    yield b
    b.close()


# -- requests --------------------------------------------------------------------------------

_INTS = [0, 1, -1, 2, 255, 256, 1000, CHUNK, CHUNK + 1, 256 << 20, (256 << 20) + 1, 2 ** 31,
         2 ** 32 - 1, 2 ** 32, 2 ** 63 - 1, 2 ** 63, -2 ** 63, 2 ** 64 - 1]
_FLOATS = [0.0, -0.0, 1.0, 0.5, 1e-300, 86400.0, 86400.5, 1e308, math.inf, -math.inf,
           math.nan, 1000.0]
_STRS = ["", "a", "b", "c", "evil", "linked", "hard", "fifo", "nolog", "damaged", "r0", ".",
         "..", "../outside", "a/../b", "/etc/passwd", "a\x00", "a\n", "\x00", "runs", "a.",
         "-a", "A" * 96, "A" * 97, "\u00e9", "status", "pd", "sac", "0" * 16, "f" * 64,
         "x.whl", "flightsw-0.2.0-py3-none-any.whl", "../x.whl", "a\u2028b"]


def value(rng: random.Random, depth: int = 0):
    k = rng.randrange(13 if depth < 2 else 9)
    if k == 0:
        return None
    if k == 1:
        return rng.random() < 0.5
    if k == 2:
        return rng.choice(_INTS)
    if k == 3:
        return rng.randint(-2 ** 63, 2 ** 64 - 1)
    if k == 4:
        return rng.choice(_FLOATS)
    if k == 5:
        return rng.choice(_STRS)
    if k == 6:
        return rng.randbytes(rng.choice([0, 1, 16, 100]))
    if k == 7:
        return msgpack.ExtType(rng.randrange(128), rng.randbytes(rng.randrange(8)))
    if k == 8:
        return msgpack.Timestamp(rng.randrange(2 ** 32), 0)
    if k == 9:
        return [value(rng, depth + 1) for _ in range(rng.randrange(4))]
    if k == 10:
        return {rng.choice(["run", "cmd", "", "x", "\x00"]): value(rng, depth + 1)
                for _ in range(rng.randrange(3))}
    if k == 11:
        return bytes(CHUNK + 1) if rng.random() < 0.1 else rng.randbytes(rng.randrange(300))
    return "x" * rng.choice([64, 65, 128, 129, 200, 201])


_CONFIG = default_config_text()


def config_text(rng: random.Random, deep: bool) -> tuple[str, bool]:
    """A run's configuration, and whether it is the shipped one (known valid); nested
    deeply only if ``deep`` (the run_start case: see BUGS)."""
    k = rng.randrange(10)
    if k == 7 and not deep:
        k = 0
    if k < 5:
        return _CONFIG if k else _CONFIG + "\n# a comment\n", True
    if k == 5:                                      # a line dropped or changed
        lines = _CONFIG.splitlines()
        j = rng.randrange(len(lines))
        lines[j] = rng.choice(["", "x = 1", "[nope]", lines[j] + "0", "= ="])
        return "\n".join(lines), False
    if k == 6:
        if rng.random() < 0.03:                     # past the limit, or just at it
            return "#" * ((1 << 20) + rng.choice([0, 1])), False
        return rng.choice(["", "a = 1", "[run]\nduration_s = -1", "\x00", "[[[", "a = 1e999",
                           "a = " + "9" * 5000]), False
    if k == 7:                                      # nested deeply
        d = rng.choice([100, 3000])
        return rng.choice(["a = " + "[" * d + "]" * d, "a = " + "{b = " * d + "1" + "}" * d]), \
            False
    if k == 8:
        return rng.randbytes(rng.randrange(200)).decode("latin-1"), False
    return _CONFIG.replace("duration_s", "duration_s = 5.0\n#", 1), False


def run_name(rng: random.Random, bench: Bench) -> str:
    r = rng.random()
    d = bench.daemon
    if r < 0.35:
        return rng.choice(sorted(LOGS))
    if r < 0.55:
        return rng.choice(PLANTED)
    if r < 0.7 and d.run is not None:
        return d.run.name
    if r < 0.85:
        return rng.choice(POOL)
    return rng.choice(["missing", "A" * 96, "a..", "b.fswlog", "Z9._-"])


def valid(cmd: str, rng: random.Random, bench: Bench, deep: bool = False) -> tuple[dict, dict]:
    """A request check_request takes, and what the test means by it."""
    req = {"cmd": cmd}
    note = {}
    if cmd == "deploy_begin":
        size = rng.choice([1, 100, 5000, CHUNK, CHUNK + 1, rng.randint(1, 20000)])
        blob = rng.randbytes(size)
        sha = hashlib.sha256(blob).hexdigest() if rng.random() < 0.8 else \
            rng.randbytes(32).hex()
        announced = size if rng.random() < 0.95 else rng.choice([256 << 20, 200 << 20])
        req.update(name=rng.choice(["flightsw-0.2.0-py3-none-any.whl", "a.whl", "..whl"]),
                   size=announced, sha256=sha)
        note["upload"] = Upload(announced, sha, req["name"], blob, rng.random() < 0.7)
    elif cmd == "deploy_chunk":
        live = list(bench.uploads)
        uid = rng.choice(live) if live and rng.random() < 0.9 else rng.randbytes(8).hex()
        up = bench.uploads.get(uid)
        have = len(up.sent) if up else 0
        offset = have if rng.random() < 0.85 else rng.choice([0, have + 1, max(0, have - 1),
                                                              256 << 20])
        if up and rng.random() < 0.9:
            step = rng.choice([1, 1000, 4096, CHUNK, rng.randint(1, 30000)])
            data = up.blob[offset:offset + step] if rng.random() < 0.9 else \
                rng.randbytes(min(step, max(0, len(up.blob) - offset)))
            if rng.random() < 0.05:
                data = data + b"x"                  # one byte past what was announced
        else:
            data = rng.randbytes(rng.randrange(100))
        req.update(upload=uid, offset=offset, data=data)
    elif cmd == "deploy_commit":
        live = list(bench.uploads)
        req["upload"] = rng.choice(live) if live and rng.random() < 0.9 else \
            rng.randbytes(8).hex()
    elif cmd == "run_start":
        taken = set(bench.kept) | ({bench.daemon.run.name} if bench.daemon.run else set())
        free = [n for n in POOL if n not in taken]
        req["run"] = rng.choice(free) if free and rng.random() < 0.7 else run_name(rng, bench)
        req["config"], note["good_config"] = config_text(rng, deep)
        for k, v in (("controller", lambda: rng.choice(["pd", "sac"])),
                     ("duration", lambda: rng.choice([1, 0.5, 86400, 60.0, 1e-9])),
                     ("scenario", lambda: rng.choice(["", "circle", "a b c", "x" * 128])),
                     ("token", lambda: rng.choice([0, 1, 2 ** 32 - 1]))):
            if rng.random() < 0.4:
                req[k] = v()
    elif cmd == "clock":
        if rng.random() < 0.8:
            req["t0"] = rng.choice([time.time(), 0, -1.5, 1e300, 2 ** 63 - 1])
    elif cmd in ("run_info", "log_info", "log_delete", "log_read"):
        req["run"] = run_name(rng, bench)
        if cmd == "log_read":
            if rng.random() < 0.7:
                size = len(bench.logs.get(req["run"], b""))
                req["offset"] = rng.choice([0, 1, 999, 1000, 1001, CHUNK, size, size + 1,
                                            rng.randrange(size + 2), 2 ** 63 - 1])
            if rng.random() < 0.7:
                req["length"] = rng.choice([1, 7, 1000, CHUNK, rng.randint(1, CHUNK)])
    if rng.random() < 0.2:
        req["id"] = rng.choice([0, 7, -2 ** 63, 2 ** 63 - 1, "x", "a" * 64])
    return req, note


def mutated(req: dict, rng: random.Random) -> dict:
    req = dict(req)
    fields = list(REQUESTS.get(req.get("cmd"), {})) + ["id", "extra"]
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        j = rng.randrange(10)
        key = rng.choice(fields)
        if j < 6:
            req[key] = value(rng)
        elif j < 8:
            req.pop(key, None)
        elif j == 8:
            req[rng.choice(["x", "", "run ", "\x00", "Run", "CMD"])] = value(rng)
        else:
            cmd = req.get("cmd")
            req["cmd"] = rng.choice([value(rng), "Status", (cmd + " ") if type(cmd) is str
                                     else "status "])
    return req


def unknown(rng: random.Random) -> dict:
    cmd = rng.choice([None, "", "Status", "cmd_status", "_answer", "__init__", "serve",
                      "run", "internal", "status ", "deploy", b"status", ["status"],
                      {"cmd": "status"}, 1, True, 2.5, "\x00", "log_read\n",
                      rng.choice(sorted(REQUESTS)).upper()])
    req = {"cmd": cmd} if rng.random() < 0.9 else {}
    for _ in range(rng.randrange(3)):
        req[rng.choice(["run", "id", "x"])] = value(rng)
    return req


def wire(req: dict) -> dict:
    """The request as Link.recv hands it over: through msgpack."""
    return msgpack.unpackb(msgpack.packb(req, use_bin_type=True), raw=False)


# -- the test -----------------------------------------------------------------------------------

def classify(req: dict):
    try:
        cmd, fields = check_request(req)
    except LookupError:
        return "unknown", None, None
    except BadRequest as exc:
        assert str(exc).startswith(f"{req['cmd']}: ") and "expected" in str(exc)
        return "bad", req["cmd"], None
    return "ok", cmd, fields


_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,95}")
_MIB = 1 << 20
# the fields each command takes, stated again from daemon.py's docstring and table (not
# taken from REQUESTS): a weakened check_request is caught here, not only by its effects
FIELDS = {
    "status": {}, "ping": {}, "releases": {}, "rollback": {}, "abort": {}, "logs": {},
    "clock": {"t0": (False, lambda v: type(v) in (int, float) and math.isfinite(v))},
    "deploy_begin": {
        "name": (True, lambda v: type(v) is str and re.fullmatch(r"[A-Za-z0-9_.+!-]{1,200}"
                                                                 r"\.whl", v)),
        "size": (True, lambda v: type(v) is int and 0 < v <= 256 * _MIB),
        "sha256": (True, lambda v: type(v) is str and re.fullmatch(r"[0-9a-f]{64}", v))},
    "deploy_chunk": {
        "upload": (True, lambda v: type(v) is str and re.fullmatch(r"[0-9a-f]{16}", v)),
        "offset": (True, lambda v: type(v) is int and 0 <= v <= 256 * _MIB),
        "data": (True, lambda v: type(v) is bytes and len(v) <= 256 * 1024)},
    "deploy_commit": {
        "upload": (True, lambda v: type(v) is str and re.fullmatch(r"[0-9a-f]{16}", v))},
    "run_start": {
        "run": (True, lambda v: type(v) is str and _NAME.fullmatch(v)),
        "config": (True, lambda v: type(v) is str and len(v) <= _MIB),
        "controller": (False, lambda v: type(v) is str and v in ("pd", "sac")),
        "duration": (False, lambda v: type(v) in (int, float) and math.isfinite(v)
                     and 0 < v <= 86400),
        "scenario": (False, lambda v: type(v) is str and len(v) <= 128 and v.isprintable()),
        "token": (False, lambda v: type(v) is int and 0 <= v < 2 ** 32)},
    "log_read": {
        "run": (True, lambda v: type(v) is str and _NAME.fullmatch(v)),
        "offset": (False, lambda v: type(v) is int and 0 <= v < 2 ** 63),
        "length": (False, lambda v: type(v) is int and 0 < v <= 256 * 1024)},
}
for _c in ("run_info", "log_info", "log_delete"):
    FIELDS[_c] = {"run": FIELDS["log_read"]["run"]}


def check_fields(cmd: str, req: dict, fields: dict) -> None:
    """What check_request let through is what the table above says, envelope too."""
    assert set(FIELDS) == set(REQUESTS) and cmd in FIELDS
    if "id" in req:
        v = req["id"]
        assert (type(v) is int and -2 ** 63 <= v < 2 ** 63) or (type(v) is str
                                                                and len(v) <= 64), v
    assert fields == {k: req[k] for k in FIELDS[cmd] if k in req}
    for k, (required, ok) in FIELDS[cmd].items():
        if k in fields:
            assert ok(fields[k]), f"{cmd}: {k} = {_short(fields[k])} let through"
        else:
            assert not required, f"{cmd}: {k} missing, let through"
        if k == "run" and k in fields:
            v = fields[k]
            assert "/" not in v and not v.startswith(".") and "\x00" not in v


class Case:
    def __init__(self, bench: Bench, command: str, n: int):
        self.b = bench
        self.command = command
        self.n = n
        self.failures: list[str | None] = []
        self.known: dict[str, list[str]] = {}
        self.counts = {"fed": 0, "answered_ok": 0, "refused": 0, "bad_request": 0,
                       "unknown": 0, "helpers": 0}

    def fail(self, text: str) -> None:
        self.failures.append(text if len(self.failures) < 5 else None)

    async def run(self) -> None:
        b = self.b
        i = 0
        while self.counts["fed"] < self.n:
            rng = random.Random(SEED * 1_000_003 + COMMANDS.index(self.command) * 10 ** 7 + i)
            i += 1
            # the supervisor's part, now and then: the run is ready, its loop ends, it ends
            d = b.daemon
            if d.run is not None:
                r = rng.random()
                if r < 0.2:                    # as _read_status does with the pipe's bytes
                    d.run.on_status(b"R")
                    d._deliver_abort(d.run)
                elif r < 0.25:
                    d.run.on_status(b"E")
                elif r < 0.35:
                    b.end_run(rng)
            if rng.random() < 0.01:
                b.swap_b()
            helper = self.command in HELPERS and rng.random() < 0.3
            cmd = rng.choice(HELPERS[self.command]) if helper else self.command
            if cmd == UNKNOWN:
                req, note = unknown(rng), {}
            else:
                req, note = valid(cmd, rng, b, deep=not helper)
                if rng.random() < (0.55 if not helper else 0.1):
                    original = req
                    req = mutated(req, rng)
                    if req.get("config") != original.get("config"):
                        note["good_config"] = False
            req = wire(req)
            if helper:
                self.counts["helpers"] += 1
            else:
                self.counts["fed"] += 1
            try:
                await self.one(i, req, note)
            except Exception as exc:
                self.fail(f"request {i - 1} {_short(req)}: {type(exc).__name__}: "
                          f"{str(exc)[:300]}")
        if b.daemon.run is not None:
            b.end_run(random.Random(0))

    async def one(self, i: int, req: dict, note: dict) -> None:
        b, d = self.b, self.b.daemon
        kind, cmd, fields = classify(req)
        bad0, int0, sig0, spawn0 = d.bad_requests, d.internal_errors, len(b.signals), \
            len(b.spawns)
        run0 = d.run
        # (an abort escalates whatever the child said on its pipe: "E" included)
        ready0 = run0 is not None and run0.ready_at is not None and run0.abort_at is None
        committing = b.uploads.get(req.get("upload")) if kind == "ok" and \
            cmd == "deploy_commit" else None
        existed = {n: os.path.lexists(b.runs / n) for n in (req.get("run"),)
                   if type(n) is str and kind == "ok"}
        free = shutil.disk_usage(b.root / "uploads").free
        resp = await d._answer(req)
        assert type(resp) is dict and type(resp.get("ok")) is bool, f"answer {resp!r:.200}"
        msgpack.packb(resp, use_bin_type=True)           # what Link.send does with it
        if not resp["ok"]:
            assert type(resp.get("error")) is str and resp["error"].strip(), resp
            self.counts["refused"] += 1
        else:
            self.counts["answered_ok"] += 1
        if d.internal_errors != int0:
            if cmd == "run_start" and _deep(req["config"]):
                self.known.setdefault("deep-config", []).append(_short(req))
                assert resp.get("code") == "internal"
                assert not os.path.lexists(b.runs / req["run"]) or existed[req["run"]]
                return
            raise AssertionError(f"internal error: {resp}")
        if kind == "unknown":
            self.counts["unknown"] += 1
            assert resp == {"ok": False, "code": "unknown_command",
                            "error": resp["error"]} and d.bad_requests == bad0
            assert resp["error"].startswith("unknown command ")
            return
        if kind == "bad":
            self.counts["bad_request"] += 1
            assert resp["ok"] is False and resp.get("code") == "bad_request", resp
            assert d.bad_requests == bad0 + 1
            assert len(b.spawns) == spawn0 and len(b.signals) == sig0
            return
        assert d.bad_requests == bad0 and resp.get("code") not in ("bad_request",
                                                                   "unknown_command"), resp
        check_fields(cmd, req, fields)
        await getattr(self, f"after_{cmd}")(fields, resp, note, run0=run0, ready0=ready0,
                                            sig0=sig0, spawn0=spawn0, existed=existed,
                                            committing=committing, free=free)
        assert len(b.signals) == sig0 or cmd == "abort", "a signal from another command"
        assert len(b.spawns) == spawn0 or cmd == "run_start", "a process from another command"

    # -- each command's answer, against what the test knows ---------------------------------

    async def after_ping(self, f, resp, note, **_):
        assert resp == {"ok": True, "platform": "red"}

    async def after_clock(self, f, resp, note, **_):
        # the receipt and the answer on the capture clock (no offset injected here)
        assert resp["ok"] is True and set(resp) == {"ok", "t1", "t2"} | set(f), resp
        assert type(resp["t1"]) is float and resp["t1"] <= resp["t2"] <= time.time()
        assert resp.get("t0") == f.get("t0")

    async def after_status(self, f, resp, note, **_):
        d = self.b.daemon
        assert resp["ok"] and resp["platform"] == "red"
        assert resp["state"] == ("running" if d.run else "idle")
        assert resp["bad_requests"] == d.bad_requests
        assert resp["internal_errors"] == d.internal_errors == sum(map(len, self.known.values()))
        assert resp["release"] == self.b.current
        if d.run:
            assert resp["run"]["run"] == d.run.name and resp["run"]["pid"] == FAKE_PID
            assert resp["run"]["ready"] == (d.run.ready_at is not None)

    async def after_releases(self, f, resp, note, **_):
        assert resp["ok"] and resp["current"] == self.b.current
        assert [r["id"] for r in resp["releases"]] == list(RELEASES)

    async def after_rollback(self, f, resp, note, run0, **_):
        if run0 is not None:
            assert resp == {"ok": False, "code": "busy", "error": "a run is in progress"}
            return
        other = RELEASES[0] if self.b.current == RELEASES[1] else RELEASES[1]
        assert resp == {"ok": True, "current": other}
        self.b.current = other
        assert os.readlink(self.b.root / "current") == str(Path("releases") / other)

    async def after_abort(self, f, resp, note, run0, ready0, sig0, **_):
        b = self.b
        if run0 is None:
            assert resp == {"ok": False, "error": "no run in progress", "code": "no_run"}
            assert len(b.signals) == sig0
            return
        assert resp == {"ok": True, "run": run0.name, "delivered": run0.ready_at is not None}
        assert run0.abort_at is not None
        new = b.signals[sig0:]
        # SIGUSR1, once, only to a run that is ready, not ended, not aborted before
        assert new == ([(run0.proc.serial, signal.SIGUSR1)] if ready0 else []), new
        assert sum(1 for n, _ in b.signals if n == run0.proc.serial) <= 1

    async def after_logs(self, f, resp, note, **_):
        b = self.b
        got = [(e["run"], e["size"]) for e in resp["logs"]]
        assert got == sorted((n, len(b.logs[n])) for n in b.readable()), got
        assert not any(e["running"] for e in resp["logs"])

    async def after_log_info(self, f, resp, note, **_):
        b, name = self.b, f["run"]
        if name in b.readable():
            blob = b.logs[name]
            assert resp == {"ok": True, "run": name, "size": len(blob),
                            "sha256": hashlib.sha256(blob).hexdigest()}
        else:
            assert resp["ok"] is False, f"log_info of {name}: {resp}"

    async def after_log_read(self, f, resp, note, **_):
        b, name = self.b, f["run"]
        if name in b.readable():
            off, n = f.get("offset", 0), f.get("length", CHUNK)
            if off + n >= 2 ** 63:            # past what pread takes: refused, or nothing
                assert resp["ok"] is False or resp["data"] == b"", resp
                return
            assert resp == {"ok": True, "run": name, "offset": off,
                            "data": b.logs[name][off:off + n]}
        else:
            assert resp["ok"] is False, f"log_read of {name} served {resp!r:.120}"

    async def after_log_delete(self, f, resp, note, run0, **_):
        b, name = self.b, f["run"]
        if name in b.readable():
            assert resp == {"ok": True, "deleted": name}
            assert not os.path.lexists(b.runs / name)
            b.restore(name)                    # back, for the next requests
        else:
            assert resp["ok"] is False, f"log_delete of {name}: {resp}"
            if name in PLANTED or name == "b" or (run0 and name == run0.name):
                assert os.path.lexists(b.runs / name), f"{name} deleted"

    async def after_run_info(self, f, resp, note, run0, **_):
        b, name = self.b, f["run"]
        if run0 is not None and name == run0.name:
            assert resp == {"ok": True, "run": name, "running": True}
        elif name in b.exits:
            assert resp == {"ok": True, "run": name, "running": False, "exit": b.exits[name]}
        elif name == "damaged":
            assert resp["ok"] is False and resp.get("code") == "damaged"
        else:
            assert resp["ok"] is False, resp

    async def after_run_start(self, f, resp, note, run0, spawn0, existed, **_):
        b, d, name = self.b, self.b.daemon, f["run"]
        leftovers = [p.name for p in b.runs.iterdir() if p.name.startswith(".new-")]
        assert not leftovers, leftovers
        if run0 is not None:
            assert resp == {"ok": False, "code": "busy",
                            "error": f"run {run0.name} is in progress"}
        elif existed[name]:
            assert resp == {"ok": False, "error": f"run_start: run {name} exists"}
        elif len(b.spawns) == spawn0 + 1 and b.spawn_failed[-1]:
            assert resp == {"ok": False, "error": "[Errno 11] stub: fork refused"}, resp
        elif note.get("good_config") and resp["ok"] is False:
            raise AssertionError(f"a valid run_start refused: {resp}")
        if not resp["ok"]:
            assert len(b.spawns) == spawn0 + (1 if b.spawn_failed[spawn0:] else 0)
            assert d.run is run0
            assert os.path.lexists(b.runs / name) == existed[name]
            return
        # started, in the stub: the folder whole, the command documented
        assert run0 is None and not existed[name] and len(b.spawns) == spawn0 + 1
        folder = b.runs / name
        assert resp == {"ok": True, "run": name, "pid": FAKE_PID, "release": b.current}
        assert isinstance(d.run, Run) and d.run.name == name and d.run.proc.pid == FAKE_PID
        assert (folder / "config.toml").read_text(encoding="utf-8") == f["config"]
        want = {k: f[k] for k in ("run", "controller", "duration", "scenario", "token")
                if k in f}
        assert json.loads((folder / "request.json").read_text()) == {**want,
                                                                     "release": b.current}
        assert (folder / "pid").read_text() == f"{FAKE_PID}\n"
        argv, kw = b.spawns[-1]
        assert argv[argv.index("--run-id") + 1] == name and kw["cwd"] == folder
        assert argv[argv.index("--config") + 1] == str(folder / "config.toml")
        assert kw["start_new_session"] is True and "--no-realtime" in argv
        await asyncio.sleep(0)                    # the supervisor task's turn
        assert b.supervised[-1] == name

    async def after_deploy_begin(self, f, resp, note, free, **_):
        b = self.b
        if f["size"] + (1 << 20) > free:
            assert resp["ok"] is False and resp["code"] == "disk_full"
            return
        assert resp["ok"] and set(resp) == {"ok", "upload", "chunk"} and resp["chunk"] == CHUNK
        uid = resp["upload"]
        assert len(uid) == 16 and all(c in "0123456789abcdef" for c in uid)
        while len(b.uploads) >= 2:            # the oldest unfinished one goes
            b.uploads.pop(next(iter(b.uploads)))
        up = note.get("upload")
        if up is None or (up.size, up.sha, up.name) != (f["size"], f["sha256"], f["name"]):
            up = Upload(f["size"], f["sha256"], f["name"], b"", False)     # a mutated one
        b.uploads[uid] = up
        self._uploads_on_disk()

    async def after_deploy_chunk(self, f, resp, note, **_):
        b = self.b
        up = b.uploads.get(f["upload"])
        if up is None:
            assert resp == {"ok": False, "error": "deploy_chunk: unknown upload"}
        elif f["offset"] != len(up.sent):
            assert resp == {"ok": False, "have": len(up.sent),
                            "error": f"deploy_chunk: offset {f['offset']}, expected "
                                     f"{len(up.sent)}"}
        elif len(up.sent) + len(f["data"]) > up.size:
            assert resp == {"ok": False, "error": "deploy_chunk: more bytes than announced"}
        else:
            up.sent += f["data"]
            assert resp == {"ok": True, "have": len(up.sent)}
        self._uploads_on_disk()

    async def after_deploy_commit(self, f, resp, note, run0, committing, **_):
        b = self.b
        up = committing
        n_installs = sum(1 for x in b.installs if x["upload"] == f["upload"])
        if up is None:
            assert resp == {"ok": False, "error": "deploy_commit: unknown upload"}
            assert n_installs == 0
            return
        b.uploads.pop(f["upload"])
        size = up.size
        if run0 is not None:
            assert resp == {"ok": False, "error": "a run is in progress", "code": "busy"}
            assert n_installs == 0
        elif len(up.sent) != size:
            assert resp == {"ok": False, "error": f"deploy_commit: {len(up.sent)} of "
                                                  f"{size} bytes received"}
            assert n_installs == 0
        else:
            assert n_installs == 1
            digest = hashlib.sha256(bytes(up.sent)).hexdigest()
            if digest != up.sha:
                assert resp["ok"] is False and "does not match" in resp["error"]
            elif up.selftest_ok:
                assert resp["ok"] is True and resp["release"] == f"0.2.0-{digest[:12]}"
            else:
                assert resp["ok"] is False and resp["code"] == "selftest_failed"
        assert not (b.root / "uploads" / f"{f['upload']}.part").exists()
        self._uploads_on_disk()

    def _uploads_on_disk(self) -> None:
        on_disk = sorted(p.name for p in (self.b.root / "uploads").iterdir())
        assert on_disk == sorted(f"{u}.part" for u in self.b.uploads), on_disk
        for u, up in self.b.uploads.items():
            assert (self.b.root / "uploads" / f"{u}.part").read_bytes() == bytes(up.sent)

    def finish(self) -> None:
        b, d = self.b, self.b.daemon
        if b.swapped:
            b.swap_b()
        assert snapshot(b.base, skip=b.root) == b.before, "something outside the root changed"
        assert sorted(p.name for p in b.root.iterdir()) == [".daemon.lock", "current",
                                                            "releases", "runs", "uploads"]
        for n in LOGS:
            assert (b.runs / n / f"{n}.fswlog").read_bytes() == b.logs[n]
        assert (b.outside / "secret.txt").read_text() == "the lab's wifi password\n"
        assert len(os.listdir("/proc/self/fd")) == b.fds, "descriptors left open"
        assert not b.violations, b.violations[:3]
        assert not self.failures, (f"{len(self.failures)} of {self.n} {self.command} requests "
                                   f"failed ({self.counts}); first: "
                                   + "; ".join(x for x in self.failures if x))
        assert d.internal_errors == sum(len(v) for v in self.known.values())
        c = self.counts
        assert c["fed"] >= self.n and c["refused"]
        if self.command != UNKNOWN:
            assert c["bad_request"] and c["answered_ok"], c
        if self.known:
            pytest.xfail("; ".join(f"{BUGS[k]}: {len(v)} requests, e.g. {v[0]}"
                                   for k, v in self.known.items()))


def _deep(text) -> bool:
    try:
        tomllib.loads(text)
    except RecursionError:
        return True
    except Exception:
        return False
    return False


def _short(req: dict) -> str:
    r = repr(req)
    return r if len(r) <= 160 else r[:157] + "..."


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_answers_and_changes_only_what_it_should(bench, command, fuzz_n):
    case = Case(bench, command, fuzz_n)
    asyncio.run(case.run())
    print(f"\n{command}: {case.counts}, spawns {len(bench.spawns)}, signals "
          f"{len(bench.signals)}, installs {len(bench.installs)}")
    case.finish()


def test_an_answer_always_fits_the_link(bench, monkeypatch):
    """Every answer must pack as Link.send packs it, whatever a run's child printed as
    its summary: a run whose summary holds 2**64 is ended by the daemon's own
    _finish_run (valves-off stubbed: no process), then status and run_info are asked."""
    d = bench.daemon

    async def valves_off(config):
        return {"valves_off": True, "valves_off_attempts": 1}

    class Sink:
        def write(self, data):
            pass

        async def drain(self):
            pass

        def get_extra_info(self, name, default=None):
            return default

    async def main():
        monkeypatch.setattr(d, "_valves_off", valves_off)
        (bench.runs / "big").mkdir()
        r, w = os.pipe()
        os.close(w)
        run = Run("big", bench.runs / "big", FakeProc(bench, "big"), {"run": "big"}, r)
        run.stdout += b'{"ok": true, "ticks": 18446744073709551616}'
        d.run = run
        await d._finish_run(run)
        # the summary the link could not carry is not in the record (its text is kept,
        # as printed, in summary.json)
        assert d.run is None and json.loads((bench.runs / "big" / "exit.json").read_text())[
            "summary"] is None
        assert json.loads((bench.runs / "big" / "summary.json").read_text()) == {
            "ok": True, "ticks": 2 ** 64}
        out = []
        for req in ({"cmd": "status"}, {"cmd": "run_info", "run": "big"}):
            resp = await d._answer(req)
            assert type(resp) is dict and resp["ok"] is True
            try:
                await Link(asyncio.StreamReader(), Sink(), bytes(32), "platform").send(resp)
            except Exception as exc:       # noqa: BLE001 - what the connection would see
                out.append(f"{req['cmd']}: {type(exc).__name__}: {exc}")
        return out

    failed = asyncio.run(main())
    assert d.internal_errors == 0
    if failed:
        pytest.xfail(f"{BUGS['unsendable']} ({'; '.join(failed)})")
