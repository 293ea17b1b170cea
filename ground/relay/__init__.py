"""The motion-capture relay (``ground relay``): a process of its own, beside the ground
daemon, that turns a motion-capture system's frames into each platform's pose packets.

A :class:`~ground.relay.frames.Source` (NatNet, libmotioncapture, SPOT, a replay of a
recording) yields :class:`~ground.relay.frames.Frame` objects; the relay maps each
rigid body to its platform, transforms it into the table frame, packs (and signs) a
pose packet and sends it to the platform. It is a process of its own so that nothing
the ground daemon does (a run's collection, a report) ever delays a pose.

Vendor libraries (natnet, motioncapture) are imported lazily, by the source that
needs them; ``pip install 'flightsw[relay]'`` installs them.
"""

from ground.relay.frames import Body, Frame, Source, SourceError

__all__ = ["Body", "Frame", "Source", "SourceError"]
