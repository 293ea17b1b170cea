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

Hand-shake (version 2), with K the platform's key and P its name (UTF-8 bytes):

1. platform -> ground, sequence 0: ``{"v": 2, "kind": "hello", "nonce": Ns,
   "platform": P}`` (Ns: 32 random bytes); tag = HMAC(K, "fsw2 hello" | payload)
   (nothing secret yet: it lets a client with the wrong key, or one that called the
   wrong platform, notice at once).
2. ground -> platform, sequence 0: ``{"v": 2, "kind": "auth", "nonce": Nc,
   "platform": P, "proof": HMAC(K, "fsw2 client" | Ns | Nc | P)}``, P the platform
   the ground means to reach; tag = HMAC(K, "fsw2 auth" | payload).
3. platform -> ground, sequence 1: ``{"kind": "ok", "proof": HMAC(K, "fsw2 server" |
   Nc | Ns | P)}``, tagged with the session key: both sides have proved they hold K,
   and agree on whom the ground is talking to.

Session key Ks = HMAC(K, "fsw2 session" | Ns | Nc | P). The platform's identity is
bound into the proofs and the session key, and each side checks it: a ground that
called "red" and reached "blue" (two platforms sharing a key, a wrong address) stops
at the hello; a platform refuses an auth meant for another. Every frame after the
hello and auth is tagged HMAC(Ks, direction | sequence | payload), direction b"P"
(platform to ground) or b"G"; the sequence of each direction goes 1, 2, 3, ...
without gaps. Replay protection follows: a frame of another connection fails its tag
(other nonces, other Ks), a frame repeated, dropped or reordered within one fails its
sequence.

Before authentication a frame may be at most ``AUTH_MAX_FRAME`` (1 KiB: a hand-shake
frame is under 200 bytes), so an unauthenticated peer cannot make the platform buffer
more; after it, ``max_frame``.

A receiver closes the connection, without acting, on: a length over the limit, a
short read (truncated frame), a bad tag, a wrong sequence number, a payload that is
not a msgpack map, a hand-shake field of the wrong type, size or value (a proof that
is a string, a nonce of 31 bytes, another version). :class:`LinkError` says which; no
input makes the hand-shake raise anything else.

Requirements (tests/flightsw/service/test_link.py; against a real daemon, tests/e2e/test_daemon.py):
LINK-1 only a peer with the key completes the hand-shake, on either side; LINK-2 a
forged, altered, reflected or replayed frame (within or across connections) is
refused, whichever byte of its tag or sequence is changed; LINK-3 truncated,
oversized (before its body is read), too short and non-map frames are refused;
LINK-4 a key file others can read is refused; LINK-5 the ground refuses a platform
that answers under another name, the platform an auth meant for another; LINK-6 every
malformed hand-shake field is a LinkError (fuzzed: tests/fuzz).
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import reprlib
import secrets
import struct
import time

import msgpack

from flightsw.keyfile import new_key, read_key

__all__ = ["LinkError", "Link", "read_key", "new_key", "MAX_FRAME", "AUTH_MAX_FRAME",
           "VERSION", "server_handshake", "client_handshake"]

VERSION = 2
MAX_FRAME = 1 << 20          # 1 MiB: a deploy chunk of 256 KiB with room to spare
AUTH_MAX_FRAME = 1024        # before authentication: a hand-shake frame is < 200 bytes
TAG = 32
NONCE = 32
MAX_NAME = 64
_SEQ = struct.Struct(">Q")
_LEN = struct.Struct(">I")


class LinkError(Exception):
    """The peer broke the protocol; the connection must be closed."""


# The key file is read below the layers (the pose input reads the same file):
# flightsw.keyfile. Re-exported here, where the link's users have always found it.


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
        # time.time() when the last frame recv() returned had been read whole (s): the
        # receive timestamp of the clock exchange (flightsw.service.daemon cmd_clock,
        # ground.link), taken before its tag is checked and its body decoded
        self.rx_unix = 0.0

    async def send(self, payload: dict) -> None:
        body = msgpack.packb(payload, use_bin_type=True)
        seq = _SEQ.pack(self._out_seq)
        tag = _mac(self._key, self._out_dir, seq, body)
        await write_frame(self.writer, seq + body + tag, self.max_frame)
        self._out_seq += 1

    async def recv(self) -> dict:
        frame = await read_frame(self.reader, self.max_frame)
        self.rx_unix = time.time()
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


def _name(platform: str) -> bytes:
    b = platform.encode("utf-8")
    if not 0 < len(b) <= MAX_NAME:
        raise ValueError(f"platform name: expected 1 to {MAX_NAME} bytes of UTF-8, "
                         f"got {len(b)}")
    return b


def _field(m: dict, key: str, kind, what: str):
    """``m[key]`` if it is a ``kind`` (bytes: of length NONCE or TAG as ``what`` says);
    LinkError otherwise."""
    v = m.get(key)
    if kind is bytes:
        size = TAG if key == "proof" else NONCE
        if not isinstance(v, bytes) or len(v) != size:
            raise LinkError(f"malformed {what}: {key} is not {size} bytes")
    elif kind is str:
        if not isinstance(v, str) or not 0 < len(v.encode("utf-8", "replace")) <= MAX_NAME:
            raise LinkError(f"malformed {what}: {key} is not a name")
    elif type(v) is not str or v != kind:
        raise LinkError(f"malformed {what}: {key} {_short(v)}, expected {kind!r}")
    return v


_REPR = reprlib.Repr()
_REPR.maxlevel = 2            # (a value nested hundreds deep: repr() would recurse)
_REPR.maxstring = 40
_REPR.maxother = 40


def _short(v) -> str:
    """A short repr of a peer's value, whatever it is."""
    try:
        return _REPR.repr(v)
    except Exception:         # noqa: BLE001 - nothing a peer sends may raise here
        return f"a {type(v).__name__}"


async def _read_exchange_frame(reader, timeout: float, what: str) -> bytes:
    try:
        return await asyncio.wait_for(read_frame(reader, AUTH_MAX_FRAME), timeout)
    except asyncio.TimeoutError:
        raise LinkError(f"no {what} in time") from None


async def server_handshake(reader, writer, key: bytes, platform: str,
                           max_frame: int = MAX_FRAME, timeout: float = 10.0) -> Link:
    """The platform's side; returns the Link or raises LinkError (for any input)."""
    name = _name(platform)
    ns = secrets.token_bytes(NONCE)
    hello = msgpack.packb({"v": VERSION, "kind": "hello", "nonce": ns, "platform": platform},
                          use_bin_type=True)
    seq0 = _SEQ.pack(0)
    await write_frame(writer, seq0 + hello + _mac(key, b"fsw2 hello", hello), AUTH_MAX_FRAME)
    frame = await _read_exchange_frame(reader, timeout, "authentication")
    seq, body, tag = frame[:8], frame[8:-TAG], frame[-TAG:]
    if seq != seq0 or not hmac.compare_digest(tag, _mac(key, b"fsw2 auth", body)):
        raise LinkError("authentication frame with a bad tag (wrong key?)")
    auth = _decode(body)
    version = auth.get("v")
    if type(version) is not int or version != VERSION:    # (2.0 and True are not 2)
        raise LinkError(f"authentication of link version {_short(version)}, expected "
                        f"{VERSION} (update the ground station)")
    _field(auth, "kind", "auth", "authentication")
    nc = _field(auth, "nonce", bytes, "authentication")
    wanted = _field(auth, "platform", str, "authentication")
    proof = _field(auth, "proof", bytes, "authentication")
    if wanted != platform:
        raise LinkError(f"authentication meant for {_short(wanted)}, this is {platform!r}")
    if not hmac.compare_digest(proof, _mac(key, b"fsw2 client", ns, nc, name)):
        raise LinkError("bad client proof")
    ks = _mac(key, b"fsw2 session", ns, nc, name)
    link = Link(reader, writer, ks, "platform", max_frame)
    ok = msgpack.packb({"kind": "ok", "proof": _mac(key, b"fsw2 server", nc, ns, name)},
                       use_bin_type=True)
    seq1 = _SEQ.pack(1)
    await write_frame(writer, seq1 + ok + _mac(ks, b"P", seq1, ok), AUTH_MAX_FRAME)
    return link


async def client_handshake(reader, writer, key: bytes, max_frame: int = MAX_FRAME,
                           timeout: float = 10.0,
                           platform: str | None = None) -> tuple[Link, dict]:
    """The ground's side; returns (Link, the platform's hello). ``platform``: the name
    the ground means to reach (None: whoever answers, for tools that only look)."""
    frame = await _read_exchange_frame(reader, timeout, "hello")
    seq, body, tag = frame[:8], frame[8:-TAG], frame[-TAG:]
    if seq != _SEQ.pack(0) or not hmac.compare_digest(tag, _mac(key, b"fsw2 hello", body)):
        if seq == _SEQ.pack(0) and hmac.compare_digest(tag, _mac(key, b"fsw1 hello", body)):
            raise LinkError("the platform speaks link version 1, this ground version 2: "
                            "update the platform's flightsw daemon")
        raise LinkError("hello with a bad tag: the platform has another key")
    hello = _decode(body)
    version = hello.get("v")
    if type(version) is not int or version != VERSION:
        raise LinkError(f"hello of link version {_short(version)}, expected {VERSION}")
    _field(hello, "kind", "hello", "hello")
    ns = _field(hello, "nonce", bytes, "hello")
    answered = _field(hello, "platform", str, "hello")
    if platform is not None and answered != platform:
        raise LinkError(f"the platform answered as {answered!r}, expected {platform!r} "
                        f"(a wrong address, or a key shared by two platforms)")
    name = _name(answered)
    nc = secrets.token_bytes(NONCE)
    auth = msgpack.packb({"v": VERSION, "kind": "auth", "nonce": nc, "platform": answered,
                          "proof": _mac(key, b"fsw2 client", ns, nc, name)},
                         use_bin_type=True)
    await write_frame(writer, _SEQ.pack(0) + auth + _mac(key, b"fsw2 auth", auth),
                      AUTH_MAX_FRAME)
    ks = _mac(key, b"fsw2 session", ns, nc, name)
    frame = await _read_exchange_frame(reader, timeout, "answer to the authentication")
    seq, body, tag = frame[:8], frame[8:-TAG], frame[-TAG:]
    if seq != _SEQ.pack(1) or not hmac.compare_digest(tag, _mac(ks, b"P", seq, body)):
        raise LinkError("the platform did not accept the key")
    ok = _decode(body)
    _field(ok, "kind", "ok", "answer")
    proof = _field(ok, "proof", bytes, "answer")
    if not hmac.compare_digest(proof, _mac(key, b"fsw2 server", nc, ns, name)):
        raise LinkError("bad platform proof")
    return Link(reader, writer, ks, "ground", max_frame), hello
