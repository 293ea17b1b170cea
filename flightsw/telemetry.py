"""Telemetry: the live stream to the ground and the full-rate onboard log.

- :class:`LiveStream`: every k-th tick (``telemetry.rate_hz``, 50 Hz by default) a
  live frame (flightsw.wire, msgpack, under 256 bytes) goes to the ground over UDP.
  Filling and sending it allocates nothing; a send the socket refuses is counted.
- :class:`LogWriter`: the tick record of every tick goes into blocks of
  ``telemetry.block_records`` records. The loop only copies the record into a
  preallocated block; a background thread checksums full blocks and writes them
  (the loop never waits on the disk: when every block is still waiting for the disk,
  records are dropped and counted). At the end the partial block is written, the file
  flushed and fsynced. Format: flightsw.wire (onboard log v1).
- :func:`read_log`: a log file to numpy arrays, up to its last whole block.
- :class:`Telemetry`: the TelemetrySink port, both of the above.

Requirements (tests/test_telemetry.py): TEL-1 a log holds every tick record, bit for
bit; TEL-2 a log cut anywhere reads up to its last whole block; TEL-3 live frames
decode with msgpack to the record's values; TEL-4 no allocation per tick.
"""

from __future__ import annotations

import binascii
import math
import datetime as _dt
import os
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from .posein import REJECT_FIELDS
from .record import RecordLayout
from .wire import BLOCK_HEADER, BLOCK_MAGIC, LIVE_FIELDS, LOG_MAGIC, LOG_VERSION, LiveFrame

__all__ = ["LiveStream", "LogWriter", "LogData", "read_log", "Telemetry"]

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
_F32_MAX = 3.4028234663852886e38
_INF = float("inf")


class LiveStream:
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
        self._count += 1
        if self._count < self._every:
            return
        self._count = 0
        v = self.frame.values
        idx = self._idx
        scale = self._scale
        i = 0
        big = _F32_MAX
        while i < self._n:
            j = idx[i]
            if j >= 0:
                x = record[j] * scale[i]
                # float32 cannot hold it: packing would raise, so send +-inf
                if x > big:
                    x = _INF
                elif x < -big:
                    x = -_INF
                v[i] = x
            else:
                rej = 0.0
                rj = self._rej
                k = 0
                while k < self._nrej:
                    rej += record[rj[k]]
                    k += 1
                v[i] = rej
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


class LogWriter:
    """The onboard log of one run at ``path`` (created, never overwritten).

    ``header``: JSON-like values stored in the file header (run id, release, the
    configuration text...). ``ring``: how many blocks may wait for the disk.
    """

    def __init__(self, path: str | Path, layout: RecordLayout, header: dict,
                 block_records: int = 250, ring: int = 8):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        meta = {"v": LOG_VERSION, "fields": list(layout.names),
                "units": [f.unit for f in layout.fields], "record_bytes": 8 * layout.size,
                "n_nozzles": layout.n_nozzles, "block_records": block_records,
                "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat()}
        meta.update(header)
        if meta.get("started_utc") is None:    # a deterministic (lockstep) log: no wall time
            meta.pop("started_utc")
        head = msgpack.packb(meta, use_bin_type=True)
        os.write(self._fd, LOG_MAGIC + struct.pack("<I", len(head)) + head)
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
        self._state = [_FREE] * ring
        self._count = [0] * ring          # records in each block
        self._ring = ring
        self._cur = 0
        self._pos = 0
        self._filling = True
        self._rec = None
        self._rec_bytes = None
        self.dropped_records = 0.0
        self.blocks_written = 0
        self.records_written = 0
        self._block_no = 0
        self._next_write = 0
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flightsw-log", daemon=True)
        self._thread.start()

    def append(self, record) -> None:
        """Copy one tick record (an ``array('d')`` of the layout's size) into the log."""
        if not self._filling:
            # Waiting for a free block: is the next one free now?
            nxt = self._cur
            if self._state[nxt] != _FREE:
                self.dropped_records += 1.0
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

    def _write_block(self, i: int) -> None:
        blk = self._blocks[i]
        n = self._count[i]
        end = BLOCK_HEADER.size + n * self.record_bytes
        payload = memoryview(blk)[BLOCK_HEADER.size:end]
        BLOCK_HEADER.pack_into(blk, 0, BLOCK_MAGIC, self._block_no, n, binascii.crc32(payload))
        view = memoryview(blk)[:end]
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
        self._block_no += 1
        self.blocks_written += 1
        self.records_written += n

    def _run(self) -> None:
        try:
            while True:
                i = self._next_write
                if self._state[i] == _FULL:
                    self._write_block(i)
                    self._state[i] = _FREE
                    self._next_write = (i + 1) % self._ring
                    continue
                if self._stop.is_set():
                    return
                time.sleep(0.02)
        except BaseException as exc:   # disk full, I/O error: reported at close
            self._error = exc

    def close(self) -> None:
        """Write what is left, flush and fsync. Raises the writer's I/O error, if any."""
        if self._fd < 0:
            return
        if self._filling and self._pos:
            self._hand_over()
        self._stop.set()
        self._thread.join()
        try:
            if self._error is None:
                # Blocks the thread had not reached yet (it stops once caught up).
                i = self._next_write
                while self._state[i] == _FULL:
                    self._write_block(i)
                    self._state[i] = _FREE
                    i = (i + 1) % self._ring
                os.fsync(self._fd)
        finally:
            os.close(self._fd)
            self._fd = -1
        if self._error is not None:
            raise self._error


@dataclass
class LogData:
    """A log read back. ``records``: (N, W) float64, columns ``fields``."""

    header: dict
    fields: tuple[str, ...]
    records: np.ndarray
    blocks: int
    complete: bool          # False if the file ends in a partial or damaged block
    trailing_bytes: int     # bytes after the last whole block

    def column(self, name: str) -> np.ndarray:
        return self.records[:, self.fields.index(name)]

    def as_structured(self) -> np.ndarray:
        """The records as a structured array, one named float64 field per column."""
        dt = np.dtype([(n, "<f8") for n in self.fields])
        return np.ascontiguousarray(self.records).view(dt).reshape(-1)


class LogFormatError(ValueError):
    pass


def read_log(path: str | Path) -> LogData:
    """Read an onboard log: its header and every whole, checksummed block.

    Raises :class:`LogFormatError` if the file is not a log (bad magic or header);
    a damaged or partial tail is not an error: reading stops there and
    ``complete`` is False.
    """
    data = Path(path).read_bytes()
    if not data.startswith(LOG_MAGIC) or len(data) < len(LOG_MAGIC) + 4:
        raise LogFormatError(f"{path}: expected an onboard log (magic {LOG_MAGIC!r}), got "
                             f"{data[:8]!r}")
    (hlen,) = struct.unpack_from("<I", data, len(LOG_MAGIC))
    start = len(LOG_MAGIC) + 4
    try:
        header = msgpack.unpackb(data[start:start + hlen], raw=False)
    except Exception as exc:
        raise LogFormatError(f"{path}: expected a msgpack header of {hlen} bytes, got "
                             f"{type(exc).__name__}") from None
    if not isinstance(header, dict) or header.get("v") != LOG_VERSION:
        raise LogFormatError(f"{path}: expected log version {LOG_VERSION}, got "
                             f"{header.get('v') if isinstance(header, dict) else header!r}")
    fields = tuple(header["fields"])
    rb = int(header["record_bytes"])
    off = start + hlen
    chunks = []
    blocks = 0
    complete = True
    while off < len(data):
        if len(data) - off < BLOCK_HEADER.size:
            complete = False
            break
        magic, number, count, crc = BLOCK_HEADER.unpack_from(data, off)
        end = off + BLOCK_HEADER.size + count * rb
        if magic != BLOCK_MAGIC or number != blocks or end > len(data):
            complete = False
            break
        payload = data[off + BLOCK_HEADER.size:end]
        if binascii.crc32(payload) != crc:
            complete = False
            break
        chunks.append(np.frombuffer(payload, dtype="<f8").reshape(count, rb // 8))
        blocks += 1
        off = end
    records = np.concatenate(chunks) if chunks else np.empty((0, rb // 8))
    return LogData(header, fields, records, blocks, complete, len(data) - off)


class Telemetry:
    """The TelemetrySink of the platform: the live stream and the log, either may be
    None."""

    def __init__(self, live: LiveStream | None, log: LogWriter | None):
        self.live = live
        self.log = log
        self._live = live.write if live is not None else None
        self._log = log.append if log is not None else None

    def write(self, record) -> None:
        if self._live is not None:
            self._live(record)
        if self._log is not None:
            self._log(record)

    def close(self) -> None:
        if self.live is not None:
            self.live.close()
        if self.log is not None:
            self.log.close()
