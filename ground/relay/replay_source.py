"""A recording played back as a source (``relay.source = "replay"``, [relay.replay]
file, speed): the records of ``relay.record`` (flightsw.wire, "Relay recording v1")
decoded again by the recorded source's own decoder (natnet: the NatNet decoder the
live source uses, from the header's describe(); spot: the SPOT decoder;
motioncapture: the bodies as recorded), at the recorded pace times ``speed`` (0: as
fast as the relay asks).

The frames' ``arrival`` is now (the relay's clock as it replays); their
``source_time`` the decoded frame's own time (NatNet's timestamp, SPOT's time), or
the recorded arrival when the source had none (motioncapture), so that ``relay.time =
"source"`` replays the original capture times. After a header that comes again (the
recorded source reopened) the pace starts again from its first record: the time the
source was away is not waited for; nor is a pause of more than MAX_GAP_S between two
records, nor recorded arrivals that go backwards (a clock stepped while recording):
the pace starts again there (``pace_resets``), so that no recording can stall a
replay.

A truncated tail (a relay killed mid-write) or a corrupt record ends the replay
cleanly, counted (``truncated``, ``corrupt``); ``finished`` is then True, as at the
end of the file, and the relay stops.
"""

from __future__ import annotations

import json
import math
import time

from flightsw.wire import (RECORDING_HEADER, RECORDING_MAGIC, RECORDING_MAX_HEADER,
                          RECORDING_MAX_RAW, RECORDING_RECORD, RECORDING_VERSION)
from ground.relay.frames import Frame, SourceError

MAX_GAP_S = 1.0     # a longer pause between two recorded frames is not waited for

__all__ = ["ReplaySource", "RecordingReader", "decoder_for", "KINDS"]

KINDS = ("natnet", "spot", "motioncapture")
_MAGIC_U32 = int.from_bytes(RECORDING_MAGIC[:4], "little")


def decoder_for(kind: str, describe: dict, counters: dict[str, int]):
    """The decoder of a recorded source kind (``feed(raw, arrival, arrival_ns)``).
    Raises SourceError for a kind this relay does not know or whose library is missing."""
    if kind == "spot":
        from ground.relay.spot_source import SpotDecoder

        return SpotDecoder.from_description(describe, counters)
    if kind == "motioncapture":
        from ground.relay.mocaplib_source import MotionCaptureDecoder

        return MotionCaptureDecoder(counters)
    if kind == "natnet":
        from ground.relay.natnet_source import NatNetDecoder

        return NatNetDecoder.from_description(describe, counters)
    raise SourceError(f"replay: kind: expected one of {', '.join(map(repr, KINDS))}, "
                      f"got {kind!r}")


class RecordingReader:
    """The items of a recording file, one at a time: ("header", doc), ("record",
    arrival, raw) or None at its end (clean, truncated or corrupt: ``counters``
    "truncated", "corrupt"; ``why`` says which)."""

    def __init__(self, f, counters: dict[str, int]):
        self.f = f
        self.counters = counters
        for k in ("records", "headers", "truncated", "corrupt"):
            counters.setdefault(k, 0)
        self.why: str | None = None
        self.done = False

    def _end(self, counter: str | None, why: str) -> None:
        if counter:
            self.counters[counter] += 1
        self.why = why
        self.done = True

    def next(self):
        if self.done:
            return None
        head = self.f.read(RECORDING_RECORD.size)
        if not head:
            self._end(None, "end of the recording")
            return None
        if len(head) < RECORDING_RECORD.size:
            self._end("truncated", f"truncated: {len(head)} bytes of a record's 12")
            return None
        length = int.from_bytes(head[:4], "little")
        if length == _MAGIC_U32:
            magic, n = RECORDING_HEADER.unpack(head)
            if magic != RECORDING_MAGIC:
                self._end("corrupt", "corrupt: a header's magic half there")
                return None
            if n > RECORDING_MAX_HEADER:
                self._end("corrupt", f"corrupt: a header of {n} bytes")
                return None
            body = self.f.read(n)
            if len(body) < n:
                self._end("truncated", "truncated: inside a header")
                return None
            try:
                doc = json.loads(body)
                ok = (isinstance(doc, dict) and doc.get("version") == RECORDING_VERSION
                      and isinstance(doc.get("kind"), str)
                      and isinstance(doc.get("describe", {}), dict))
            except (ValueError, RecursionError):
                ok = False
            if not ok:
                self._end("corrupt", "corrupt: a header that is not a v1 recording's JSON")
                return None
            self.counters["headers"] += 1
            return ("header", doc)
        if not 0 < length <= RECORDING_MAX_RAW:
            self._end("corrupt", f"corrupt: a record of {length} bytes")
            return None
        arrival = RECORDING_RECORD.unpack(head)[1]
        raw = self.f.read(length)
        if len(raw) < length:
            self._end("truncated", f"truncated: {len(raw)} of a record's {length} bytes")
            return None
        if not math.isfinite(arrival):
            self._end("corrupt", "corrupt: a record's arrival is not finite")
            return None
        self.counters["records"] += 1
        return ("record", arrival, raw)


class ReplaySource:
    """The replay source, from a [relay.replay] section (ground.config.ReplaySection:
    file, speed). ``record_kind``: the recorded source's kind (a recording of a
    replay is a recording of that kind)."""

    kind = "replay"

    def __init__(self, section):
        self.path = section.file
        self.speed = float(section.speed)
        self.counters: dict[str, int] = {"frames": 0, "decode_errors": 0, "drops": 0,
                                         "pace_resets": 0}
        self.finished = False
        self.record_kind: str | None = None
        self._f = None
        self._reader: RecordingReader | None = None
        self._decoder = None
        self._describe: dict = {}
        self._pending = None            # (arrival, raw) read, not yet due
        self._base: tuple[float, float] | None = None   # (recorded arrival, monotonic)
        self._last_rec: float | None = None              # the last record's arrival

    def open(self) -> None:
        if self._f is not None:
            return
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise SourceError(f"replay: {self.path}: {exc.strerror or exc}") from None
        start = f.read(len(RECORDING_MAGIC))
        if start != RECORDING_MAGIC:
            f.close()
            raise SourceError(f"replay: {self.path}: expected a relay recording "
                              f"(starting {RECORDING_MAGIC!r}), got {start[:8]!r}")
        f.seek(0)
        self._f = f
        self._reader = RecordingReader(f, self.counters)
        item = self._reader.next()
        if item is None or item[0] != "header":
            self.close()
            raise SourceError(f"replay: {self.path}: {self._reader.why}")
        try:
            self._header(item[1])
        except SourceError:
            self.close()
            raise

    def _header(self, doc: dict) -> None:
        self._decoder = decoder_for(doc["kind"], doc.get("describe") or {}, self.counters)
        self.record_kind = doc["kind"]
        self._describe = doc.get("describe") or {}
        self._base = None

    def _finish(self) -> None:
        self.finished = True
        self._pending = None

    def next_frame(self, timeout: float) -> Frame | None:
        if self._f is None:
            if self.finished:
                return None
            raise SourceError("replay: not open")
        deadline = time.monotonic() + timeout
        while not self.finished:
            if self._pending is None:
                item = self._reader.next()
                if item is None:
                    self._finish()
                    return None
                if item[0] == "header":
                    try:
                        self._header(item[1])
                    except SourceError:
                        self.counters["corrupt"] += 1
                        self._finish()
                        return None
                    continue
                self._pending = (item[1], item[2])
            rec_arrival, raw = self._pending
            now = time.monotonic()
            if self.speed > 0:
                last = self._last_rec
                if self._base is not None and last is not None and not (
                        0.0 <= rec_arrival - last <= MAX_GAP_S):
                    self.counters["pace_resets"] += 1
                    self._base = None
                if self._base is None:
                    self._base = (rec_arrival, now)
                due = self._base[1] + (rec_arrival - self._base[0]) / self.speed
                if due > now:
                    if due > deadline:
                        time.sleep(max(0.0, deadline - now))
                        return None
                    time.sleep(due - now)
            self._pending = None
            self._last_rec = rec_arrival
            frame = self._decoder.feed(raw, time.time(), time.perf_counter_ns())
            if frame is not None:
                if not math.isfinite(frame.source_time):
                    frame.source_time = rec_arrival
                return frame
            if time.monotonic() >= deadline:
                return None
        return None

    def close(self) -> None:
        f, self._f = self._f, None
        if f is not None:
            f.close()

    def describe(self) -> dict:
        return dict(self._describe)
