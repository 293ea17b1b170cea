"""The relay's status file (JSON, rewritten atomically once a second) and its reading,
shared by the relay (writer), ``ground relay status`` and the ground daemon (readers).

    {"version": 1, "state": "running" | "connecting" | "stopped", "written_at": unix_s,
     "pid": n, "source": {"kind", "frames", "decode_errors", "drops", "unknown_bodies",
     "unknown_names": [...], ...the source's other counters},
     "latency_us": {"p50", "p99", "max", "n"}   (frame arrival -> its last packet sent),
     "platforms": {NAME: {"poses_out", "untracked_out", "lost", "send_errors",
                          "clock_offset_s", "clock_warning", "last_tracked_age_s"}},
     "warnings": [...]}

It imports nothing of the relay's loop, so that the daemon may read it.
"""

from __future__ import annotations

import json
import os
import stat
import time
from pathlib import Path

__all__ = ["STATUS_VERSION", "write_status", "read_status", "read_small", "platform_entry",
           "platform_summary"]

STATUS_VERSION = 1
STALE_S = 5.0        # a status not rewritten for this long: its relay is not running
MAX_FILE = 1 << 20   # a status or clock file larger than this is not one (~1 kB a platform)


def read_small(path: str | Path, limit: int = MAX_FILE) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit``: ValueError for a
    larger one or one that is not a regular file (a FIFO would block the reader for
    good, /dev/zero never end), OSError as open() raises it. Readers call this once a
    second and on every ``ground platforms``: a file's size must not be their memory."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ValueError(f"{path}: not a regular file")
        chunks, left = [], limit + 1
        while left > 0:
            b = os.read(fd, min(left, 1 << 16))
            if not b:
                break
            chunks.append(b)
            left -= len(b)
    finally:
        os.close(fd)
    if left <= 0:
        raise ValueError(f"{path}: larger than {limit} bytes")
    return b"".join(chunks)


def write_status(path: str | Path, status: dict) -> None:
    """Write ``status`` to ``path`` atomically (a temporary file in the same folder,
    then os.replace): a reader sees the old file or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    data = json.dumps(status, indent=1, allow_nan=False).encode() + b"\n"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:                 # os.write may write less (a filesystem nearly full)
            view = view[os.write(fd, view):]
    except BaseException:
        os.close(fd)
        os.unlink(tmp)              # never a half status in place, nor left behind
        raise
    os.close(fd)
    os.replace(tmp, path)


def read_status(path: str | Path) -> dict | None:
    """The status in ``path``, or None when there is none (no relay ever ran there) or
    it is not a status (a file of something else, half-written by hand). Adds
    ``"age_s"``: seconds since it was written (by its own ``written_at``)."""
    try:
        obj = json.loads(read_small(path))
    except (OSError, ValueError):
        return None
    if not isinstance(obj, dict) or obj.get("version") != STATUS_VERSION:
        return None
    written = obj.get("written_at")
    obj["age_s"] = (time.time() - written) if isinstance(written, (int, float)) else None
    return obj


def platform_entry(status: dict | None, name: str) -> dict | None:
    """What ``ground platforms``/``ground status`` show of the relay for platform
    ``name``: its counters with the relay's state, the status's age and the latency;
    None when there is no status or it has no such platform."""
    if not status:
        return None
    p = (status.get("platforms") or {}).get(name)
    if not isinstance(p, dict):
        return None
    return {**p, "state": status.get("state"), "age_s": status.get("age_s"),
            "latency_us": status.get("latency_us")}


def platform_summary(entry: dict | None) -> str | None:
    """One line of a :func:`platform_entry` (None for None)."""
    if not entry:
        return None
    state = entry.get("state", "?")
    age = entry.get("age_s")
    if state != "stopped" and isinstance(age, (int, float)) and age > STALE_S:
        state = f"{state}? (status {age:.0f} s old)"
    off = entry.get("clock_offset_s")
    clock = f"offset {off:+.6f} s" if isinstance(off, (int, float)) else "offset unknown"
    if entry.get("clock_warning"):
        clock += f" ({entry['clock_warning']})"
    lat = entry.get("latency_us") or {}
    lat_text = (f", latency p50 {lat['p50']:.0f} us p99 {lat['p99']:.0f} us"
                if isinstance(lat.get("p50"), (int, float))
                and isinstance(lat.get("p99"), (int, float)) else "")
    return (f"relay {state}: {entry.get('poses_out', 0)} poses, "
            f"{entry.get('untracked_out', 0)} untracked ({entry.get('lost', 0)} lost), "
            f"{entry.get('send_errors', 0)} send errors; clock {clock}{lat_text}")
