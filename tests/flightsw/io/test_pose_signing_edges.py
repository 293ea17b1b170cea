"""Edges of signed pose packets that the main tests (test_posein_signed.py) left open,
each pinned by a mutant that survived them (issue 11's review): the counter over its
whole u64 range, the signer's refusals, a key file of the wrong length, the tag
checker's own guards and its fallback where no libcrypto loads, the lockstep clock's
peek at a 72-byte packet, and the capture clock's injected offset."""

from __future__ import annotations

import array
import dataclasses
import hashlib
import hmac
import os
import socket
import struct
import time

import pytest

import flightsw.io.hmac256 as hmac256
from flightsw.config import ConfigError, PoseLimits, default_config
from flightsw.io.clock import (CAPTURE_OFFSET_ENV, LockstepClock, MonotonicClock,
                               capture_offset_from_env)
from flightsw.io.hmac256 import TagChecker
from flightsw.io.posein import RX_FIELDS, UdpPoseSource
from flightsw.keyfile import new_key, read_key
from flightsw.wire import pack_pose, pose_key, sign_pose

BODY = default_config().pose.body_id
RX = {name: i for i, name in enumerate(RX_FIELDS)}


def write_key(path, key: bytes):
    path.write_text(key.hex() + "\n", encoding="ascii")
    os.chmod(path, 0o600)
    return path


def counts(src) -> dict:
    return {k: v for k, v in zip(RX_FIELDS, src.counters) if v}


@pytest.fixture
def pair(tmp_path):
    """(source with a key file, pose key, sender socket); closed after."""
    link = new_key()
    cfg = dataclasses.replace(default_config().pose, bind="127.0.0.1", port=0,
                              allow=("127.0.0.1",),
                              key_file=str(write_key(tmp_path / "k.key", link)))
    limits = dataclasses.replace(PoseLimits.of(cfg), speed_max=float("inf"),
                                 rate_max=float("inf"))
    src = UdpPoseSource(cfg, lambda: 10.0, limits=limits)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    yield src, pose_key(link), tx
    tx.close()
    src.close()


def one(src, tx, datagram) -> tuple | None:
    """Send one datagram, poll until it has been read; the pose delivered or None."""
    out = memoryview(array.array("d", bytes(56)))
    want = src.counters[RX["rx_datagrams"]] + 1
    tx.sendto(datagram, src.address)
    deadline = time.monotonic() + 5.0
    got = None
    while src.counters[RX["rx_datagrams"]] < want:
        src.poll(out)
        if out[0]:
            got = tuple(out)
        assert time.monotonic() < deadline, counts(src)
    return got


def signed(key, seq, counter):
    return sign_pose(pack_pose(BODY, seq, 10.0 + 0.002 * seq, 1.0, 0.5, 0.25, 0.9), key,
                     counter)


def test_the_counter_is_compared_exactly_over_its_whole_range(pair):
    """Strictly above the last verified, as integers: above 2**53 too, where one float
    of the whole counter would round 2**53 + 1 down to 2**53 and refuse it as a
    replay, and a counter's top byte counts (2**56 is above 2**53 + 1)."""
    src, key, tx = pair
    seq = 1
    for c in (2**53, 2**53 + 1, 2**56, 2**56 + 1, 2**63 + 5, 2**64 - 2, 2**64 - 1):
        assert one(src, tx, signed(key, seq, c)) is not None, hex(c)
        assert one(src, tx, signed(key, seq + 1, c)) is None, hex(c)       # the same
        seq += 2
    # below the last one, by one in the low half and by one in the high half: replays
    assert one(src, tx, signed(key, seq, 2**64 - 3)) is None
    assert one(src, tx, signed(key, seq, 2**64 - 1 - 2**32)) is None
    assert counts(src) == {"rx_datagrams": 16.0, "rx_accepted": 7.0, "rx_replayed": 9.0}


def test_the_counter_halves_carry(pair):
    """A counter whose low half wraps (2**32 - 1 -> 2**32) is above; one whose high
    half is larger but low half smaller is above too; the low half alone never is."""
    src, key, tx = pair
    assert one(src, tx, signed(key, 1, 2**32 - 1)) is not None
    assert one(src, tx, signed(key, 2, 2**32)) is not None
    assert one(src, tx, signed(key, 3, 2**33 + 0xFFFFFFFF)) is not None
    assert one(src, tx, signed(key, 4, 2**34)) is not None
    assert one(src, tx, signed(key, 5, 0xFFFFFFFF)) is None
    assert counts(src) == {"rx_datagrams": 5.0, "rx_accepted": 4.0, "rx_replayed": 1.0}


def test_sign_pose_bytes_and_refusals():
    key = bytes(range(32))
    plain = pack_pose(BODY, 7, 12.5, 1.0, 2.0, 0.5, 1.0)
    out = sign_pose(plain, key, 0x0102030405060708)
    assert len(out) == 72 and out[5] == plain[5] | 0x02
    assert out[:5] == plain[:5] and out[6:56] == plain[6:56]
    assert out[56:64] == bytes([8, 7, 6, 5, 4, 3, 2, 1])
    assert out[64:] == hmac.new(key, out[:64], hashlib.sha256).digest()[:8]
    for bad in (0, -1, 2**64):
        with pytest.raises(ValueError, match=r"counter: expected 1 \.\. 2\*\*64 - 1"):
            sign_pose(plain, key, bad)
    assert sign_pose(plain, key, 2**64 - 1)[56:64] == b"\xff" * 8
    with pytest.raises(ValueError, match="expected a 56-byte pose packet, got 72 bytes"):
        sign_pose(out, key, 5)          # a signed packet is not signed again


def test_a_key_file_of_more_than_64_hex_digits_is_refused(tmp_path):
    path = tmp_path / "long.key"
    path.write_text("ab" * 33)
    os.chmod(path, 0o600)
    with pytest.raises(ValueError) as e:
        read_key(path)
    assert str(e.value) == f"{path}: expected a key of 64 hex digits, got 66 characters"


def test_the_tag_checker_refuses_a_wrong_key_or_a_short_buffer():
    with pytest.raises(ValueError, match="expected a 32-byte pose key, got 16 bytes"):
        TagChecker(bytes(16), bytearray(512))
    with pytest.raises(ValueError, match="expected a buffer of at least 72 bytes, got 71"):
        TagChecker(bytes(32), bytearray(71))


def test_a_library_that_computes_another_hmac_is_not_used():
    """The known-vector check at load: a library whose SHA256_Final writes nothing (or
    anything else than hmac's result) is refused, so the fallback is used instead."""
    found = hmac256.libcrypto()
    assert found is not None
    init, update, final = found[1]
    assert hmac256._agrees((init, update, final))
    assert not hmac256._agrees((init, update, lambda *args: None))

    def final_then_flip(md, ctx):
        final(md, ctx)
        ctypes_md = md._obj                       # the digest buffer behind byref
        ctypes_md[0] = bytes([ctypes_md.raw[0] ^ 1])

    assert not hmac256._agrees((init, update, final_then_flip))


def test_without_libcrypto_the_pose_input_checks_tags_with_hmac(pair, monkeypatch):
    """libcrypto absent (none of the candidates loads): the source says "hashlib" and
    still refuses a bad tag and a replay, and takes a good packet."""
    src0, key, tx = pair
    monkeypatch.setattr(hmac256, "_lib", False)     # "looked, none could be loaded"
    assert hmac256.libcrypto() is None
    src = UdpPoseSource(src0.cfg, lambda: 10.0, limits=src0.limits)
    try:
        assert src.signing_backend == "hashlib"
        good = signed(key, 1, 1000)
        bad = bytearray(signed(key, 2, 1001))
        bad[71] ^= 0x40
        assert one(src, tx, good) is not None
        assert one(src, tx, bytes(bad)) is None
        assert one(src, tx, good) is None
        assert one(src, tx, signed(key, 2, 1001)) is not None
        assert counts(src) == {"rx_datagrams": 4.0, "rx_accepted": 2.0, "rx_bad_tag": 1.0,
                               "rx_replayed": 1.0}
    finally:
        src.close()


# ----------------------------------------------------------------------------------
# the clock's side


@pytest.fixture
def udp_pair():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield rx, tx
    tx.close()
    rx.close()


def wait_readable(sock):
    import select
    assert select.select([sock], [], [], 5.0)[0]


def test_the_lockstep_clock_takes_its_time_from_a_signed_packet(udp_pair):
    rx, tx = udp_pair
    clock = LockstepClock(rx, 0.002, wall_timeout_s=2.0)
    try:
        key = bytes(32)
        tx.sendto(signed(key, 1, 5)[:16] + struct.pack("<d", 0.004) + signed(key, 1, 5)[24:],
                  rx.getsockname())
        wait_readable(rx)
        clock.sleep_until(0.002)
        assert clock.now() == 0.004 and clock.stalls == 0 and clock.dropped == 0
        assert len(rx.recv(100)) == 72              # peeked, left for the pose source
        # (an earlier time, a repeat: the next test, sleeping and spinning)
    finally:
        clock.close()


@pytest.mark.parametrize("busy_poll", [False, True])
def test_the_lockstep_clock_spinning_or_sleeping_takes_the_same_time(udp_pair, busy_poll):
    """An earlier time (a repeat) is taken off the socket and the next one counts;
    busy_poll: the same packets, the same times and drops; a packet sent while it
    spins is taken; with none the wall time-out is a stall, as sleeping."""
    import threading

    rx, tx = udp_pair
    clock = LockstepClock(rx, 0.002, wall_timeout_s=0.3, jump_s=1.0, busy_poll=busy_poll)
    try:
        key = bytes(32)
        early = bytearray(signed(key, 2, 6))
        early[16:24] = struct.pack("<d", 0.001)
        late = bytearray(signed(key, 3, 7))
        late[16:24] = struct.pack("<d", 0.006)
        tx.sendto(bytes(early), rx.getsockname())
        tx.sendto(bytes(late), rx.getsockname())
        wait_readable(rx)
        time.sleep(0.01)
        clock.sleep_until(0.006)
        assert (clock.now(), clock.dropped, clock.stalls) == (0.006, 1, 0)
        assert rx.recv(100) == bytes(late)                 # peeked, left for the source
        # one sent 50 ms into the wait: taken when it comes
        later = bytearray(signed(key, 4, 8))
        later[16:24] = struct.pack("<d", 0.008)
        threading.Timer(0.05, tx.sendto, (bytes(later), rx.getsockname())).start()
        clock.sleep_until(0.008)
        assert (clock.now(), clock.stalls) == (0.008, 0)
        rx.recv(100)
        # none: after the wall time-out, a stall, time jumps past the deadline
        clock.sleep_until(0.010)
        assert clock.stalls == 1 and clock.now() == pytest.approx(1.010)
    finally:
        clock.close()


def test_the_capture_clock_offset_from_the_environment():
    assert capture_offset_from_env({}) == 0.0
    assert capture_offset_from_env({CAPTURE_OFFSET_ENV: "  "}) == 0.0
    assert capture_offset_from_env({CAPTURE_OFFSET_ENV: "-1234.5"}) == -1234.5
    assert capture_offset_from_env({CAPTURE_OFFSET_ENV: "1e9"}) == 1e9
    for bad in ("1.0000001e9", "-2e9", "nan", "inf", "37 s"):
        with pytest.raises(ConfigError) as e:
            capture_offset_from_env({CAPTURE_OFFSET_ENV: bad})
        assert str(e.value) == (f"{CAPTURE_OFFSET_ENV}: expected seconds, a finite number "
                                f"within +-1e+09, got {bad!r}")
    # the offset is added (platform clock = time.time() + offset)
    c = MonotonicClock(37.25)
    before = time.time()
    t = c.capture_time()
    after = time.time()
    assert before + 37.25 <= t <= after + 37.25
    assert MonotonicClock().capture_time is time.time
