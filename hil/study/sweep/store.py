"""A sweep's results: one row per trial, in a Parquet dataset written as results
arrive, so that an interrupted sweep resumes where it stopped.

The dataset is a folder (``trials.parquet/``) of part files, one per finished task,
each written whole to a hidden temporary name and renamed (a part is there complete
or not at all; Parquet readers skip names that start with a dot). A row's
``trial_key`` (point key, controller, seed: :func:`hil.study.sweep.spec.trial_key`)
is its identity: the store writes a key once, whatever comes again (a task re-run
after a worker was lost), and a resumed sweep flies only the keys not on record.

Columns: ``sweep``, ``point`` (the point's key), ``point_index``, ``trial_key``,
``controller``, ``seed``, one column per parameter (its key, e.g.
``scenario.mass_kg``), the metrics (``steady_max_mm``, ``steady_rms_mm``,
``transient_max_mm``, ``impulse_ns`` (the nozzles' total impulse, N s: the fuel),
``force_saturated_s``, ``torque_saturated_s``), ``faults`` (comma-separated),
``wall_s`` and ``code`` (the version that flew it).

Requirements (tests/hil/test_sweep.py): SWP-4 every trial is on record exactly once,
whatever is written twice; a part is complete or absent.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

__all__ = ["ResultStore", "StoreBusy", "METRICS"]

METRICS = ("steady_max_mm", "steady_rms_mm", "transient_max_mm", "impulse_ns",
           "force_saturated_s", "torque_saturated_s")


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:                     # (the export extra)
        raise RuntimeError("hil sweep needs pyarrow: pip install 'flightsw[sweep]'") from None
    return pa, pq


class StoreBusy(RuntimeError):
    """Another sweep is writing to the folder."""


class ResultStore:
    """The trials of a sweep in ``folder``/trials.parquet (module docstring). A writer
    holds the folder's lock (:meth:`lock`): two sweeps into one folder would each
    believe its own view of what is on record."""

    def __init__(self, folder: Path):
        self.folder = Path(folder) / "trials.parquet"
        self.folder.mkdir(parents=True, exist_ok=True)
        self._done: set[str] | None = None
        self._lock_fd: int | None = None

    def lock(self) -> None:
        """Take the folder for writing (an advisory lock, let go at exit or
        :meth:`unlock`); StoreBusy if another process holds it."""
        import fcntl

        fd = os.open(self.folder / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreBusy(f"{self.folder.parent}: another sweep is writing to it (its "
                            f"lock {self.folder / '.lock'} is held)") from None
        self._lock_fd = fd
        self._done = None                      # what is on record, read under the lock

    def unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def parts(self) -> list[Path]:
        return sorted(p for p in self.folder.glob("part-*.parquet"))

    def done(self) -> set[str]:
        """The trial keys on record."""
        if self._done is None:
            _, pq = _pa()
            keys: set[str] = set()
            for p in self.parts():
                keys.update(pq.read_table(p, columns=["trial_key"]).column(0).to_pylist())
            self._done = keys
        return self._done

    def write(self, rows: list[dict]) -> int:
        """Record ``rows`` (dicts of one schema); the keys already on record are left
        out. Returns how many were written."""
        done = self.done()
        fresh, seen = [], set()
        for r in rows:
            k = r["trial_key"]
            if k not in done and k not in seen:
                fresh.append(r)
                seen.add(k)
        if not fresh:
            return 0
        pa, pq = _pa()
        table = pa.Table.from_pylist(fresh)
        name = hashlib.sha256("\n".join(sorted(seen)).encode()).hexdigest()[:24]
        tmp = self.folder / f".part-{name}-{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp"
        pq.write_table(table, tmp)
        with open(tmp, "rb") as f:             # on disk before it is on record
            os.fsync(f.fileno())
        os.replace(tmp, self.folder / f"part-{name}.parquet")
        done.update(seen)
        return len(fresh)

    def table(self):
        """Every row on record (a pyarrow Table; empty with no part yet)."""
        pa, pq = _pa()
        parts = self.parts()
        if not parts:
            return pa.table({})
        table = pa.concat_tables([pq.read_table(p) for p in parts], promote_options="default")
        # a key once, whatever was written twice (a folder from before the lock)
        keys = table.column("trial_key").to_pylist()
        if len(set(keys)) == len(keys):
            return table
        first: dict[str, int] = {}
        for i, k in enumerate(keys):
            first.setdefault(k, i)
        return table.take(sorted(first.values()))
