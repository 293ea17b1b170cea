"""Fuzz: the command link's hand-shake (both sides) and Link.recv (flightsw.service.link,
protocol version 2; LINK-6, and LINK-2..3 for Link.recv) on ``fuzz_n`` inputs each
(``--fuzz N``), without sockets: an ``asyncio.StreamReader`` fed the bytes (then EOF)
and a writer stub that keeps what is written.

Inputs (each made by ``random.Random(SEED * 1_000_003 + i)``, so input i reproduces
alone; the link's nonces come from that generator too, through a stand-in for
``flightsw.service.link.secrets``): real hand-shake frames built here from the module's
docstring with the key (hello, auth, ok), then mutated: fields replaced by values of
every msgpack type (nil, bools, ints of every width, floats with 2.0 and NaN, str,
bin of 31/32/33 bytes, arrays, maps, ext, timestamps), removed or added; the same
valid map in other msgpack encodings (non-minimal ints, str8/16, bin16, map16: still
valid); another valid nonce with its proof; another platform; proofs for another
nonce, key or label; bytes flipped anywhere; the length prefix changed (oversized,
too short); frames cut; sequence numbers changed; payloads that are not maps or not
msgpack (tagged); random bytes. For Link.recv: runs of frames of a session, the last
one valid or with a byte of its tag or sequence changed, replayed, skipped ahead,
reflected (the other direction's tag), tagged by another session, oversized, cut.

Asserted: nothing but LinkError is ever raised (never TypeError, KeyError,
ValueError or msgpack's errors), and its message is one non-empty line; a frame is
accepted if and only if it is valid by the docstring (checked here, by hand: length,
sequence, tag, and every field's type, size and value; a key the protocol does not
define is ignored, as in requests); what the platform writes (hello, ok) and the
ground writes (auth) is, byte for byte, what the docstring says, and nothing is
written after a refused frame; an accepted hand-shake gives a Link keyed with the
documented session key; Link.recv returns every valid frame's payload, in order,
and refuses every frame whose tag or sequence was changed.

Found (xfail, see BUGS): link.py accepts a version given as the float 2.0 (``v !=
VERSION`` is False for 2.0) in the auth and in the hello, and client_handshake does
not check the ok frame's "kind" (missing or any value passes).
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import math
import random
import struct

import msgpack
import pytest

from flightsw.service import link as link_module
from flightsw.service.link import AUTH_MAX_FRAME, MAX_FRAME, Link, LinkError, client_handshake, \
    server_handshake

SEED = 20240614
KEY = bytes(range(100, 132))
NAME = "red"
FIELDS_AUTH = ("v", "kind", "nonce", "platform", "proof")
FIELDS_HELLO = ("v", "kind", "nonce", "platform")
BUGS = {
    "version-float": "flightsw/service/link.py server_handshake/client_handshake: `version != "
                     "VERSION` lets the float 2.0 through as version 2 (a hand-shake field "
                     "of the wrong type must be a LinkError)",
    "ok-kind": "flightsw/service/link.py client_handshake: the platform's answer is taken without "
               "checking its \"kind\" is \"ok\" (missing or any value passes)",
}


def mac(key: bytes, *parts: bytes) -> bytes:
    return hmac.new(key, b"".join(parts), hashlib.sha256).digest()


def frame(seq: int, body: bytes, tag: bytes) -> bytes:
    f = struct.pack(">Q", seq) + body + tag
    return struct.pack(">I", len(f)) + f


class Writer:
    """What the link needs of an asyncio.StreamWriter; keeps the bytes."""

    def __init__(self):
        self.out = bytearray()
        self.closed = False

    def write(self, data: bytes) -> None:
        self.out += data

    async def drain(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True

    def get_extra_info(self, name: str, default=None):
        return ("fuzz", 0) if name == "peername" else default


class Nonces:
    """Stands in for ``flightsw.service.link.secrets``: the nonces the test chose, in order."""

    def __init__(self):
        self.queue: list[bytes] = []

    def token_bytes(self, n: int) -> bytes:
        b = self.queue.pop(0)
        assert len(b) == n
        return b


@pytest.fixture
def nonces(monkeypatch) -> Nonces:
    n = Nonces()
    monkeypatch.setattr(link_module, "secrets", n)
    return n


def reader_of(data: bytes) -> asyncio.StreamReader:
    r = asyncio.StreamReader()
    r.feed_data(data)
    r.feed_eof()
    return r


# -- values of every msgpack type, and other encodings of valid ones ----------------------

_INTS = [0, 1, 2, 3, -1, -2, 127, 128, 255, 256, 65535, 65536, 2 ** 31, 2 ** 32, 2 ** 63 - 1,
         -2 ** 63, 2 ** 64 - 1]
_FLOATS = [2.0, 1.0, 0.0, -0.0, math.nan, math.inf, -math.inf, 2.5, 1e308]
_STRS = ["", "auth", "hello", "ok", "red", "Red", "red\x00", "blue", "v", "\u00e9", "x" * 32,
         "r" * 64, "r" * 65, "\U0001f680" * 16, "\U0001f680" * 17]


def value(rng: random.Random, depth: int = 0):
    k = rng.randrange(12 if depth < 2 else 9)
    if k == 0:
        return None
    if k == 1:
        return rng.random() < 0.5
    if k == 2:
        return rng.choice(_INTS)
    if k == 3:
        return rng.choice(_FLOATS)
    if k == 4:
        return rng.choice(_STRS)
    if k == 5:
        return rng.randbytes(rng.choice([0, 1, 31, 32, 32, 33, 64]))
    if k == 6:
        return rng.choice([b"red", b"auth", bytes(32)])
    if k == 7:
        return msgpack.ExtType(rng.randrange(128), rng.randbytes(rng.choice([0, 1, 32])))
    if k == 8:
        return msgpack.Timestamp(rng.randrange(2 ** 32), rng.randrange(10 ** 9))
    if k == 9:
        return [value(rng, depth + 1) for _ in range(rng.randrange(4))]
    if k == 10:
        return {rng.choice(FIELDS_AUTH + ("x",)): value(rng, depth + 1)
                for _ in range(rng.randrange(3))}
    return rng.randint(-2 ** 63, 2 ** 64 - 1)


def pack_alt(obj, rng: random.Random) -> bytes:
    """``obj`` in msgpack, each int, str, bin, array and map in a randomly chosen
    encoding of its value (not always the shortest): the same value to any reader."""
    if type(obj) is int:
        choices = []
        if 0 <= obj <= 127:
            choices.append(bytes([obj]))
        for code, fmt, lo, hi in ((0xcc, ">B", 0, 255), (0xcd, ">H", 0, 65535),
                                  (0xce, ">I", 0, 2 ** 32 - 1), (0xcf, ">Q", 0, 2 ** 64 - 1),
                                  (0xd0, ">b", -128, 127), (0xd1, ">h", -2 ** 15, 2 ** 15 - 1),
                                  (0xd2, ">i", -2 ** 31, 2 ** 31 - 1),
                                  (0xd3, ">q", -2 ** 63, 2 ** 63 - 1)):
            if lo <= obj <= hi:
                choices.append(bytes([code]) + struct.pack(fmt, obj))
        return rng.choice(choices) if choices else msgpack.packb(obj)
    if type(obj) is str:
        b = obj.encode()
        choices = [b"\xda" + struct.pack(">H", len(b)) + b, b"\xdb" + struct.pack(">I", len(b)) + b]
        if len(b) <= 31:
            choices.append(bytes([0xa0 | len(b)]) + b)
        if len(b) <= 255:
            choices.append(b"\xd9" + bytes([len(b)]) + b)
        return rng.choice(choices)
    if type(obj) is bytes:
        choices = [b"\xc5" + struct.pack(">H", len(obj)) + obj,
                   b"\xc6" + struct.pack(">I", len(obj)) + obj]
        if len(obj) <= 255:
            choices.append(b"\xc4" + bytes([len(obj)]) + obj)
        return rng.choice(choices)
    if type(obj) is dict:
        head = rng.choice(([bytes([0x80 | len(obj)])] if len(obj) <= 15 else [])
                          + [b"\xde" + struct.pack(">H", len(obj)),
                             b"\xdf" + struct.pack(">I", len(obj))])
        return head + b"".join(pack_alt(k, rng) + pack_alt(v, rng) for k, v in obj.items())
    if type(obj) is list:
        head = rng.choice(([bytes([0x90 | len(obj)])] if len(obj) <= 15 else [])
                          + [b"\xdc" + struct.pack(">H", len(obj))])
        return head + b"".join(pack_alt(v, rng) for v in obj)
    return msgpack.packb(obj, use_bin_type=True)


def sized(m: dict, size: int) -> bytes:
    """``m`` with a "pad" entry of zero bytes making its msgpack ``size`` bytes long."""
    k = max(0, size - len(msgpack.packb({**m, "pad": b""}, use_bin_type=True)))
    for _ in range(4):
        body = msgpack.packb({**m, "pad": bytes(k)}, use_bin_type=True)
        if len(body) == size or k == 0:
            break
        k = max(0, k + size - len(body))
    return body


def encode(m, rng: random.Random) -> bytes:
    return pack_alt(m, rng) if rng.random() < 0.3 else msgpack.packb(m, use_bin_type=True)


# -- the protocol, by hand from the docstring ---------------------------------------------

def split(data: bytes, limit: int):
    """(seq, payload, tag) of the first frame in ``data``, or a reason it is none."""
    if len(data) < 4:
        return "short length"
    (n,) = struct.unpack(">I", data[:4])
    if n > limit or n < 8 + 32 or len(data) < 4 + n:
        return f"length {n}"
    f = data[4:4 + n]
    return f[:8], f[8:-32], f[-32:]


def unpack(body: bytes):
    try:
        return msgpack.unpackb(body, raw=False)
    except Exception:
        return None


def problems(m, expected: dict) -> list[str]:
    """Why the map ``m`` is not the hand-shake map ``expected`` ({key: value}; values
    compared with their types: 2 is not 2.0 nor True); [] if it is. Keys the protocol
    does not define are ignored."""
    if type(m) is not dict:
        return ["not a map"]
    out = []
    for k, want in expected.items():
        if k not in m:
            out.append(f"{k}-missing")
        elif type(m[k]) is not type(want) or m[k] != want:
            out.append("version-float" if k == "v" and type(m[k]) is float and m[k] == want
                       else f"{k}-value")
    return out


def known_only(reasons: list[str], bug: str) -> bool:
    """The reasons for refusing are exactly one known bug's (so an acceptance is it)."""
    if bug == "ok-kind":
        return bool(reasons) and all(r in ("kind-missing", "kind-value") for r in reasons)
    return reasons == [bug]


def one_line(exc: Exception) -> bool:
    text = str(exc)
    return bool(text.strip()) and "\n" not in text


class Outcome:
    """Failures (at most five described), and inputs that hit a known bug."""

    def __init__(self):
        self.failures: list[str | None] = []
        self.known: dict[str, list[str]] = {}

    def fail(self, text: str) -> None:
        self.failures.append(text if len(self.failures) < 5 else None)

    def hit(self, bug: str, text: str) -> None:
        self.known.setdefault(bug, []).append(text)

    def finish(self, total: int, **counts) -> None:
        assert not self.failures, (f"{len(self.failures)} of {total} inputs failed ({counts}); "
                                   "first: " + "; ".join(f for f in self.failures if f))
        assert all(counts.values()), counts          # every way was exercised
        if self.known:
            pytest.xfail("; ".join(f"{BUGS[b]}: {len(v)} inputs, e.g. {v[0]}"
                                   for b, v in self.known.items()))


def mutate_map(rng: random.Random, m: dict, fields: tuple) -> dict:
    m = dict(m)
    for _ in range(rng.choice([1, 1, 1, 2])):
        j = rng.randrange(10)
        key = rng.choice(fields)
        if j < 7:
            m[key] = value(rng)
        elif j == 7:
            m.pop(key, None)
        elif j == 8:
            m[rng.choice(["x", "V", "kind ", "", "nonce2"])] = value(rng)      # ignored
        else:
            m = {k: m[k] for k in rng.sample(list(m), len(m))}                # reordered
    return m


def mutate_bytes(rng: random.Random, data: bytes) -> tuple[str, bytes]:
    b = bytearray(data)
    k = rng.randrange(6)
    if k == 0:
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] ^= rng.randint(1, 255)
        return "flip", bytes(b)
    if k == 1:
        return "cut", bytes(b[:rng.randrange(len(b))])
    if k == 2:
        n = rng.choice([0, 1, 39, 40, len(b) - 5, len(b) - 3, len(b) + 1, AUTH_MAX_FRAME,
                        AUTH_MAX_FRAME + 1, 2 ** 32 - 1, rng.randrange(2 ** 32)])
        return "length", struct.pack(">I", n) + bytes(b[4:])
    if k == 3:
        p = rng.randrange(len(b) + 1)
        return "insert", bytes(b[:p]) + rng.randbytes(rng.randint(1, 8)) + bytes(b[p:])
    if k == 4:
        p = rng.randrange(len(b))
        return "delete", bytes(b[:p]) + bytes(b[p + rng.randint(1, 8):])
    p = rng.randrange(4, 12)                          # the sequence number
    b[p] ^= rng.randint(1, 255)
    return "seq", bytes(b)


# -- the platform's side --------------------------------------------------------------------

def check_hello(out: bytes, ns: bytes) -> int:
    """The platform's hello, per the docstring; its length in ``out``."""
    parts = split(out, AUTH_MAX_FRAME)
    assert type(parts) is tuple, f"no hello frame: {parts}"
    seq, body, tag = parts
    assert seq == bytes(8) and tag == mac(KEY, b"fsw2 hello", body)
    assert unpack(body) == {"v": 2, "kind": "hello", "nonce": ns, "platform": NAME}
    return 4 + 8 + len(body) + 32


async def server_inputs(nonces: Nonces, n: int) -> Outcome:
    res = Outcome()
    counts = {"accepted": 0, "refused": 0, "valid-other-encoding": 0}
    name = NAME.encode()
    for i in range(n):
        rng = random.Random(SEED * 1_000_003 + i)
        ns, nc = rng.randbytes(32), rng.randbytes(32)
        nonces.queue[:] = [ns]
        good = {"v": 2, "kind": "auth", "nonce": nc, "platform": NAME,
                "proof": mac(KEY, b"fsw2 client", ns, nc, name)}
        m, how, retag, label, key = good, "valid", True, b"fsw2 auth", KEY
        seq, raw, body = 0, None, None
        r = rng.random()
        if r < 0.08:
            pass
        elif r < 0.18:                       # valid still: another encoding, nonce or key
            how = "valid-other-encoding"
            m = dict(good)
            if rng.random() < 0.4:
                nc2 = rng.randbytes(32)
                m["nonce"], m["proof"] = nc2, mac(KEY, b"fsw2 client", ns, nc2, name)
            if rng.random() < 0.3:
                m["extra"] = value(rng)
            body = pack_alt(m, rng)
        elif r < 0.6:
            how = "field"
            m = mutate_map(rng, good, FIELDS_AUTH)
            retag = rng.random() < 0.9
        elif r < 0.7:                        # plausible wrong values
            how = "wrong"
            m = dict(good)
            w = rng.randrange(8)
            if w == 6:                          # a nonce of another size, its proof made
                m["nonce"] = rng.randbytes(rng.choice([0, 1, 31, 33, 64]))
                m["proof"] = mac(KEY, b"fsw2 client", ns, m["nonce"], name)
            elif w == 7:                        # a valid map in a frame at the limit, or past
                body = sized(m, AUTH_MAX_FRAME - 40 + rng.choice([-1, 0, 0, 1, 1, 500]))
            elif w == 0:
                m["platform"] = rng.choice(["blue", "Red", "red ", "r" * 64])
                m["proof"] = mac(KEY, b"fsw2 client", ns, nc, m["platform"].encode())
            elif w == 1:
                m["proof"] = mac(KEY, b"fsw2 client", rng.randbytes(32), nc, name)
            elif w == 2:
                m["proof"] = mac(KEY, b"fsw2 server", nc, ns, name)
            elif w == 3:
                m["proof"] = mac(rng.randbytes(32), b"fsw2 client", ns, nc, name)
            elif w == 4:
                label = rng.choice([b"fsw1 auth", b"fsw2 hello", b"fsw2 auth "])
            else:
                key = rng.randbytes(32)
        elif r < 0.78:                       # a tagged payload that is no map
            how = "payload"
            body = rng.choice([msgpack.packb(value(rng)), rng.randbytes(rng.randrange(60)),
                               msgpack.packb(good, use_bin_type=True) + b"\x00",
                               msgpack.packb(good, use_bin_type=True)[:-3]])
        elif r < 0.82:                       # right everything, but the sequence
            how = "seq"
            seq = rng.choice([1, 2, 2 ** 63, 2 ** 64 - 1])
        elif r < 0.93:
            how = "bytes"
        else:
            how = "random"
            raw = rng.randbytes(rng.randrange(120)) if rng.random() < 0.5 else \
                struct.pack(">I", rng.randrange(40, 200)) + rng.randbytes(rng.randrange(200))
        if raw is None:
            if body is None:
                body = encode(m, rng)
            tag = mac(key, label, body) if retag else mac(KEY, b"fsw2 auth", encode(good, rng))
            raw = frame(seq, body, tag)
            if how == "bytes":
                how, raw = mutate_bytes(rng, raw)
        # the ground's first session frame follows: an accepted hand-shake must read it
        ks = mac(KEY, b"fsw2 session", ns, nc, name)
        first = msgpack.packb({"cmd": "ping", "i": i})
        stream = raw + frame(1, first, mac(ks, b"G", struct.pack(">Q", 1), first))
        # by hand: is it a valid auth frame?
        reasons = []
        got = None
        exact = False                   # the input is that one frame and nothing after it
        parts = split(raw, AUTH_MAX_FRAME)
        if type(parts) is not tuple:
            reasons.append(parts)
        else:
            s, b, t = parts
            exact = len(raw) == 4 + 8 + len(b) + 32
            got = unpack(b)
            if s != bytes(8):
                reasons.append("seq")
            if t != mac(KEY, b"fsw2 auth", b):
                reasons.append("tag")
            nonce = got.get("nonce") if type(got) is dict else None
            want = dict(good)
            if type(nonce) is bytes and len(nonce) == 32:
                want["nonce"] = nonce
                want["proof"] = mac(KEY, b"fsw2 client", ns, nonce, name)
            reasons += problems(got, want)
        valid = not reasons
        writer = Writer()
        desc = f"input {i} ({how}, {raw[:48].hex()}...)"
        try:
            try:
                lk = await server_handshake(reader_of(stream), writer, KEY, NAME, timeout=5.0)
            except LinkError as exc:
                counts["refused"] += 1
                assert one_line(exc), f"LinkError without a message: {exc!r}"
                assert not valid, f"a valid auth refused: {exc}"
                assert len(writer.out) == check_hello(bytes(writer.out), ns), \
                    "something written after a refused auth"
                continue
            counts["accepted"] += 1
            if how == "valid-other-encoding":
                counts[how] += 1
            if not valid:
                if known_only(reasons, "version-float"):
                    res.hit("version-float", desc)
                else:
                    raise AssertionError(f"accepted an invalid auth: {reasons}")
            out = bytes(writer.out)
            at = check_hello(out, ns)
            parts = split(out[at:], AUTH_MAX_FRAME)
            assert type(parts) is tuple, f"no ok frame: {parts}"
            s, b, t = parts
            nonce = got["nonce"]
            ks = mac(KEY, b"fsw2 session", ns, nonce, name)
            assert s == struct.pack(">Q", 1) and t == mac(ks, b"P", s, b)
            assert unpack(b) == {"kind": "ok", "proof": mac(KEY, b"fsw2 server", nonce, ns, name)}
            assert len(out) == at + 4 + 8 + len(b) + 32
            if nonce == nc and exact:        # the session key is the documented one
                assert await lk.recv() == {"cmd": "ping", "i": i}
        except Exception as exc:
            res.fail(f"{desc}: {type(exc).__name__}: {str(exc)[:200]}")
    res.counts = counts
    return res


def test_server_handshake_raises_only_link_error_and_accepts_only_valid_auth(nonces, fuzz_n):
    res = asyncio.run(server_inputs(nonces, fuzz_n))
    res.finish(fuzz_n, **res.counts)


# -- the ground's side ------------------------------------------------------------------------

async def client_inputs(nonces: Nonces, n: int) -> Outcome:
    res = Outcome()
    counts = {"accepted": 0, "refused": 0, "hello-refused": 0, "ok-refused": 0}
    for i in range(n):
        rng = random.Random(SEED * 1_000_003 + i + 7)
        ns, nc = rng.randbytes(32), rng.randbytes(32)
        nonces.queue[:] = [nc]
        want_platform = rng.choice([None, None, NAME, "blue"])
        hello = {"v": 2, "kind": "hello", "nonce": ns, "platform": NAME}
        r = rng.random()
        where = "valid"
        hello_raw = ok_raw = None
        if r < 0.1:
            pass
        elif r < 0.35:
            where = "hello-field"
            hello = mutate_map(rng, hello, FIELDS_HELLO)
        elif r < 0.4:
            where = "hello-valid-other"
            hello = dict(hello, platform=rng.choice(["blue", "r" * 64, "\u00e9t\u00e9", "a"]),
                     nonce=rng.randbytes(32))
        elif r < 0.45:
            where = "hello-v1"
        hb = encode(hello, rng)
        if where == "hello-v1":
            hello_raw = frame(0, hb, mac(KEY, b"fsw1 hello", hb))
        else:
            hello_raw = frame(0, hb, mac(KEY, b"fsw2 hello", hb))
        if 0.45 <= r < 0.55:
            what, hello_raw = mutate_bytes(rng, hello_raw)
            where = "hello-" + what
        # the answer, for whatever nonce and name the hello carried
        h_n = hello.get("nonce") if type(hello.get("nonce")) is bytes else ns
        h_p = hello.get("platform") if type(hello.get("platform")) is str else NAME
        name = h_p.encode()
        ks = mac(KEY, b"fsw2 session", h_n, nc, name)
        ok = {"kind": "ok", "proof": mac(KEY, b"fsw2 server", nc, h_n, name)}
        okseq, oktag_key = 1, ks
        if 0.55 <= r < 0.8:
            where = "ok-field"
            ok = mutate_map(rng, ok, ("kind", "proof"))
        elif 0.8 <= r < 0.85:
            where = "ok-wrong"
            w = rng.randrange(4)
            if w == 0:
                ok["proof"] = mac(KEY, b"fsw2 client", nc, h_n, name)
            elif w == 1:
                okseq = rng.choice([0, 2])
            elif w == 2:
                oktag_key = mac(KEY, b"fsw2 session", rng.randbytes(32), nc, name)
            else:
                ok["proof"] = mac(KEY, b"fsw2 server", nc, h_n, b"blue")
        ob = encode(ok, rng)
        s1 = struct.pack(">Q", okseq)
        ok_raw = frame(okseq, ob, mac(oktag_key, b"P", s1, ob))
        if 0.85 <= r < 0.95:
            where, ok_raw = "ok-bytes", mutate_bytes(rng, ok_raw)[1]
        if r >= 0.95:
            where = "random"
            hello_raw = rng.randbytes(rng.randrange(150))
        # by hand, on the stream as the ground reads it: a frame, then the next
        stream = hello_raw + ok_raw
        h_reasons, o_reasons = [], []
        parts = split(stream, AUTH_MAX_FRAME)
        got_hello = None
        rest = b""
        if type(parts) is not tuple:
            h_reasons.append(parts)
        else:
            s, b, t = parts
            rest = stream[4 + 8 + len(b) + 32:]
            got_hello = unpack(b)
            if s != bytes(8) or t != mac(KEY, b"fsw2 hello", b):
                h_reasons.append("tag")
            want = {"v": 2, "kind": "hello", "nonce": ns, "platform": NAME}
            if type(got_hello) is dict:
                for k in ("nonce", "platform"):
                    v = got_hello.get(k)
                    if k == "nonce" and type(v) is bytes and len(v) == 32:
                        want[k] = v
                    if k == "platform" and type(v) is str and 0 < len(v.encode()) <= 64:
                        want[k] = v
            h_reasons += problems(got_hello, want)
            if not h_reasons and want_platform is not None and want["platform"] != want_platform:
                h_reasons.append("another platform")
        parts = split(rest, AUTH_MAX_FRAME)
        if type(parts) is not tuple:
            o_reasons.append(parts)
        elif not h_reasons or known_only(h_reasons, "version-float"):
            s, b, t = parts
            hn, hp = got_hello["nonce"], got_hello["platform"].encode()
            k_s = mac(KEY, b"fsw2 session", hn, nc, hp)
            if s != struct.pack(">Q", 1) or t != mac(k_s, b"P", s, b):
                o_reasons.append("tag")
            o_reasons += problems(unpack(b), {"kind": "ok",
                                              "proof": mac(KEY, b"fsw2 server", nc, hn, hp)})
        writer = Writer()
        desc = f"input {i} ({where}, hello {hello_raw[:40].hex()}..., ok {ok_raw[:40].hex()}...)"
        try:
            try:
                lk, got = await client_handshake(reader_of(stream), writer, KEY,
                                                 timeout=5.0, platform=want_platform)
            except LinkError as exc:
                counts["refused"] += 1
                assert one_line(exc), f"LinkError without a message: {exc!r}"
                if where == "hello-v1" and h_reasons == ["tag"]:
                    assert "version 1" in str(exc), str(exc)
                assert h_reasons or o_reasons, f"a valid hand-shake refused: {exc}"
                if h_reasons and not known_only(h_reasons, "version-float"):
                    counts["hello-refused"] += 1
                    assert not writer.out, "an auth was sent in answer to a bad hello"
                elif h_reasons and not writer.out:
                    pass                  # the float version refused at the hello: fixed
                else:
                    counts["ok-refused"] += 1
                    check_auth(bytes(writer.out), got_hello, nc, whole=True)
                continue
            counts["accepted"] += 1
            bug = None
            if h_reasons:
                bug = "version-float" if known_only(h_reasons, "version-float") else None
                assert bug, f"accepted an invalid hello: {h_reasons}"
            if o_reasons:
                assert known_only(o_reasons, "ok-kind"), f"accepted an invalid answer: {o_reasons}"
                bug = "ok-kind"
            if bug:
                res.hit(bug, desc)
            assert type(got) is dict and msgpack.packb(got) == msgpack.packb(got_hello)
            check_auth(bytes(writer.out), got_hello, nc, whole=True)
            at = len(writer.out)
            await lk.send({"x": i})       # the session key is the documented one
            hp = got_hello["platform"].encode()
            k_s = mac(KEY, b"fsw2 session", got_hello["nonce"], nc, hp)
            s, b, t = split(bytes(writer.out[at:]), MAX_FRAME)
            assert s == struct.pack(">Q", 1) and t == mac(k_s, b"G", s, b) \
                and unpack(b) == {"x": i}
        except Exception as exc:
            res.fail(f"{desc}: {type(exc).__name__}: {str(exc)[:200]}")
    res.counts = counts
    return res


def check_auth(out: bytes, hello: dict, nc: bytes, whole: bool) -> None:
    """The ground's auth frame, per the docstring, for this hello."""
    parts = split(out, AUTH_MAX_FRAME)
    assert type(parts) is tuple, f"no auth frame: {parts}"
    s, b, t = parts
    p = hello["platform"]
    assert s == bytes(8) and t == mac(KEY, b"fsw2 auth", b)
    assert unpack(b) == {"v": 2, "kind": "auth", "nonce": nc, "platform": p,
                         "proof": mac(KEY, b"fsw2 client", hello["nonce"], nc, p.encode())}
    assert not whole or len(out) == 4 + 8 + len(b) + 32


def test_client_handshake_raises_only_link_error_and_accepts_only_valid_frames(nonces, fuzz_n):
    res = asyncio.run(client_inputs(nonces, fuzz_n))
    res.finish(fuzz_n, **res.counts)


# -- a session: Link.recv -----------------------------------------------------------------

def payload(rng: random.Random) -> dict:
    return {rng.choice(["cmd", "id", "run", "data", "x"]): value(rng)
            for _ in range(rng.randrange(5))}


async def recv_inputs(n: int) -> Outcome:
    res = Outcome()
    counts = {"returned": 0, "refused": 0, "tag-or-seq-refused": 0, "last-valid": 0}
    for i in range(n):
        rng = random.Random(SEED * 1_000_003 + i + 11)
        ks = rng.randbytes(32)
        side = rng.choice(["platform", "ground"])
        in_dir, out_dir = (b"G", b"P") if side == "platform" else (b"P", b"G")
        seq0 = 1 if side == "platform" else 2
        max_frame = rng.choice([MAX_FRAME, MAX_FRAME, 4096, 200])
        good = []
        for j in range(rng.randrange(4)):
            body = msgpack.packb(payload(rng), use_bin_type=True)
            if 8 + len(body) + 32 > max_frame:
                body = msgpack.packb({"x": j})
            s = struct.pack(">Q", seq0 + j)
            good.append((frame(seq0 + j, body, mac(ks, in_dir, s, body)), body))
        nxt = seq0 + len(good)
        body = msgpack.packb(payload(rng), use_bin_type=True)
        s = struct.pack(">Q", nxt)
        last = bytearray(frame(nxt, body, mac(ks, in_dir, s, body)))
        k = rng.randrange(13)
        tag_or_seq = False
        if k == 0:                                   # the next valid frame
            how = "valid"
        elif k == 12 and max_frame < MAX_FRAME:      # a valid one at the limit, or past it
            how = "size"
            body = sized({"cmd": "x"}, max_frame - 40 + rng.choice([-1, 0, 0, 1, 1, 700]))
            last = bytearray(frame(nxt, body, mac(ks, in_dir, s, body)))
        elif k == 1:
            how, tag_or_seq = "tag byte", True
            last[len(last) - 32 + rng.randrange(32)] ^= rng.randint(1, 255)
        elif k == 2:
            how, tag_or_seq = "seq byte", True
            last[4 + rng.randrange(8)] ^= rng.randint(1, 255)
        elif k == 3:                                 # another sequence, tagged right
            how, tag_or_seq = "seq retagged", True
            other = rng.choice([nxt - 1, nxt + 1, nxt + 2, 0, 2 ** 64 - 1, seq0 - 1])
            so = struct.pack(">Q", other)
            last = bytearray(frame(other, body, mac(ks, in_dir, so, body)))
        elif k == 4 and good:                        # replayed
            how, tag_or_seq = "replay", True
            last = bytearray(rng.choice(good)[0])
        elif k == 5:                                 # reflected
            how, tag_or_seq = "reflected", True
            last = bytearray(frame(nxt, body, mac(ks, out_dir, s, body)))
        elif k == 6:                                 # another session's
            how, tag_or_seq = "other session", True
            last = bytearray(frame(nxt, body, mac(rng.randbytes(32), in_dir, s, body)))
        elif k == 7:                                 # the payload changed, tag kept
            how = "payload byte"
            if len(last) > 4 + 8 + 32:
                last[4 + 8 + rng.randrange(len(last) - 44)] ^= rng.randint(1, 255)
        elif k == 8:                                 # tagged right, not a map
            nb = rng.choice([msgpack.packb(value(rng)), rng.randbytes(rng.randrange(40)),
                             body + b"\xc0", msgpack.packb([1, 2])])
            how = "payload retagged"
            last = bytearray(frame(nxt, nb, mac(ks, in_dir, s, nb)))
        elif k == 9:
            how, last = mutate_bytes(rng, bytes(last))
            last = bytearray(last)
            tag_or_seq = how == "seq"
        elif k == 10:
            how, last = "cut", last[:rng.randrange(len(last))]
        else:
            how, last = "random", bytearray(rng.randbytes(rng.randrange(1, 120)))
        # by hand: the next frame is valid if framed within the limit, its sequence the
        # next, its tag the session's for this direction, its payload a map
        parts = split(bytes(last), max_frame)
        must_refuse = type(parts) is not tuple or parts[0] != struct.pack(">Q", nxt) \
            or parts[2] != mac(ks, in_dir, parts[0], parts[1]) or type(unpack(parts[1])) is not dict
        if tag_or_seq and not must_refuse:
            raise AssertionError(f"input {i}: the test changed a tag or sequence and left it valid")
        writer = Writer()
        stream = b"".join(f for f, _ in good) + bytes(last)
        lk = Link(reader_of(stream), writer, ks, side, max_frame)
        desc = f"input {i} ({side}, {how}, {len(good)} before, {bytes(last)[:40].hex()}...)"
        try:
            for f, b in good:
                got = await lk.recv()
                counts["returned"] += 1
                assert msgpack.packb(got) == msgpack.packb(unpack(b)), "payload changed"
            try:
                got = await lk.recv()
            except LinkError as exc:
                counts["refused"] += 1
                assert one_line(exc), f"LinkError without a message: {exc!r}"
                assert must_refuse, f"a valid frame refused: {exc}"
                if tag_or_seq:
                    counts["tag-or-seq-refused"] += 1
                continue
            counts["returned"] += 1
            assert not must_refuse, f"accepted: {got!r:.80}"
            counts["last-valid"] += 1
            assert type(got) is dict
            assert not writer.out, "recv wrote something"
        except Exception as exc:
            res.fail(f"{desc}: {type(exc).__name__}: {str(exc)[:200]}")
    res.counts = counts
    return res


def test_link_recv_raises_only_link_error_and_refuses_changed_tags_and_sequences(fuzz_n):
    res = asyncio.run(recv_inputs(fuzz_n))
    res.finish(fuzz_n, **res.counts)
