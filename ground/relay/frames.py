"""What every motion-capture source hands the relay: frames of rigid bodies.

A source (NatNet, libmotioncapture, SPOT, a replay) implements :class:`Source`; the
relay calls :meth:`Source.next_frame` in its loop and gets a :class:`Frame` (or None
when nothing came within the timeout). A decoder never raises on bad bytes: it counts
``decode_errors`` and returns None.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = ["Body", "Frame", "Source", "SourceError"]


class SourceError(Exception):
    """A source could not be opened or has failed for good; ``str()`` is one line for
    the user (what, where, why), printed without a traceback."""


@dataclass(slots=True)
class Body:
    """One rigid body of a frame.

    ``name``: the source's rigid-body name (NatNet: its name in the model definitions,
    or its numeric id as text when it has none; SPOT: "red"/"black").
    ``tracked``: the source says the body is tracked in this frame (NatNet's
    tracking_valid); an untracked body is sent as UNTRACKED, never as its last pose.
    ``position``: (x, y, z) in the source's units (m or mm), mocap frame; None if the
    source has none (SPOT).
    ``quaternion``: (qx, qy, qz, qw), mocap frame; None if none.
    ``planar``: (x m, y m, theta rad) already in the table frame (SPOT); None otherwise.
    When ``planar`` is set the relay uses it as it is and does not transform.
    ``quality``: 0..1, the source's confidence (1.0 when it gives none).
    """

    name: str
    tracked: bool
    position: tuple[float, float, float] | None
    quaternion: tuple[float, float, float, float] | None
    planar: tuple[float, float, float] | None
    quality: float = 1.0


@dataclass(slots=True)
class Frame:
    """One frame of a source.

    ``arrival``: ``time.time()`` (s) when the relay received it (the ground's clock);
    ``arrival_ns``: ``time.perf_counter_ns()`` at the same moment (the latency's start);
    ``source_time``: the source's own frame time (s; NaN if it has none);
    ``number``: the source's frame number (-1 if none);
    ``bodies``: the rigid bodies in it;
    ``raw``: the bytes it was decoded from (for a recording), None if not available.
    """

    arrival: float
    arrival_ns: int
    source_time: float
    number: int
    bodies: list[Body]
    raw: bytes | None


@runtime_checkable
class Source(Protocol):
    """A motion-capture source.

    ``kind``: "natnet" | "motioncapture" | "spot" | "replay" (as ``relay.source``).
    ``counters``: at least "frames", "decode_errors", "drops" (integers; the relay
    copies them into its status once a second).
    """

    kind: str
    counters: dict[str, int]

    def open(self) -> None:
        """Connect. Raises :class:`SourceError` (one-line message) on failure."""
        ...

    def next_frame(self, timeout: float) -> Frame | None:
        """The next frame, waiting up to ``timeout`` s; None if none came (or what came
        could not be decoded, counted in ``decode_errors``)."""
        ...

    def close(self) -> None:
        """Disconnect; safe to call twice."""
        ...

    def describe(self) -> dict:
        """What a replay needs to decode this source's raw frames again (JSON-able):
        e.g. the NatNet protocol version and the rigid-body id -> name map."""
        ...
