"""The relay's decoders on ``fuzz_n`` mutated vendor frames in all (tests/conftest.py:
``--fuzz N``; 10,000 in CI), spread over them: NatNet datagrams (protocol 3.1, built
by hil's Motive emulator, through the NatNet decoder the relay's natnet source wraps
around the natnet library), SPOT answers, libmotioncapture raw frames, and recording
files replayed. None raises; every input ends in exactly one counter; each decoded
frame goes through the relay's per-frame path (real UDP sends) without raising; and
the traced memory after all of them is not above that after the first tenth by more
than a small bound (nothing grows per input)."""

from __future__ import annotations

import gc
import io
import math
import random
import socket
import struct
import tracemalloc

import pytest

from flightsw.wire import pack_spot_mocap
from ground.config import load_ground_config
from ground.relay.mocaplib_source import MotionCaptureDecoder, pack_bodies
from ground.relay.natnet_source import NAT_SERVERINFO, NatNetDecoder
from ground.relay.record import header_bytes
from ground.relay.relay import Relay
from ground.relay.replay_source import RecordingReader, decoder_for
from ground.relay.spot_source import SpotDecoder
from hil.wire.natnet import RigidBody, pack_frame, pack_modeldef, pack_server_info

GROWTH_LIMIT = 64 * 1024        # bytes: traced memory may wander, not grow per input
_U32 = struct.Struct("<I")


def mutate(rng: random.Random, data: bytes) -> bytes:
    """One of: bit flips, random bytes, a count field made huge, cut, extended, spliced,
    emptied, or left whole (a valid input among the fuzzed)."""
    b = bytearray(data)
    op = rng.randrange(9)
    if op == 0 and b:
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif op == 1 and b:
        for _ in range(rng.randint(1, 16)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif op == 2 and len(b) >= 8:
        off = rng.randrange(0, len(b) - 4)
        _U32.pack_into(b, off, rng.choice((0xFFFFFFFF, 0x7FFFFFFF, 1 << 20, 65535,
                                           rng.getrandbits(32))))
    elif op == 3:
        del b[rng.randrange(len(b) + 1):]
    elif op == 4:
        b += rng.randbytes(rng.randint(1, 64))
    elif op == 5 and b:
        i = rng.randrange(len(b))
        b[i:i + rng.randint(1, 32)] = rng.randbytes(rng.randint(0, 32))
    elif op == 6:
        b = bytearray()
    elif op == 7 and len(b) >= 4:          # the size field right, the payload wrong
        b[4:] = rng.randbytes(rng.randint(0, 200))
        struct.pack_into("<H", b, 2, (len(b) - 4) & 0xFFFF)
    return bytes(b)


@pytest.fixture
def relay(tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    (tmp_path / "g.toml").write_text(
        f'[ground]\nclock_file = "{tmp_path / "clock.json"}"\n'
        f'[[platform]]\nname = "red"\naddress = "127.0.0.1"\nport = 7700\nkey_file = ""\n'
        f'config = ""\nrigid_body = "RB1"\npose_port = {rx.getsockname()[1]}\n'
        f'[[platform]]\nname = "black"\naddress = "127.0.0.1"\nport = 7700\nkey_file = ""\n'
        f'config = ""\nrigid_body = "black"\npose_port = {rx.getsockname()[1]}\n'
        f'[relay]\nsign = false\n[relay.transform]\nup = "y"\nunits = "mm"\nyaw_deg = 30\n')
    cfg = load_ground_config(tmp_path / "g.toml")
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out.setblocking(False)
    r = Relay(cfg, {"red": None, "black": None}, out)
    yield r
    out.close()
    rx.close()


def natnet_inputs(rng):
    bodies = [RigidBody("RB1", 1, (100.0, 200.0, -300.0), (0.0, 0.3, 0.0, math.sqrt(0.91))),
              RigidBody("other", 7, (1.0, 2.0, 3.0), tracked=False)]
    return bodies, pack_server_info(), pack_modeldef(bodies)


def fuzz_natnet(rng, n, relay, counts):
    bodies, info, modeldef = natnet_inputs(rng)
    c: dict[str, int] = {}
    dec = NatNetDecoder(c)
    dec.feed(info, 0.0, 0)
    dec.feed(modeldef, 0.0, 0)
    c0 = dict(c)
    ignored = ("drops", "frame_jumps")    # frame-number gaps: not one per input
    served = 0
    for k in range(n):
        r = rng.random()
        if r < 0.02:
            data = mutate(rng, info)
        elif r < 0.05:
            data = mutate(rng, modeldef)
        else:
            data = mutate(rng, pack_frame(1000 + k, 0.002 * k, bodies, scale=0.001))
        before = sum(v for key, v in c.items() if key not in ignored)
        frame = dec.feed(data, 1000.0 + k, 0)
        after = sum(v for key, v in c.items() if key not in ignored)
        if dec.message_id(data) == NAT_SERVERINFO and after == before:
            served += 1                   # a server info taken: no counter of its own
        else:
            assert after == before + 1, (k, data[:16])
        if frame is not None:
            relay.handle(frame)
        if dec.version is None or not dec.names:     # a mutated info/modeldef took them
            dec.feed(info, 0.0, 0)
            dec.feed(modeldef, 0.0, 0)
    counts["natnet"] = (n, {k: v - c0.get(k, 0) for k, v in c.items()}, served)


def fuzz_spot(rng, n, relay, counts):
    c: dict[str, int] = {}
    dec = SpotDecoder(c, {0: "red", 1: "black"})
    specials = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, 5e-324)
    for k in range(n):
        vals = [float(k)] + [rng.choice(specials) if rng.random() < 0.1 else rng.uniform(-5, 5)
                             for _ in range(12)]
        data = pack_spot_mocap(vals)
        if rng.random() < 0.5:
            data = mutate(rng, data)
        frame = dec.feed(data, 1000.0 + k, 0)
        if frame is not None:
            relay.handle(frame)
    assert c["frames"] + c["decode_errors"] + c["unchanged"] == n
    counts["spot"] = (n, dict(c), 0)


def fuzz_motioncapture(rng, n, relay, counts):
    c: dict[str, int] = {}
    dec = MotionCaptureDecoder(c)
    for k in range(n):
        raw = pack_bodies([("RB1", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),
                           (rng.randbytes(rng.randint(0, 20)).decode("latin-1"),
                            (rng.uniform(-1e3, 1e3), math.nan, 0.0), (0.0, 1.0, 0.0, 0.0))])
        frame = dec.feed(mutate(rng, raw), 1000.0 + k, 0)
        if frame is not None:
            relay.handle(frame)
    assert c["frames"] + c["decode_errors"] == n
    counts["motioncapture"] = (n, dict(c), 0)


def fuzz_recordings(rng, n, relay, counts):
    """``n`` recordings of 8 SPOT records each, mutated, read and decoded to their end."""
    totals = {"records": 0, "frames": 0, "decode_errors": 0, "unchanged": 0, "headers": 0,
              "truncated": 0, "corrupt": 0}
    for k in range(n):
        parts = [header_bytes("spot", {"names": {"0": "red", "1": "black"}}, 1.0)]
        for j in range(8):
            raw = pack_spot_mocap([float(j)] + [0.5] * 12)
            parts.append(struct.pack("<Id", len(raw), 1000.0 + j) + raw)
        data = mutate(rng, b"".join(parts))
        c: dict[str, int] = {}
        reader = RecordingReader(io.BytesIO(data), c)
        dec = None
        for _ in range(100):
            item = reader.next()
            if item is None:
                break
            if item[0] == "header":
                try:
                    dec = decoder_for(item[1]["kind"], item[1].get("describe") or {}, c)
                except Exception:
                    break         # an unknown kind: the replay ends there (counted corrupt)
                continue
            if dec is None:
                break
            frame = dec.feed(item[2], 1000.0, 0)
            if frame is not None:
                relay.handle(frame)
        assert c.get("frames", 0) + c.get("decode_errors", 0) + c.get("unchanged", 0) == \
            c["records"] or dec is None
        for key in totals:
            totals[key] += c.get(key, 0)
    counts["recordings"] = (n, totals, 0)


def test_relay_decoders_fuzzed(fuzz_n, relay):
    rng = random.Random(20250611)
    n_nat, n_spot, n_mc = fuzz_n // 2, fuzz_n // 4, fuzz_n // 10
    n_rec = max(1, (fuzz_n - n_nat - n_spot - n_mc) // 8)   # 8 records each
    counts: dict = {}
    # a tenth first, as warm-up (caches, interned names, the relay's unknown names)
    tracemalloc.start()
    try:
        fuzz_natnet(rng, n_nat // 10, relay, {})
        fuzz_spot(rng, n_spot // 10, relay, {})
        fuzz_motioncapture(rng, n_mc // 10, relay, {})
        fuzz_recordings(rng, max(1, n_rec // 10), relay, {})
        # struct's cache of compiled formats (the library unpacks "f" * count: up to
        # 100 formats, cleared whole when full) is bounded, not ours: out of the sums
        struct._clearcache()
        gc.collect()        # the library's exceptions leave cycles (tracebacks): garbage
        first = tracemalloc.get_traced_memory()[0]
        fuzz_natnet(rng, n_nat, relay, counts)
        fuzz_spot(rng, n_spot, relay, counts)
        fuzz_motioncapture(rng, n_mc, relay, counts)
        fuzz_recordings(rng, n_rec, relay, counts)
        struct._clearcache()
        gc.collect()
        last = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    fed = sum(v[0] for k, v in counts.items() if k != "recordings") + 8 * counts["recordings"][0]
    print(f"fuzzed {fed} inputs; memory {first} -> {last} B")
    for k, (n, c, served) in counts.items():
        print(f"  {k}: {n} inputs, {c}" + (f", {served} server infos" if served else ""))
    assert fed >= 0.9 * fuzz_n
    assert last - first < GROWTH_LIMIT
    # each kind had both outcomes: the mutations reach the decoders' both sides
    nat = counts["natnet"][1]
    assert nat["frames"] > 0 and nat["decode_errors"] > 0
    assert counts["spot"][1]["frames"] > 0 and counts["spot"][1]["decode_errors"] > 0
    assert counts["motioncapture"][1]["frames"] > 0
    rec = counts["recordings"][1]
    assert rec["truncated"] > 0 and rec["corrupt"] > 0 and rec["frames"] > 0
    assert relay.frames > 0 and len(relay.unknown_names) <= 32
    assert relay.outs[0].counters()["poses_out"] > 0
