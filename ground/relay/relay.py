"""The relay's loop: frames in, pose packets out.

Per frame (the only per-frame path; nothing on it reads a file or allocates more than
a packet): for each platform its rigid body is looked up by name; a tracked body is
transformed into the table frame (or taken as it is when the source gives it planar,
SPOT) and sent as a pose; a body absent (lost) or untracked is sent UNTRACKED (flags
0, x = y = theta = 0, quality 0), never as its last pose; a body no platform maps is
counted with its name. The capture time is the frame's arrival in the platform's
clock (``relay.time = "arrival"``: plus its measured offset) or the source's own
(``"source"``). The time from the frame's arrival to its last packet sent goes into
a ring of the last LATENCY_RING values.

Once a second, in a thread of its own: the clock file read and the offsets swapped in
(one reference: the loop reads whichever it sees), the status file rewritten.
"""

from __future__ import annotations

import array
import math
import socket
import threading
import time
from typing import Callable

from ground.relay.clockfile import Offset, read_offsets
from ground.relay.frames import Body, Frame, Source, SourceError
from ground.relay.sender import PlatformOut, resolve
from ground.relay.status import STATUS_VERSION, write_status

__all__ = ["Relay", "make_transform", "LATENCY_RING", "MAX_UNKNOWN_NAMES"]

LATENCY_RING = 4096          # the last 4096 frames' latencies (8 s at 500 Hz)
MAX_UNKNOWN_NAMES = 32       # names kept of unknown rigid bodies (a flood stays bounded)
STATUS_PERIOD_S = 1.0
_AMBIGUOUS = Body("", False, None, None, None, 0.0)   # a name two bodies of a frame had: untracked


def make_transform(section) -> Callable:
    """``f(position, quaternion) -> (x m, y m, theta rad)`` in the table frame, from the
    [relay.transform] section: ground.relay.transform's :class:`Transform`."""
    from ground.relay.transform import Transform
    return Transform.from_section(section).planar


class Relay:
    """The mapping of rigid bodies to platforms and their pose streams.

    ``cfg``: the ground configuration (its [relay] and [[platform]]); ``keys``: each
    platform's 32-byte link key, or None for unsigned packets (``relay.sign = false``
    or no key); ``sock``: the UDP socket packets leave by; ``transform``: as
    :func:`make_transform` returns (default: from ``cfg.relay.transform``).
    """

    def __init__(self, cfg, keys: dict[str, bytes | None], sock: socket.socket,
                 transform: Callable | None = None):
        self.cfg = cfg
        self.sock = sock
        self.time_mode = cfg.relay.time
        self.transform = transform or make_transform(cfg.relay.transform)
        self.outs: list[PlatformOut] = []
        self.by_body: dict[str, PlatformOut] = {}
        for p in cfg.platform:
            out = PlatformOut(p.name, p.body_id, resolve(p.pose_host, p.pose_port),
                              keys.get(p.name))
            self.outs.append(out)
            self.by_body[p.relay_body] = out
        self.body_of = {o.name: b for b, o in self.by_body.items()}
        # swapped whole by the status thread, read once per frame by the loop
        self.offsets: dict[str, Offset | None] = {o.name: None for o in self.outs}
        self.clock_warnings: dict[str, str | None] = {o.name: None for o in self.outs}
        self.clock_file_warnings: list[str] = []
        self.frames = 0
        self.unknown_bodies = 0
        self.unknown_names: list[str] = []
        self.no_source_time = 0     # frames of time = "source" without a source time
        self.duplicate_names = 0    # bodies whose name another body of the frame had
        self.latency_ns = array.array("q", bytes(8 * LATENCY_RING))
        self.latency_count = 0
        self.latency_max_ns = 0
        self.recorder = None        # ground.relay.record.Recorder when relay.record is set

    # -- the per-frame path --------------------------------------------------------

    def handle(self, frame: Frame) -> None:
        """Send every platform its packet for ``frame``."""
        self.frames += 1
        bodies = {b.name: b for b in frame.bodies}
        if len(bodies) < len(frame.bodies):
            # a name twice in one frame (two rigid bodies of one name in Motive, a body
            # named as another's id): which is the platform is unknown, so neither is
            # sent: the platform's packet is UNTRACKED (not the last of them as it was)
            seen: set[str] = set()
            for b in frame.bodies:
                if b.name in seen:
                    bodies[b.name] = _AMBIGUOUS
                    self.duplicate_names += 1
                seen.add(b.name)
        if len(bodies) > len(self.by_body) or any(n not in self.by_body for n in bodies):
            for n in bodies:
                if n not in self.by_body:
                    self.unknown_bodies += 1
                    if n not in self.unknown_names and len(self.unknown_names) < MAX_UNKNOWN_NAMES:
                        self.unknown_names.append(n)
        if self.time_mode == "source":
            t_src = frame.source_time
            if not math.isfinite(t_src):
                self.no_source_time += 1
                t_src = frame.arrival
        offsets = self.offsets
        for out in self.outs:
            if self.time_mode == "source":
                t = t_src
            else:
                off = offsets.get(out.name)
                t = frame.arrival if off is None else off.to_platform(frame.arrival)
            b = bodies.get(self.body_of[out.name])
            if b is None:
                out.lost += 1
                out.send(self.sock, t, 0.0, 0.0, 0.0, 0.0, False)
                continue
            if not b.tracked:
                out.send(self.sock, t, 0.0, 0.0, 0.0, 0.0, False)
                continue
            if b.planar is not None:
                x, y, th = b.planar
            elif b.position is not None and b.quaternion is not None:
                x, y, th = self.transform(b.position, b.quaternion)
            else:                               # a source's bug: nothing to send but this
                out.send(self.sock, t, 0.0, 0.0, 0.0, 0.0, False)
                continue
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
                out.send(self.sock, t, 0.0, 0.0, 0.0, 0.0, False)
                continue
            out.send(self.sock, t, x, y, th, b.quality, True)
            out.last_tracked = frame.arrival
        lat = time.perf_counter_ns() - frame.arrival_ns
        self.latency_ns[self.latency_count % LATENCY_RING] = lat
        self.latency_count += 1
        if lat > self.latency_max_ns:
            self.latency_max_ns = lat

    # -- once a second ----------------------------------------------------------------

    def refresh_clock(self, now: float | None = None) -> None:
        """Read the clock file (ground.clock_file) and swap the offsets in."""
        if self.time_mode != "arrival":
            return
        offsets, warnings, file_warnings = read_offsets(
            self.cfg.ground.clock_file, [o.name for o in self.outs], now)
        self.offsets = offsets
        self.clock_warnings = warnings
        self.clock_file_warnings = file_warnings

    def latency(self) -> dict:
        """p50, p99 (of the last LATENCY_RING frames) and max (of all) in microseconds,
        and n: frames measured. None for each figure before the first frame."""
        n = min(self.latency_count, LATENCY_RING)
        if n == 0:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        vals = sorted(self.latency_ns[:n])      # a copy: the loop goes on writing
        return {"p50": vals[(n - 1) // 2] / 1e3, "p99": vals[min(n - 1, math.ceil(0.99 * n) - 1)] / 1e3,
                "max": self.latency_max_ns / 1e3, "n": self.latency_count}

    def status(self, state: str, source: Source | None, kind: str,
               warnings: list[str] = (), now: float | None = None) -> dict:
        """The status document (ground.relay.status)."""
        now = time.time() if now is None else now
        counters = dict(source.counters) if source is not None else {}
        src = {"kind": kind, "frames": counters.pop("frames", 0),
               "decode_errors": counters.pop("decode_errors", 0),
               "drops": counters.pop("drops", 0),
               "unknown_bodies": self.unknown_bodies,
               "unknown_names": list(self.unknown_names),
               "relayed": self.frames, "duplicate_names": self.duplicate_names}
        src.update(counters)
        platforms = {}
        for o in self.outs:
            off = self.offsets.get(o.name)
            d = o.counters()
            d["rigid_body"] = self.body_of[o.name]
            d["clock_offset_s"] = off.offset_s if off is not None else None
            d["clock_warning"] = self.clock_warnings.get(o.name) if self.time_mode == "arrival" else None
            d["last_tracked_age_s"] = (now - o.last_tracked) if o.last_tracked is not None else None
            platforms[o.name] = d
        warns = list(warnings)
        if self.time_mode == "arrival":
            warns += self.clock_file_warnings
            warns += [f"{n}: {w}" for n, w in self.clock_warnings.items() if w]
        if self.duplicate_names:
            warns.append(f"{self.duplicate_names} bodies shared a name with another body of "
                         f"their frame: those platforms were sent untracked")
        if self.no_source_time:
            warns.append(f"{self.no_source_time} frames had no source time (relay.time = "
                         f"'source'): their arrival was sent")
        doc = {"version": STATUS_VERSION, "state": state, "written_at": now,
               "source": src, "latency_us": self.latency(), "platforms": platforms,
               "warnings": warns}
        if self.recorder is not None:       # relay.record: what was (not) recorded
            doc["record"] = dict(self.recorder.counters)
            warns += self.recorder.warnings()
        return doc


class StatusWriter(threading.Thread):
    """Once a second: the clock file read into the relay, the status file written.
    ``snapshot()`` gives (state, source, warnings) of the loop."""

    def __init__(self, relay: Relay, path: str, kind: str, snapshot: Callable):
        super().__init__(name="relay-status", daemon=True)
        self.relay = relay
        self.path = path
        self.kind = kind
        self.snapshot = snapshot
        self.stop = threading.Event()
        self.write_errors = 0
        self.last_error: str | None = None

    def write_once(self) -> None:
        self.relay.refresh_clock()
        state, source, warnings = self.snapshot()
        if self.last_error:
            warnings = [*warnings, f"status file: {self.last_error}"]
        try:
            write_status(self.path, self.relay.status(state, source, self.kind, warnings))
            self.last_error = None
        except OSError as exc:
            self.write_errors += 1
            self.last_error = f"{self.path}: {exc.strerror or exc}"

    def run(self) -> None:
        while not self.stop.wait(STATUS_PERIOD_S):
            try:
                self.write_once()
            except Exception as exc:    # a status must never stop the status for good
                self.write_errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"


__all__ += ["StatusWriter", "SourceError"]
