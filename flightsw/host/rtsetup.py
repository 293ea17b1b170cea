"""Real-time set-up of the loop's process, each step where permitted.

Steps (``loop`` section of the configuration):

- before the flight's threads start (:func:`prepare_threads`, done by the host): one
  malloc arena (``mallopt(M_ARENA_MAX, 1)``, glibc) and thread stacks of
  ``THREAD_STACK_BYTES`` (``threading.stack_size``);
- memory locked (``lock_memory``; see *Memory* below): ``STACK_PREFAULT_BYTES`` of the
  loop's stack touched, then every page the process has touched locked (``mlock``)
  and every later mapping too (``mlockall(MCL_FUTURE | MCL_ONFAULT)``). Needs
  ``LimitMEMLOCK=infinity`` (systemd) or root;
- ``SCHED_FIFO`` at ``priority``: the loop preempts ordinary processes. Needs root or
  CAP_SYS_NICE (``LimitRTPRIO``);
- CPU affinity to ``cpu``;
- timer slack of 1 ns (``prctl(PR_SET_TIMERSLACK)``): ordinary threads wake up to
  50 us late by default;
- a short GIL switch interval (0.5 ms), so a background thread (the log writer) can
  never hold the interpreter for the default 5 ms;
- the cyclic GC frozen and disabled for the run (flightsw.host.rt.gc_paused, done by the
  loop itself).

Memory. Locking is there for one reason: a page fault in the loop (a page never
touched yet, or one the kernel took back under memory pressure: swapped out, or code
dropped from the page cache) costs from microseconds (a zeroed page) to
milliseconds (code read back from the SD card), in the middle of a tick.
``mlockall(MCL_CURRENT | MCL_FUTURE)`` gets that by faulting in and locking every
byte of every mapping, used or not: 8 MiB per thread stack, a 64 MiB malloc arena
per thread, OpenBLAS's 32 MiB buffers and its threads, every page of numpy's and
OpenBLAS's 30 MB of code: 250-330 MB locked for 35 MB the process uses (measured
on x86_64), most of a Pi Zero 2 W's 512 MB. ``MCL_ONFAULT`` alone faults nothing in,
but the kernel still counts (VmLck, and against ``RLIMIT_MEMLOCK``) every mapping it
marks, touched or not: 140 MB. So what is locked is what the process has touched by
the time the loop starts, read from ``/proc/self/pagemap`` (pages present or
swapped; untouched stretches under ``LOCK_GAP_BYTES`` inside a touched range
included), plus whatever it maps later, on fault. The trade-off: the loop runs the
code and the buffers the set-up already ran and wrote (imports, the configuration,
the ports opened, every buffer written when made, nothing allocated per tick), so
its pages are among those locked; a page it touches first in the loop, outside
them, faults once and is not kept. The summary counts the page faults while flying
(``memory.minor_faults``: 0 measured), which is what shows that this holds. The
stack may go deeper in the loop than anything went before (a signal frame, a
traceback), so ``STACK_PREFAULT_BYTES`` of it are touched first. Where
``MCL_ONFAULT`` is refused (EINVAL: Linux older than 4.4) it falls back to
``MCL_FUTURE`` (later mappings locked whole) with a warning; where pagemap cannot be
read, to ``MCL_CURRENT`` (every mapping, on fault where the kernel can). The
OpenBLAS threads numpy would start at import (one per CPU, each with its stack and
buffers) never start: the ``flightsw`` command sets ``OPENBLAS_NUM_THREADS=1``
before numpy is imported (flightsw.cli), and the daemon's runs inherit it.

Each step is attempted once and reported: where it is not permitted (not root, not
Linux) it is skipped with a warning, never an error. :func:`restore` undoes what can
be undone (scheduler, affinity, switch interval, thread stack size).
:func:`memory_status` and :func:`minor_faults` are what the summaries report.

Requirements (tests/flightsw/host/test_footprint.py): MEM-1 a run (and bench --loop)
with the real-time set-up locks at most 64 MiB (VmLck), most of what it has
resident, and its summary says so as /proc does; MEM-2 the flight's threads run on
stacks of THREAD_STACK_BYTES, on which a recursion to Python's limit raises
RecursionError and the watchdog trips, and no other thread runs (no OpenBLAS
threads); MEM-3 the summary counts the page faults while flying, and there are next
to none; MEM-4 where MCL_ONFAULT is refused the set-up falls back with a warning
naming it (where pagemap cannot be read, to MCL_CURRENT | MCL_FUTURE), and a finite
LimitMEMLOCK too small is refused before anything is locked; MEM-5 what gets locked
is what the process touched, small gaps included, and the stack pre-faulted first;
MEM-6 one malloc arena is asked for (mallopt(M_ARENA_MAX, 1)) with the stacks bounded.
"""

from __future__ import annotations

import ctypes
import errno
import os
import re
import resource
import sys
import threading
from dataclasses import asdict, dataclass

__all__ = ["RtStep", "setup_realtime", "prepare_threads", "restore", "summary",
           "memory_status", "minor_faults", "format_memory", "thread_stack_size",
           "thread_stacks", "THREAD_STACK_BYTES", "STACK_PREFAULT_BYTES", "LOCK_GAP_BYTES"]

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
_MLOCK_ONFAULT = 1
_PR_SET_TIMERSLACK = 29
_M_ARENA_MAX = -8

# The flight's own threads (the tick watchdog, the log writer) run flat loops (sleep,
# read /proc, close the valves, write a block): they fly with 32 KiB, the least
# threading allows (bench --watchdog trips and a log written, measured). 1 MiB is what
# a recursion through C functions needs to reach Python's recursion limit (1000) and
# raise RecursionError instead of overflowing the stack (about 560 KiB, CPython 3.11,
# x86_64). Only the pages a thread touched are locked, so the bound costs nothing
# there; it keeps the fallbacks (every mapping whole) small.
THREAD_STACK_BYTES = 1 << 20
# How much of the loop's (the main thread's) stack below the set-up's frame is
# touched, and so locked, before the loop runs: room for whatever the loop does deeper
# than the set-up went (the imports before it went deeper than the ticks do).
STACK_PREFAULT_BYTES = 256 << 10
_STACK_BYTES_PER_LEVEL = 512     # C stack one nested call through map() takes, at least
# Untouched stretches shorter than this inside a touched range are locked with it (on
# fault): fewer ranges to lock, fewer mappings split.
LOCK_GAP_BYTES = 64 << 10


@dataclass
class RtStep:
    name: str
    ok: bool
    detail: str


class _Saved:
    policy = None
    param = None
    affinity = None
    switch = None
    stack_size = None


_saved = _Saved()
_libc_handle = None


def _libc():
    """The C library (``ctypes.CDLL(None)``); tests put a stand-in in its place."""
    global _libc_handle
    if _libc_handle is None:
        _libc_handle = ctypes.CDLL(None, use_errno=True)
    return _libc_handle


def _say(warn):
    return warn or (lambda msg: print(f"flightsw: warning: {msg}", file=sys.stderr))


def _adder(steps: list[RtStep], say):
    def add(name: str, ok: bool, detail: str) -> None:
        steps.append(RtStep(name, ok, detail))
        if not ok and not detail.startswith("not asked"):
            say(f"{name}: {detail}")
    return add


def prepare_threads(loop_cfg, warn=None) -> list[RtStep]:
    """Before the flight starts any thread: one malloc arena, bounded thread stacks.

    glibc gives every thread that allocates an arena of its own, reserved 64 MiB at a
    time (and locked whole without MCL_ONFAULT); the loop allocates nothing, so one
    arena costs no contention. Threads started before this call keep their stack and
    arena: it must come before the log writer and the watchdog start.
    """
    steps: list[RtStep] = []
    add = _adder(steps, _say(warn))
    glibc = False
    if sys.platform.startswith("linux"):
        try:
            glibc = bool(os.confstr("CS_GNU_LIBC_VERSION"))
        except (ValueError, OSError):
            glibc = False
    if not glibc:
        add("malloc_arenas", False, "not asked (not glibc)")
    else:
        ok = _libc().mallopt(_M_ARENA_MAX, 1) == 1
        add("malloc_arenas", ok, "1 (M_ARENA_MAX)" if ok else "mallopt(M_ARENA_MAX) refused")
    try:
        old = threading.stack_size(THREAD_STACK_BYTES)     # (returns the one it replaced)
        if _saved.stack_size is None:
            _saved.stack_size = old
        add("thread_stack", True, f"{THREAD_STACK_BYTES >> 10} KiB")
    except (ValueError, RuntimeError) as exc:      # a platform that cannot set it
        add("thread_stack", False, f"not set ({exc})")
    return steps


def _mlockall(flags: int) -> int:
    """mlockall(flags): 0, or the errno it failed with."""
    rc = _libc().mlockall(flags)
    return 0 if rc == 0 else (ctypes.get_errno() or errno.EPERM)


def _mlock(addr: int, length: int, onfault: bool) -> int:
    """mlock2(MLOCK_ONFAULT) (or mlock, which faults the range in) of one range: 0,
    or the errno it failed with."""
    libc = _libc()
    fn = getattr(libc, "mlock2", None) if onfault else None
    if fn is not None:
        rc = fn(ctypes.c_void_p(addr), ctypes.c_size_t(length), _MLOCK_ONFAULT)
        if rc == 0:
            return 0
        err = ctypes.get_errno()
        if err not in (errno.EINVAL, errno.ENOSYS):
            return err or errno.EPERM
    rc = libc.mlock(ctypes.c_void_p(addr), ctypes.c_size_t(length))
    return 0 if rc == 0 else (ctypes.get_errno() or errno.EPERM)


# What the kernel maps for itself, never locked: and PROT_NONE ("---p"), never touched.
_NOT_LOCKED = {"[vvar]", "[vvar_vclock]", "[vdso]", "[vsyscall]"}
# A page's pagemap entry: bit 63 present, bit 62 swapped (the top byte: 0x80, 0x40).
_TOUCHED = bytes(1 if b & 0xC0 else 0 for b in range(256))


def _touched_ranges(gap_bytes: int = LOCK_GAP_BYTES) -> list[tuple[int, int]] | None:
    """The ranges (address, length in bytes) of every mapping that this process has
    touched (its pages present or swapped, from ``/proc/self/pagemap``), untouched
    runs shorter than ``gap_bytes`` included; None where pagemap cannot be read."""
    page = os.sysconf("SC_PAGE_SIZE")
    gap = re.compile(b"\x00{%d,}" % max(1, gap_bytes // page))
    top = 7 if sys.byteorder == "little" else 0        # the entry's byte of bits 56-63
    try:
        with open("/proc/self/maps", "rb") as f:
            maps = f.read().splitlines()
        fd = os.open("/proc/self/pagemap", os.O_RDONLY)
    except OSError:
        return None
    ranges = []
    try:
        for line in maps:
            fields = line.split(None, 5)
            name = fields[5].strip().decode("utf-8", "replace") if len(fields) > 5 else ""
            if fields[1].startswith(b"---") or name in _NOT_LOCKED:
                continue
            lo, hi = (int(x, 16) for x in fields[0].split(b"-"))
            n = (hi - lo) // page
            try:
                entries = os.pread(fd, 8 * n, 8 * (lo // page))
            except OSError:
                return None
            t = entries[top::8].translate(_TOUCHED)
            pos = 0
            for m in (*gap.finditer(t), None):
                a, b = (pos, m.start()) if m is not None else (pos, len(t))
                seg = t[a:b]
                a += len(seg) - len(seg.lstrip(b"\x00"))
                b -= len(seg) - len(seg.rstrip(b"\x00"))
                if b > a:
                    ranges.append((lo + a * page, (b - a) * page))
                if m is not None:
                    pos = m.end()
    finally:
        os.close(fd)
    return ranges


def _lock_limit() -> int | None:
    """How many bytes this process may lock (RLIMIT_MEMLOCK), None: no limit (root,
    CAP_IPC_LOCK, or an infinite limit)."""
    soft = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        with open("/proc/self/status", "rb") as f:
            for line in f:
                if line.startswith(b"CapEff:"):
                    if int(line.split()[1], 16) >> 14 & 1:      # CAP_IPC_LOCK
                        return None
    except (OSError, ValueError, IndexError):
        pass
    return soft


def _lock_memory(add, say) -> None:
    """Lock what the process has touched and every mapping made from now on."""
    ranges = _touched_ranges()
    limit = _lock_limit()
    if ranges is not None and limit is not None and sum(n for _, n in ranges) > limit:
        # (mlockall(MCL_FUTURE) would succeed, then every later mapping would fail)
        add("mlockall", False, f"not permitted ({sum(n for _, n in ranges) >> 20} MiB to "
            f"lock, LimitMEMLOCK {limit >> 20} MiB; LimitMEMLOCK=infinity or root)")
        return
    # Without pagemap: every current mapping (on fault, or whole in the fallback).
    current = _MCL_CURRENT if ranges is None else 0
    onfault = True
    err = _mlockall(current | _MCL_FUTURE | _MCL_ONFAULT)
    if err == errno.EINVAL:
        # Linux < 4.4 knows no MCL_ONFAULT: every page of each new mapping, then
        onfault = False
        flags = "MCL_CURRENT | MCL_FUTURE" if current else "MCL_FUTURE"
        say(f"mlockall: MCL_ONFAULT refused (EINVAL: Linux older than 4.4?); locking "
            f"with {flags}, every new mapping whole")
        err = _mlockall(current | _MCL_FUTURE)
    if err:
        add("mlockall", False, f"not permitted ({os.strerror(err)}; LimitMEMLOCK=infinity "
            f"or root)")
        return
    how = "" if onfault else ", MCL_ONFAULT refused"
    if ranges is None:
        add("mlockall", True, "every mapping" + (", on fault" if onfault else " whole")
            + f" (/proc/self/pagemap unreadable{how})")
        return
    failed = [(e, n) for e, n in ((_mlock(a, n, onfault), n) for a, n in ranges) if e]
    locked = sum(n for _, n in ranges) - sum(n for _, n in failed)
    detail = (f"{locked / 1048576:.1f} MiB touched, in {len(ranges)} ranges, and every "
              f"new mapping {'on fault' if onfault else 'whole'}{how}")
    if failed:
        detail += (f"; {len(failed)} ranges ({sum(n for _, n in failed) >> 10} KiB) not "
                   f"locked: {os.strerror(failed[0][0])}")
        say(f"mlockall: {detail}")
    add("mlockall", True, detail)


def _nested(levels: int) -> int:
    # Each level goes through map(), a C function calling back into Python: the
    # interpreter nests a C frame per level, so the C stack really grows (a plain
    # Python call nests none on CPython >= 3.11).
    return 0 if levels <= 0 else next(map(_nested, (levels - 1,))) + 1


def prefault_stack(nbytes: int = STACK_PREFAULT_BYTES) -> int:
    """Touch at least ``nbytes`` of this thread's C stack below the caller's frame;
    returns the number of nested levels made (bounded by the recursion limit)."""
    depth = 0
    f = sys._getframe()
    while f is not None:
        depth += 1
        f = f.f_back
    levels = min(nbytes // _STACK_BYTES_PER_LEVEL + 1,
                 max(0, sys.getrecursionlimit() - depth - 100))
    return _nested(levels)


def setup_realtime(loop_cfg, warn=None) -> list[RtStep]:
    """Apply the real-time settings of ``loop_cfg``; ``warn(str)`` reports skipped ones."""
    steps: list[RtStep] = []
    say = _say(warn)
    add = _adder(steps, say)

    if loop_cfg.lock_memory:
        if not sys.platform.startswith("linux"):
            add("mlockall", False, "not Linux")
        else:
            # touched first, so that it is among what gets locked
            before = memory_status().get("stack_bytes")
            levels = prefault_stack()
            after = memory_status().get("stack_bytes")
            _lock_memory(add, say)
            if steps[-1].ok:
                add("stack_prefault", True, f"{STACK_PREFAULT_BYTES >> 10} KiB below the "
                    f"set-up ({levels} levels; stack {_kib(before)} -> {_kib(after)} KiB)")
    else:
        add("mlockall", False, "not asked (loop.lock_memory = false)")

    if loop_cfg.priority > 0:
        if not hasattr(os, "sched_setscheduler"):
            add("sched_fifo", False, "not available on this system")
        else:
            try:
                _saved.policy = os.sched_getscheduler(0)
                _saved.param = os.sched_getparam(0)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(loop_cfg.priority))
                add("sched_fifo", True, f"priority {loop_cfg.priority}")
            except OSError as exc:
                _saved.policy = None
                add("sched_fifo", False, f"not permitted ({exc.strerror}; root or "
                    f"CAP_SYS_NICE, LimitRTPRIO)")
    else:
        add("sched_fifo", False, "not asked (loop.priority = 0)")

    if loop_cfg.cpu >= 0:
        if not hasattr(os, "sched_setaffinity"):
            add("affinity", False, "not available on this system")
        else:
            try:
                _saved.affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {loop_cfg.cpu})
                add("affinity", True, f"cpu {loop_cfg.cpu}")
            except OSError as exc:
                _saved.affinity = None
                add("affinity", False, f"cpu {loop_cfg.cpu}: {exc.strerror}")
    else:
        add("affinity", False, "not asked (loop.cpu = -1)")

    if sys.platform.startswith("linux"):
        # Timer slack (50 us by default for ordinary threads) delays every wake-up.
        libc = _libc()
        rc = libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)
        add("timer_slack", rc == 0, "1 ns" if rc == 0 else os.strerror(ctypes.get_errno()))
    _saved.switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    add("switch_interval", True, "0.5 ms")
    return steps


def restore() -> None:
    """Undo the scheduler, affinity, switch-interval and thread-stack changes (memory
    stays locked, the arena limit stays)."""
    if _saved.policy is not None:
        try:
            os.sched_setscheduler(0, _saved.policy, _saved.param)
        except OSError:
            pass
        _saved.policy = None
    if _saved.affinity is not None:
        try:
            os.sched_setaffinity(0, _saved.affinity)
        except OSError:
            pass
        _saved.affinity = None
    if _saved.switch is not None:
        sys.setswitchinterval(_saved.switch)
        _saved.switch = None
    if _saved.stack_size is not None:
        threading.stack_size(_saved.stack_size)
        _saved.stack_size = None


def thread_stack_size() -> int:
    """The stack size new threads get (bytes; 0: the platform's default, on Linux
    RLIMIT_STACK, 8 MiB). (``threading.stack_size()`` with no argument also sets the
    size back to 0: read it, then put it back.)"""
    size = threading.stack_size()
    threading.stack_size(size)
    return size


def thread_stacks(prefix: str = "flightsw-") -> dict:
    """The stack size of each live thread named ``prefix...`` (bytes, by name), as the
    thread has it (``pthread_getattr_np``, glibc); {} where that cannot be read."""
    libc = _libc()
    getattr_np = getattr(libc, "pthread_getattr_np", None)
    if getattr_np is None:
        return {}
    out = {}
    for t in threading.enumerate():
        if not t.name.startswith(prefix) or t.ident is None or not t.is_alive():
            continue
        attr = ctypes.create_string_buffer(256)       # a pthread_attr_t, with room
        if getattr_np(ctypes.c_ulong(t.ident), attr) != 0:
            continue
        addr, size = ctypes.c_void_p(), ctypes.c_size_t()
        if libc.pthread_attr_getstack(attr, ctypes.byref(addr), ctypes.byref(size)) == 0:
            out[t.name] = size.value
        libc.pthread_attr_destroy(attr)
    return out


def summary(steps: list[RtStep]) -> dict:
    return {s.name: asdict(s) for s in steps}


# -- what it costs: memory and page faults -----------------------------------------

_STATUS_FIELDS = {"VmLck": "locked_bytes", "VmRSS": "resident_bytes",
                  "VmHWM": "peak_resident_bytes", "VmStk": "stack_bytes"}


def _kib(n) -> str:
    return "?" if n is None else f"{n >> 10}"


def memory_status() -> dict:
    """This process's memory from ``/proc/self/status``, in bytes: ``locked_bytes``
    (VmLck), ``resident_bytes`` (VmRSS), ``peak_resident_bytes`` (VmHWM),
    ``stack_bytes`` (VmStk, the main thread's stack); {} where there is no /proc."""
    out = {}
    try:
        with open("/proc/self/status", "rb") as f:
            for line in f:
                key, _, value = line.partition(b":")
                name = _STATUS_FIELDS.get(key.decode("ascii", "replace"))
                if name is not None:
                    out[name] = int(value.split()[0]) * 1024      # "123 kB"
    except (OSError, ValueError, IndexError):
        return {}
    return out


def minor_faults(thread: bool = False) -> int:
    """Minor page faults so far (``getrusage``: the process, or this thread alone
    where the system can tell)."""
    who = getattr(resource, "RUSAGE_THREAD", None) if thread else resource.RUSAGE_SELF
    if who is None:
        who = resource.RUSAGE_SELF
    return int(resource.getrusage(who).ru_minflt)


def format_memory(mem: dict, during: str) -> str:
    """One line: locked and resident memory, the page faults ``during`` the loop."""
    def mib(key):
        v = mem.get(key)
        return "?" if v is None else f"{v / 1048576:.1f} MiB"
    faults = mem.get("minor_faults")
    stacks = mem.get("thread_stacks") or {}
    return (f"memory: {mib('locked_bytes')} locked, {mib('resident_bytes')} resident; "
            + f"page faults {during}: {'not measured' if faults is None else faults}"
            + (f"; thread stacks {', '.join(f'{n} {b >> 10} KiB' for n, b in stacks.items())}"
               if stacks else ""))
