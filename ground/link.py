"""The ground's connection to one platform: a command link (flightsw.service.link),
authenticated with the platform's key and under its name, kept up with backoff
(0.5 s doubling to 10 s), pinged when idle, one request at a time.

A link that goes is noticed without waiting for the next request: the connection's
transport reads all the time, so a platform daemon that exits or is killed (its
kernel closes the socket: FIN or RST) shows as the end of the stream within
``WATCH_S``; a platform that vanishes without a word (its cable, its power) fails
the ping, every ``PING_S``, within its 5 s timeout. Either way ``since`` says when
(``ground platforms``: "disconnected since T").

The platform's clock is measured over the link (:meth:`PlatformLink.measure_clock`:
the four-timestamp exchange of ground.clocksync, ``SAMPLES`` samples, the best by
round trip) at each connection and every ``CLOCK_S``. Each sample takes the link for
one round trip only, so a request waits at most one sample's round trip behind it.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

from flightsw.config import ConfigError
from flightsw.service import LinkError, client_handshake, read_key

from ground.clocksync import SAMPLES, ClockTrack, Measurement, Sample, measurement
from ground.config import PlatformEntry

__all__ = ["PlatformLink", "refused_for"]

log = logging.getLogger("ground.daemon")      # the daemon's log, as before the split


def refused_for(resp: dict, code: str, legacy_prefix: str) -> bool:
    """Whether the platform refused a request for the reason ``code`` (its answer's
    ``code``). A platform daemon older than the codes is recognised by the start of its
    error text, ``legacy_prefix``: deploys replace the release, not the daemon."""
    if resp.get("ok", True):
        return False
    if "code" in resp:
        return resp["code"] == code
    return str(resp.get("error", "")).startswith(legacy_prefix)


class PlatformLink:
    """One platform: connect, authenticate, one request at a time."""

    def __init__(self, entry: PlatformEntry):
        self.entry = entry
        try:
            self.key = read_key(entry.key_file)
        except ValueError as exc:
            raise ConfigError(f"platform {entry.name!r}: key_file: {exc}") from None
        self.link = None
        self.hello: dict | None = None
        self.local_address: str | None = None
        self.error: str | None = None
        # Unix time of the last change of state (connected, or lost); until the first
        # connection, of the first attempt that failed
        self.since: float | None = None
        self.ever_connected = False
        self.lost: str | None = None     # why the last link ended (``error``: the latest)
        self._lock = asyncio.Lock()
        self._task: asyncio.Task | None = None
        self.connected = asyncio.Event()
        self.clock = ClockTrack()                 # the platform's clock offset
        self.clock_error: str | None = None       # why the last measurement failed
        self.on_clock = None                      # called (with self) after each attempt
        self._connections = 0                     # a measurement at each connection
        self._clock_task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._keep_connected())
        self._clock_task = asyncio.create_task(self._keep_measuring())

    async def _connect(self) -> None:
        reader, writer = await asyncio.wait_for(
            asyncio.open_connection(self.entry.address, self.entry.port), 5.0)
        try:
            # the name it must answer under: a wrong address, or a key shared by two
            # platforms, is refused at the hello (flightsw.service.link, LINK-5)
            self.link, self.hello = await client_handshake(reader, writer, self.key,
                                                           platform=self.entry.name)
        except BaseException:
            writer.close()
            raise
        self.local_address = writer.get_extra_info("sockname")[0]
        self._connections += 1
        self.error = None
        self.since = time.time()
        self.ever_connected = True
        self.connected.set()
        log.info("%s: connected (%s)", self.entry.name, self.hello.get("platform"))

    PING_S = 5.0        # an idle link is pinged: a platform gone is noticed, and the
                        # platform's idle timeout (120 s by default) never closes it
    WATCH_S = 0.2       # how often an idle link is looked at for its end (a closed stream)

    @property
    def state(self) -> str:
        """"connected", "disconnected" (it was, and is no more) or "connecting"
        (never yet)."""
        if self.link is not None:
            return "connected"
        return "disconnected" if self.ever_connected else "connecting"

    def _closed_by_peer(self) -> str | None:
        """Why the link is over, seen without reading from it, or None while it is up.
        The platform sends nothing unasked, so anything at the end of the stream is
        its end: EOF (the peer's FIN), an error (RST), a transport closing."""
        link = self.link
        if link is None:
            return None
        reader, writer = link.reader, link.writer
        exc = reader.exception()
        if exc is not None:
            return f"the platform reset the link ({exc or type(exc).__name__})"
        if reader.at_eof() or writer.is_closing():
            return "the platform closed the link"
        return None

    def _why_lost(self, exc: BaseException) -> str:
        """Why a request failed, for ``lost``: the stream's own end when the peer
        ended it (a request in flight when the platform daemon dies sees its EOF first,
        and must say the same as the watcher would), else the exception."""
        return self._closed_by_peer() or str(exc) or type(exc).__name__

    async def _keep_connected(self) -> None:
        backoff = 0.5
        last = time.monotonic()
        while True:
            if self.link is None:
                try:
                    await self._connect()
                    backoff = 0.5
                    last = time.monotonic()
                except (OSError, LinkError, asyncio.TimeoutError) as exc:
                    self.error = str(exc) or type(exc).__name__
                    if self.since is None:
                        self.since = time.time()
                    await asyncio.sleep(backoff)
                    backoff = min(10.0, backoff * 2)
                    continue
            await asyncio.sleep(self.WATCH_S)
            if self.link is not None and not self._lock.locked():
                gone = self._closed_by_peer()
                if gone is not None:
                    self._drop(gone)          # reconnect on the next turn
                    continue
            if self.link is not None and not self._lock.locked() \
                    and time.monotonic() - last > self.PING_S:
                last = time.monotonic()
                try:
                    await self.call({"cmd": "ping"}, timeout=5.0)
                except ConnectionError:
                    pass                # dropped by call(): reconnect on the next turn

    def _drop(self, why: str) -> None:
        if self.link is not None:
            self.link.close()
            self.since = time.time()
            self.lost = why
        self.link = None
        self.connected.clear()
        self.error = why
        log.warning("%s: link lost: %s", self.entry.name, why)

    async def call(self, req: dict, timeout: float = 30.0) -> dict:
        """Send ``req``; the platform's answer. Raises ConnectionError if unreachable."""
        async with self._lock:
            if self.link is None:
                try:
                    await asyncio.wait_for(self.connected.wait(), 5.0)
                except asyncio.TimeoutError:
                    raise ConnectionError(f"{self.entry.name} is not reachable "
                                          f"({self.error or 'connecting'})") from None
            try:
                return await asyncio.wait_for(self.link.request(req), timeout)
            except (LinkError, OSError, asyncio.TimeoutError, asyncio.IncompleteReadError) as exc:
                self._drop(self._why_lost(exc))
                raise ConnectionError(f"{self.entry.name} is not reachable (link lost: "
                                      f"{exc or type(exc).__name__})") from None

    # -- the platform's clock ------------------------------------------------------------

    CLOCK_S = 10.0          # a measurement this often (and at each connection), s
    CLOCK_TIMEOUT_S = 2.0   # one sample's answer at most, s (then the link is dropped,
                            # as a request's would be)

    def clock_entry(self) -> dict:
        """The platform's clock as ``ground status``/``platforms`` and run records say
        it: ClockTrack.entry (offset_s, rtt_s, measured_at, samples, drift_ppm,
        warning, age_s, steps) and ``error``, why the last attempt failed (or None)."""
        e = self.clock.entry(time.time())
        e["error"] = self.clock_error
        return e

    async def _keep_measuring(self) -> None:
        measured, last = 0, -math.inf
        while True:
            await self.connected.wait()
            if self._connections != measured or time.monotonic() - last >= self.CLOCK_S:
                measured, last = self._connections, time.monotonic()
                await self.measure_clock()
            await asyncio.sleep(self.WATCH_S)

    async def measure_clock(self, n: int = SAMPLES) -> Measurement | None:
        """Measure the platform's capture clock against this one: ``n`` exchanges, the
        best by round trip, into ``self.clock``; the measurement, or None (why in
        ``clock_error``: not connected, a platform daemon without the ``clock``
        command, a malformed answer). Never raises; ``on_clock`` is told either way."""
        samples: list[Sample] = []
        error = None
        for _ in range(n):
            try:
                samples.append(await self._clock_sample())
            except (ConnectionError, ValueError) as exc:
                error = str(exc)
                break
        try:
            m = measurement(samples)
        except ValueError as exc:
            m = None
            self.clock_error = error or str(exc)
        else:
            self.clock.add(m)
            self.clock_error = None
        if self.on_clock is not None:
            self.on_clock(self)
        return m

    async def _clock_sample(self) -> Sample:
        """One exchange: t0 just before the request is packed and sent, t3 when its
        answer has been read (Link.rx_unix), both time.time(). ConnectionError when
        the link is not there or goes; ValueError for a refusal or a malformed answer."""
        async with self._lock:
            link = self.link
            if link is None:
                raise ConnectionError(f"{self.entry.name} is not connected "
                                      f"({self.error or 'connecting'})")
            t0 = time.time()
            try:
                resp = await asyncio.wait_for(link.request({"cmd": "clock", "t0": t0}),
                                              self.CLOCK_TIMEOUT_S)
            except (LinkError, OSError, asyncio.TimeoutError,
                    asyncio.IncompleteReadError) as exc:
                self._drop(self._why_lost(exc))
                raise ConnectionError(f"{self.entry.name}: link lost during a clock "
                                      f"sample ({exc or type(exc).__name__})") from None
            t3 = link.rx_unix
        if not resp.get("ok"):
            raise ValueError(f"the platform refused the clock command ({resp.get('error')})")
        t1, t2 = resp.get("t1"), resp.get("t2")
        if not (_seconds(t1) and _seconds(t2)) or resp.get("t0") != t0:
            raise ValueError("a malformed clock answer")
        return Sample(t0, float(t1), float(t2), t3)


def _seconds(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
