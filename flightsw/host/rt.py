"""Run-time hygiene shared by every host of the tick."""

from __future__ import annotations

import contextlib
import gc

__all__ = ["gc_paused"]


@contextlib.contextmanager
def gc_paused():
    """Collect, freeze what survives, and keep the cyclic GC off inside the block.

    The tick allocates nothing, so there is nothing for the collector to find; a
    collection would only be a pause of milliseconds in the middle of a run. The
    previous state is restored on the way out.
    """
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
