"""Real-time set-up of the loop's process, each step where permitted.

Steps (``loop`` section of the configuration):

- ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes (``lock_memory``): no page
  faults in the loop. Needs ``LimitMEMLOCK=infinity`` (systemd) or root;
- ``SCHED_FIFO`` at ``priority``: the loop preempts ordinary processes. Needs root or
  CAP_SYS_NICE (``LimitRTPRIO``);
- CPU affinity to ``cpu``;
- timer slack of 1 ns (``prctl(PR_SET_TIMERSLACK)``): ordinary threads wake up to
  50 us late by default;
- a short GIL switch interval (0.5 ms), so a background thread (the log writer) can
  never hold the interpreter for the default 5 ms;
- the cyclic GC frozen and disabled for the run (flightsw.host.rt.gc_paused, done by the
  loop itself).

Each step is attempted once and reported: where it is not permitted (not root, not
Linux) it is skipped with a warning, never an error. :func:`restore` undoes what can
be undone (scheduler, affinity, switch interval).
"""

from __future__ import annotations

import ctypes
import os
import sys
from dataclasses import asdict, dataclass

__all__ = ["RtStep", "setup_realtime", "restore", "summary"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK = 29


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


_saved = _Saved()


def setup_realtime(loop_cfg, warn=None) -> list[RtStep]:
    """Apply the real-time settings of ``loop_cfg``; ``warn(str)`` reports skipped ones."""
    steps: list[RtStep] = []
    say = warn or (lambda msg: print(f"flightsw: warning: {msg}", file=sys.stderr))

    def add(name: str, ok: bool, detail: str) -> None:
        steps.append(RtStep(name, ok, detail))
        if not ok and not detail.startswith("not asked"):
            say(f"{name}: {detail}")

    if loop_cfg.lock_memory:
        if not sys.platform.startswith("linux"):
            add("mlockall", False, "not Linux")
        else:
            libc = ctypes.CDLL(None, use_errno=True)
            rc = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE)
            err = ctypes.get_errno()
            add("mlockall", rc == 0, "locked" if rc == 0 else
                f"not permitted ({os.strerror(err)}; LimitMEMLOCK=infinity or root)")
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
        libc = ctypes.CDLL(None, use_errno=True)
        rc = libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)
        add("timer_slack", rc == 0, "1 ns" if rc == 0 else os.strerror(ctypes.get_errno()))
    _saved.switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    add("switch_interval", True, "0.5 ms")
    return steps


def restore() -> None:
    """Undo the scheduler, affinity and switch-interval changes (memory stays locked)."""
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


def summary(steps: list[RtStep]) -> dict:
    return {s.name: asdict(s) for s in steps}
