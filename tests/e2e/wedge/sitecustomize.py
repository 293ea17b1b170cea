"""A stand-in for a defect: on PYTHONPATH of a daemon under test, it turns the run
child of a run whose name starts with "wedge" into a wedged process, as
``FSW_TEST_WEDGE`` says (nothing else it starts is touched: not valves-off, not a
run of another name):

- ``ignore-signals``: it opens every valve at 50 %, says it is ready, beats its heart,
  and ignores SIGUSR1 and SIGTERM while it spins: only SIGKILL ends it;
- ``hold-gil``: it opens every valve, says it is ready, then holds the interpreter in
  C code that does not return (a regular expression backtracking for ever), so no
  Python thread runs in it: not its watchdog, not its heartbeat;
- ``fork-hold``: it opens every valve, says it is ready, forks and exits; the
  grandchild keeps its pipes (stdout, the status pipe) and the valves open, beating;
- ``fork-detach``: the same, but the grandchild leaves the session (setsid) and closes
  every pipe first;
- ``early-end``: it opens every valve, says it is ready and that its loop has ended
  ("E"), then flies on with the valves open, ignoring SIGUSR1 and SIGTERM;
- ``never-ready``: it opens every valve and never says it is ready;
- ``big-summary``: it flies nothing and prints a summary of 1 MiB.
"""

import os
import sys

_MODE = os.environ.get("FSW_TEST_WEDGE")
if _MODE and "run" in sys.argv and any(a.startswith("wedge") for a in sys.argv):
    import flightsw.host.flight as _flight

    def _wedged(self):
        import re
        import signal
        import time

        def spin_open(seconds=3600.0):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                self.actuator.write([50.0] * n + [1.0])
                self._report(b"h")
                t = time.monotonic() + 0.05
                while time.monotonic() < t:
                    pass

        signal.signal(signal.SIGUSR1, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        n = len(self.cfg.thrusters.nozzle)
        if _MODE == "big-summary":
            self._report(b"R")
            print('{"pad": "' + "x" * (1 << 20) + '"}')
            raise SystemExit(0)
        self.actuator.write([50.0] * n + [1.0])      # every valve open
        if _MODE == "never-ready":
            spin_open()
        self._report(b"R")
        if _MODE == "ignore-signals":
            spin_open()
        if _MODE == "early-end":
            self._report(b"E")
            spin_open()
        if _MODE in ("fork-hold", "fork-detach"):
            if os.fork() == 0:                         # the grandchild
                if _MODE == "fork-detach":
                    os.setsid()
                    for fd in range(3, 256):
                        if fd != self.actuator.sock.fileno():
                            try:
                                os.close(fd)
                            except OSError:
                                pass
                    os.close(1)
                    os.close(2)
                spin_open()
                os._exit(0)
            os._exit(0)                                # the child: gone at once
        re.match(r"(a+)+$", "a" * 64 + "b")           # 2**64 steps, the GIL held

    _flight.Flight.run = _wedged

# ``FSW_TEST_STUCK_AFTER=N``: in any ``flightsw run``, the guidance's N-th update never
# returns (the old estimator's unwrap loop at theta = 1e17, in pure Python): the tick
# watchdog must close the valves and end the run.
_STUCK = os.environ.get("FSW_TEST_STUCK_AFTER")
if _STUCK and "run" in sys.argv:
    import math

    import flightsw.tick.guidance as _guidance

    _real = _guidance.CircleGuidance.update
    _calls = [0]

    def _stuck(self, t):
        _calls[0] += 1
        if _calls[0] == int(_STUCK):
            x = 1e17
            while x > math.pi:              # 1e17 - 2 pi == 1e17: never ends
                x = x - 2.0 * math.pi
        _real(self, t)

    _guidance.CircleGuidance.update = _stuck

# ``FSW_TEST_VALVES_OFF_FAIL_ONCE=PATH``: the first ``flightsw valves-off`` fails (exit
# 1, PATH created); later ones run as they are. The daemon must try again.
_FAIL_ONCE = os.environ.get("FSW_TEST_VALVES_OFF_FAIL_ONCE")
if _FAIL_ONCE and "valves-off" in sys.argv and not os.path.exists(_FAIL_ONCE):
    open(_FAIL_ONCE, "w").close()
    print("valves-off: the board is not answering (a stand-in failure)", file=sys.stderr)
    raise SystemExit(1)
