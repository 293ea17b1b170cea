"""A probe that sees every object a call makes, with no slack: the hot-path rule "the
tick allocates nothing" checked to the byte (``flightsw bench``, ``flightsw selftest``,
tests/flightsw/tick/test_hot_path.py). Off the hot path: it costs some 10 us a call.

Why tracemalloc alone is not enough: CPython keeps free lists of small tuples, lists,
dicts (and floats). A tuple made and dropped inside a tick is taken from its free list
and given back to it, and the allocator never hears of it; and a comparison of peaks
("no higher than an empty function") leaves the slack of whatever the harness itself
allocates, which hid a small list (16 bytes of item array) under 156 bytes of the
harness's own ints.

So, around every call:

1. the free lists of tuples (sizes 0..20), dicts and lists are emptied, by taking from
   them and holding what was taken: whatever the call makes of those must come from
   the allocator, where tracemalloc sees it;
2. the traced memory is read, and the one tuple that reading made is taken off its
   free list again, so that the call cannot get it back;
3. the peak is reset, the call runs, the traced memory and the peak are read.

``(current after - current before, peak - current after)`` of an empty function is a
fixed pair; a call that makes and keeps nothing gives exactly the same pair, and any
object it makes shows: kept (its memory stays traced, on a free list or not) in the
first, dropped (freed back to the allocator) in the second. Floats are the exception
by design: float arithmetic is what a tick is made of, and it costs no allocation in
steady state; so their free list is set half full before every call instead (a
tick that for once has more floats alive than ever before would otherwise grow it,
once, and look as if it kept 24 bytes; one that drops a few more than it makes would
look as if it freed them).
"""

from __future__ import annotations

import tracemalloc

__all__ = ["AllocProbe", "excess_bytes"]

_PROTOS = [[None] * n for n in range(21)]
_TWO = _PROTOS[2]
_FLOATS = [float(i) for i in range(256)]       # CPython keeps at most 100 free
_HALF = _FLOATS[:50]


class AllocProbe:
    """``probe.run(fn, args)``: ``fn(a)`` for every ``a`` in ``args``, each under the
    probe; returns the set of (kept, dropped) byte pairs seen. ``probe.baseline(args)``
    is the same for an empty function."""

    def __init__(self, hold: int = 4, batch: int = 500, settle: int = 50):
        self.hold = hold            # objects of each kind taken before every call
        self.batch = batch          # calls between two releases of what was held
        self.settle = settle        # calls run under the probe first, not counted
        self._held: list = []
        self._slots = [None] * len(_FLOATS)

    def _drain(self, k: int) -> None:
        # the floats' free list full first: 256 alive at once, then all dropped (into
        # slots made once: no list is made here, which would go on a free list)
        slots = self._slots
        i = 0
        for x in _FLOATS:
            slots[i] = x + 0.5
            i += 1
        i = 0
        for _ in _FLOATS:
            slots[i] = None
            i += 1
        # ... then half of it taken out and held: the call can make or drop up to 50
        # floats on balance without the allocator hearing of it, either way
        i = 0
        for x in _HALF:
            slots[i] = x + 0.25
            i += 1
        h = self._held
        for p in _PROTOS:
            for _ in range(k):
                h.append(tuple(p))
        for _ in range(k):
            h.append({})
            h.append([])

    def run(self, fn, args) -> set[tuple[int, int]]:
        get = tracemalloc.get_traced_memory
        reset = tracemalloc.reset_peak
        drain = self._drain
        held = self._held
        seen = set()
        tracemalloc.start()
        try:
            drain(2100)                  # every free list empty (at most 2000 each)
            n = 0
            skip = self.settle           # the first calls settle under the probe
            for a in args:
                if n == self.batch:      # give back what was held, then empty again
                    held.clear()
                    drain(2100)
                    n = 0
                drain(self.hold)
                c0 = get()[0]
                h2 = tuple(_TWO)         # get()'s own tuple, off its free list again
                reset()
                fn(a)
                c1, p1 = get()
                held.append(h2)
                if skip:
                    skip -= 1
                else:
                    seen.add((c1 - c0, p1 - c1))
                n += 1
        finally:
            tracemalloc.stop()
            held.clear()
        return seen

    def baseline(self, args) -> set[tuple[int, int]]:
        return self.run(_empty, args)

    @staticmethod
    def within(seen, base) -> bool:
        """Whether every pair of ``seen`` is no higher, in either part, than the
        highest of ``base``: nothing made, kept or dropped, beyond the harness."""
        kept = max(k for k, _ in base)
        dropped = max(d for _, d in base)
        return all(k <= kept and d <= dropped for k, d in seen)


def _empty(a) -> None:
    pass


def excess_bytes(seen, base) -> int:
    """The most any call of ``seen`` made beyond the harness (kept plus dropped bytes
    above ``base``'s highest): 0 for a call that makes nothing."""
    kept = max(k for k, _ in base)
    dropped = max(d for _, d in base)
    return max((max(0, k - kept) + max(0, d - dropped) for k, d in seen), default=0)
