"""The command link (flightsw.service.link) over real TCP sockets on 127.0.0.1: the hand-shake,
and every way a peer can break the protocol, each ending in a LinkError that names it.

LINK-1 only a peer with the key completes the hand-shake, on either side; LINK-2
forged, altered, reflected, replayed and skipped-ahead frames, any byte of the tag or
sequence; LINK-3 truncated, oversized, too short, non-map and non-msgpack frames, and
the 1024-byte limit before authentication; LINK-4 key files; LINK-5 the name each side
expects; LINK-6 each malformed hand-shake field (fuzzed in tests/fuzz/test_fuzz_link.py).
Against a real daemon: tests/e2e/test_daemon.py."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import struct

import msgpack
import pytest

from flightsw.service.link import (AUTH_MAX_FRAME, MAX_FRAME, TAG, LinkError, client_handshake,
                           new_key, read_key, server_handshake)

KEY = bytes(range(32))


def mac(key, *parts):
    return hmac.new(key, b"".join(parts), hashlib.sha256).digest()


class Pair:
    """A platform side and a ground side joined over loopback TCP."""

    def __init__(self, server_key=KEY, client_key=KEY, max_frame=MAX_FRAME):
        self.server_key, self.client_key, self.max_frame = server_key, client_key, max_frame

    async def __aenter__(self):
        self.server_side = asyncio.get_running_loop().create_future()
        self.server = await asyncio.start_server(self._accept, "127.0.0.1", 0)
        port = self.server.sockets[0].getsockname()[1]
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", port)
        return self

    async def _accept(self, reader, writer):
        try:
            link = await server_handshake(reader, writer, self.server_key, "red",
                                          self.max_frame, timeout=2.0)
            self.server_side.set_result(link)
        except Exception as exc:
            self.server_side.set_exception(exc)

    async def __aexit__(self, *exc):
        self.writer.close()
        self.server.close()
        await self.server.wait_closed()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10))


def test_hand_shake_and_requests_both_ways():
    """LINK-1, the peer with the key: the hand-shake completes and requests go both ways."""
    async def main():
        async with Pair() as p:
            ground, hello = await client_handshake(p.reader, p.writer, KEY)
            platform = await p.server_side
            assert hello["platform"] == "red" and len(hello["nonce"]) == 32
            for i in range(3):
                await ground.send({"cmd": "status", "id": i, "blob": bytes(1000)})
                req = await platform.recv()
                assert req == {"cmd": "status", "id": i, "blob": bytes(1000)}
                await platform.send({"ok": True, "id": i})
                assert await ground.recv() == {"ok": True, "id": i}
    run(main())


def test_each_connection_has_its_own_session_key():
    async def session():
        async with Pair() as p:
            ground, _ = await client_handshake(p.reader, p.writer, KEY)
            await p.server_side
            return ground._key
    assert run(session()) != run(session())


@pytest.mark.parametrize("side", ["platform", "ground"])
def test_a_wrong_key_is_refused_by_both_sides(side):
    """LINK-1: whichever side holds the other key, the ground's hand-shake fails."""
    other = bytes(32)

    async def main():
        kw = {"server_key": other} if side == "platform" else {"client_key": other}
        async with Pair(**kw) as p:
            with pytest.raises(LinkError, match="another key"):
                await client_handshake(p.reader, p.writer, p.client_key)
    run(main())


def test_a_client_with_the_wrong_key_never_gets_a_session():
    """LINK-1: a client that ignores the hello's tag and answers anyway: the platform
    refuses its authentication frame."""
    async def main():
        async with Pair() as p:
            head = await p.reader.readexactly(4)
            await p.reader.readexactly(struct.unpack(">I", head)[0])
            wrong = bytes(32)
            auth = msgpack.packb({"v": 2, "kind": "auth", "nonce": bytes(32),
                                  "platform": "red", "proof": bytes(32)})
            frame = struct.pack(">Q", 0) + auth + mac(wrong, b"fsw2 auth", auth)
            p.writer.write(struct.pack(">I", len(frame)) + frame)
            with pytest.raises(LinkError, match="bad tag"):
                await p.server_side
    run(main())


async def _connected():
    p = Pair()
    await p.__aenter__()
    ground, _ = await client_handshake(p.reader, p.writer, KEY)
    platform = await p.server_side
    return p, ground, platform


def _raw(ground, seq, payload, tag=None, key=None):
    body = msgpack.packb(payload, use_bin_type=True)
    s = struct.pack(">Q", seq)
    t = tag if tag is not None else mac(key or ground._key, b"G", s, body)
    frame = s + body + t
    return struct.pack(">I", len(frame)) + frame


@pytest.mark.parametrize("where", [f"tag[{i}]" for i in range(TAG)]
                         + [f"seq[{i}]" for i in range(8)])
def test_any_single_byte_of_the_tag_or_the_sequence_changed_is_refused(where):
    """LINK-2. Mutation testing found that only the tag's last byte was ever tried: every
    byte of the tag and of the sequence number, each flipped alone, is refused, and the
    link acts on nothing."""
    async def main():
        p, ground, platform = await _connected()
        frame = bytearray(_raw(ground, 1, {"cmd": "log_delete", "run": "a"}))
        i = int(where[4:-1])
        at = len(frame) - TAG + i if where.startswith("tag") else 4 + i
        frame[at] ^= 0x5A
        p.writer.write(bytes(frame))
        with pytest.raises(LinkError, match="bad tag"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_the_ground_refuses_a_platform_answering_under_another_name():
    """LINK-5, the ground's side: a key shared by two platforms: the ground that called
    "blue" and reached "red" stops at the hello, before it authenticates. (The
    platform's side, an auth meant for another: "platform-another" below.)"""
    async def main():
        async with Pair() as p:
            with pytest.raises(LinkError, match="answered as 'red', expected 'blue'"):
                await client_handshake(p.reader, p.writer, KEY, platform="blue")
            ground = None
        async with Pair() as p:
            ground, hello = await client_handshake(p.reader, p.writer, KEY, platform="red")
            assert hello["platform"] == "red" and ground is not None
    run(main())


def _auth_frame(ns, **fields):
    """An auth frame, valid unless told otherwise (fields override the map; the proof
    is computed for the map's platform)."""
    nc = fields.pop("nc", bytes(range(32)))
    platform = fields.get("platform", "red")
    name = platform.encode() if isinstance(platform, str) else b""
    auth = {"v": 2, "kind": "auth", "nonce": nc, "platform": platform,
            "proof": mac(KEY, b"fsw2 client", ns, nc, name)}
    auth.update(fields)
    body = msgpack.packb(auth, use_bin_type=True)
    frame = struct.pack(">Q", 0) + body + mac(KEY, b"fsw2 auth", body)
    return struct.pack(">I", len(frame)) + frame


MALFORMED_AUTH = {
    "proof-a-string": ({"proof": "x" * 32}, "proof is not 32 bytes"),
    "proof-31-bytes": ({"proof": bytes(31)}, "proof is not 32 bytes"),
    "proof-missing": ({"proof": None}, "proof is not 32 bytes"),
    "nonce-31-bytes": ({"nonce": bytes(31)}, "nonce is not 32 bytes"),
    "nonce-an-int": ({"nonce": 7}, "nonce is not 32 bytes"),
    "platform-an-int": ({"platform": 3}, "platform is not a name"),
    "platform-empty": ({"platform": ""}, "platform is not a name"),
    "platform-another": ({"platform": "blue"}, "meant for 'blue', this is 'red'"),
    "kind-hello": ({"kind": "hello"}, "kind 'hello', expected 'auth'"),
    "version-1": ({"v": 1}, "link version 1, expected 2"),
    "version-a-list": ({"v": [2]}, "link version"),
    "wrong-proof": ({"proof": bytes(32)}, "bad client proof"),
}


@pytest.mark.parametrize("case", MALFORMED_AUTH)
def test_every_malformed_auth_field_is_a_link_error(case):
    """LINK-6, each field by hand (tests/fuzz/test_fuzz_link.py fuzzes them); its
    "platform-another" case is LINK-5 on the platform's side."""
    fields, why = MALFORMED_AUTH[case]

    async def main():
        async with Pair() as p:
            head = await p.reader.readexactly(4)
            f = await p.reader.readexactly(struct.unpack(">I", head)[0])
            ns = msgpack.unpackb(f[8:-32])["nonce"]
            p.writer.write(_auth_frame(ns, **fields))
            with pytest.raises(LinkError, match=why):
                await p.server_side
    run(main())


def test_more_than_a_kilobyte_before_authentication_is_refused_unread():
    """LINK-3: oversized before authentication, refused from its length alone."""
    async def main():
        async with Pair() as p:
            head = await p.reader.readexactly(4)
            await p.reader.readexactly(struct.unpack(">I", head)[0])
            p.writer.write(struct.pack(">I", AUTH_MAX_FRAME + 1))
            with pytest.raises(LinkError, match=f"frame of {AUTH_MAX_FRAME + 1} bytes "
                                                f"announced, at most {AUTH_MAX_FRAME}"):
                await p.server_side
    run(main())


def test_a_version_1_platform_is_named_as_such():
    """A platform daemon older than the identity binding: the ground says what to do."""
    async def main():
        async def old_platform(reader, writer):
            hello = msgpack.packb({"v": 1, "kind": "hello", "nonce": bytes(32),
                                   "platform": "red"})
            frame = struct.pack(">Q", 0) + hello + mac(KEY, b"fsw1 hello", hello)
            writer.write(struct.pack(">I", len(frame)) + frame)
            await writer.drain()

        server = await asyncio.start_server(old_platform, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        with pytest.raises(LinkError, match="link version 1.*update the platform"):
            await client_handshake(reader, writer, KEY)
        writer.close()
        server.close()
    run(main())


def test_a_forged_tag_is_refused():
    """LINK-2: forged."""
    async def main():
        p, ground, platform = await _connected()
        frame = bytearray(_raw(ground, 1, {"cmd": "log_delete", "run": "a"}))
        frame[-1] ^= 1
        p.writer.write(bytes(frame))
        with pytest.raises(LinkError, match="bad tag"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_an_altered_payload_is_refused():
    """LINK-2: altered."""
    async def main():
        p, ground, platform = await _connected()
        frame = bytearray(_raw(ground, 1, {"cmd": "log_delete", "run": "a"}))
        i = frame.index(b"a", 20)
        frame[i] = ord("b")
        p.writer.write(bytes(frame))
        with pytest.raises(LinkError, match="bad tag"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_a_frame_replayed_within_the_connection_is_refused():
    """LINK-2: replayed within the connection."""
    async def main():
        p, ground, platform = await _connected()
        frame = _raw(ground, 1, {"cmd": "status"})
        p.writer.write(frame)
        assert await platform.recv() == {"cmd": "status"}
        p.writer.write(frame)                               # the same bytes again
        with pytest.raises(LinkError, match="sequence 1, expected 2"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_a_frame_skipped_ahead_is_refused():
    """LINK-2: a sequence number skipped ahead."""
    async def main():
        p, ground, platform = await _connected()
        p.writer.write(_raw(ground, 2, {"cmd": "status"}))
        with pytest.raises(LinkError, match="sequence 2, expected 1"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_a_frame_from_another_connection_is_refused():
    """LINK-2: replayed across connections."""
    async def main():
        p1, g1, pl1 = await _connected()
        captured = _raw(g1, 1, {"cmd": "log_delete", "run": "a"})
        await p1.__aexit__()
        p2, g2, pl2 = await _connected()
        p2.writer.write(captured)                 # right sequence, the old session's key
        with pytest.raises(LinkError, match="bad tag"):
            await pl2.recv()
        await p2.__aexit__()
    run(main())


def test_the_platforms_frames_cannot_be_reflected_back():
    """LINK-2, reflected: a frame the platform sent, echoed to it: the direction is in
    the tag."""
    async def main():
        p, ground, platform = await _connected()
        body = msgpack.packb({"cmd": "status"})
        s = struct.pack(">Q", 1)
        frame = s + body + mac(ground._key, b"P", s, body)
        p.writer.write(struct.pack(">I", len(frame)) + frame)
        with pytest.raises(LinkError, match="bad tag"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_a_truncated_frame_is_refused():
    """LINK-3: truncated."""
    async def main():
        p, ground, platform = await _connected()
        frame = _raw(ground, 1, {"cmd": "status"})
        p.writer.write(frame[:-5])
        await p.writer.drain()
        p.writer.write_eof()
        with pytest.raises(LinkError, match="truncated frame"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_a_truncated_length_is_refused():
    """LINK-3: truncated in its length."""
    async def main():
        p, ground, platform = await _connected()
        p.writer.write(b"\x00\x00")
        p.writer.write_eof()
        with pytest.raises(LinkError, match="truncated length"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_an_oversized_frame_is_refused_before_it_is_read():
    """LINK-3: oversized, refused before its body is read (none is sent)."""
    async def main():
        p = Pair(max_frame=64 * 1024)
        await p.__aenter__()
        ground, _ = await client_handshake(p.reader, p.writer, KEY, max_frame=64 * 1024)
        platform = await p.server_side
        p.writer.write(struct.pack(">I", 64 * 1024 + 1))     # and no body at all
        with pytest.raises(LinkError, match="65537 bytes announced, at most 65536"):
            await platform.recv()
        # and a sender will not build one
        with pytest.raises(LinkError, match="at most 65536"):
            await ground.send({"data": bytes(70000)})
        await p.__aexit__()
    run(main())


def test_a_frame_too_short_for_its_tag_is_refused():
    """LINK-3: too short."""
    async def main():
        p, ground, platform = await _connected()
        p.writer.write(struct.pack(">I", 8 + TAG - 1) + bytes(8 + TAG - 1))
        with pytest.raises(LinkError, match="too short"):
            await platform.recv()
        await p.__aexit__()
    run(main())


@pytest.mark.parametrize("payload,why", [([1, 2, 3], "is a list, expected a map"),
                                         ("status", "is a str, expected a map")])
def test_a_payload_that_is_not_a_map_is_refused(payload, why):
    """LINK-3: not a map."""
    async def main():
        p, ground, platform = await _connected()
        p.writer.write(_raw(ground, 1, payload))
        with pytest.raises(LinkError, match=why):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_a_tagged_payload_that_is_not_msgpack_is_refused():
    async def main():
        p, ground, platform = await _connected()
        body = b"\xc1\xc1\xc1"                    # 0xc1 is never used in msgpack
        s = struct.pack(">Q", 1)
        frame = s + body + mac(ground._key, b"G", s, body)
        p.writer.write(struct.pack(">I", len(frame)) + frame)
        with pytest.raises(LinkError, match="not msgpack"):
            await platform.recv()
        await p.__aexit__()
    run(main())


def test_a_silent_client_is_dropped():
    async def main():
        p = Pair()
        await p.__aenter__()
        with pytest.raises(LinkError, match="no authentication in time"):
            await p.server_side                       # 2 s timeout in Pair
        await p.__aexit__()
    run(main())


def test_key_files(tmp_path):
    """LINK-4: a key file others can read is refused (0644), the owner's only taken."""
    k = new_key()
    assert len(k) == 32 and k != new_key()
    f = tmp_path / "key"
    f.write_text("  " + k.hex() + "\n")
    f.chmod(0o644)
    with pytest.raises(ValueError, match="expected mode 0600 or stricter .* got 0644"):
        read_key(f)
    f.chmod(0o600)
    assert read_key(f) == k
    f.chmod(0o400)
    assert read_key(f) == k
    f.chmod(0o600)
    f.write_text(k.hex()[:-2])
    with pytest.raises(ValueError, match="expected a key of 64 hex digits, got 62"):
        read_key(f)
    f.write_text("zz" * 32)
    with pytest.raises(ValueError, match="expected a key of 64 hex digits"):
        read_key(f)
    with pytest.raises(ValueError, match="expected a readable key file"):
        read_key(tmp_path / "absent")


# -- the limit before authentication: 1024 bytes taken, 1025 refused ---------------------

def _padded(m: dict, key: bytes, label: bytes, size: int) -> bytes:
    """``m`` with a "pad" field sized so that its frame (sequence 0, the msgpack map,
    the tag HMAC(key, label | map)) is exactly ``size`` bytes; the frame with its
    length prefix."""
    for pad in range(size):
        body = msgpack.packb({**m, "pad": bytes(pad)}, use_bin_type=True)
        frame = struct.pack(">Q", 0) + body + mac(key, label, body)
        if len(frame) == size:
            return struct.pack(">I", size) + frame
    raise AssertionError(f"no padding makes a frame of {size} bytes")


@pytest.mark.parametrize("size", [1024, 1025])
def test_the_platform_takes_an_authentication_frame_of_1024_bytes_not_1025(size):
    """AUTH_MAX_FRAME at its boundary, on the platform's side: a valid authentication
    frame (padded with a field the platform ignores) of 1024 bytes completes the
    hand-shake and the link carries a request; the same at 1025 bytes, body and all,
    is refused from its length."""
    async def main():
        async with Pair() as p:
            head = await p.reader.readexactly(4)
            f = await p.reader.readexactly(struct.unpack(">I", head)[0])
            ns = msgpack.unpackb(f[8:-32])["nonce"]
            nc = bytes(range(100, 132))
            auth = {"v": 2, "kind": "auth", "nonce": nc, "platform": "red",
                    "proof": mac(KEY, b"fsw2 client", ns, nc, b"red")}
            frame = _padded(auth, KEY, b"fsw2 auth", size)
            assert len(frame) == 4 + size
            p.writer.write(frame)
            await p.writer.drain()
            if size == 1025:
                with pytest.raises(LinkError, match=r"^frame of 1025 bytes announced, "
                                                    r"at most 1024$"):
                    await p.server_side
                return
            platform = await p.server_side
            ks = mac(KEY, b"fsw2 session", ns, nc, b"red")
            head = await p.reader.readexactly(4)
            ok = await p.reader.readexactly(struct.unpack(">I", head)[0])
            assert ok[:8] == struct.pack(">Q", 1)
            assert ok[-TAG:] == mac(ks, b"P", ok[:8], ok[8:-TAG])
            assert msgpack.unpackb(ok[8:-TAG])["proof"] == mac(KEY, b"fsw2 server", nc, ns,
                                                                b"red")
            body = msgpack.packb({"cmd": "status"})
            s = struct.pack(">Q", 1)
            req = s + body + mac(ks, b"G", s, body)
            p.writer.write(struct.pack(">I", len(req)) + req)
            assert await platform.recv() == {"cmd": "status"}
    run(main())


@pytest.mark.parametrize("size", [1024, 1025])
def test_the_ground_takes_a_hello_of_1024_bytes_not_1025(size):
    """The same boundary on the ground's side: a platform whose hello is 1024 bytes is
    authenticated with; one of 1025 bytes is refused from its length."""
    async def main():
        ns = bytes(range(32))
        failures = []

        async def platform(reader, writer):
            try:
                hello = {"v": 2, "kind": "hello", "nonce": ns, "platform": "red"}
                writer.write(_padded(hello, KEY, b"fsw2 hello", size))
                await writer.drain()
                head = await reader.readexactly(4)
                f = await reader.readexactly(struct.unpack(">I", head)[0])
                nc = msgpack.unpackb(f[8:-TAG])["nonce"]
                ks = mac(KEY, b"fsw2 session", ns, nc, b"red")
                ok = msgpack.packb({"kind": "ok",
                                    "proof": mac(KEY, b"fsw2 server", nc, ns, b"red")})
                s = struct.pack(">Q", 1)
                frame = s + ok + mac(ks, b"P", s, ok)
                writer.write(struct.pack(">I", len(frame)) + frame)
                await writer.drain()
            except (asyncio.IncompleteReadError, ConnectionError) as exc:
                failures.append(exc)         # (the ground hung up: the 1025 case)

        server = await asyncio.start_server(platform, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            if size == 1025:
                with pytest.raises(LinkError, match=r"^frame of 1025 bytes announced, "
                                                    r"at most 1024$"):
                    await client_handshake(reader, writer, KEY)
            else:
                ground, hello = await client_handshake(reader, writer, KEY, platform="red")
                assert hello["platform"] == "red" and len(hello["pad"]) > 900
                assert ground is not None and failures == []
        finally:
            writer.close()
            server.close()
            await server.wait_closed()
    run(main())
