"""Telemetry: the live stream to the ground and the full-rate onboard log.

- :class:`LiveStream`: every k-th tick (``telemetry.rate_hz``, 50 Hz by default) a
  live frame (flightsw.wire, msgpack, under 256 bytes) goes to the ground over UDP.
  Filling and sending it allocates nothing; a send the socket refuses is counted.
- :class:`LogWriter`: the tick record of every tick goes into blocks of
  ``telemetry.block_records`` records. The loop only copies the record into a
  preallocated block; a background thread checksums full blocks and writes them
  (the loop never waits on the disk: when every block is still waiting for the disk,
  records are dropped and counted). At the end the partial block and the end record
  are written, the file fsynced. A full disk or an I/O error stops the writing, not
  the run: every record not stored from then on is counted, and ``close()`` never
  raises. Format: flightsw.wire (onboard log v1).
- :func:`read_log`, :func:`read_log_bytes`: a log to numpy arrays, up to its last
  whole block; anything that is not a log raises :class:`LogFormatError`, only.
- :class:`Telemetry`: the TelemetrySink port, both of the above.

Requirements (tests/flightsw/io/test_telemetry.py): TEL-1 a log holds every tick record, bit for
bit; TEL-2 a log cut anywhere reads up to its last whole block, and is complete only
if its writer closed it; TEL-3 live frames decode with msgpack to the record's values;
TEL-4 no allocation per tick; TEL-5 a full disk or an I/O error loses only what did
not fit, counted, and never raises from close(); TEL-6 what is not a log raises
LogFormatError and nothing else (tests/fuzz/test_fuzz_log.py); TEL-7 live frames
carry finite values only.
"""

from __future__ import annotations

import binascii
import datetime as _dt
import errno
import math
import os
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

import flightsw
from flightsw.io.posein import REJECT_FIELDS
from flightsw.tick.ports import TelemetrySinkBase
from flightsw.tick.record import RecordLayout
from flightsw.wire import (BLOCK_HEADER, BLOCK_MAGIC, END_MAGIC, END_RECORD, F32_MAX, LIVE_FIELDS,
                   LOG_MAGIC, LOG_MAX_BLOCK_RECORDS, LOG_VERSION, LiveFrame)

__all__ = ["LiveStream", "LogWriter", "LogError", "LogData", "LogFormatError", "read_log",
           "read_log_bytes", "Telemetry"]

# Record fields behind each live field, and the factor to the live unit.
_LIVE_SOURCE = {
    "t": ("t", 1.0), "state": ("state", 1.0), "faults": ("faults", 1.0),
    "x": ("est_x", 1.0), "y": ("est_y", 1.0), "theta": ("est_theta", 1.0),
    "vx": ("est_vx", 1.0), "vy": ("est_vy", 1.0), "omega": ("est_omega", 1.0),
    "des_x": ("des_x", 1.0), "des_y": ("des_y", 1.0), "des_theta": ("des_theta", 1.0),
    "track_err": ("track_err", 1.0), "cmd_fx": ("cmd_fx", 1.0), "cmd_fy": ("cmd_fy", 1.0),
    "cmd_tau": ("cmd_tau", 1.0), "slips": ("slips", 1.0), "late_us": ("late", 1e6),
    "compute_us": ("compute_prev", 1e6), "rx_accepted": ("rx_accepted", 1.0),
    "rx_rejected": (None, 1.0), "pose_missing": ("pose_missing", 1.0),
    "sat_force": ("sat_force", 1.0),
}
_REJECT_FIELDS = REJECT_FIELDS
CLOSE_TIMEOUT_S = 30.0      # LogWriter.close: the longest wait for the writer thread
_F32_MAX = F32_MAX
_F32_MIN = -F32_MAX        # made once: negating in the loop would make a float per value


class LiveStream(TelemetrySinkBase):
    """The decimated live stream. ``write(record)`` every tick."""

    def __init__(self, layout: RecordLayout, host: str, port: int, rate_hz: float,
                 loop_rate_hz: float, token: int = 0):
        assert tuple(_LIVE_SOURCE) == LIVE_FIELDS
        self.frame = LiveFrame(layout.n_nozzles, token)
        self.address = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self._sendto = self.sock.sendto
        idx = []
        scale = []
        for name in LIVE_FIELDS:
            src, k = _LIVE_SOURCE[name]
            idx.append(-1 if src is None else layout.index[src])
            scale.append(k)
        first_valve = layout.index["valve_0"]
        for i in range(layout.n_nozzles):
            idx.append(first_valve + i)
            scale.append(1.0)
        self._idx = idx
        self._scale = scale
        self._rej = [layout.index[f] for f in _REJECT_FIELDS]
        self._nrej = len(self._rej)
        self._n = len(idx)
        self._every = max(1, math.ceil(loop_rate_hz / rate_hz - 1e-9))
        self._count = self._every - 1
        self.sent = 0.0
        self.dropped = 0.0

    def write(self, record) -> None:
        """Every tick: every k-th call fills the frame from ``record`` (the tick record,
        an ``array('d')``) and sends it. Values go out finite (see flightsw.wire): NaN
        as 0.0 (the record's ``faults`` has the NON_FINITE bit then), beyond float32,
        infinities included, as +-F32_MAX. Allocates nothing."""
        self._count += 1
        if self._count < self._every:
            return
        self._count = 0
        v = self.frame.values
        idx = self._idx
        scale = self._scale
        i = 0
        big = _F32_MAX
        small = _F32_MIN
        while i < self._n:
            j = idx[i]
            if j >= 0:
                x = record[j] * scale[i]
            else:
                x = 0.0
                rj = self._rej
                k = 0
                while k < self._nrej:
                    x += record[rj[k]]
                    k += 1
            # float32 holds neither NaN nor more than F32_MAX (a store might raise, or
            # make inf): the ground gets finite numbers only, and a NaN is a fault
            # already (Fault.NON_FINITE in "faults")
            if x > big:
                x = big
            elif x < small:
                x = small
            elif x != x:
                x = 0.0
            v[i] = x
            i += 1
        self.frame.stamp()
        try:
            self._sendto(self.frame.buffer, self.address)
            self.sent += 1.0
        except OSError:
            self.dropped += 1.0

    def close(self) -> None:
        self.sock.close()


_FREE, _FULL = 0, 1
_HEADER_DEPTH = 16       # nesting of header values (the writer's are 2 deep at most)


class LogError(OSError):
    """The onboard log could not be made: its folder, the file or its header could not
    be created or written (a full disk, a read-only or missing file system). The
    message names the path and the reason; ``errno`` is the underlying error's, and
    nothing is left behind."""

    def __init__(self, path: Path, what: str, exc: OSError):
        why = exc.strerror or str(exc) or type(exc).__name__
        if exc.errno is None:
            super().__init__(f"{path}: {what}: {why}")
        else:       # str(): "[Errno 28] /x/y.fswlog: cannot write the log's header: No space..."
            super().__init__(exc.errno, f"{path}: {what}: {why}")
        self.path = path


def _describe(exc: BaseException) -> str:
    """A short one-line account of an error: ``"OSError: [Errno 28] No space left on
    device"``."""
    return f"{type(exc).__name__}: {exc}".replace("\n", " ")[:200]


def _show(value) -> str:
    """A value found in a file, for a message: its repr, cut to 60 characters."""
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


def _plain(value, depth: int) -> str | None:
    """None if ``value`` is JSON-like (str, int, float, bool, None, lists and str-keyed
    dicts of those) and nested at most ``depth`` deep; else what is wrong."""
    if value is None or type(value) in (str, int, float, bool):
        return None
    if depth == 0:
        return f"values nested at most {_HEADER_DEPTH} deep, got deeper"
    if type(value) is list:
        for x in value:
            bad = _plain(x, depth - 1)
            if bad:
                return bad
        return None
    if type(value) is dict:
        for k, x in value.items():
            if type(k) is not str:
                return f"string keys, got {_show(k)}"
            bad = _plain(x, depth - 1)
            if bad:
                return bad
        return None
    return f"JSON-like values, got a {type(value).__name__}"


def _int_in(header: dict, key: str, lo: int, hi: int, required: bool) -> str | None:
    if key not in header:
        return f"{key!r}: expected an integer in [{lo}, {hi}], got none" if required else None
    x = header[key]
    if type(x) is not int or not lo <= x <= hi:      # (True is no integer here)
        return f"{key!r}: expected an integer in [{lo}, {hi}], got {_show(x)}"
    return None


def _header_problem(header) -> str | None:
    """None if ``header`` is a valid onboard log v1 header (flightsw.wire), else what
    was expected and what was found. Used by the writer and the reader alike."""
    if type(header) is not dict:
        return f"expected a map, got a {type(header).__name__}"
    bad = _plain(header, _HEADER_DEPTH)
    if bad:
        return f"expected {bad}"
    v = header.get("v")
    if type(v) is not int or v != LOG_VERSION:
        return f"'v': expected log version {LOG_VERSION}, got {_show(v) if 'v' in header else 'none'}"
    fields = header.get("fields")
    if type(fields) is not list or not fields:
        return f"'fields': expected a non-empty list of names, got {_show(fields)}"
    for f in fields:
        if type(f) is not str or not f:
            return f"'fields': expected non-empty strings, got {_show(f)}"
    if len(set(fields)) != len(fields):
        twice = next(f for i, f in enumerate(fields) if f in fields[:i])
        return f"'fields': expected distinct names, got {_show(twice)} twice"
    if "units" in header:
        units = header["units"]
        if type(units) is not list or len(units) != len(fields) \
                or not all(type(u) is str for u in units):
            return (f"'units': expected a list of {len(fields)} strings (one per field), "
                    f"got {_show(units)}")
    rb = header.get("record_bytes")
    if type(rb) is not int or rb != 8 * len(fields):
        return (f"'record_bytes': expected {8 * len(fields)} (8 x {len(fields)} fields), "
                f"got {_show(rb) if 'record_bytes' in header else 'none'}")
    return (_int_in(header, "n_nozzles", 0, 255, False)
            or _int_in(header, "block_records", 1, LOG_MAX_BLOCK_RECORDS, False))


def _write_all(fd: int, data) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:      # (a file never does this; a broken fake might loop forever)
            raise OSError(errno.EIO, f"write returned {written}")
        view = view[written:]


class LogWriter:
    """The onboard log of one run at ``path`` (created, never overwritten).

    ``header``: JSON-like values stored in the file header (run id, release, the
    configuration text...). ``ring``: how many blocks may wait for the disk.

    Raises FileExistsError if ``path`` exists, :class:`LogError` (an OSError) if the
    file cannot be made or its header written (nothing is left behind then), and
    ValueError for a header or block size the format cannot hold.

    After that nothing raises: a write error (ENOSPC, EIO) stops the writing; from
    then on every record not stored is counted in :attr:`dropped_records` and the
    error is kept in :attr:`error`. Counters: ``records_written``, ``blocks_written``
    (in the file), ``dropped_records`` (appended but not in the file; once closed, the
    figure in the end record).
    """

    def __init__(self, path: str | Path, layout: RecordLayout, header: dict,
                 block_records: int = 250, ring: int = 8):
        self.path = Path(path)
        if type(block_records) is not int or not 1 <= block_records <= LOG_MAX_BLOCK_RECORDS:
            raise ValueError(f"LogWriter: block_records: expected an integer in "
                             f"[1, {LOG_MAX_BLOCK_RECORDS}], got {block_records!r}")
        if type(ring) is not int or ring < 1:
            raise ValueError(f"LogWriter: ring: expected an integer >= 1, got {ring!r}")
        meta = {"v": LOG_VERSION, "fields": list(layout.names),
                "units": [f.unit for f in layout.fields], "record_bytes": 8 * layout.size,
                "n_nozzles": layout.n_nozzles, "block_records": block_records,
                "flightsw_version": flightsw.__version__,  # the build that wrote it
                "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat()}
        meta.update(header)
        if meta.get("started_utc") is None:    # a deterministic (lockstep) log: no wall time
            meta.pop("started_utc")
        bad = _header_problem(meta)            # never write what read_log would refuse
        if bad:
            raise ValueError(f"LogWriter: header: {bad}")
        head = msgpack.packb(meta, use_bin_type=True)
        self.record_bytes = 8 * layout.size
        self.block_records = block_records
        size = BLOCK_HEADER.size + block_records * self.record_bytes
        self._blocks = [bytearray(size) for _ in range(ring)]
        # One memoryview per record slot of every block, made once.
        self._slots = []
        for blk in self._blocks:
            mv = memoryview(blk)
            self._slots.append([mv[BLOCK_HEADER.size + i * self.record_bytes:
                                   BLOCK_HEADER.size + (i + 1) * self.record_bytes]
                                for i in range(block_records)])
        self._end = bytearray(END_RECORD.size)
        self._state = [_FREE] * ring
        self._count = [0] * ring          # records in each block
        self._ring = ring
        self._cur = 0
        self._pos = 0
        self._filling = True
        self._rec = None
        self._rec_bytes = None
        self._dropped = 0.0       # by the loop (a float: += allocates nothing)
        self._lost = 0            # in blocks never written (counted at close)
        self._stopped = False     # True once writing failed or the log is closed
        self._abandoned = False   # True once close() stopped waiting for the writer
        self.blocks_written = 0
        self.records_written = 0
        self.errors: list[str] = []
        self._block_no = 0
        self._next_write = 0
        self._fd = -1
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flightsw-log", daemon=True)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogError(self.path, "cannot make the log's folder", exc) from None
        self._fd = self._create()
        try:
            _write_all(self._fd, LOG_MAGIC + struct.pack("<I", len(head)) + head)
            self._good = len(LOG_MAGIC) + 4 + len(head)    # file size up to the last whole block
            self._thread.start()
        except BaseException as exc:
            self._discard()
            if isinstance(exc, OSError):
                raise LogError(self.path, "cannot write the log's header", exc) from None
            raise

    def _create(self) -> int:
        try:
            return os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise                              # never overwritten: the caller's mistake
        except OSError as exc:
            raise LogError(self.path, "cannot create the log", exc) from None

    def _discard(self) -> None:
        """Remove the half-made file (the header could not be written)."""
        try:
            os.close(self._fd)
        except OSError:
            pass
        self._fd = -1
        try:
            os.unlink(self.path)
        except OSError:
            pass

    @property
    def dropped_records(self) -> int:
        """Records appended that are not in the file (ring full, write error)."""
        return int(self._dropped) + self._lost

    @property
    def error(self) -> str | None:
        """The first error of the writing (e.g. "OSError: [Errno 28] No space left on
        device"), or None."""
        return self.errors[0] if self.errors else None

    def append(self, record) -> None:
        """Copy one tick record (an ``array('d')`` of the layout's size) into the log.
        Never blocks, allocates nothing, never raises."""
        if self._stopped:                      # the disk failed: nothing more is kept
            self._dropped += 1.0
            return
        if not self._filling:
            # Waiting for a free block: is the next one free now?
            nxt = self._cur
            if self._state[nxt] != _FREE:
                self._dropped += 1.0
                return
            self._filling = True
            self._pos = 0
        if record is not self._rec:            # a byte view of the record, made once
            self._rec = record
            self._rec_bytes = memoryview(record).cast("B")
        slots = self._slots[self._cur]
        slots[self._pos][:] = self._rec_bytes
        self._pos += 1
        if self._pos == self.block_records:
            self._hand_over()

    def _hand_over(self) -> None:
        cur = self._cur
        self._count[cur] = self._pos
        self._state[cur] = _FULL
        nxt = cur + 1
        if nxt == self._ring:
            nxt = 0
        self._cur = nxt
        self._pos = 0
        if self._state[nxt] != _FREE:
            self._filling = False

    # -- the writer thread -----------------------------------------------------------

    def _write_block(self, i: int, fd: int) -> None:
        blk = self._blocks[i]
        n = self._count[i]
        end = BLOCK_HEADER.size + n * self.record_bytes
        payload = memoryview(blk)[BLOCK_HEADER.size:end]
        BLOCK_HEADER.pack_into(blk, 0, BLOCK_MAGIC, self._block_no, n, binascii.crc32(payload))
        _write_all(fd, memoryview(blk)[:end])
        self._good += end
        self._block_no += 1
        self.blocks_written += 1
        self.records_written += n

    def _fail(self, exc: BaseException) -> None:
        """A write failed: stop writing, and cut the file back to its last whole block
        (a short write may have left part of one), which also gives back the room the
        end record needs on a full disk."""
        self._stopped = True
        self.errors.append(_describe(exc))
        try:
            os.ftruncate(self._fd, self._good)
            os.lseek(self._fd, self._good, os.SEEK_SET)
        except OSError as exc2:    # (/dev/full, a dead disk): the reader stops there anyway
            self.errors.append(_describe(exc2))

    def _run(self) -> None:
        fd = self._fd              # its own copy: close() may give up on this thread
        try:
            while True:
                i = self._next_write
                if self._state[i] == _FULL:
                    self._write_block(i, fd)
                    if self._abandoned:
                        # close() gave up waiting on this write (a hung disk): write
                        # nothing more, and give the descriptor back.
                        os.close(fd)
                        return
                    self._state[i] = _FREE
                    self._next_write = (i + 1) % self._ring
                    continue
                if self._stop.is_set():
                    return
                time.sleep(0.02)
        except BaseException as exc:   # disk full, I/O error: blocks from here are lost
            if self._abandoned:        # already given up on and counted: just let go
                os.close(fd)
                return
            self._fail(exc)

    def close(self) -> None:
        """Write what is left and the end record, fsync, close. Never raises: an error
        is kept in :attr:`error` (and :attr:`errors`), and what could not be written is
        counted in :attr:`dropped_records`. A second call does nothing."""
        if self._fd < 0:
            return
        if self._filling and self._pos:
            self._hand_over()
        self._stop.set()
        self._thread.join(timeout=CLOSE_TIMEOUT_S)
        if self._thread.is_alive():
            # A disk that hangs inside a write (a dying SD card, a stalled network
            # mount): the run's end is not held up by it. The file is left as it is
            # (its blocks so far are readable); its descriptor stays with the thread.
            # Every record not yet written is counted lost (the block in the hung
            # write too: whether it lands is the disk's affair).
            self._stopped = True
            self._abandoned = True
            self._lost = sum(self._count[i] for i in range(self._ring)
                             if self._state[i] == _FULL)
            self.errors.append(f"the disk took no block for {CLOSE_TIMEOUT_S:g} s: the "
                               f"log ends at its last whole block, without an end record")
            self._fd = -1
            return
        if not self._stopped:
            try:
                # Blocks the thread had not reached yet (it stops once caught up).
                i = self._next_write
                while self._state[i] == _FULL:
                    self._write_block(i, self._fd)
                    self._state[i] = _FREE
                    i = (i + 1) % self._ring
            except Exception as exc:
                self._fail(exc)
        self._stopped = True                   # appends from now on are dropped
        self._lost = sum(self._count[i] for i in range(self._ring) if self._state[i] == _FULL)
        end = self._end
        END_RECORD.pack_into(end, 0, END_MAGIC, self._block_no, self.records_written,
                             self.dropped_records, 0)
        struct.pack_into("<I", end, END_RECORD.size - 4,
                         binascii.crc32(memoryview(end)[:END_RECORD.size - 4]))
        try:
            _write_all(self._fd, end)
        except Exception as exc:
            self._fail(exc)                    # (no half end record left behind)
        try:
            os.fsync(self._fd)
        except Exception as exc:
            self.errors.append(_describe(exc))
        try:
            os.close(self._fd)
        except Exception as exc:
            self.errors.append(_describe(exc))
        self._fd = -1


@dataclass
class LogData:
    """A log read back. ``records``: (N, W) float64, columns ``fields`` (W of them)."""

    header: dict
    fields: tuple[str, ...]
    records: np.ndarray
    blocks: int
    complete: bool          # the end record closes the file: the writer closed the log
    trailing_bytes: int     # bytes after the last whole block (or the end record)
    dropped_records: int | None = None   # the writer's count, from the end record

    def column(self, name: str) -> np.ndarray:
        return self.records[:, self.fields.index(name)]

    def as_structured(self) -> np.ndarray:
        """The records as a structured array, one named float64 field per column."""
        dt = np.dtype([(n, "<f8") for n in self.fields])
        return np.ascontiguousarray(self.records).view(dt).reshape(-1)


class LogFormatError(ValueError):
    """Not an onboard log v1: the message names the file, what was expected and what
    was found."""


def read_log_bytes(data: bytes, name: str = "log") -> LogData:
    """Read an onboard log from its bytes: its header and every whole, checksummed
    block, in order (no file I/O; ``name`` is for messages).

    Raises :class:`LogFormatError`, and nothing else, if ``data`` is not a log (magic,
    header length, msgpack, or a header field wrong: see flightsw.wire). A damaged,
    partial or missing tail is not an error: reading stops at the first block that is
    not whole, in sequence and matching its CRC, and ``complete`` is False unless a
    valid end record follows the last block and ends the data.
    """
    data = bytes(data)
    n = len(data)
    start = len(LOG_MAGIC) + 4
    if n < start or not data.startswith(LOG_MAGIC):
        raise LogFormatError(f"{name}: expected an onboard log (magic {LOG_MAGIC!r} and a "
                             f"header length), got {_show(data[:start])} ({n} bytes)")
    (hlen,) = struct.unpack_from("<I", data, len(LOG_MAGIC))
    if hlen > n - start:
        raise LogFormatError(f"{name}: header: expected {hlen} bytes (its length field), "
                             f"got {n - start} in the file")
    try:
        header = msgpack.unpackb(data[start:start + hlen], raw=False)
    except Exception as exc:     # msgpack raises many kinds: any is "not a header"
        raise LogFormatError(f"{name}: header: expected {hlen} bytes of msgpack, got "
                             f"{_describe(exc)}") from None
    bad = _header_problem(header)
    if bad:
        raise LogFormatError(f"{name}: header: {bad}")
    fields = tuple(header["fields"])
    width = len(fields)
    rb = header["record_bytes"]
    most = header.get("block_records", LOG_MAX_BLOCK_RECORDS)
    mv = memoryview(data)
    off = start + hlen
    chunks = []
    blocks = 0
    total = 0
    complete = False
    dropped = None
    while off < n:
        if data[off:off + 4] == END_MAGIC:
            if n - off >= END_RECORD.size:
                _, nb, nr, nd, crc = END_RECORD.unpack_from(data, off)
                if crc == binascii.crc32(mv[off:off + END_RECORD.size - 4]) \
                        and nb == blocks and nr == total:
                    dropped = nd
                    off += END_RECORD.size
                    complete = off == n
            break
        if n - off < BLOCK_HEADER.size:
            break
        magic, number, count, crc = BLOCK_HEADER.unpack_from(data, off)
        # count is bounded before it sizes anything: a damaged one is a damaged block
        if magic != BLOCK_MAGIC or number != blocks or not 1 <= count <= most:
            break
        end = off + BLOCK_HEADER.size + count * rb
        if end > n:
            break
        payload = mv[off + BLOCK_HEADER.size:end]
        if binascii.crc32(payload) != crc:
            break
        chunks.append(np.frombuffer(payload, dtype="<f8").reshape(count, width))
        blocks += 1
        total += count
        off = end
    records = np.concatenate(chunks) if chunks else np.empty((0, width))
    return LogData(header, fields, records, blocks, complete, n - off, dropped)


def read_log(path: str | Path) -> LogData:
    """Read the onboard log file at ``path`` (see :func:`read_log_bytes`).

    Raises OSError (FileNotFoundError, PermissionError, IsADirectoryError...) if the
    file cannot be read, :class:`LogFormatError` if it is not a log.
    """
    return read_log_bytes(Path(path).read_bytes(), str(path))


class Telemetry(TelemetrySinkBase):
    """The TelemetrySink of the platform: the live stream and the log, either may be
    None. ``errors``: what went wrong closing them (strings), filled by close()."""

    def __init__(self, live: LiveStream | None, log: LogWriter | None):
        self.live = live
        self.log = log
        self._live = live.write if live is not None else None
        self._log = log.append if log is not None else None
        self.errors: list[str] = []
        self._closed = False

    def write(self, record) -> None:
        if self._live is not None:
            self._live(record)
        if self._log is not None:
            self._log(record)

    def close(self) -> None:
        """Close the live stream and the log, each whatever the other raised. Raises
        no Exception (the run's summary must still be made): errors are appended to
        :attr:`errors`, the log's among them (``"log: OSError: ..."``). A second call
        does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.live is not None:
                try:
                    self.live.close()
                except Exception as exc:
                    self.errors.append(f"live: {_describe(exc)}")
        finally:                 # (a KeyboardInterrupt above still closes the log)
            if self.log is not None:
                try:
                    self.log.close()
                except Exception as exc:     # (it does not raise: belt and braces)
                    self.errors.append(f"log: {_describe(exc)}")
                self.errors.extend(f"log: {e}" for e in self.log.errors)
