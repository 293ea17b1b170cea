"""MEM-1..6: the memory the real-time set-up locks (flightsw.host.rtsetup).

The first tests fly ``flightsw run`` (poses and valves on loopback, the Bench of
tests/e2e/daemon_kit.py) and ``flightsw bench --loop`` as processes, with the
real-time set-up: what they report (VmLck, VmRSS, the page faults while flying, each
thread's stack) is checked against the bound and against what /proc says of the
process while it flies. They need mlockall to be permitted (root, or a large
LimitMEMLOCK) and are skipped, saying why, where it is refused. The others run the
set-up in-process on a stand-in C library (nothing is locked) or in a child process
(the stacks). No figure here is a time.
"""

from __future__ import annotations

import ctypes
import errno
import json
import mmap
import os
import re
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from flightsw.host import rtsetup
from flightsw.host.flight import format_summary
from flightsw.host.rtsetup import (STACK_PREFAULT_BYTES, THREAD_STACK_BYTES, format_memory,
                                   setup_realtime)

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "tests" / "e2e"))      # for daemon_kit

from daemon_kit import Bench  # noqa: E402

MiB = 1 << 20
LOCKED_MAX = 64 * MiB
# Page faults while flying, process-wide, over a 4 s run: 0 measured (x86_64 VM, idle
# and with the suite running beside it); the bound says "next to none" with room.
FAULTS_MAX = 200


def _status(pid: int) -> dict:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmLck", "VmRSS", "Threads"):
                out[key] = int(value.split()[0]) * (1024 if key != "Threads" else 1)
    return out


def _smaps(pid: int) -> dict:
    """Rss and Locked (bytes) of the [heap] and [stack] mappings of ``pid``."""
    out = {}
    name = None
    with open(f"/proc/{pid}/smaps") as f:
        for line in f:
            if re.match(r"^[0-9a-f]+-[0-9a-f]+ ", line):
                parts = line.split()
                name = parts[5] if len(parts) > 5 and parts[5] in ("[heap]", "[stack]") else None
            elif name and line.startswith(("Rss:", "Locked:")):
                key = line.split(":")[0]
                out.setdefault(name, {"Rss": 0, "Locked": 0})[key] += int(line.split()[1]) * 1024
    return out


class RealtimeBench(Bench):
    """Bench's relay and valves, for a ``flightsw run`` *with* the real-time set-up."""

    def start(self, *args):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "flightsw", "run", "--config", str(self.cfg),
             "--log-dir", str(self.logs), "--json", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.threads = [threading.Thread(target=f, daemon=True)
                        for f in (self._send_poses, self._read_valves, self._read_ground)]
        for t in self.threads:
            t.start()


@pytest.fixture
def bench(tmp_path):
    b = RealtimeBench(tmp_path)
    yield b
    b.stop.set()
    if getattr(b, "proc", None) is not None and b.proc.poll() is None:
        b.proc.kill()


def _skip_unless_locked(realtime: dict, err: str = "") -> None:
    step = realtime.get("mlockall") or {}
    if not step.get("ok"):
        pytest.skip(f"mlockall refused here ({step.get('detail')}): the real-time "
                    f"set-up needs root or LimitMEMLOCK=infinity {err[-200:]}")


def test_a_realtime_run_locks_at_most_64_mib_and_says_so(bench):
    """MEM-1..3, a run: flown 4 s with the real-time set-up; /proc read while it flies."""
    bench.start("--duration", "4", "--controller", "sac", "--run-id", "footprint")
    pid = bench.proc.pid
    # While it flies (RUNNING from its first pose, a few ms in): what /proc says.
    time.sleep(2.5)
    assert bench.proc.poll() is None, bench.proc.communicate()
    seen = _status(pid)
    tasks = sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    maps = _smaps(pid)
    code, out, err = bench.finish()
    assert code == 0, err
    s = json.loads(out)
    _skip_unless_locked(s["realtime"], err)
    assert s["ended"] and s["faults"] == []
    mem = s["memory"]
    print("run:", format_memory(mem, "while flying"), "| /proc while flying:", seen)
    # MEM-1: at most 64 MiB locked, and most of what is resident is locked
    assert 0 < mem["locked_bytes"] <= LOCKED_MAX
    assert 0 < seen["VmLck"] <= LOCKED_MAX
    assert mem["locked_bytes"] >= 0.7 * mem["resident_bytes"]
    # the summary's figures are the process's (taken at SAFE, /proc's a second before)
    assert abs(mem["locked_bytes"] - seen["VmLck"]) <= 8 * MiB
    assert abs(mem["resident_bytes"] - seen["VmRSS"]) <= 8 * MiB
    # what the loop works in is locked: the heap, the stack pre-faulted with it
    for name in ("[heap]", "[stack]"):
        assert maps[name]["Locked"] >= 0.9 * maps[name]["Rss"] > 0, (name, maps[name])
    assert maps["[stack]"]["Locked"] >= STACK_PREFAULT_BYTES
    # MEM-2: the flight's threads on bounded stacks, and no other thread at all (no
    # OpenBLAS thread per CPU: OPENBLAS_NUM_THREADS=1 before numpy was imported)
    stacks = mem["thread_stacks"]
    assert set(stacks) >= {"flightsw-watchdog", "flightsw-log"}, stacks
    assert all(0 < b <= THREAD_STACK_BYTES for b in stacks.values()), stacks
    assert len(tasks) == 1 + len(stacks) == seen["Threads"], (tasks, stacks)
    assert s["realtime"]["thread_stack"]["ok"] and s["realtime"]["malloc_arenas"]["ok"]
    # MEM-3: the page faults while flying are counted, and next to none
    assert isinstance(mem["minor_faults"], int) and isinstance(
        mem["minor_faults_loop_thread"], int)
    assert 0 <= mem["minor_faults_loop_thread"] <= mem["minor_faults"] <= FAULTS_MAX, mem
    # the text summary says the same, in one line
    line = format_summary(s).splitlines()
    mem_line = [x for x in line if x.startswith("  memory: ")]
    assert mem_line == [f"  memory: {mem['locked_bytes'] / MiB:.1f} MiB locked, "
                        f"{mem['resident_bytes'] / MiB:.1f} MiB resident; "
                        f"page faults while flying: {mem['minor_faults']}; thread stacks "
                        + ", ".join(f"{n} {b >> 10} KiB" for n, b in stacks.items())]


def test_bench_loop_reports_the_footprint_in_json_and_text():
    """MEM-1..3, flightsw bench --loop: the same figures, --json and as text."""
    cmd = [sys.executable, "-m", "flightsw", "bench", "--loop", "--seconds", "2"]
    r = subprocess.run(cmd + ["--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    j = json.loads(r.stdout)
    _skip_unless_locked(j["realtime"], r.stderr)
    mem = j["memory"]
    assert 0 < mem["locked_bytes"] <= LOCKED_MAX
    assert mem["locked_bytes"] >= 0.7 * mem["resident_bytes"] > 0
    assert 0 <= mem["minor_faults_loop_thread"] <= mem["minor_faults"] <= FAULTS_MAX
    assert 0 < mem["thread_stacks"]["flightsw-watchdog"] <= THREAD_STACK_BYTES
    assert mem["stack_bytes"] >= STACK_PREFAULT_BYTES
    t = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert t.returncode == 0, t.stderr
    last = t.stdout.splitlines()[-1]
    m = re.fullmatch(r"memory: ([\d.]+) MiB locked, ([\d.]+) MiB resident; page faults "
                     r"in the loop after its first second: (\d+); thread stacks "
                     r"flightsw-watchdog (\d+) KiB", last)
    assert m, last
    assert 0 < float(m[1]) <= 64 and int(m[4]) * 1024 <= THREAD_STACK_BYTES


# -- in a child process: the stacks ---------------------------------------------------

CHILD = textwrap.dedent("""
    import json, sys, threading, traceback
    from flightsw.config import default_config, with_overrides
    from flightsw.host.bench import run_watchdog_bench
    from flightsw.host.rtsetup import memory_status, prefault_stack, prepare_threads, thread_stacks

    cfg = default_config()
    out = {"steps": [(s.name, s.ok) for s in prepare_threads(cfg.loop)]}

    def deep(n):                      # a C frame per level (through map), to the limit
        return next(map(deep, (n + 1,)))

    def body():
        try:
            deep(0)
        except RecursionError:
            out["traceback"] = traceback.format_exc()
        wait.wait()

    wait = threading.Event()
    t = threading.Thread(target=body, name="flightsw-deep")
    t.start()
    while "traceback" not in out and t.is_alive():
        t.join(0.01)
    out["stacks"] = thread_stacks()
    wait.set()
    t.join()
    # the watchdog's own work, on a thread with the bounded stack: trips close the valves
    # (a loaded machine's late ticks must not end these runs with the slips fault first)
    calm = with_overrides(cfg, **{"safety.max_consecutive_slips": 10**6})
    out["trips"] = {k: v["tripped"] for k, v in run_watchdog_bench(calm, trips=2)["kinds"].items()}
    before = memory_status()["stack_bytes"]
    prefault_stack()
    out["stack"] = [before, memory_status()["stack_bytes"]]
    print(json.dumps(out))
""")


def test_the_bounded_stacks_hold_a_deep_traceback_and_the_watchdogs_work():
    """MEM-2: threads started after prepare_threads have THREAD_STACK_BYTES; on it a
    recursion through C to Python's limit raises RecursionError (no crash) and the
    watchdog trips; MEM-5: prefault_stack grows the main stack by STACK_PREFAULT_BYTES."""
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])   # -11: the stack overflowed
    out = json.loads(r.stdout)
    assert out["steps"] == [["malloc_arenas", True], ["thread_stack", True]]
    assert out["stacks"] == {"flightsw-deep": THREAD_STACK_BYTES}
    tb = out["traceback"]                           # a deep one, formatted
    assert re.search(r"Previous line repeated 9\d\d more times", tb), tb
    assert tb.endswith("RecursionError: maximum recursion depth exceeded\n"), tb
    assert out["trips"] == {"loop": 2, "syscall": 2}
    before, after = out["stack"]
    assert after >= STACK_PREFAULT_BYTES and after >= before


# -- in-process, on a stand-in C library: the choices the set-up makes ----------------


class FakeLibc:
    """The calls the set-up makes, recorded; mlockall refuses MCL_ONFAULT (EINVAL) as
    Linux < 4.4 does when ``onfault`` is False."""

    def __init__(self, onfault: bool):
        self.onfault = onfault
        self.mlockall_calls = []
        self.mlock_calls = []
        self.mlock2_calls = []
        self.mallopt_calls = []

    def mlockall(self, flags):
        self.mlockall_calls.append(flags)
        if flags & 4 and not self.onfault:
            ctypes.set_errno(errno.EINVAL)
            return -1
        return 0

    def mlock(self, addr, length):
        self.mlock_calls.append((addr.value, length.value))
        return 0

    def mlock2(self, addr, length, flags):
        self.mlock2_calls.append((addr.value, length.value, flags))
        return 0

    def prctl(self, *args):
        return 0

    def mallopt(self, param, value):
        self.mallopt_calls.append((param, value))
        return 1


LOOP = SimpleNamespace(lock_memory=True, priority=0, cpu=-1)


@pytest.fixture
def fake_libc(monkeypatch):
    def make(onfault):
        libc = FakeLibc(onfault)
        monkeypatch.setattr(rtsetup, "_libc", lambda: libc)
        monkeypatch.setattr(rtsetup, "_lock_limit", lambda: None)
        return libc
    yield make
    rtsetup.restore()


def test_mcl_onfault_refused_falls_back_with_a_warning_naming_it(fake_libc):
    """MEM-4: EINVAL for MCL_ONFAULT: MCL_FUTURE alone, the touched ranges by mlock."""
    libc = fake_libc(onfault=False)
    warnings = []
    steps = {s.name: s for s in setup_realtime(LOOP, warn=warnings.append)}
    assert libc.mlockall_calls == [2 | 4, 2]             # FUTURE|ONFAULT, then FUTURE
    assert [w for w in warnings if "MCL_ONFAULT" in w] == [
        "mlockall: MCL_ONFAULT refused (EINVAL: Linux older than 4.4?); locking with "
        "MCL_FUTURE, every new mapping whole"]
    assert steps["mlockall"].ok and "MCL_ONFAULT refused" in steps["mlockall"].detail
    assert libc.mlock2_calls == [] and len(libc.mlock_calls) > 10    # no on-fault lock
    assert steps["stack_prefault"].ok


def test_without_pagemap_it_falls_back_to_mcl_current_and_mcl_future(fake_libc,
                                                                     monkeypatch):
    """MEM-4: no /proc/self/pagemap: every current mapping; without MCL_ONFAULT, the
    MCL_CURRENT | MCL_FUTURE of old, with the warning."""
    libc = fake_libc(onfault=False)
    monkeypatch.setattr(rtsetup, "_touched_ranges", lambda: None)
    warnings = []
    steps = {s.name: s for s in setup_realtime(LOOP, warn=warnings.append)}
    assert libc.mlockall_calls == [1 | 2 | 4, 1 | 2]
    assert any("MCL_ONFAULT refused" in w and "MCL_CURRENT | MCL_FUTURE" in w
               for w in warnings), warnings
    assert steps["mlockall"].ok and libc.mlock_calls == libc.mlock2_calls == []


def test_with_mcl_onfault_the_touched_ranges_are_locked_on_fault(fake_libc):
    """MEM-5: the usual path: MCL_FUTURE | MCL_ONFAULT, each touched range by mlock2
    with MLOCK_ONFAULT, and no warning."""
    libc = fake_libc(onfault=True)
    warnings = []
    steps = {s.name: s for s in setup_realtime(LOOP, warn=warnings.append)}
    assert libc.mlockall_calls == [2 | 4] and warnings == []
    assert libc.mlock_calls == [] and len(libc.mlock2_calls) > 10
    assert {f for _, _, f in libc.mlock2_calls} == {1}
    # the ranges do not overlap and the stack (the set-up's own frame) is among them
    spans = sorted((a, a + n) for a, n, _ in libc.mlock2_calls)
    assert all(b0 <= a1 for (_, b0), (a1, _) in zip(spans, spans[1:]))
    here = ctypes.addressof(ctypes.c_int.from_buffer(bytearray(4)))     # the heap
    assert any(a <= here < b for a, b in spans)
    assert steps["mlockall"].detail.endswith("and every new mapping on fault")


def test_a_lock_limit_too_small_is_refused_before_anything_is_locked(fake_libc,
                                                                     monkeypatch):
    """MEM-4: with LimitMEMLOCK=1M (and no CAP_IPC_LOCK), mlockall(MCL_FUTURE) would
    succeed and every later mapping fail: refused, nothing called, a warning."""
    libc = fake_libc(onfault=True)
    monkeypatch.setattr(rtsetup, "_lock_limit", lambda: 1 * MiB)
    warnings = []
    steps = {s.name: s for s in setup_realtime(LOOP, warn=warnings.append)}
    assert libc.mlockall_calls == [] and libc.mlock2_calls == []
    assert not steps["mlockall"].ok
    assert "LimitMEMLOCK 1 MiB" in steps["mlockall"].detail
    assert any(w.startswith("mlockall: not permitted") for w in warnings)
    assert "stack_prefault" not in steps


@pytest.mark.skipif(not (sys.platform.startswith("linux") and os.confstr("CS_GNU_LIBC_VERSION")),
                    reason="glibc's mallopt")
def test_one_malloc_arena_is_asked_for_before_the_threads(fake_libc):
    """MEM-6: prepare_threads asks glibc for one arena, mallopt(M_ARENA_MAX = -8, 1),
    once, and bounds the stacks of threads started after it."""
    libc = fake_libc(onfault=True)
    steps = {s.name: s for s in rtsetup.prepare_threads(LOOP)}
    assert libc.mallopt_calls == [(-8, 1)]
    assert steps["malloc_arenas"].ok and steps["malloc_arenas"].detail == "1 (M_ARENA_MAX)"
    assert steps["thread_stack"].ok and rtsetup.thread_stack_size() == THREAD_STACK_BYTES


def test_the_touched_ranges_are_the_pages_written_and_small_gaps():
    """MEM-5: in a fresh 1 MiB mapping, pages 0-3 and 10 written (a 6-page gap: one
    range) and page 100 (an 89-page gap: a range of its own); nothing else of it."""
    page = os.sysconf("SC_PAGE_SIZE")
    m = mmap.mmap(-1, 256 * page)
    m.madvise(mmap.MADV_NOHUGEPAGE)      # one write, one page (not a 2 MiB huge page)
    base = ctypes.addressof(ctypes.c_char.from_buffer(m))
    try:
        for k in (0, 1, 2, 3, 10, 100):
            m[k * page] = 1
        ranges = rtsetup._touched_ranges(gap_bytes=16 * page)
        assert ranges is not None
        inside = sorted((max(a, base), min(a + n, base + 256 * page)) for a, n in ranges
                        if a < base + 256 * page and a + n > base)
        assert [((a - base) // page, (b - base) // page) for a, b in inside] == [
            (0, 11), (100, 101)]
    finally:
        m.close()
