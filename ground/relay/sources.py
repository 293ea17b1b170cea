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
    # RECONCILE (helper E): the other sources' modules and constructors
    if kind == "spot":
        module, name, section = "ground.relay.spot", "SpotSource", relay.spot
    elif kind == "motioncapture":
        module, name, section = "ground.relay.mocap", "MotionCaptureSource", relay.motioncapture
    elif kind == "replay":
        if not relay.replay.file:
            raise SourceError("relay.replay.file: expected a recording (relay.source = "
                              "'replay'), got ''")
        module, name, section = "ground.relay.replay", "ReplaySource", relay.replay
    else:
        raise SourceError(f"relay.source: expected one of 'natnet', 'motioncapture', "
                          f"'spot', 'replay', got {kind!r}")
    import importlib

    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("ground"):
            raise SourceError(f"relay.source = {kind!r}: not available in this build "
                              f"({module} missing)") from None
        raise SourceError(f"relay.source = {kind!r} needs {exc.name}: "
                          f"pip install 'flightsw[relay]'") from None
    return getattr(mod, name)(section)
