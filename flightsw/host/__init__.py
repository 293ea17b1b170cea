"""The real-time host: what makes a tick a flight.

- :mod:`.flight`: ``flightsw run``, the one place a flight's real ports are built and
  its way out (every valve closed, whatever ended it) is written.
- :mod:`.scheduler`: the 500 Hz rate loop and its statistics.
- :mod:`.watchdog`: the tick watchdog (a stuck tick closes the valves within
  ``loop.watchdog_s``).
- :mod:`.rtsetup`, :mod:`.rt`: SCHED_FIFO, locked memory, CPU affinity; the GC paused.
- :mod:`.bench`, :mod:`.allocprobe`: ``flightsw bench`` and the allocation probe.
- :mod:`.status`: the status line on a terminal.
- :mod:`.steady`: where the steady state starts, and the words for a run without one
  (the summaries of flightsw and hil).
"""

from flightsw.host.rt import gc_paused
from flightsw.host.scheduler import LoopStats, RateLoop
from flightsw.host.steady import STEADY_NA, STEADY_START_S, mm_text

__all__ = ["RateLoop", "LoopStats", "gc_paused", "STEADY_START_S", "STEADY_NA", "mm_text"]
