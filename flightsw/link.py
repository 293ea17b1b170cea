"""The command link between the ground and a platform: TCP, msgpack, HMAC-SHA256.

Why HMAC with a pre-shared key rather than mutual TLS: a lab has a handful of
platforms on its own network and no certificate authority; a 32-byte key per platform
in a file (``ground keygen``) is all there is to manage, needs no clock (certificates
expire), and the whole protocol fits on a page and in the standard library (``hmac``,
``secrets``). Python 3.11's ``ssl`` has no TLS-PSK, so TLS would mean certificates.
What HMAC does not give is confidentiality: commands, configurations, builds and logs
cross the lab network readable (not alterable). That is the trade made here.

Frames (both directions): ``u32`` big-endian length L of the rest (at most
``max_frame``), then L bytes: ``u64`` big-endian sequence number, the payload (a
msgpack map), and a 32-byte tag.

Hand-shake, with K the platform's key:

1. platform -> ground, sequence 0: ``{"v": 1, "kind": "hello", "nonce": Ns}`` (32
   random bytes); tag = HMAC(K, "fsw1 hello" | payload) (nothing secret yet: it
   only lets a client with the wrong key notice at once).
2. ground -> platform, sequence 0: ``{"v": 1, "kind": "auth", "nonce": Nc,
   "proof": HMAC(K, "fsw1 client" | Ns | Nc)}``; tag = HMAC(K, "fsw1 auth" | payload).
3. platform -> ground, sequence 1: ``{"kind": "ok", "proof": HMAC(K, "fsw1 server" |
   Nc | Ns)}``, tagged with the session key: both sides have proved they hold K.

Session key Ks = HMAC(K, "fsw1 session" | Ns | Nc). Every frame after the hello and
auth is tagged HMAC(Ks, direction | sequence | payload), direction b"P" (platform to
ground) or b"G"; the sequence of each direction goes 1, 2, 3, ... without gaps.
Replay protection follows: a frame of another connection fails its tag (other
nonces, other Ks), a frame repeated, dropped or reordered within one fails its
sequence.

A receiver closes the connection, without acting, on: a length over ``max_frame``, a
short read (truncated frame), a bad tag, a wrong sequence number, a payload that is
not a msgpack map. :class:`LinkError` says which.

Requirements (tests/test_link.py; against a real daemon, tests/e2e/test_daemon.py):
LINK-1 only a peer with the key completes the hand-shake, on either side; LINK-2 a
forged, altered, reflected or replayed frame (within or across connections) is
refused; LINK-3 truncated, oversized (before its body is read), too short and non-map
frames are refused; LINK-4 a key file others can read is refused.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import secrets
import struct
from pathlib import Path

import msgpack

__all__ = ["LinkError", "Link", "read_key", "new_key", "MAX_FRAME", "server_handshake",
           "client_handshake"]

MAX_FRAME = 1 << 20          # 1 MiB: a deploy chunk of 256 KiB with room to spare
TAG = 32
_SEQ = struct.Struct(">Q")
_LEN = struct.Struct(">I")


class LinkError(Exception):
    """The peer broke the protocol; the connection must be closed."""


def new_key() -> bytes:
    return secrets.token_bytes(32)


def read_key(path: str | Path) -> bytes:
    """A key file: 64 hex digits (``ground keygen``), whitespace ignored. Like ssh with
    a private key, a file that others than its owner can read or write is refused:
    whoever can read the key can command the platform."""
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o777
        text = path.read_text(encoding="ascii").strip()
    except OSError as exc:
        raise ValueError(f"{path}: expected a readable key file, got: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: expected a key of 64 hex digits, got binary data") from None
    if mode & 0o077:
        raise ValueError(f"{path}: expected mode 0600 or stricter (the key readable by its "
                         f"owner only), got {mode:04o}; chmod 600 {path}")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{path}: expected a key of 64 hex digits, got something else") from None
    if len(key) != 32:
        raise ValueError(f"{path}: expected a key of 64 hex digits, got {len(text)} characters")
    return key


def _mac(key: bytes, *parts: bytes) -> bytes:
    return hmac.new(key, b"".join(parts), hashlib.sha256).digest()


class Link:
    """One authenticated connection, after the hand-shake. ``send``/``recv`` dicts."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                 session_key: bytes, side: str, max_frame: int = MAX_FRAME):
        self.reader = reader
        self.writer = writer
        self._key = session_key
        self._out_dir = b"P" if side == "platform" else b"G"
        self._in_dir = b"G" if side == "platform" else b"P"
        self._out_seq = 1 if side == "ground" else 2      # the platform's "ok" was 1
        self._in_seq = 2 if side == "ground" else 1
        self.max_frame = max_frame
        self.peer = writer.get_extra_info("peername")

    async def send(self, payload: dict) -> None:
        body = msgpack.packb(payload, use_bin_type=True)
        seq = _SEQ.pack(self._out_seq)
        tag = _mac(self._key, self._out_dir, seq, body)
        await write_frame(self.writer, seq + body + tag, self.max_frame)
        self._out_seq += 1

    async def recv(self) -> dict:
        frame = await read_frame(self.reader, self.max_frame)
        seq, body, tag = frame[:8], frame[8:-TAG], frame[-TAG:]
        if not hmac.compare_digest(tag, _mac(self._key, self._in_dir, seq, body)):
            raise LinkError("bad tag (wrong key, or the frame was altered)")
        n = _SEQ.unpack(seq)[0]
        if n != self._in_seq:
            raise LinkError(f"sequence {n}, expected {self._in_seq} (a replayed, dropped "
                            f"or reordered frame)")
        self._in_seq += 1
        return _decode(body)

    async def request(self, payload: dict) -> dict:
        await self.send(payload)
        return await self.recv()

    def close(self) -> None:
        try:
            self.writer.close()
        except Exception:
            pass

    async def wait_closed(self) -> None:
        try:
            await self.writer.wait_closed()
        except Exception:
            pass


def _decode(body: bytes) -> dict:
    try:
        obj = msgpack.unpackb(body, raw=False)
    except Exception:
        raise LinkError("payload is not msgpack") from None
    if not isinstance(obj, dict):
        raise LinkError(f"payload is a {type(obj).__name__}, expected a map")
    return obj


async def write_frame(writer: asyncio.StreamWriter, frame: bytes, max_frame: int) -> None:
    if len(frame) > max_frame:
        raise LinkError(f"frame of {len(frame)} bytes, at most {max_frame}")
    writer.write(_LEN.pack(len(frame)) + frame)
    await writer.drain()


async def read_frame(reader: asyncio.StreamReader, max_frame: int) -> bytes:
    try:
        head = await reader.readexactly(4)
    except asyncio.IncompleteReadError as exc:
        raise LinkError("connection closed" if not exc.partial else "truncated length") from None
    (n,) = _LEN.unpack(head)
    if n > max_frame:
        raise LinkError(f"frame of {n} bytes announced, at most {max_frame}")
    if n < 8 + TAG:
        raise LinkError(f"frame of {n} bytes, too short for a sequence and a tag")
    try:
        return await reader.readexactly(n)
    except asyncio.IncompleteReadError:
        raise LinkError("truncated frame") from None


async def server_handshake(reader, writer, key: bytes, platform: str,
                           max_frame: int = MAX_FRAME, timeout: float = 10.0) -> Link:
    """The platform's side; returns the Link or raises LinkError."""
    ns = secrets.token_bytes(32)
    hello = msgpack.packb({"v": 1, "kind": "hello", "nonce": ns, "platform": platform},
                          use_bin_type=True)
    seq0 = _SEQ.pack(0)
    await write_frame(writer, seq0 + hello + _mac(key, b"fsw1 hello", hello), max_frame)
    try:
        frame = await asyncio.wait_for(read_frame(reader, max_frame), timeout)
    except asyncio.TimeoutError:
        raise LinkError("no authentication in time") from None
    seq, body, tag = frame[:8], frame[8:-TAG], frame[-TAG:]
    if seq != seq0 or not hmac.compare_digest(tag, _mac(key, b"fsw1 auth", body)):
        raise LinkError("authentication frame with a bad tag (wrong key?)")
    auth = _decode(body)
    nc = auth.get("nonce")
    if (auth.get("v") != 1 or auth.get("kind") != "auth" or not isinstance(nc, bytes)
            or len(nc) != 32):
        raise LinkError("malformed authentication")
    if not hmac.compare_digest(auth.get("proof", b""), _mac(key, b"fsw1 client", ns, nc)):
        raise LinkError("bad client proof")
    ks = _mac(key, b"fsw1 session", ns, nc)
    link = Link(reader, writer, ks, "platform", max_frame)
    ok = msgpack.packb({"kind": "ok", "proof": _mac(key, b"fsw1 server", nc, ns)},
                       use_bin_type=True)
    seq1 = _SEQ.pack(1)
    await write_frame(writer, seq1 + ok + _mac(ks, b"P", seq1, ok), max_frame)
    return link


async def client_handshake(reader, writer, key: bytes, max_frame: int = MAX_FRAME,
                           timeout: float = 10.0) -> tuple[Link, dict]:
    """The ground's side; returns (Link, the platform's hello)."""
    try:
        frame = await asyncio.wait_for(read_frame(reader, max_frame), timeout)
    except asyncio.TimeoutError:
        raise LinkError("no hello in time") from None
    seq, body, tag = frame[:8], frame[8:-TAG], frame[-TAG:]
    if seq != _SEQ.pack(0) or not hmac.compare_digest(tag, _mac(key, b"fsw1 hello", body)):
        raise LinkError("hello with a bad tag: the platform has another key")
    hello = _decode(body)
    ns = hello.get("nonce")
    if hello.get("v") != 1 or hello.get("kind") != "hello" or not isinstance(ns, bytes) \
            or len(ns) != 32:
        raise LinkError("malformed hello")
    nc = secrets.token_bytes(32)
    auth = msgpack.packb({"v": 1, "kind": "auth", "nonce": nc,
                          "proof": _mac(key, b"fsw1 client", ns, nc)}, use_bin_type=True)
    await write_frame(writer, _SEQ.pack(0) + auth + _mac(key, b"fsw1 auth", auth), max_frame)
    ks = _mac(key, b"fsw1 session", ns, nc)
    frame = await asyncio.wait_for(read_frame(reader, max_frame), timeout)
    seq, body, tag = frame[:8], frame[8:-TAG], frame[-TAG:]
    if seq != _SEQ.pack(1) or not hmac.compare_digest(tag, _mac(ks, b"P", seq, body)):
        raise LinkError("the platform did not accept the key")
    ok = _decode(body)
    if not hmac.compare_digest(ok.get("proof", b""), _mac(key, b"fsw1 server", nc, ns)):
        raise LinkError("bad platform proof")
    return Link(reader, writer, ks, "ground", max_frame), hello
