"""What the ``ground`` CLI shows while bytes move (a deploy's upload, a log's fetch),
on a terminal only.

- stderr a terminal, tqdm installed (the ``progress`` extra, imported here and only
  when a bar is drawn): a tqdm bar per transfer, in bytes;
- stderr a terminal without tqdm, or not a terminal (a pipe, a log file, systemd's
  journal): no bar and no carriage return, one line once the transfer is complete
  (``fetch: 16617472 bytes``).

Requirements (tests/e2e/test_ground_fetch.py): GPROG-1 with stderr a pipe the CLI
writes no carriage return, one final line per transfer; GPROG-2 with stderr a
pseudo-terminal tqdm's bar is drawn; GPROG-3 on a terminal without tqdm, no bar and
the final line; GPROG-4 ``ground watch`` into a pipe writes a line per reading and no
carriage return.
"""

from __future__ import annotations

import os
import sys
from typing import TextIO

__all__ = ["Transfers", "is_terminal"]


def is_terminal(stream: TextIO | None) -> bool:
    """Whether ``stream`` is a terminal (False for a pipe, a file, a closed stream)."""
    try:
        return stream is not None and stream.isatty()
    except (AttributeError, ValueError):
        return False


def _screen(stream: TextIO) -> dict:
    """tqdm's ``ncols`` and ``nrows``: the terminal's size, 80 x 24 where it says 0 (a
    terminal whose size was never set: tqdm would draw an empty bar, or hide it as
    beyond the last row)."""
    try:
        size = os.get_terminal_size(stream.fileno())
        cols, rows = size.columns, size.lines
    except (OSError, ValueError, AttributeError):
        cols, rows = 0, 0
    return {"ncols": cols or 80, "nrows": rows or 24}


class Transfers:
    """The transfers of one command, each named (``upload``, ``fetch``), on ``stream``
    (default: stderr). ``update(name, done, total)`` in bytes; ``close()`` at the end."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self._tqdm = None
        if is_terminal(self.stream):
            try:
                from tqdm import tqdm
                self._tqdm = tqdm
            except ImportError:       # no bar: the final line, as off a terminal
                pass
        self._bars: dict = {}
        self._finished: set[str] = set()

    def update(self, name: str, done: int, total: int) -> None:
        if name in self._finished:
            return
        if self._tqdm is not None:
            bar = self._bars.get(name)
            if bar is None:
                bar = self._bars[name] = self._tqdm(
                    total=total, desc=name, unit="B", unit_scale=True, unit_divisor=1024,
                    file=self.stream, leave=True, **_screen(self.stream))
            if total != bar.total:
                bar.total = total
            bar.update(done - bar.n)
        if done >= total:
            self._finish(name, total)

    def _finish(self, name: str, total: int) -> None:
        self._finished.add(name)
        bar = self._bars.pop(name, None)
        if bar is not None:
            bar.close()               # tqdm leaves its last state as the final line
        else:
            print(f"{name}: {total} bytes", file=self.stream, flush=True)

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()
