"""``relay.source`` -> its :class:`~ground.relay.frames.Source`, each imported only
when chosen (the vendor libraries are an extra: ``pip install 'flightsw[relay]'``)."""

from __future__ import annotations

from ground.relay.frames import Source, SourceError

__all__ = ["make_source"]


def make_source(cfg) -> Source:
    """The source of ``cfg.relay.source``, not yet open. Raises SourceError (one line)
    when its module or library is missing or its section is unusable."""
    relay = cfg.relay
    kind = relay.source
    if kind == "natnet":
        from ground.relay.natnet_source import NatNetSource, import_natnet

        import_natnet()         # the missing extra said now, not at the first connect
        return NatNetSource(relay.natnet)
    try:
        if kind == "spot":
            from ground.relay.spot_source import SpotSource, spot_bodies

            # SPOT's bodies by index, named as the platforms name them ("red"/"0", ...)
            return SpotSource(relay.spot, spot_bodies(cfg.platform))
        if kind == "motioncapture":
            from ground.relay.mocaplib_source import MotionCaptureSource

            return MotionCaptureSource(relay.motioncapture)
        if kind == "replay":
            if not relay.replay.file:
                raise SourceError("relay.replay.file: expected a recording (relay.source = "
                                  "'replay'), got ''")
            from ground.relay.replay_source import ReplaySource

            return ReplaySource(relay.replay)
    except ImportError as exc:
        if exc.name and exc.name.startswith("ground"):
            raise SourceError(f"relay.source = {kind!r}: not available in this build "
                              f"({exc.name} missing)") from None
        raise SourceError(f"relay.source = {kind!r} needs {exc.name}: "
                          f"pip install 'flightsw[relay]'") from None
    raise SourceError(f"relay.source: expected one of 'natnet', 'motioncapture', "
                      f"'spot', 'replay', got {kind!r}")
