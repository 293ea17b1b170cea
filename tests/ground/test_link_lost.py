"""Why the ground says a link was lost (ground.link.PlatformLink.lost), on real sockets
on 127.0.0.1 against a platform side that does the real hand-shake.

A request in flight when the platform daemon dies reads the stream's end before the
watcher looks: it must say what the watcher would ("the platform closed the link"),
not the framing layer's "connection closed" (a loaded CI run showed the latter).
A platform that stays connected but does not answer is a timeout, not a close.
"""

from __future__ import annotations

import asyncio
import os

import pytest

from flightsw.service.link import server_handshake
from ground.config import PlatformEntry
from ground.link import PlatformLink

KEY = bytes(range(32))


def _entry(tmp_path, port: int) -> PlatformEntry:
    key = tmp_path / "red.key"
    key.write_text(KEY.hex() + "\n")
    os.chmod(key, 0o600)
    return PlatformEntry(name="red", address="127.0.0.1", port=port, key_file=str(key),
                         config="")


async def _platform(behaviour):
    """A platform side on an ephemeral port: the hand-shake, then ``behaviour(link)``."""
    async def serve(reader, writer):
        link = await server_handshake(reader, writer, KEY, platform="red")
        await behaviour(link)

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


async def _connected(tmp_path, behaviour):
    server, port = await _platform(behaviour)
    pl = PlatformLink(_entry(tmp_path, port))
    await pl._connect()
    assert pl.state == "connected" and pl.lost is None
    return server, pl


async def _read_then_die(link):
    await link.recv()                     # the request arrives; no answer, the end
    link.writer.close()


def test_a_request_in_flight_when_the_platform_dies_says_it_closed_the_link(tmp_path):
    async def main():
        server, pl = await _connected(tmp_path, _read_then_die)
        try:
            with pytest.raises(ConnectionError, match="not reachable"):
                await pl.call({"cmd": "ping"}, timeout=5.0)
            assert pl.lost == "the platform closed the link"
            assert pl.error == pl.lost and pl.state == "disconnected"
        finally:
            server.close()
    asyncio.run(main())


def test_a_clock_sample_in_flight_when_the_platform_dies_says_the_same(tmp_path):
    async def main():
        server, pl = await _connected(tmp_path, _read_then_die)
        try:
            assert await pl.measure_clock(n=2) is None
            assert pl.lost == "the platform closed the link"
            assert "link lost during a clock sample" in pl.clock_error
        finally:
            server.close()
    asyncio.run(main())


def test_a_platform_that_does_not_answer_is_a_timeout_not_a_close(tmp_path):
    async def read_and_sit(link):
        await link.recv()
        await asyncio.sleep(5)            # connected, silent

    async def main():
        server, pl = await _connected(tmp_path, read_and_sit)
        try:
            with pytest.raises(ConnectionError):
                await pl.call({"cmd": "ping"}, timeout=0.3)
            assert pl.lost == "TimeoutError" and pl.state == "disconnected"
        finally:
            server.close()
    asyncio.run(main())
