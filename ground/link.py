"""The ground's connection to one platform: a command link (flightsw.service.link),
authenticated with the platform's key and under its name, kept up with backoff
(0.5 s doubling to 10 s), pinged when idle, one request at a time.
"""

from __future__ import annotations

import asyncio
import logging
import time

from flightsw.config import ConfigError
from flightsw.service import LinkError, client_handshake, read_key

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
        self._lock = asyncio.Lock()
        self._task: asyncio.Task | None = None
        self.connected = asyncio.Event()

    def start(self) -> None:
        self._task = asyncio.create_task(self._keep_connected())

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
        self.error = None
        self.connected.set()
        log.info("%s: connected (%s)", self.entry.name, self.hello.get("platform"))

    PING_S = 5.0        # an idle link is pinged: a platform gone is noticed, and the
                        # platform's idle timeout (120 s by default) never closes it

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
                    await asyncio.sleep(backoff)
                    backoff = min(10.0, backoff * 2)
                    continue
            await asyncio.sleep(0.5)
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
                self._drop(str(exc) or type(exc).__name__)
                raise ConnectionError(f"{self.entry.name} is not reachable (link lost: "
                                      f"{exc or type(exc).__name__})") from None
