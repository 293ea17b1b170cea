"""``relay.record``: every raw frame the relay handles, appended to a file (the layout:
flightsw.wire, "Relay recording v1"; docs/interfaces.md), for a replay later
(``relay.source = "replay"``).

The relay's loop must never wait on a disk: :meth:`Recorder.add` only appends the
record to a buffer in memory (under a lock held for a copy), and a thread of its own
writes the buffer out every FLUSH_S or as soon as it holds FLUSH_BYTES. The buffer is
bounded (MAX_BUFFER): a disk slower than the frames costs records (``dropped``), never
the loop's time or unbounded memory. A write that fails (a full disk, an I/O error)
stops the recording for good with one warning (``write_errors``, :meth:`warnings`):
what was written stays a readable recording up to its last whole record, the relay
runs on, frames after are counted ``not_recorded``. Nothing here raises into the
relay.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

from flightsw.wire import (RECORDING_HEADER, RECORDING_MAGIC, RECORDING_MAX_HEADER,
                          RECORDING_MAX_RAW, RECORDING_RECORD, RECORDING_VERSION)

__all__ = ["Recorder", "header_bytes", "FLUSH_S", "FLUSH_BYTES", "MAX_BUFFER"]

FLUSH_S = 0.2               # the writer's period: at most this much is lost in a crash
FLUSH_BYTES = 256 * 1024    # ... or sooner when this much is waiting
MAX_BUFFER = 8 * 1024 * 1024    # 8 MiB waiting (about 40 s of 2 bodies at 500 Hz): more is dropped
DESCRIBE_CHECK_S = 1.0      # the source's describe() compared this often (NatNet's names)


def header_bytes(kind: str, describe: dict, started_at: float) -> bytes:
    """A recording header (magic, u32 length, JSON)."""
    doc = json.dumps({"version": RECORDING_VERSION, "kind": kind, "describe": describe,
                      "started_at": started_at}, sort_keys=True).encode()
    if len(doc) > RECORDING_MAX_HEADER:
        raise ValueError(f"recording header: {len(doc)} bytes of JSON, at most "
                         f"{RECORDING_MAX_HEADER}")
    return RECORDING_HEADER.pack(RECORDING_MAGIC, len(doc)) + doc


class Recorder:
    """Appends to ``path`` (created, or a recording already there: appended to, a new
    header first). ``out``: where its one warning goes (stderr).

    ``counters``: "records" (written or waiting), "bytes" (written), "dropped"
    (buffer full), "not_recorded" (no raw bytes, too large, or after a stop),
    "write_errors", "headers".
    """

    def __init__(self, path: str, *, out=None, flush_s: float = FLUSH_S,
                 max_buffer: int = MAX_BUFFER):
        self.path = str(path)
        self.out = out if out is not None else sys.stderr
        self.flush_s = flush_s
        self.max_buffer = max_buffer
        self.counters = dict.fromkeys(("records", "bytes", "dropped", "not_recorded",
                                       "write_errors", "headers"), 0)
        self.error: str | None = None
        self._buf = bytearray()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = False
        self._source = None
        self._describe = None
        self._next_check = 0.0
        self._fd: int | None = None
        try:
            self._fd = self._open()
        except OSError as exc:
            self._stop(f"{exc.strerror or exc}")
        except ValueError as exc:
            self._stop(str(exc))
        self._thread = threading.Thread(target=self._run, name="relay-record", daemon=True)
        if self._fd is not None:
            self._thread.start()

    def _open(self) -> int:
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644)
        try:
            size = os.fstat(fd).st_size
            if size:
                with open(self.path, "rb") as f:
                    head = f.read(len(RECORDING_MAGIC))
                if head != RECORDING_MAGIC:     # never append to a file of something else
                    raise ValueError(f"expected a recording ({RECORDING_MAGIC[:7].decode()}) "
                                     f"or a new file, got {size} bytes of something else")
        except BaseException:
            os.close(fd)
            raise
        return fd

    def _stop(self, why: str) -> None:
        """Recording off for good, said once."""
        if self.error is None:
            self.error = why
            print(f"ground relay: warning: relay.record: {self.path}: {why}; not recording "
                  f"from now on", file=self.out, flush=True)

    def warnings(self) -> list[str]:
        """For the relay's status: the reason recording stopped, if it did."""
        return [] if self.error is None else [f"relay.record: {self.path}: {self.error}"]

    # -- the relay's calls ------------------------------------------------------------

    def begin(self, source) -> None:
        """A header for ``source`` (after each open: its describe() may have changed)."""
        self._source = source
        self._write_header(source)

    def _write_header(self, source) -> None:
        if self.error is not None:
            return
        try:
            desc = source.describe()
            # a replay's frames are its recorded source's: record them as that kind
            kind = getattr(source, "record_kind", None) or source.kind
            data = header_bytes(kind, desc, time.time())
        except Exception as exc:        # a describe() that is not JSON: say so, go on
            self._stop(f"the source's description cannot be recorded ({exc})")
            return
        self._describe = desc
        with self._lock:
            self._buf += data
        self.counters["headers"] += 1
        self._wake.set()

    def add(self, frame) -> None:
        """Append ``frame`` (its raw bytes and arrival); never blocks on the disk."""
        raw = frame.raw
        if self.error is not None or raw is None or not 0 < len(raw) <= RECORDING_MAX_RAW:
            self.counters["not_recorded"] += 1
            return
        src = self._source
        if src is not None and frame.arrival >= self._next_check:
            self._next_check = frame.arrival + DESCRIBE_CHECK_S
            try:
                changed = src.describe() != self._describe
            except Exception:
                changed = False
            if changed:
                self._write_header(src)
        with self._lock:
            if len(self._buf) + len(raw) + RECORDING_RECORD.size > self.max_buffer:
                self.counters["dropped"] += 1
                return
            self._buf += RECORDING_RECORD.pack(len(raw), frame.arrival)
            self._buf += raw
            n = len(self._buf)
        self.counters["records"] += 1
        if n >= FLUSH_BYTES:
            self._wake.set()

    def close(self) -> None:
        """Write what is waiting, close the file. Safe to call twice."""
        self._closing = True
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.fsync(fd)
            except OSError:
                pass
            os.close(fd)

    # -- the writer thread --------------------------------------------------------------

    def _run(self) -> None:
        while True:
            self._wake.wait(self.flush_s)
            self._wake.clear()
            closing = self._closing
            with self._lock:
                data, self._buf = self._buf, bytearray()
            if data and self.error is None:
                self._write(data)
            if closing:
                return

    def _write(self, data: bytearray) -> None:
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                self.counters["bytes"] += n
                view = view[n:]
        except OSError as exc:
            self.counters["write_errors"] += 1
            self._stop(exc.strerror or str(exc))
