"""The loops the stages share, made once: so far, filling a buffer (every reset's zeroing).

See :mod:`flightsw.tick`, the hot-path rules: a helper here is a ``while`` loop over a
length the caller fixed at construction, makes nothing (no iterator, no slice, no
temporary, no result: it writes into a buffer the caller owns) and raises nothing for
the buffers it is given. A buffer is a list of floats, an ``array('d')`` or a
memoryview of doubles (a slice of the tick record). A stage that calls one per tick
binds it in ``__init__`` (``self._fill = fill``), like any other callable.

The vector arithmetic of a tick (allocation's sums and scalings, SAC's gain update)
stays written out where it runs: those loops run every tick, and calling a helper for
them costs time (measured: about 0.3 us a tick for allocation's two, 5 % of the stage).
"""

from __future__ import annotations

__all__ = ["fill"]


def fill(buf, n: int, value: float) -> None:
    """``buf[i] = value`` for ``i < n`` (zeroing: ``fill(buf, n, 0.0)``)."""
    i = 0
    while i < n:
        buf[i] = value
        i += 1
