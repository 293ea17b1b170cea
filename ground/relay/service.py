"""``ground relay run``: the relay as a service (systemd Type=notify, or in the
foreground): the source opened (again and again, once a second, while it cannot be),
its frames handed to :class:`~ground.relay.relay.Relay`, the status written once a
second, READY=1 once running, WATCHDOG=1 from the loop itself, SIGTERM/SIGINT: the
source closed, the status "stopped", exit status 0."""

from __future__ import annotations


import signal
import socket
import sys
import threading
import time

from flightsw.service import notify, watchdog_interval
from ground.relay.frames import SourceError
from ground.relay.relay import Relay, StatusWriter
from ground.relay.sources import make_source

__all__ = ["serve", "read_keys"]

RETRY_S = 1.0
FRAME_WAIT_S = 0.1       # the loop's longest wait: a stop or a watchdog ping is this late
SILENT_WARN_S = 2.0


def read_keys(cfg) -> dict[str, bytes | None]:
    """Each platform's link key (relay.sign), or None for all (unsigned). Raises
    ValueError (one line naming the file) for a key that cannot be read."""
    from flightsw.keyfile import read_key

    if not cfg.relay.sign:
        return {p.name: None for p in cfg.platform}
    keys = {}
    for i, p in enumerate(cfg.platform):
        if not p.key_file:
            raise ValueError(f"platform[{i}].key_file: expected a key file (relay.sign = "
                             f"true signs with it), got ''; or relay.sign = false")
        keys[p.name] = read_key(p.key_file)
    return keys


def serve(cfg, *, out=sys.stderr) -> int:
    """Run the relay until SIGTERM/SIGINT. Exit status 0 on a stop, 2 on a configuration
    that cannot run (a key, an address, a source without its library)."""
    try:
        keys = read_keys(cfg)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        relay = Relay(cfg, keys, sock)
        source = make_source(cfg)
    except (ValueError, SourceError) as exc:
        print(f"ground relay: {exc}", file=out)
        return 2
    if not cfg.platform:
        print("ground relay: warning: no [[platform]] configured: frames are counted, "
              "nothing is sent", file=out)
    stop = threading.Event()
    state = {"state": "connecting", "warnings": [], "open": False}

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    status = StatusWriter(relay, cfg.relay.status_file, source.kind,
                          lambda: (state["state"], source, list(state["warnings"])))
    recorder = _recorder(cfg, source, out)
    relay.recorder = recorder
    status.write_once()
    if status.last_error:       # it runs on without one: say so once, not every second
        print(f"ground relay: warning: no status file: {status.last_error} "
              f"(relay.status_file)", file=out, flush=True)
    status.start()
    interval = watchdog_interval()
    next_ping = time.monotonic()
    ready_sent = False
    last_frame = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            if interval is not None and now >= next_ping:
                notify("WATCHDOG=1")
                next_ping = now + interval
            if not state["open"]:
                try:
                    source.open()
                except SourceError as exc:
                    state["state"], state["warnings"] = "connecting", [str(exc)]
                    if not ready_sent:      # the service is up; its source may come later
                        notify(f"READY=1\nSTATUS=connecting: {exc}")
                        ready_sent = True
                    stop.wait(RETRY_S)
                    continue
                state["open"], state["state"], state["warnings"] = True, "running", []
                last_frame = time.monotonic()
                print(f"ground relay: {source.kind} open, {len(cfg.platform)} platforms",
                      file=out, flush=True)
                if recorder is not None:
                    recorder.begin(source)
                notify(f"{'' if ready_sent else 'READY=1' + chr(10)}STATUS=running")
                ready_sent = True
            try:
                frame = source.next_frame(FRAME_WAIT_S)
            except SourceError as exc:
                source.close()
                state["open"], state["state"], state["warnings"] = False, "connecting", [str(exc)]
                if getattr(source, "finished", False):
                    break               # a replay at its end
                continue
            if frame is None:
                if getattr(source, "finished", False):
                    break
                silent = time.monotonic() - last_frame
                state["warnings"] = ([f"no frames for {silent:.0f} s"]
                                     if silent >= SILENT_WARN_S else [])
                continue
            last_frame = time.monotonic()
            relay.handle(frame)
            if recorder is not None:
                recorder.add(frame)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        notify("STOPPING=1")
        status.stop.set()
        status.join(timeout=5)
        source.close()
        if recorder is not None:
            recorder.close()
        state["state"] = "stopped"
        status.write_once()
        sock.close()
    return 0


def _recorder(cfg, source, out):
    """The recording of every raw frame (relay.record), or None."""
    if not cfg.relay.record:
        return None
    from ground.relay.record import Recorder

    return Recorder(cfg.relay.record, out=out)     # never raises: a failure is a warning
