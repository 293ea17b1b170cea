"""POSE-2: the pose source's judgement against a plain model of its documented rules,
on ``fuzz_n`` datagrams (tests/conftest.py: ``--fuzz N``), and the pose packet decoder
on as many.

The source's ``poll`` runs for real, on a stand-in for its socket that holds the
datagrams of one poll (so that the split of datagrams into polls is the test's, not
the network's; the sockets themselves, the kernel's steering and its dropping of
zero-length datagrams are tested in tests/flightsw/io/test_posein.py). The model below is written from the
module docstring of flightsw.io.posein, not from its code: every counter after every
poll, and every pose delivered, must agree. Signed packets among them (issue 11):
without a key taken on their pose; with one, the model checks each tag with
:mod:`hmac` (flightsw.wire.pose_tag) and each counter against the last verified, so a
packet with a wrong tag that passed, or a raise, would break the agreement.
"""

from __future__ import annotations

import array
import dataclasses
import math
import random
import struct

from flightsw.config import JUMP_SLACK_M, JUMP_SLACK_RAD, PoseLimits, default_config
from flightsw.io.posein import RESYNC_AFTER, RESYNC_SILENCE, RX_FIELDS, UdpPoseSource
from flightsw.wire import (POSE_MAGIC, POSE_SIGNED_SIZE, POSE_SIZE, pack_pose, pose_key,
                           pose_tag, sign_pose, unpack_pose)

BODY = 1
NOW = 1000.0
_POSE = struct.Struct("<4sBBHII5d")


class Model:
    """The rules of flightsw.io.posein, plainly: state-free checks, then continuity with
    the accepted stream (sequence, time and motion), a new stream followed after
    RESYNC_AFTER consistent packets once the accepted one has been silent for
    RESYNC_SILENCE polls, the newest of a poll delivered."""

    def __init__(self, cfg, limits: PoseLimits, now: float, key: bytes | None = None):
        self.cfg, self.lim, self.now = cfg, limits, now
        self.key = key                    # the pose key, or None: tags not checked
        self.counter = -1                 # the last verified counter
        self.counts = dict.fromkeys(RX_FIELDS, 0)
        self.last = None                  # (seq, time, x, y, theta) of the last accepted
        self.cand = None                  # (count, seq, time, x, y, theta) of another
        self.silent = 0                   # polls without a packet of the accepted stream

    def verdict(self, d: bytes):
        """The state-free counter for ``d``, or None: a plausible, fresh pose."""
        c, lim = self.cfg, self.lim
        if len(d) not in (POSE_SIZE, POSE_SIGNED_SIZE):
            return "rx_bad_size"
        if d[:4] != POSE_MAGIC:
            return "rx_bad_magic"
        _, ver, flags, body, seq, _, t, x, y, th, q = _POSE.unpack_from(d)
        if ver != 1:
            return "rx_bad_version"
        if flags & 2:                     # signed
            if len(d) != POSE_SIGNED_SIZE:
                return "rx_bad_size"
            if self.key is not None:
                if pose_tag(self.key, d) != d[64:72]:
                    return "rx_bad_tag"
                counter = int.from_bytes(d[56:64], "little")
                if counter <= self.counter:
                    return "rx_replayed"
                self.counter = counter
        elif len(d) != POSE_SIZE:
            return "rx_bad_size"
        elif c.require_signed:
            return "rx_unsigned"
        if body != c.body_id:
            return "rx_other_body"
        if not flags & 1:
            return "rx_untracked"
        if not all(map(math.isfinite, (t, x, y, th, q))):
            return "rx_non_finite"
        if q < c.min_quality:
            return "rx_low_quality"
        if not (lim.x_min <= x <= lim.x_max and lim.y_min <= y <= lim.y_max):
            return "rx_off_table"
        if abs(th) > lim.theta_max:
            return "rx_theta_range"
        if not 0.0 <= t <= lim.time_max:
            return "rx_time_step"
        if c.max_age_s > 0 and abs(self.now - t) > c.max_age_s:
            return "rx_stale"
        return None

    def why_not(self, prev, seq, t, x, y, th):
        """Why (seq, t, x, y, th) does not continue ``prev``, or None if it does."""
        lim = self.lim
        ds, dt = seq - prev[0], t - prev[1]
        if ds <= 0:
            return "rx_old_sequence"
        if ds > lim.sequence_gap_max:
            return "rx_sequence_jump"
        if not lim.time_step_min <= dt <= lim.time_step_max:
            return "rx_time_step"
        turn = abs(math.remainder(th - prev[4], 2 * math.pi))
        if (math.hypot(x - prev[2], y - prev[3]) > lim.speed_max * dt + JUMP_SLACK_M
                or turn > lim.rate_max * dt + JUMP_SLACK_RAD):
            return "rx_jump"
        return None

    def poll(self, datagrams):
        """Judge one poll's datagrams; the pose delivered: (fresh, seq, t, x, y, th, q)
        or None."""
        best = None
        resync = False
        self.silent = min(self.silent + 1, RESYNC_SILENCE)
        for d in datagrams:
            self.counts["rx_datagrams"] += 1
            v = self.verdict(d)
            if v is not None:
                self.counts[v] += 1
                continue
            _, _, _, _, seq, _, t, x, y, th, q = _POSE.unpack_from(d)
            here = (seq, t, x, y, th)
            reason = None if self.last is None else self.why_not(self.last, *here)
            if reason is not None:
                if self.cand is not None and self.why_not(self.cand[1:], *here) is None:
                    self.cand = (self.cand[0] + 1, *here)
                else:
                    self.cand = (1, *here)
                if self.cand[0] < RESYNC_AFTER or self.silent < RESYNC_SILENCE:
                    self.counts[reason] += 1
                    continue
                # a stream of its own, and ours silent: follow it
                self.cand = None
                self.counts["rx_resynced"] += 1
                self.last = here
                resync = True
                if best is not None:
                    self.counts["rx_superseded"] += 1
                best = (seq, t, x, y, th, q)
                continue
            if self.last is not None:
                self.cand = None          # ours is alive
                self.silent = 0
            if best is not None:
                self.counts["rx_superseded"] += 1
                if seq <= best[0]:
                    continue
            best = (seq, t, x, y, th, q)
        if best is None:
            return None
        self.last = best[:5]
        self.counts["rx_accepted"] += 1
        return (2.0 if resync else 1.0, float(best[0]), *best[1:])


def _packet(rng: random.Random, stream: dict) -> bytes:
    """One datagram: mostly the next packet of a stream (which now and then jumps,
    steps its clock, restarts), else a damaged or random one."""
    stream["now"] += 0.002                       # the platform's clock: 500 Hz
    r = rng.random()
    if r < 0.06:                                 # the sender restarts, or jumps
        stream["seq"] = rng.choice([0, 1, rng.randrange(2**32), 2**32 - 1,
                                    stream["seq"] + rng.randrange(1, 3000),
                                    max(0, stream["seq"] - rng.randrange(1, 50))])
    else:
        stream["seq"] += rng.choice([1, 1, 1, 1, 2, 3, 0])
    if r < 0.02:                                 # its clock steps (and later back)
        stream["offset"] = rng.choice([0.0, 0.0, 2.0, -1.0, 6.0, -1000.0, -1e6])
    elif r < 0.04:
        stream["offset"] += rng.choice([5e-5, 1e-5, -0.002, 0.5])
    seq = stream["seq"] % 2**32
    t = stream["now"] + stream["offset"]
    if rng.random() < 0.01:
        t = rng.choice([-1.0, 0.0, 1e10, 1e12, math.nan])
    x, y, th, q, body, tracked, version = 1.5, 1.0, 0.5, 1.0, BODY, True, 1
    if rng.random() < 0.25:            # one field at, or just past, its bound
        which = rng.randrange(7)
        if which == 0:
            x = rng.choice([-0.5, -0.5000001, 4.2, 4.2000001, rng.uniform(-2, 6)])
        elif which == 1:
            y = rng.choice([-0.5, 2.9, 2.9000001, rng.uniform(-2, 5)])
        elif which == 2:
            th = rng.choice([-3.1, 100.0, 100.0000001, -1e17, math.nan, math.inf])
        elif which == 3:
            q = rng.choice([0.25, 0.2499, math.inf, -0.0])
        elif which == 4:
            body = rng.choice([2, BODY + 256, 0])
        elif which == 5:
            tracked = False
        else:
            version = rng.choice([0, 2, 255])
    d = bytearray(pack_pose(body, seq, t, x, y, th, q, tracked=tracked, version=version))
    if rng.random() < 0.05:
        d[rng.randrange(POSE_SIZE)] ^= 1 << rng.randrange(8)
    if rng.random() < 0.02:
        d = d[:rng.randrange(POSE_SIZE)] if rng.random() < 0.5 else d + b"\0"
    if rng.random() < 0.01:
        d = bytearray(rng.randbytes(rng.choice([POSE_SIZE, rng.randrange(256)])))
    return _signed(rng, stream, bytes(d))


def _signed(rng: random.Random, stream: dict, d: bytes) -> bytes:
    """``d``, signed with ``stream["key"]`` at the stream's rate ``stream["sign"]``:
    mostly with the sender's counter rule, else damaged (a tag or signed byte changed,
    another key, an older or the same counter, a packet sent before replayed)."""
    if stream.get("sign", 0.0) == 0.0 or len(d) != POSE_SIZE:
        return d
    sent = stream["sent"]
    r = rng.random()
    if r > stream["sign"]:
        return d                                          # unsigned
    if r < 0.03 and sent:                                 # a packet sent before
        return rng.choice(sent)
    key = stream["key"]
    stream["counter"] = max(stream["counter"] + 1, stream["clock_us"] + int(
        stream["now"] * 1e6))
    counter = stream["counter"]
    if r < 0.06:                                          # an older, or the same, counter
        counter -= rng.choice([0, 1, 2, 1000])
    elif r < 0.08:
        key = pose_key(bytes(32))                         # another platform's key
    out = bytearray(sign_pose(d, key, max(1, counter)))
    if rng.random() < 0.06:                               # one byte changed, anywhere
        out[rng.randrange(POSE_SIGNED_SIZE)] ^= 1 << rng.randrange(8)
    if rng.random() < 0.01:                               # or cut
        out = out[:rng.randrange(POSE_SIGNED_SIZE)]
    out = bytes(out)
    sent.append(out)
    del sent[:-20]
    return out


class Queue:
    """The socket's face poll() uses: ``recv_into`` of the next datagram queued."""

    def __init__(self):
        self.datagrams = []

    def recv_into(self, buf, nbytes=0):  # (as the socket's: its arguments, a tuple)
        d = self.datagrams.pop(0)
        n = min(len(d), nbytes or len(buf))
        buf[:n] = d[:n]
        return n

    def close(self):
        pass


def _agree(fuzz_n, tmp_path=None, sign=0.0, require_signed=False, seed=20261215,
           delivered_min=0.1):
    """Fuzz the source against the model; ``sign``: the share of packets signed, with
    the platform's key when ``tmp_path`` is given (a key file there), else with a key
    the source does not know. Returns the model's counts."""
    rng = random.Random(seed)
    link = bytes(rng.randrange(256) for _ in range(32))
    key_file = ""
    if tmp_path is not None:
        path = tmp_path / "red.key"
        path.write_text(link.hex())
        path.chmod(0o600)
        key_file = str(path)
    cfg = dataclasses.replace(default_config().pose, bind="127.0.0.1", port=0, allow=(),
                              max_age_s=5.0, min_quality=0.25, key_file=key_file,
                              require_signed=require_signed)
    limits = PoseLimits.of(cfg, (3.7, 2.4))
    stream = {"seq": 1, "now": NOW, "offset": 0.0, "sign": sign, "sent": [],
              "key": pose_key(link if key_file else bytes(range(32))), "counter": 0,
              "clock_us": 1_700_000_000_000_000}
    src = UdpPoseSource(cfg, capture_time=lambda: stream["now"], kernel_filter=False,
                        limits=limits)
    try:
        assert src.signing_backend == ("libcrypto" if key_file else "off")
        model = Model(cfg, limits, NOW, pose_key(link) if key_file else None)
        out = memoryview(array.array("d", bytes(56)))
        c = src.counters
        real_socks = src._socks
        queue = Queue()
        src.sock = queue
        src._recv = queue.recv_into
        src._waiting = lambda fd: bool(queue.datagrams)
        assert src.filtering == "none" and src._empty_filtered
        sent = polls = delivered = resyncs = 0
        while sent < fuzz_n:
            batch = [_packet(rng, stream) for _ in range(rng.choice([0, 1, 1, 1, 1, 2, 3, 6]))]
            batch = [d for d in batch if d]       # (the kernel drops empty datagrams)
            model.now = stream["now"]
            sent += len(batch)
            queue.datagrams[:] = batch
            src.poll(out)
            want = model.poll(batch)
            polls += 1
            got = tuple(out) if out[0] else None
            assert got == want, (polls, batch, got, want)
            if got:
                delivered += 1
                resyncs += got[0] == 2.0
                assert all(map(math.isfinite, got[2:])) and -0.5 <= got[3] <= 4.2
            assert dict(zip(RX_FIELDS, map(int, c))) == model.counts, polls
        print(f"fuzz_pose: {sent} datagrams in {polls} polls, {delivered} delivered, "
              f"{resyncs} after a resync; {dict((k, v) for k, v in model.counts.items() if v)}")
        assert delivered > sent * delivered_min and resyncs > 10
        return model.counts
    finally:
        for sock in real_socks:
            sock.close()


SIGNING = {"rx_unsigned", "rx_bad_tag", "rx_replayed"}


def test_the_pose_source_agrees_with_the_model_of_its_rules(fuzz_n):
    counts = _agree(fuzz_n)
    # the fuzzer reached every rule, or the agreement says little
    reached = {k for k, v in counts.items() if v}
    assert reached == set(RX_FIELDS) - {"rx_not_allowed"} - SIGNING, \
        set(RX_FIELDS) - reached


def test_without_a_key_signed_packets_are_judged_on_their_pose(fuzz_n):
    """A quarter signed, with a key the platform does not have: no tag is checked."""
    counts = _agree(fuzz_n, sign=0.25, seed=11, delivered_min=0.05)
    reached = {k for k, v in counts.items() if v}
    assert reached == set(RX_FIELDS) - {"rx_not_allowed"} - SIGNING, \
        set(RX_FIELDS) - reached


def test_with_a_key_no_bad_tag_and_no_replay_passes(fuzz_n, tmp_path):
    """Nine in ten signed with the platform's key (some damaged, replayed, under an
    older counter or another key), the rest unsigned and required to be signed: the
    source agrees with a model that checks every tag with hmac, and never raises."""
    counts = _agree(fuzz_n, tmp_path, sign=0.9, require_signed=True, seed=12,
                    delivered_min=0.05)
    reached = {k for k, v in counts.items() if v}
    assert SIGNING <= reached, SIGNING - reached
    assert reached == set(RX_FIELDS) - {"rx_not_allowed"}, set(RX_FIELDS) - reached


def test_unpack_pose_returns_none_or_exact_fields(fuzz_n):
    rng = random.Random(7)
    for k in range(fuzz_n):
        if k % 2:
            d = bytearray(pack_pose(rng.randrange(65536), rng.randrange(2**32),
                                    rng.uniform(-1e9, 1e9), rng.uniform(-10, 10),
                                    rng.uniform(-10, 10), rng.uniform(-4, 4), rng.random(),
                                    tracked=rng.random() < 0.5))
            for _ in range(rng.randrange(3)):
                d[rng.randrange(len(d))] = rng.randrange(256)
            if rng.random() < 0.1:
                d = d[:rng.randrange(len(d) + 1)] + rng.randbytes(rng.randrange(4))
        else:
            d = rng.randbytes(rng.choice([POSE_SIZE, rng.randrange(200)]))
        d = bytes(d)
        f = unpack_pose(d)
        if len(d) != POSE_SIZE or d[:4] != POSE_MAGIC:
            assert f is None
            continue
        fields = _POSE.unpack(d)
        assert (f.version, f.flags, f.body, f.seq) == fields[1:5]
        assert [struct.pack("<d", v) for v in (f.time, f.x, f.y, f.theta, f.quality)] == \
            [d[16 + 8 * i:24 + 8 * i] for i in range(5)]
