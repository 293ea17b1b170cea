"""libmotioncapture's systems as a source (``relay.source = "motioncapture"``): Vicon,
OptiTrack, Qualisys, VRPN, NOKOV, ... through its Python package ``motioncapture``
(PyPI 1.1; ``pip install 'flightsw[relay]'``), [relay.motioncapture] type, hostname,
options (libmotioncapture's cfg, every value a string).

``motioncapture.connect(type, cfg)`` makes the client; ``waitForNextFrame()`` blocks
until the next frame (it lets the GIL go) and ``rigidBodies`` is then a dict of name
-> body (``position``: a numpy array, m in the systems we know of; ``rotation``: a
quaternion with .x .y .z .w). So a thread of its own waits for frames and hands them
over in a bounded queue; :meth:`MotionCaptureSource.next_frame` returns within its
timeout. What the library does not give: a frame time (``source_time`` NaN), a frame
number (-1), raw bytes (the bodies are packed in flightsw.wire's RECORDING_MC layout
as the frame's ``raw``, for a recording), a tracked flag (a body is tracked when its
position and quaternion are finite; one the system lost is absent from the dict and
the relay counts it lost).

``connect()`` keeps the GIL while it connects (the binding does not release it), so a
system that does not answer holds the process in open() until the library gives up;
the relay's status thread waits with it.
"""

from __future__ import annotations

import collections
import math
import threading
import time

from flightsw.wire import RECORDING_MAX_RAW, RECORDING_MC_BODY, RECORDING_MC_COUNT
from ground.relay.frames import Body, Frame, SourceError

__all__ = ["MotionCaptureSource", "MotionCaptureDecoder", "import_motioncapture",
           "pack_bodies"]

QUEUE = 64                  # frames waiting for the loop (older ones dropped: overruns)


def import_motioncapture():
    """The ``motioncapture`` package, or SourceError naming the extra."""
    try:
        import motioncapture
    except ImportError:
        raise SourceError("relay.source = 'motioncapture' needs the motioncapture package "
                          "(libmotioncapture): pip install 'flightsw[relay]'") from None
    return motioncapture


def pack_bodies(bodies: list[tuple[str, tuple, tuple]]) -> bytes:
    """The raw frame (flightsw.wire RECORDING_MC_*) of (name, position (3,), quaternion
    (qx, qy, qz, qw)) triples; names cut to 255 bytes."""
    parts = [RECORDING_MC_COUNT.pack(len(bodies))]
    for name, p, q in bodies:
        nb = name.encode("utf-8", "replace")[:255]
        parts += [bytes((len(nb),)), nb, RECORDING_MC_BODY.pack(*p, *q)]
    return b"".join(parts)


class MotionCaptureDecoder:
    """RECORDING_MC raw frames -> :class:`Frame` (a replay's decoder; the live source
    packs what it decodes the same way). ``feed`` never raises: a frame whose bytes do
    not add up exactly is counted in ``decode_errors``."""

    def __init__(self, counters: dict[str, int]):
        self.counters = counters
        for k in ("frames", "decode_errors"):
            counters.setdefault(k, 0)

    def feed(self, data, arrival: float, arrival_ns: int) -> Frame | None:
        data = bytes(data)
        try:
            (n,) = RECORDING_MC_COUNT.unpack_from(data, 0)
            off = RECORDING_MC_COUNT.size
            bodies = []
            for _ in range(n):
                k = data[off]
                name = data[off + 1:off + 1 + k]
                if len(name) != k:
                    raise ValueError("a name past the end")
                off += 1 + k
                v = RECORDING_MC_BODY.unpack_from(data, off)
                off += RECORDING_MC_BODY.size
                bodies.append(_body(name.decode("utf-8", "replace"), v[:3], v[3:]))
            if off != len(data):
                raise ValueError("bytes after the last body")
        except (IndexError, ValueError, Exception):     # struct.error is an Exception
            self.counters["decode_errors"] += 1
            return None
        self.counters["frames"] += 1
        return Frame(arrival, arrival_ns, math.nan, -1, bodies, data)


def _body(name: str, p, q) -> Body:
    tracked = all(math.isfinite(v) for v in p) and all(math.isfinite(v) for v in q)
    return Body(name, tracked, tuple(p), tuple(q), None, 1.0 if tracked else 0.0)


class MotionCaptureSource:
    """The libmotioncapture source, from a [relay.motioncapture] section
    (ground.config.MotionCaptureSection: type, hostname, options as (key, value)
    pairs)."""

    kind = "motioncapture"

    def __init__(self, section):
        self.section = section
        import_motioncapture()          # the missing extra said now, not at open()
        self.counters: dict[str, int] = {"frames": 0, "decode_errors": 0, "drops": 0,
                                         "overruns": 0}
        self._queue: collections.deque[Frame] = collections.deque()
        self._ready = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: str | None = None
        self._mc = None

    def config(self) -> dict[str, str]:
        """libmotioncapture's cfg: the options, and hostname when given."""
        cfg = {str(k): str(v) for k, v in self.section.options}
        if self.section.hostname:
            cfg["hostname"] = self.section.hostname
        return cfg

    def open(self) -> None:
        mc_mod = import_motioncapture()
        s = self.section
        try:
            self._mc = mc_mod.connect(s.type, self.config())
        except Exception as exc:        # RuntimeError("Unknown motion capture type!"), ...
            first = (str(exc).splitlines() or [""])[0] or type(exc).__name__
            raise SourceError(f"motioncapture: {s.type!r}"
                              + (f" at {s.hostname}" if s.hostname else "")
                              + f": {first}") from None
        self._stop.clear()
        self._error = None
        self._queue.clear()
        self._thread = threading.Thread(target=self._run, args=(self._mc,),
                                        name="relay-motioncapture", daemon=True)
        self._thread.start()

    def _run(self, mc) -> None:
        try:
            while not self._stop.is_set():
                mc.waitForNextFrame()       # the GIL let go while it waits
                arrival, arrival_ns = time.time(), time.perf_counter_ns()
                triples = []
                for name, rb in mc.rigidBodies.items():
                    p, r = rb.position, rb.rotation
                    triples.append((str(name), (float(p[0]), float(p[1]), float(p[2])),
                                    (float(r.x), float(r.y), float(r.z), float(r.w))))
                bodies = [_body(n, p, q) for n, p, q in triples]
                raw = pack_bodies(triples)
                frame = Frame(arrival, arrival_ns, math.nan, -1, bodies,
                              raw if len(raw) <= RECORDING_MAX_RAW else None)
                with self._ready:
                    if len(self._queue) >= QUEUE:
                        self._queue.popleft()
                        self.counters["overruns"] += 1
                    self._queue.append(frame)
                    self.counters["frames"] += 1
                    self._ready.notify()
        except Exception as exc:            # the library failed: next_frame says so
            with self._ready:
                self._error = (str(exc).splitlines() or [""])[0] or type(exc).__name__
                self._ready.notify()

    def next_frame(self, timeout: float) -> Frame | None:
        if self._mc is None:
            raise SourceError("motioncapture: not open")
        with self._ready:
            if not self._queue and self._error is None:
                self._ready.wait(timeout)
            if self._queue:
                return self._queue.popleft()
            if self._error is not None:
                raise SourceError(f"motioncapture: {self.section.type!r}: {self._error}")
        return None

    def close(self) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            # a wait in the library cannot be cut short: it ends at its next frame
            t.join(timeout=0.5)
        self._mc = None

    def describe(self) -> dict:
        return {"type": self.section.type, "hostname": self.section.hostname}
