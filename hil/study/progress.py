"""Progress bars, on a terminal only (``hil run``, ``hil thesis``, ``hil bench-run``).

A bar is drawn on stderr with tqdm (the ``progress`` extra, imported here and only when
a bar is asked for) when stderr is a terminal; otherwise there is no bar at all: no
carriage return ever goes into a pipe or a log file, and without tqdm a terminal gets
the plain lines the commands print anyway, with no error.

Requirements (tests/hil/test_progress_tty.py): PROGRESS-1 with stderr a pipe a run writes
no carriage return and no bar; PROGRESS-2 with stderr a pseudo-terminal the bar is drawn
(tqdm's ``%|`` and the tick count).
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Callable

__all__ = ["terminal", "Bar", "open_bar", "Follow"]


def terminal() -> bool:
    """Whether stderr is a terminal (False for a pipe, a file, or no stderr)."""
    try:
        return sys.stderr is not None and sys.stderr.isatty()
    except (AttributeError, ValueError):       # replaced by an object, or closed
        return False


class Bar:
    """A tqdm bar on stderr: ``set(n)`` moves it to ``n`` of ``total``; ``write(line)``
    prints a line above it; ``close()`` takes it off the screen."""

    def __init__(self, tqdm_bar):
        self._bar = tqdm_bar
        self._lock = threading.Lock()           # set() from a follower thread

    def set(self, n: int, total: int | None = None) -> None:
        with self._lock:
            if total is not None and total != self._bar.total:
                self._bar.total = total
                self._bar.refresh()            # the bar with its total, at once
            if n != self._bar.n:
                self._bar.update(n - self._bar.n)

    def write(self, line: str) -> None:
        with self._lock:
            self._bar.write(line, file=sys.stderr)

    def close(self) -> None:
        with self._lock:
            self._bar.close()


def open_bar(total: int | None, desc: str, unit: str = "tick") -> Bar | None:
    """A bar of ``total`` ``unit`` on stderr, or None: stderr is not a terminal, or tqdm
    is not installed (``pip install 'flightsw[progress]'`` brings it)."""
    if not terminal():
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    try:
        sized = os.get_terminal_size(sys.stderr.fileno()).columns > 0
    except (OSError, ValueError):
        sized = False
    # A terminal that reports no size (a fresh pseudo-terminal, some containers) would
    # get a bar 0 columns wide on 0 rows, that is nothing: it gets 80 x 24.
    return Bar(tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
                    dynamic_ncols=sized, ncols=None if sized else 80,
                    nrows=None if sized else 24, mininterval=0.2, unit_scale=True))


class Follow:
    """A thread that moves ``bar`` to ``count()`` every ``every_s`` until closed: for a
    count another thread (or process) advances. A no-op when ``bar`` is None."""

    def __init__(self, bar: Bar | None, count: Callable[[], int],
                 total: Callable[[], int | None] | None = None, every_s: float = 0.2):
        self.bar = bar
        self._count = count
        self._total = total
        self._every = every_s
        self._done = threading.Event()
        self._thread = None
        if bar is not None:
            self._thread = threading.Thread(target=self._run, name="progress", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._done.wait(self._every):
            self.bar.set(self._count(), self._total() if self._total else None)

    def close(self) -> None:
        """Stop following and take the bar away (idempotent)."""
        self._done.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            self.bar.set(self._count(), self._total() if self._total else None)   # the end
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
