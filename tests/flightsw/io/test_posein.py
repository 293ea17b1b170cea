"""POSE-1..5: the UDP pose source (flightsw.io.posein), over real sockets on loopback.

POSE-1 every rejection reason is counted (exactly one counter, exactly once) and none
raises; POSE-2 arbitrary datagrams never raise and never pass an invalid pose
(hypothesis here; the exact rules against a plain model in tests/fuzz); POSE-3
polling allocates nothing (tracemalloc, against an empty function measured the same
way); POSE-4 zero-length and junk datagrams do not starve valid ones; POSE-5 no
single packet locks the sender out, and a restarted sender is followed.

Senders on 127.0.0.1 / .2 / .3 stand for the relay and for other hosts. Loopback
delivery is immediate in practice; the tests still poll until ``rx_datagrams``
reaches the count sent (with a timeout) before asserting. Time is never asserted.

The allow-list filtering modes: "kernel" (reuseport BPF steering, the default),
"python" (``kernel_filter=False``: ``recvfrom_into`` and a check in Python) and
"none" (empty allow-list; the kernel still steers sizes). Unless a test says
otherwise, "kernel" and "python" run with ``allow = ["127.0.0.1"]`` so the 127.0.0.1
senders are allowed.

Packets made by ``P(seq)`` are stamped ``T(seq) = 10 + 0.002 seq`` unless told
otherwise, so that a stream of them has the capture-time steps of 500 Hz.
"""

from __future__ import annotations

import array
import dataclasses
import math
import select
import socket
import struct
import time
import tracemalloc

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import flightsw.io.posein as posein
from flightsw.config import PoseLimits, default_config, with_overrides
from flightsw.tick.pipeline import Pipeline
from flightsw.io.posein import RX_FIELDS, UdpPoseSource
from flightsw.tick.record import GROUPS
from flightsw.host.rt import gc_paused
from flightsw.wire import POSE_MAGIC, POSE_SIZE, POSE_VERSION, pack_pose, unpack_pose

RX = {name: i for i, name in enumerate(RX_FIELDS)}
D = RX["rx_datagrams"]
ACC = RX["rx_accepted"]
BODY = default_config().pose.body_id
NAN = float("nan")
INF = float("inf")
MODES = ("none", "kernel", "python")
FILTERED = ("kernel", "python")
_POSE = struct.Struct("<4sBBHII5d")


# ----------------------------------------------------------------------------------
# helpers


class Clock:
    """A controllable capture clock (the source's ``capture_time`` callable)."""

    def __init__(self, now: float = 10.0):
        self.now = now

    def __call__(self) -> float:
        return self.now


def pose_cfg(**kw):
    """The shipped [pose] section, bound to 127.0.0.1 on a port the OS picks.

    (``with_overrides`` checks the port like the file does, 1..65535, so port 0 is
    set with dataclasses.replace.)"""
    kw.setdefault("bind", "127.0.0.1")
    kw.setdefault("port", 0)
    if "allow" in kw:
        kw["allow"] = tuple(kw["allow"])
    return dataclasses.replace(default_config().pose, **kw)


def new_out() -> memoryview:
    return memoryview(array.array("d", bytes(56)))


def T(seq) -> float:
    """The default capture time of packet ``seq``: 500 Hz from 10 s."""
    return 10.0 + 0.002 * seq


def P(seq=1, time=None, x=1.25, y=0.75, theta=-0.5, quality=0.9, body=BODY, **kw) -> bytes:
    """A pose packet, valid unless told otherwise."""
    return pack_pose(body, seq, T(seq) if time is None else time, x, y, theta, quality, **kw)


def with_byte(packet: bytes, offset: int, value: int) -> bytes:
    b = bytearray(packet)
    b[offset] = value
    return bytes(b)


def values(seq=1, time=None, x=1.25, y=0.75, theta=-0.5, quality=0.9, fresh=1.0):
    """What ``out`` holds after the pose ``P(...)`` with these values was delivered
    (``fresh`` 2.0: the first of a new stream)."""
    return (fresh, float(seq), T(seq) if time is None else time, x, y, theta, quality)


def udp(host: str) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    return s


def drain(src, out, expect, timeout=2.0):
    """Poll until ``rx_datagrams`` reaches ``expect`` (or the timeout); the poses
    delivered on the way, as tuples of ``out``."""
    got = []
    deadline = time.monotonic() + timeout
    while True:
        src.poll(out)
        if out[0] == 1.0:
            got.append(tuple(out))
        if src.counters[D] >= expect or time.monotonic() > deadline:
            return got
        time.sleep(0.0002)


def wait_queued(sock, pause=0.003):
    """Wait until ``sock`` is readable, and a moment more, so that every datagram
    just sent on loopback is queued before a single poll."""
    select.select([sock], [], [], 1.0)
    time.sleep(pause)


TABLE = (3.7, 2.4)


def table_limits(**kw):
    """The plausibility limits of the shipped [pose] section on the shipped table."""
    return PoseLimits.of(pose_cfg(**kw), TABLE)


def counts(src) -> dict:
    """The non-zero counters, by name."""
    return {k: v for k, v in zip(RX_FIELDS, src.counters) if v}


@pytest.fixture(scope="module")
def senders():
    """a, b: two ports of 127.0.0.1; c: 127.0.0.2; d: 127.0.0.3."""
    s = {"a": udp("127.0.0.1"), "b": udp("127.0.0.1"), "c": udp("127.0.0.2"),
         "d": udp("127.0.0.3")}
    yield s
    for sock in s.values():
        sock.close()


@pytest.fixture
def make():
    """``make(mode, allow=None, clock=None, **pose)``: an open UdpPoseSource in that
    filtering mode, closed after the test."""
    made = []

    def _make(mode, allow=None, clock=None, table=None, motion=False, **kw):
        if mode == "none":
            allow = []
        elif allow is None:
            allow = ["127.0.0.1"]
        cfg = pose_cfg(allow=allow, **kw)
        limits = PoseLimits.of(cfg, table)
        if not motion:
            # packets of these tests tell themselves apart by x: no speed bound, unless
            # the test is about it
            limits = dataclasses.replace(limits, speed_max=INF, rate_max=INF)
        src = UdpPoseSource(cfg, capture_time=clock if clock is not None else Clock(),
                            kernel_filter=(mode != "python"), limits=limits)
        made.append(src)
        assert src.filtering == mode
        return src

    yield _make
    for src in made:
        src.close()


# ----------------------------------------------------------------------------------
# the counters


def test_rx_fields_are_the_records_rx_group_in_the_sources_order():
    assert RX_FIELDS == tuple(f.name for f in GROUPS["rx"])
    assert len(RX_FIELDS) == 22
    order = (posein._DATAGRAMS, posein._ACCEPTED, posein._SUPERSEDED, posein._BAD_SIZE,
             posein._BAD_MAGIC, posein._BAD_VERSION, posein._OTHER_BODY, posein._UNTRACKED,
             posein._NON_FINITE, posein._OLD_SEQUENCE, posein._STALE,
             posein._LOW_QUALITY, posein._NOT_ALLOWED, posein._OFF_TABLE,
             posein._THETA_RANGE, posein._TIME_STEP, posein._SEQUENCE_JUMP,
             posein._RESYNCED, posein._JUMP, posein._UNSIGNED, posein._BAD_TAG,
             posein._REPLAYED)
    names = ("rx_datagrams", "rx_accepted", "rx_superseded", "rx_bad_size", "rx_bad_magic",
             "rx_bad_version", "rx_other_body", "rx_untracked", "rx_non_finite",
             "rx_old_sequence", "rx_stale", "rx_low_quality", "rx_not_allowed",
             "rx_off_table", "rx_theta_range", "rx_time_step", "rx_sequence_jump",
             "rx_resynced", "rx_jump", "rx_unsigned", "rx_bad_tag", "rx_replayed")
    assert [RX[n] for n in names] == list(order)
    assert posein.REJECT_FIELDS == tuple(n for n in names if n not in (
        "rx_datagrams", "rx_accepted", "rx_superseded", "rx_resynced"))


@pytest.mark.parametrize("mode", MODES)
def test_a_valid_pose_is_delivered_with_its_exact_values(make, senders, mode):
    src = make(mode)
    out = new_out()
    src.poll(out)
    assert out[0] == 0.0 and counts(src) == {}
    senders["a"].sendto(P(seq=7, time=123.456, x=-0.1, y=1e-300, theta=math.pi,
                          quality=1.0), src.address)
    got = drain(src, out, 1)
    assert got == [values(7, 123.456, -0.1, 1e-300, math.pi, 1.0)]
    assert counts(src) == {"rx_datagrams": 1.0, "rx_accepted": 1.0}
    src.poll(out)                       # nothing new: not fresh, nothing counted
    assert out[0] == 0.0
    assert counts(src) == {"rx_datagrams": 1.0, "rx_accepted": 1.0}


# ----------------------------------------------------------------------------------
# POSE-1: every rejection reason, counted once, and the next valid pose still passes

def _resized(n):
    p = P()
    return p[:n] if n <= len(p) else p + bytes(n - len(p))


REJECTIONS = [
    # (id, counter, datagram, pose config overrides, sequence accepted before)
    ("size-55", "rx_bad_size", _resized(55), {}, None),
    ("size-1", "rx_bad_size", b"F", {}, None),
    ("size-16-header", "rx_bad_size", _resized(16), {}, None),
    ("size-57", "rx_bad_size", _resized(57), {}, None),
    ("size-2048-buffer", "rx_bad_size", _resized(2048), {}, None),
    ("size-2049", "rx_bad_size", _resized(2049), {}, None),
    ("size-3000", "rx_bad_size", _resized(3000), {}, None),
    ("magic-FSWQ", "rx_bad_magic", b"FSWQ" + P()[4:], {}, None),
    ("magic-lowercase", "rx_bad_magic", b"fswp" + P()[4:], {}, None),
    ("magic-zero", "rx_bad_magic", bytes(4) + P()[4:], {}, None),
    ("version-0", "rx_bad_version", P(version=0), {}, None),
    ("version-2", "rx_bad_version", P(version=2), {}, None),
    ("version-255", "rx_bad_version", P(version=255), {}, None),
    ("body-0", "rx_other_body", P(body=0), {}, None),
    ("body-2", "rx_other_body", P(body=2), {}, None),
    ("body-257-same-low-byte", "rx_other_body", P(body=BODY + 256), {}, None),
    ("untracked", "rx_untracked", P(tracked=False), {}, None),
    # (bit 1 is the signed flag: the others)
    ("untracked-other-flags-set", "rx_untracked", with_byte(P(), 5, 0xFC), {}, None),
    # the signed flag on 56 bytes: a signed packet cut short
    ("signed-flag-56-bytes", "rx_bad_size", with_byte(P(), 5, 0x03), {}, None),
] + [
    (f"{name}-{label}", "rx_non_finite", P(**{name: v}), {}, None)
    for name in ("time", "x", "y", "theta", "quality")
    for label, v in (("nan", NAN), ("inf", INF), ("-inf", -INF))
] + [
    ("quality-below-min", "rx_low_quality", P(quality=0.4999), {"min_quality": 0.5}, None),
    ("quality-zero", "rx_low_quality", P(quality=0.0), {"min_quality": 0.5}, None),
    ("quality-negative", "rx_low_quality", P(quality=-1.0), {"min_quality": 0.5}, None),
    ("quality-negative-min-0", "rx_low_quality", P(quality=-0.1), {"min_quality": 0.0}, None),
    ("sequence-duplicate", "rx_old_sequence", P(seq=10, x=0.9), {}, 10),
    ("sequence-older", "rx_old_sequence", P(seq=9), {}, 10),
    ("sequence-zero", "rx_old_sequence", P(seq=0), {}, 10),
    ("sequence-jump", "rx_sequence_jump", P(seq=10 + 1001), {}, 10),
    ("sequence-2^32-1", "rx_sequence_jump", P(seq=2**32 - 1, time=T(11)), {}, 10),
    ("sequence-jump-smaller-gap", "rx_sequence_jump", P(seq=10 + 6),
     {"max_sequence_gap": 5}, 10),
    ("stale-too-old", "rx_stale", P(time=9.4), {"max_age_s": 0.5}, None),
    ("stale-ancient", "rx_stale", P(time=0.0), {"max_age_s": 0.5}, None),
    ("stale-future", "rx_stale", P(time=10.6), {"max_age_s": 0.5}, None),
    ("theta-above", "rx_theta_range", P(theta=100.0000001), {}, None),
    ("theta-below", "rx_theta_range", P(theta=-1e17), {}, None),
    ("theta-smaller-bound", "rx_theta_range", P(theta=3.2), {"max_abs_theta_rad": 3.15},
     None),
    ("time-negative", "rx_time_step", P(time=-1e-9), {}, None),
    ("time-1e12", "rx_time_step", P(time=1e12), {}, None),
    ("time-not-after", "rx_time_step", P(seq=11, time=T(10)), {}, 10),
    ("time-before", "rx_time_step", P(seq=11, time=T(9)), {}, 10),
    ("time-step-below-min", "rx_time_step", P(seq=11, time=T(10) + 5e-5), {}, 10),
    ("time-step-above-max", "rx_time_step", P(seq=11, time=T(10) + 1.0001), {}, 10),
    # the review's glitch: 1.5 m in 2 ms (2 m/s allows 4 mm, and 5 cm of noise)
    ("jump-1.5-m", "rx_jump", P(seq=11, x=1.25 + 1.5), {"motion": True}, 10),
    ("jump-just-past", "rx_jump", P(seq=11, x=1.25 + 2.0 * 0.002 + 0.05 + 1e-6),
     {"motion": True}, 10),
    ("jump-turned-pi", "rx_jump", P(seq=11, theta=-0.5 + math.pi), {"motion": True}, 10),
    ("jump-rate-just-past", "rx_jump", P(seq=11, theta=-0.5 + 10.0 * 0.002 + 0.1 + 1e-6),
     {"motion": True}, 10),
]


def _check_rejected_then_valid(src, out, send_bad, field, send_valid, expect_valid):
    before = list(src.counters)
    send_bad()
    got = drain(src, out, before[D] + 1)
    assert got == []
    assert out[0] == 0.0
    expected = list(before)
    expected[D] += 1
    expected[RX[field]] += 1
    assert list(src.counters) == expected
    send_valid()
    got = drain(src, out, before[D] + 2)
    assert got == [expect_valid]
    expected[D] += 1
    expected[ACC] += 1
    assert list(src.counters) == expected


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", REJECTIONS, ids=[c[0] for c in REJECTIONS])
def test_each_rejection_is_counted_once_and_a_valid_pose_still_passes(make, senders,
                                                                      mode, case):
    _, field, datagram, overrides, prior = case
    src = make(mode, clock=Clock(10.0), **overrides)
    out = new_out()
    a = senders["a"]
    if prior is not None:
        a.sendto(P(seq=prior), src.address)
        assert drain(src, out, 1) == [values(seq=prior)]
    nxt = (prior or 0) + 1
    t = T(nxt) if prior is not None else 10.0
    x = 1.26 if overrides.get("motion") else 2.5       # (within the speed bound)
    _check_rejected_then_valid(
        src, out, lambda: a.sendto(datagram, src.address), field,
        lambda: a.sendto(P(seq=nxt, time=t, x=x), src.address),
        values(seq=nxt, time=t, x=x))


OFF_TABLE = [(-0.5000001, 1.0), (3.7 + 0.5000001, 1.0), (1.0, -0.5000001),
             (1.0, 2.4 + 0.5000001), (-1e300, 1.0), (1.0, 1e17)]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("xy", OFF_TABLE, ids=[f"{x:g},{y:g}" for x, y in OFF_TABLE])
def test_a_position_off_the_table_and_its_margin_is_refused(make, senders, mode, xy):
    src = make(mode, table=TABLE)
    out = new_out()
    a = senders["a"]
    x, y = xy
    _check_rejected_then_valid(
        src, out, lambda: a.sendto(P(seq=1, x=x, y=y), src.address), "rx_off_table",
        lambda: a.sendto(P(seq=2, x=-0.5, y=2.9), src.address),      # the corner: inside
        values(seq=2, x=-0.5, y=2.9))


@pytest.mark.parametrize("mode", FILTERED)
@pytest.mark.parametrize("other", ["c", "d"])
def test_a_sender_not_allowed_is_counted(make, senders, mode, other):
    src = make(mode, allow=["127.0.0.1"])
    out = new_out()
    _check_rejected_then_valid(
        src, out, lambda: senders[other].sendto(P(seq=1), src.address), "rx_not_allowed",
        lambda: senders["a"].sendto(P(seq=2), src.address), values(seq=2))


@pytest.mark.parametrize("mode", FILTERED)
def test_an_allow_entry_with_a_port_admits_that_port_only(make, senders, mode):
    port = senders["a"].getsockname()[1]
    src = make(mode, allow=[f"127.0.0.1:{port}"])
    out = new_out()
    # same address, another port: not allowed (even a valid, newer pose)
    _check_rejected_then_valid(
        src, out, lambda: senders["b"].sendto(P(seq=5), src.address), "rx_not_allowed",
        lambda: senders["a"].sendto(P(seq=2), src.address), values(seq=2))


@pytest.mark.parametrize("mode", FILTERED)
def test_several_allow_entries(make, senders, mode):
    """Address-only and address:port entries together (several BPF blocks)."""
    pa = senders["a"].getsockname()[1]
    src = make(mode, allow=["127.0.0.9", f"127.0.0.1:{pa}", "127.0.0.3"])
    out = new_out()
    seq = 0
    for name, ok in (("a", True), ("b", False), ("c", False), ("d", True), ("a", True)):
        seq += 1
        before = list(src.counters)
        senders[name].sendto(P(seq=seq, x=float(seq)), src.address)
        got = drain(src, out, before[D] + 1)
        expected = list(before)
        expected[D] += 1
        expected[ACC if ok else RX["rx_not_allowed"]] += 1
        assert list(src.counters) == expected, name
        assert got == ([values(seq=seq, x=float(seq))] if ok else []), name


@pytest.mark.parametrize("mode", MODES)
def test_age_and_quality_limits_are_inclusive(make, senders, mode):
    """"Further than max_age_s" is rejected; exactly max_age_s either way is not.
    A quality equal to min_quality passes."""
    clock = Clock(10.0)
    src = make(mode, clock=clock, max_age_s=0.5, min_quality=0.25, max_time_step_s=20.0)
    out = new_out()
    sent = [P(seq=1, time=9.5, quality=0.25), P(seq=2, time=10.5, quality=0.25)]
    for k, p in enumerate(sent):
        senders["a"].sendto(p, src.address)
        got = drain(src, out, k + 1)
        assert got == [values(seq=k + 1, time=(9.5, 10.5)[k], quality=0.25)]
    # the clock moves on: the same capture time becomes stale
    clock.now = 20.0
    senders["a"].sendto(P(seq=3, time=10.5), src.address)
    assert drain(src, out, 3) == []
    senders["a"].sendto(P(seq=4, time=19.75), src.address)
    assert drain(src, out, 4) == [values(seq=4, time=19.75)]
    assert counts(src) == {"rx_datagrams": 4.0, "rx_accepted": 3.0, "rx_stale": 1.0}


@pytest.mark.parametrize("mode", MODES)
def test_without_max_age_any_plausible_capture_time_passes(make, senders, mode):
    def clock():
        raise AssertionError("capture_time called with max_age_s = 0")

    src = make(mode, clock=clock, max_age_s=0.0)
    out = new_out()
    a = senders["a"]
    a.sendto(P(seq=1, time=0.0), src.address)                 # a simulator's first
    assert drain(src, out, 1) == [values(seq=1, time=0.0)]
    src.reset()
    a.sendto(P(seq=1, time=1e10), src.address)                # the last plausible second
    assert drain(src, out, 1) == [values(seq=1, time=1e10)]


# ----------------------------------------------------------------------------------
# newest wins


@pytest.mark.parametrize("mode", MODES)
def test_the_newest_of_one_poll_wins_and_older_ones_later_are_old(make, senders, mode):
    src = make(mode)
    out = new_out()
    a = senders["a"]
    for seq in (5, 7, 6):
        a.sendto(P(seq=seq, x=seq / 10), src.address)
    wait_queued(src.sock)
    src.poll(out)
    assert tuple(out) == values(seq=7, x=0.7)
    assert counts(src) == {"rx_datagrams": 3.0, "rx_accepted": 1.0, "rx_superseded": 2.0}
    # later polls: lower and equal sequences are old, a higher one passes
    for seq, k in ((6, 4), (7, 5)):
        a.sendto(P(seq=seq), src.address)
        assert drain(src, out, k) == []
        assert out[0] == 0.0
    assert counts(src) == {"rx_datagrams": 5.0, "rx_accepted": 1.0, "rx_superseded": 2.0,
                           "rx_old_sequence": 2.0}
    a.sendto(P(seq=8, x=0.8), src.address)
    assert drain(src, out, 6) == [values(seq=8, x=0.8)]
    assert counts(src) == {"rx_datagrams": 6.0, "rx_accepted": 2.0, "rx_superseded": 2.0,
                           "rx_old_sequence": 2.0}


@pytest.mark.parametrize("mode", MODES)
def test_invalid_packets_do_not_take_part_in_newest_wins(make, senders, mode):
    src = make(mode)
    out = new_out()
    a = senders["a"]
    batch = [P(seq=5, x=0.5), P(seq=9, x=NAN), P(seq=10, tracked=False), P(seq=6, x=0.6),
             P(seq=3, x=0.3), P(seq=11, body=BODY + 1)]
    for p in batch:
        a.sendto(p, src.address)
    wait_queued(src.sock)
    src.poll(out)
    assert tuple(out) == values(seq=6, x=0.6)
    assert counts(src) == {"rx_datagrams": 6.0, "rx_accepted": 1.0, "rx_superseded": 2.0,
                           "rx_non_finite": 1.0, "rx_untracked": 1.0, "rx_other_body": 1.0}
    # the rejected 9, 10 and 11 did not move the last sequence: 7 passes
    a.sendto(P(seq=7, x=0.7), src.address)
    assert drain(src, out, 7) == [values(seq=7, x=0.7)]


@pytest.mark.parametrize("mode", MODES)
def test_at_most_max_per_tick_datagrams_per_poll_the_rest_wait(make, senders, mode):
    src = make(mode)
    out = new_out()
    m = posein._MAX_PER_TICK
    n = m + 6
    for seq in range(1, n + 1):
        senders["a"].sendto(P(seq=seq, x=float(seq)), src.address)
    wait_queued(src.sock)
    src.poll(out)
    assert tuple(out) == values(seq=m, x=float(m))
    assert counts(src) == {"rx_datagrams": m, "rx_accepted": 1.0, "rx_superseded": m - 1}
    src.poll(out)
    assert tuple(out) == values(seq=n, x=float(n))
    assert counts(src) == {"rx_datagrams": n, "rx_accepted": 2.0, "rx_superseded": n - 2}


# ----------------------------------------------------------------------------------
# the kernel's steering: the size check of the program, the bound on draining rejects


def _pending(sock) -> int:
    """FIONREAD of a UDP socket: the size of the datagram at the head of its queue
    (0: none), without reading it."""
    import fcntl
    import termios

    b = bytearray(4)
    fcntl.ioctl(sock.fileno(), termios.FIONREAD, b, True)
    return struct.unpack("i", b)[0]


def _rmem(sock) -> int:
    """Bytes the datagrams waiting on ``sock`` hold (SO_MEMINFO's rmem_alloc)."""
    return struct.unpack("9I", sock.getsockopt(socket.SOL_SOCKET, posein._SO_MEMINFO,
                                               36))[0]


def _until(cond, what, limit=5.0):
    deadline = time.monotonic() + limit
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"expected {what} within {limit} s")
        time.sleep(0.0005)


@pytest.mark.parametrize("mode", ["kernel", "none"])
@pytest.mark.parametrize("size", [1, 55, 57, 71, 73, 300])
def test_the_kernels_program_steers_a_wrong_size_away_from_the_accepting_socket(
        make, senders, mode, size):
    """The steering program's size check: an allowed sender's datagram of any size
    but 56 or 72 bytes goes to the bad-size socket (2), never to the accepting one
    (0), which sees only 56- and 72-byte ones. (In the accepting socket it would still
    be counted as rx_bad_size by the Python check: only where it waits tells the two
    apart.)"""
    src = make(mode)
    assert src.steering
    accepting, not_allowed, bad_size, empty = src._socks
    datagram = _resized(size)
    senders["a"].sendto(datagram, src.address)
    _until(lambda: _pending(bad_size) == size, f"the {size}-byte datagram on socket 2")
    assert [_pending(s) for s in (accepting, not_allowed, bad_size)] == [0, 0, size]
    assert select.select([accepting, not_allowed], [], [], 0)[0] == []
    senders["a"].sendto(P(seq=1), src.address)      # 56 bytes: the accepting socket
    _until(lambda: _pending(accepting) == POSE_SIZE, "the pose on socket 0")
    assert [_pending(s) for s in (accepting, not_allowed, bad_size)] == [POSE_SIZE, 0, size]
    out = new_out()
    src.poll(out)                                   # the first poll drains the rejects
    assert tuple(out) == values(seq=1)
    assert counts(src) == {"rx_datagrams": 2.0, "rx_accepted": 1.0, "rx_bad_size": 1.0}
    assert [_pending(s) for s in (accepting, not_allowed, bad_size)] == [0, 0, 0]


def test_a_draining_poll_takes_at_most_64_of_each_rejecting_queue(make, senders):
    """100 datagrams wait on each rejecting socket (bad size, sender not allowed). The
    polls that drain them (every 8th, the first included) count 64 of each, then the
    other 36; the polls between count nothing."""
    src = make("kernel")
    accepting, not_allowed, bad_size, _ = src._socks
    n = 100
    assert posein._MAX_PER_TICK == 64 and posein._REJECT_EVERY == 8
    junk = _resized(57)
    senders["a"].sendto(junk, src.address)
    senders["c"].sendto(P(seq=1), src.address)       # 127.0.0.2: not allowed
    _until(lambda: _pending(bad_size) == 57 and _pending(not_allowed) == POSE_SIZE,
           "one datagram on each rejecting socket")
    per_bad, per_not = _rmem(bad_size), _rmem(not_allowed)
    for k in range(2, n + 1):
        senders["a"].sendto(junk, src.address)
        senders["c"].sendto(P(seq=k), src.address)
    _until(lambda: _rmem(bad_size) == n * per_bad and _rmem(not_allowed) == n * per_not,
           f"{n} datagrams on each rejecting socket")
    assert _pending(accepting) == 0
    out = new_out()
    seen = []
    for _ in range(2 * posein._REJECT_EVERY + 1):
        src.poll(out)
        assert out[0] == 0.0
        c = counts(src)
        seen.append((c.get("rx_bad_size", 0.0), c.get("rx_not_allowed", 0.0),
                     c.get("rx_datagrams", 0.0)))
    assert seen == [(64.0, 64.0, 128.0)] * 8 + [(100.0, 100.0, 200.0)] * 9
    assert counts(src) == {"rx_datagrams": 200.0, "rx_bad_size": 100.0,
                           "rx_not_allowed": 100.0}
    assert [_pending(s) for s in (accepting, not_allowed, bad_size)] == [0, 0, 0]


# ----------------------------------------------------------------------------------
# the two allow-list implementations


def _mixed_traffic(src, senders):
    """Send a fixed mix from four senders (allow = [127.0.0.1:<a's port>, 127.0.0.3]),
    drain; then a second round. Returns (deliveries, counters)."""
    out = new_out()
    addr = src.address
    a, b, c, d = (senders[k] for k in "abcd")
    first = [
        (a, P(seq=1, x=0.1)),
        (b, P(seq=2, x=0.2)),            # 127.0.0.1, another port
        (c, P(seq=3, x=0.3)),            # 127.0.0.2
        (d, P(seq=4, x=0.4)),
        (a, b"FSWX" + P()[4:]),
        (d, _resized(3000)),
        (c, _resized(3000)),
        (a, P(seq=5, x=NAN)),
        (a, P(seq=4, x=0.44)),           # same sequence as the best: superseded
        (c, P(seq=99)),
    ]
    for s, p in first:
        s.sendto(p, addr)
    got = drain(src, out, len(first))
    second = [(a, P(seq=3, x=0.33)), (b, P(seq=50)), (d, P(seq=6, x=0.6))]
    for s, p in second:
        s.sendto(p, addr)
    got += drain(src, out, len(first) + len(second))
    return got, list(src.counters)


def test_kernel_and_python_filtering_count_the_same(make, senders):
    allow = [f"127.0.0.1:{senders['a'].getsockname()[1]}", "127.0.0.3"]
    results = {mode: _mixed_traffic(make(mode, allow=allow), senders) for mode in FILTERED}
    assert results["kernel"] == results["python"]
    got, c = results["kernel"]
    assert got == [values(seq=4, x=0.4), values(seq=6, x=0.6)]
    assert {k: v for k, v in zip(RX_FIELDS, c) if v} == {
        "rx_datagrams": 13.0, "rx_accepted": 2.0, "rx_superseded": 2.0, "rx_bad_size": 1.0,
        "rx_bad_magic": 1.0, "rx_non_finite": 1.0, "rx_old_sequence": 1.0,
        "rx_not_allowed": 5.0}


def test_without_an_allow_list_every_sender_passes(make, senders):
    for kernel_filter in (True, False):
        src = UdpPoseSource(pose_cfg(allow=[]), capture_time=Clock(),
                            kernel_filter=kernel_filter)
        try:
            assert src.filtering == "none"
            got, c = _mixed_traffic(src, senders)
        finally:
            src.close()
        # first round: newest of 1, 2, 3, 4, 99 (seq 4 twice: the second superseded)
        assert got == [values(seq=99)]
        assert {k: v for k, v in zip(RX_FIELDS, c) if v} == {
            "rx_datagrams": 13.0, "rx_accepted": 1.0, "rx_superseded": 5.0,
            "rx_bad_size": 2.0, "rx_bad_magic": 1.0, "rx_non_finite": 1.0,
            "rx_old_sequence": 3.0}


def test_the_default_allow_list_is_kernel_filtering(make, senders):
    src = UdpPoseSource(pose_cfg(allow=["127.0.0.1"]), capture_time=Clock())
    try:
        assert src.filtering == "kernel"
        assert src.address[0] == "127.0.0.1" and src.address[1] > 0
    finally:
        src.close()


# ----------------------------------------------------------------------------------
# POSE-4: zero-length datagrams never reach a queue that is read


@pytest.mark.parametrize("mode", MODES)
def test_empty_datagrams_are_dropped_by_the_kernel_and_counted_there(make, senders, mode):
    src = make(mode)
    out = new_out()
    a, c = senders["a"], senders["c"]
    for k in range(1, 6):
        a.sendto(b"", src.address)
        c.sendto(b"", src.address)          # allowed only without an allow-list
        a.sendto(P(seq=k), src.address)
        assert drain(src, out, k) == [values(seq=k)]   # every pose at its first poll
    assert counts(src) == {"rx_datagrams": 5.0, "rx_accepted": 5.0}
    drops = src.kernel_drops()
    if src.steering:
        assert drops == {"empty": 10, "overflow": 0}
    else:
        assert drops == {"empty_or_overflow": 10}


@pytest.mark.parametrize("mode", MODES)
def test_empty_datagrams_do_not_starve_the_poses_behind_them(make, senders, mode):
    """The review's case: with a zero-length datagram before every pose, the old
    source (FIONREAD sees 0 bytes: "nothing waiting") delivered a third of them. Here
    every pose is delivered at the poll that follows it."""
    src = make(mode)
    out = new_out()
    a = senders["a"]
    n = 300
    got = 0
    for k in range(1, n + 1):
        for _ in range(3):
            a.sendto(b"", src.address)
        a.sendto(P(seq=k), src.address)
        deadline = time.monotonic() + 1.0
        while True:                  # poll until it is there (loopback: at once)
            src.poll(out)
            if out[0] == 1.0 or time.monotonic() > deadline:
                break
        got += out[0] == 1.0 and out[1] == k
    assert got == n
    assert src.counters[ACC] == n and src.counters[D] == n


@pytest.mark.parametrize("mode", MODES)
def test_a_flood_of_junk_does_not_starve_the_poses(make, senders, mode):
    """Ten junk datagrams of every kind per pose: bad magic (56 bytes), too long,
    empty, from a sender not allowed. Every pose is still delivered."""
    src = make(mode)
    out = new_out()
    a, c = senders["a"], senders["c"]
    n = 200
    junk = [(a, b"FSWX" + P()[4:]), (a, _resized(300)), (a, b""),
            (c, P(seq=10**6, body=BODY + 1)), (a, b"x")] * 2
    for k in range(1, n + 1):
        for s_, d in junk:
            s_.sendto(d, src.address)
        a.sendto(P(seq=k), src.address)
        deadline = time.monotonic() + 1.0
        while True:
            src.poll(out)
            if (out[0] == 1.0 and out[1] == k) or time.monotonic() > deadline:
                break
    assert src.counters[ACC] == n
    for _ in range(2 * posein._REJECT_EVERY):       # the rejecting queues, counted
        src.poll(out)
    c_ = counts(src)
    assert c_["rx_bad_magic"] == 2 * n
    if mode == "none":               # 127.0.0.2 is allowed: its packets are judged
        assert c_["rx_bad_size"] == 4 * n and c_["rx_other_body"] == 2 * n
    else:
        assert c_["rx_bad_size"] == 4 * n and c_["rx_not_allowed"] == 2 * n


def test_without_the_kernels_filters_a_guarded_read_flushes_an_empty_datagram(
        make, senders, monkeypatch):
    """Where no socket filter attaches (not Linux), the old way: after five quiet
    polls one guarded read takes whatever is at the head of the queue."""
    def refuse(*args):
        raise OSError("no filters here")

    monkeypatch.setattr(posein, "_attach", refuse)
    src = make("python")
    assert not src.steering and not src._empty_filtered
    out = new_out()
    a = senders["a"]
    a.sendto(b"", src.address)
    a.sendto(P(seq=1), src.address)
    wait_queued(src.sock)
    for _ in range(posein._FLUSH_AFTER - 1):
        src.poll(out)
        assert out[0] == 0.0
    assert counts(src) == {}
    src.poll(out)                          # the fifth quiet poll flushes it
    assert out[0] == 0.0
    assert counts(src) == {"rx_datagrams": 1.0, "rx_bad_size": 1.0}
    src.poll(out)
    assert tuple(out) == values(seq=1)
    assert counts(src) == {"rx_datagrams": 2.0, "rx_accepted": 1.0, "rx_bad_size": 1.0}


# ----------------------------------------------------------------------------------
# POSE-5: one implausible packet cannot lock the sender out; a restart is followed


def _step(src, out, sender, packets):
    """Send ``packets``, poll once they are queued: what the poll delivered."""
    for p in packets:
        sender.sendto(p, src.address)
    wait_queued(src.sock, pause=0.001)
    src.poll(out)
    return tuple(out) if out[0] else None


@pytest.mark.parametrize("mode", MODES)
def test_a_spoofed_sequence_or_time_does_not_lock_out_the_sender(make, senders, mode):
    src = make(mode)
    out = new_out()
    a = senders["a"]
    got = [_step(src, out, a, [P(seq=k)]) for k in range(1, 4)]
    got.append(_step(src, out, a, [P(seq=2**32 - 1, time=T(4)), P(seq=4)]))
    got.append(_step(src, out, a, [P(seq=5, time=1e9)]))        # a capture time far off
    got += [_step(src, out, a, [P(seq=k)]) for k in range(6, 10)]
    assert got == [values(seq=k) for k in range(1, 5)] + [None] + [
        values(seq=k) for k in range(6, 10)]
    assert counts(src) == {"rx_datagrams": 10.0, "rx_accepted": 8.0,
                           "rx_sequence_jump": 1.0, "rx_time_step": 1.0}


@pytest.mark.parametrize("mode", MODES)
def test_a_restarted_sender_is_followed_after_resync_after_packets(make, senders, mode):
    src = make(mode)
    out = new_out()
    a = senders["a"]
    for k in range(100, 105):
        assert _step(src, out, a, [P(seq=k)]) == values(seq=k)
    # the relay restarts: sequence from 1, its clock from 0, the body moved 0.75 m (a
    # jump that stays): followed once RESYNC_AFTER consistent packets have come and the
    # old stream has been silent for RESYNC_SILENCE polls
    n = max(posein.RESYNC_AFTER, posein.RESYNC_SILENCE)
    got = [_step(src, out, a, [P(seq=k, time=0.5 + 0.002 * k, x=2.0)]) for k in range(1, n + 3)]
    assert got[:n - 1] == [None] * (n - 1)
    assert got[n - 1] == values(seq=n, time=0.5 + 0.002 * n, x=2.0, fresh=2.0)
    assert got[n:] == [values(seq=k, time=0.5 + 0.002 * k, x=2.0) for k in (n + 1, n + 2)]
    assert counts(src) == {"rx_datagrams": 5.0 + n + 2, "rx_accepted": 5.0 + 3,
                           "rx_old_sequence": n - 1.0, "rx_resynced": 1.0}


@pytest.mark.parametrize("mode", MODES)
def test_a_burst_of_spoofed_packets_cannot_take_a_live_stream(make, senders, mode):
    """The review's takeover: every 10th tick, 5 self-consistent spoofed packets in one
    burst between two packets of the live relay. The relay is never silent for
    RESYNC_SILENCE polls, so the burst is counted and never followed."""
    src = make(mode)
    out = new_out()
    a = senders["a"]
    spoof = 10_000
    for k in range(1, 201):
        burst = []
        if k % 10 == 0:
            for _ in range(posein.RESYNC_AFTER):
                spoof += 1
                burst.append(P(seq=spoof, time=500.0 + 0.002 * spoof, x=3.0, y=2.0))
        got = _step(src, out, a, burst + [P(seq=k)])
        assert got == values(seq=k), (k, got)
    assert src.counters[RX["rx_resynced"]] == 0.0
    assert src.counters[RX["rx_accepted"]] == 200.0


@pytest.mark.parametrize("mode", MODES)
def test_a_second_stream_is_not_followed_while_the_first_is_alive(make, senders, mode):
    src = make(mode)
    out = new_out()
    a = senders["a"]
    assert _step(src, out, a, [P(seq=500)]) == values(seq=500)
    # a consistent stream of its own, interleaved with the live one: never followed
    for k in range(1, 4 * posein.RESYNC_AFTER):
        got = _step(src, out, a, [P(seq=k, time=100.0 + 0.002 * k), P(seq=500 + k)])
        assert got == values(seq=500 + k)
    assert src.counters[RX["rx_resynced"]] == 0.0
    assert src.counters[RX["rx_old_sequence"]] == 4 * posein.RESYNC_AFTER - 1


# ----------------------------------------------------------------------------------
# attach() and reset()


def test_attach_continues_the_counts_into_the_records_rx_group(make, senders):
    src = make("none")
    out = new_out()
    a = senders["a"]
    a.sendto(P(seq=1), src.address)
    a.sendto(b"FSWX" + P()[4:], src.address)
    drain(src, out, 2)
    old = src.counters
    assert counts(src) == {"rx_datagrams": 2.0, "rx_accepted": 1.0, "rx_bad_magic": 1.0}
    # a window of a larger buffer, as the record's "rx" group is
    n = len(RX_FIELDS)
    record = array.array("d", [7.0] * (n + 7))
    rx = memoryview(record)[3:3 + n]
    src.attach(rx)
    assert src.counters is rx
    assert list(rx) == list(old)
    assert record[:3] == array.array("d", [7.0] * 3)
    assert record[3 + n:] == array.array("d", [7.0] * 4)
    a.sendto(P(seq=2, x=2.0), src.address)
    assert drain(src, out, 3) == [values(seq=2, x=2.0)]
    assert rx[D] == 3.0 and rx[ACC] == 2.0 and rx[RX["rx_bad_magic"]] == 1.0
    assert old[D] == 2.0 and old[ACC] == 1.0          # the old array is left alone
    assert record[:3] == array.array("d", [7.0] * 3)
    assert record[3 + n:] == array.array("d", [7.0] * 4)


def test_counters_of_the_wrong_length_are_refused(senders):
    src = UdpPoseSource(pose_cfg(), capture_time=Clock())
    try:
        with pytest.raises(ValueError, match="expected 22 values, got 21"):
            src.attach(array.array("d", bytes(8 * 21)))
        with pytest.raises(ValueError, match="expected 22 values, got 23"):
            src.attach(array.array("d", bytes(8 * 23)))
    finally:
        src.close()
    with pytest.raises(ValueError, match="expected 22 values, got 1"):
        UdpPoseSource(pose_cfg(), capture_time=Clock(), counters=array.array("d", [0.0]))
    given_ = array.array("d", bytes(8 * 22))
    src = UdpPoseSource(pose_cfg(), capture_time=Clock(), counters=given_)
    try:
        assert src.counters is given_
    finally:
        src.close()


@pytest.mark.parametrize("mode", MODES)
def test_reset_zeroes_the_counts_and_forgets_the_last_sequence(make, senders, mode):
    src = make(mode)
    out = new_out()
    a = senders["a"]
    a.sendto(P(seq=100), src.address)
    assert drain(src, out, 1) == [values(seq=100)]
    a.sendto(P(seq=1), src.address)
    assert drain(src, out, 2) == []
    assert counts(src) == {"rx_datagrams": 2.0, "rx_accepted": 1.0, "rx_old_sequence": 1.0}
    src.reset()
    assert list(src.counters) == [0.0] * len(RX_FIELDS)
    a.sendto(P(seq=1, x=0.125), src.address)
    assert drain(src, out, 1) == [values(seq=1, x=0.125)]
    assert counts(src) == {"rx_datagrams": 1.0, "rx_accepted": 1.0}
    # seq 0 too is above "nothing yet"
    src.reset()
    a.sendto(P(seq=0), src.address)
    assert drain(src, out, 1) == [values(seq=0)]


# ----------------------------------------------------------------------------------
# POSE-2: arbitrary datagrams (hypothesis)

NOW = 1000.0
MAX_AGE = 5.0
MIN_Q = 0.25
_SPECIAL = [NAN, INF, -INF, 0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308,
            1.7976931348623157e308, -1.7976931348623157e308, 1e300, -1e-300]
FLOATS = st.one_of(st.floats(), st.sampled_from(_SPECIAL), st.floats(-10.0, 10.0))
TIMES = st.one_of(FLOATS, st.floats(NOW - 2 * MAX_AGE, NOW + 2 * MAX_AGE),
                  st.sampled_from([NOW - MAX_AGE, NOW + MAX_AGE, NOW]))
QUALITIES = st.one_of(FLOATS, st.floats(0.0, 1.0), st.sampled_from([MIN_Q, 1.0]))


@st.composite
def packets(draw):
    """A pose packet: half of them right (then perhaps mutated), the others with
    random fields; some with a few bytes flipped, some cut or extended."""
    if draw(st.booleans()):
        version, body = POSE_VERSION, BODY
        flags = draw(st.sampled_from([1, 3, 0xFF]))
        vals = (draw(st.floats(NOW - MAX_AGE, NOW + MAX_AGE)), draw(st.floats(-10.0, 10.0)),
                draw(st.floats(-10.0, 10.0)), draw(st.floats(-4.0, 4.0)),
                draw(st.floats(MIN_Q, 1.0)))
    else:
        version = draw(st.sampled_from([POSE_VERSION] * 4 + [0, 2, 255]))
        flags = draw(st.sampled_from([1, 1, 1, 0, 3, 0xFE, 0xFF]))
        body = draw(st.sampled_from([BODY] * 4 + [0, BODY + 1, BODY + 256, 65535]))
        vals = (draw(TIMES), draw(FLOATS), draw(FLOATS), draw(FLOATS), draw(QUALITIES))
    seq = draw(st.one_of(st.integers(0, 40), st.integers(0, 2**32 - 1)))
    reserved = draw(st.sampled_from([0, 0, 0, 1, 2**32 - 1]))
    raw = bytearray(_POSE.pack(POSE_MAGIC, version, flags, body, seq, reserved, *vals))
    if draw(st.integers(0, 3)) == 0:     # signed (no key here: taken on its pose)
        raw[5] |= 0x02
        raw += draw(st.binary(min_size=16, max_size=16))
    flips = draw(st.one_of(st.just([]), st.lists(
        st.tuples(st.integers(0, POSE_SIZE - 1), st.integers(1, 255)), min_size=1,
        max_size=2)))
    for i, v in flips:
        raw[i] ^= v
    cut = draw(st.sampled_from([None] * 12 + [0, 8, 55, 57, 71, 72, 73, 300]))
    if cut is not None:
        raw = raw[:cut] if cut <= len(raw) else raw + bytes(cut - len(raw))
    return bytes(raw)


DATAGRAMS = st.one_of(st.binary(max_size=3000), packets(), packets(), packets())
BATCHES = st.lists(st.lists(st.tuples(st.sampled_from("aaddbc"), DATAGRAMS),
                            min_size=1, max_size=6), min_size=1, max_size=3)


def _classify(ok_sender: bool, d: bytes):
    """The state-independent verdict on one datagram: its counter, "empty" (dropped
    by the kernel, never counted), "stale", or None (well formed, plausible and
    fresh: accepted, superseded, or refused for continuity, by the state)."""
    if not d:
        return "empty"
    if not ok_sender:
        return "rx_not_allowed"
    if len(d) not in (POSE_SIZE, 72):
        return "rx_bad_size"
    if d[:4] != POSE_MAGIC:
        return "rx_bad_magic"
    if d[4] != POSE_VERSION:
        return "rx_bad_version"
    if bool(d[5] & 2) != (len(d) == 72):      # the signed flag and the size disagree
        return "rx_bad_size"
    if d[6] | (d[7] << 8) != BODY:
        return "rx_other_body"
    if not d[5] & 1:
        return "rx_untracked"
    vals = struct.unpack_from("<5d", d, 16)
    if not all(math.isfinite(v) for v in vals):
        return "rx_non_finite"
    if vals[4] < MIN_Q:
        return "rx_low_quality"
    if not abs(vals[3]) <= 100.0:
        return "rx_theta_range"
    if not 0.0 <= vals[0] <= 1e10:
        return "rx_time_step"
    if abs(NOW - vals[0]) > MAX_AGE:
        return "stale"
    return None


def _f64(v: float) -> bytes:
    return struct.pack("<d", v)


STATE_FREE = ("rx_not_allowed", "rx_bad_size", "rx_bad_magic", "rx_bad_version",
              "rx_other_body", "rx_untracked", "rx_non_finite", "rx_low_quality",
              "rx_theta_range")
CONTINUITY = ("rx_old_sequence", "rx_sequence_jump", "rx_time_step", "rx_jump")


@pytest.mark.parametrize("mode", MODES)
def test_arbitrary_datagrams_never_raise_and_never_pass_an_invalid_pose(senders, mode):
    pa = senders["a"].getsockname()[1]
    allow = [] if mode == "none" else [f"127.0.0.1:{pa}", "127.0.0.3"]
    allowed = {"a": True, "b": mode == "none", "c": mode == "none", "d": True}
    cfg = pose_cfg(allow=allow, max_age_s=MAX_AGE, min_quality=MIN_Q)

    @settings(max_examples=200, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(batches=BATCHES)
    def run(batches):
        src = UdpPoseSource(cfg, capture_time=Clock(NOW), kernel_filter=(mode != "python"))
        try:
            assert src.filtering == mode
            out = new_out()
            last = None            # (seq, time) of the last pose delivered
            sent = 0
            for batch in batches:
                before = list(src.counters)
                expected = dict.fromkeys(RX_FIELDS, 0.0)
                fresh, stale = [], 0
                for who, d in batch:
                    senders[who].sendto(d, src.address)
                    verdict = _classify(allowed[who], d)
                    event(f"datagram: {verdict or 'fresh'}")
                    if verdict is None:
                        fresh.append(d)
                    elif verdict == "stale":
                        stale += 1
                    elif verdict != "empty":
                        expected[verdict] += 1.0
                sent += sum(1 for _, d in batch if d)
                got = drain(src, out, sent)
                for _ in range(posein._REJECT_EVERY):      # the rejecting queues too
                    src.poll(out)
                    if out[0]:
                        got.append(tuple(out))
                assert src.counters[D] == sent
                delta = {k: src.counters[i] - before[i] for i, k in enumerate(RX_FIELDS)}
                for k in STATE_FREE:
                    assert delta[k] == expected[k], k
                assert delta["rx_time_step"] >= expected["rx_time_step"]
                continuity = sum(delta[k] for k in CONTINUITY) - expected["rx_time_step"]
                assert (continuity + delta["rx_stale"] + delta["rx_superseded"]
                        + delta["rx_accepted"]) == len(fresh) + stale + delta["rx_resynced"]
                assert delta["rx_stale"] <= stale
                assert delta["rx_accepted"] == len(got)
                event(f"batch: {len(got)} delivered")
                for pose in got:
                    match = [d for d in fresh
                             if float(d[8] | d[9] << 8 | d[10] << 16 | d[11] << 24) == pose[1]
                             and all(_f64(v) == _f64(pose[2 + j]) for j, v in
                                     enumerate(struct.unpack_from("<5d", d, 16)))]
                    assert match, pose
                    f = unpack_pose(match[0])
                    assert f is not None and match[0][:4] == POSE_MAGIC
                    assert f.version == POSE_VERSION and f.body == BODY and f.flags & 1
                    assert all(math.isfinite(v) for v in (f.time, f.x, f.y, f.theta,
                                                          f.quality))
                    assert f.quality >= MIN_Q and abs(f.theta) <= 100.0
                    assert abs(NOW - f.time) <= MAX_AGE
                    # it continues the stream delivered so far, or starts a new one
                    assert pose[0] in (1.0, 2.0)
                    if last is not None and pose[0] == 1.0:
                        assert 0 < f.seq - last[0] <= 1000
                        assert 1e-4 <= f.time - last[1] <= 1.0
                    last = (f.seq, f.time)
        finally:
            src.close()

    run()


# ----------------------------------------------------------------------------------
# POSE-3: allocation


def _peak_per_poll(fn, out, items, send) -> int:
    """The highest tracemalloc peak above the start of one ``fn(out)``, over
    ``items``; ``send(item)`` runs before each call, outside the measured window."""
    peak = 0
    tracemalloc.start()
    try:
        for item in items:
            send(item)
            tracemalloc.reset_peak()
            b = tracemalloc.get_traced_memory()[0]
            fn(out)
            p = tracemalloc.get_traced_memory()[1] - b
            if p > peak:
                peak = p
    finally:
        tracemalloc.stop()
    return peak


def _empty(out):
    pass


def _alloc_run(src, senders, packets_, rejects=None, warm=100):
    """(peak of poll, peak of an empty function): each poll preceded by a send of the
    next prepared packet (and of a rejected one if given), outside the window."""
    a = senders["a"]
    c = senders["c"]
    addr = src.address
    sel = select.select
    rlist = src._socks[:3] if src.steering else [src.sock]   # not the dropping one

    def send(p):
        if p is None:
            return
        a.sendto(p, addr)
        if rejects is not None:
            c.sendto(rejects, addr)
        sel(rlist, [], [], 1.0)

    out = new_out()
    with gc_paused():
        for p in packets_[:warm]:
            send(p)
            src.poll(out)
        base = _peak_per_poll(_empty, out, [None] * (len(packets_) - warm), send)
        peak = _peak_per_poll(src.poll, out, packets_[warm:], send)
    return peak, base


@pytest.mark.parametrize("mode", ["none", "kernel"])
def test_polling_a_valid_pose_allocates_nothing(make, senders, mode):
    src = make(mode, clock=Clock(10.0), max_age_s=1.0)
    n = 400
    packets_ = [P(seq=k, x=k * 1e-3) for k in range(1, n + 1)]
    peak, base = _alloc_run(src, senders, packets_)
    assert peak <= base, (peak, base)
    assert src.counters[ACC] == n and src.counters[D] == n


def test_kernel_rejects_are_drained_without_allocating(make, senders):
    src = make("kernel")
    n = 400
    packets_ = [P(seq=k) for k in range(1, n + 1)]
    peak, base = _alloc_run(src, senders, packets_, rejects=P(seq=10**6))
    assert peak <= base, (peak, base)
    # every reject was counted (they are drained first, so all of them by now)
    src.poll(new_out())
    assert src.counters[ACC] == n
    assert src.counters[RX["rx_not_allowed"]] == n


def test_python_filtering_allocates_as_documented(make, senders):
    """The fallback makes an address per datagram (recvfrom_into): the measurement
    sees it, which is why "kernel" is the default."""
    src = make("python")
    n = 300
    packets_ = [P(seq=k) for k in range(1, n + 1)]
    peak, base = _alloc_run(src, senders, packets_)
    assert peak > base, (peak, base)
    assert src.counters[ACC] == n


@pytest.mark.parametrize("mode", ["none", "kernel"])
def test_rejecting_packets_of_the_right_size_allocates_nothing(make, senders, mode):
    src = make(mode, clock=Clock(10.0), max_age_s=0.5, min_quality=0.5)
    bad = [b"FSWX" + P()[4:], P(version=2), P(body=BODY + 256), P(tracked=False),
           P(x=NAN), P(quality=INF), P(quality=0.1), P(seq=2, time=20.0), P(seq=0)]
    packets_ = [P(seq=1)] + [bad[k % len(bad)] for k in range(500)]
    peak, base = _alloc_run(src, senders, packets_)
    assert peak <= base, (peak, base)
    assert src.counters[ACC] == 1 and src.counters[D] == len(packets_)


def _per_poll_peaks(fn, out, n=100):
    import tracemalloc

    peaks = []
    tracemalloc.start()
    try:
        for _ in range(10):
            fn(out)
        for _ in range(n):
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            fn(out)
            peaks.append(tracemalloc.get_traced_memory()[1] - before)
    finally:
        tracemalloc.stop()
    return peaks


@pytest.mark.parametrize("mode", MODES)
def test_polling_an_empty_socket_allocates_nothing(make, senders, mode):
    """The kernel drops zero-length datagrams, so no guarded read is ever needed:
    no poll of an empty socket raises, and none allocates."""
    src = make(mode)
    out = new_out()
    base = max(_per_poll_peaks(_empty, out))
    peaks = _per_poll_peaks(src.poll, out)
    assert max(peaks) <= base, peaks
    assert counts(src) == {}


def test_without_the_kernels_filters_the_flush_poll_allocates_as_documented(
        make, senders, monkeypatch):
    """The fallback where no filter attaches: four polls in five allocate nothing;
    the fifth makes its guarded read, which raises BlockingIOError on an empty
    socket (documented in flightsw.io.posein)."""
    monkeypatch.setattr(posein, "_attach", lambda *a: (_ for _ in ()).throw(OSError()))
    src = make("python")
    out = new_out()
    base = max(_per_poll_peaks(_empty, out))
    peaks = _per_poll_peaks(src.poll, out)
    allocating = [i for i, p in enumerate(peaks) if p > base]
    assert allocating, "the flush poll raises on an empty socket"
    assert all(b - a == 5 for a, b in zip(allocating, allocating[1:]))
    assert len(allocating) == 20
    assert counts(src) == {}


@pytest.mark.parametrize("mode", ["none", "kernel"])
def test_rejecting_a_long_datagram_allocates_nothing(make, senders, mode):
    src = make(mode)
    packets_ = [_resized(300)] * 400
    peak, base = _alloc_run(src, senders, packets_)
    for _ in range(posein._REJECT_EVERY):       # what waits in the rejecting queue
        src.poll(new_out())
    assert src.counters[RX["rx_bad_size"]] == 400
    assert peak <= base, (peak, base)


# ----------------------------------------------------------------------------------
# the pipeline, end to end


def test_a_pipeline_fed_over_udp(senders):
    port = senders["a"].getsockname()[1]
    # (the differentiator: its estimate is the pose itself, which this test follows
    # through the source; the Kalman filter's on the same poses: test_kalman.py)
    cfg = with_overrides(default_config(), **{"pose.bind": "127.0.0.1",
                                              "pose.allow": [f"127.0.0.1:{port}"],
                                              "pose.max_age_s": 1.0,
                                              "estimator.kind": "difference"})
    clock = Clock(50.0)
    src = UdpPoseSource(dataclasses.replace(cfg.pose, port=0), capture_time=clock)
    try:
        assert src.filtering == "kernel"
        p = Pipeline(cfg, poses=src)
        v = p.values
        i = p.layout.index
        a, c = senders["a"], senders["c"]

        def tick_until(t, n):
            deadline = time.monotonic() + 2.0
            while True:
                p.tick(t)
                if v[i["rx_datagrams"]] >= n or time.monotonic() > deadline:
                    return
                t += 0.002

        p.tick(0.0)
        assert v[i["est_valid"]] == 0.0 and v[i["rx_datagrams"]] == 0.0
        a.sendto(P(seq=1, time=50.0, x=1.5, y=1.0, theta=0.25, quality=1.0), src.address)
        tick_until(0.002, 1)
        assert v[i["pose_fresh"]] == 1.0 and v[i["pose_seq"]] == 1.0
        assert v[i["est_valid"]] == 1.0
        assert (v[i["est_x"]], v[i["est_y"]], v[i["est_theta"]]) == (1.5, 1.0, 0.25)
        assert v[i["rx_accepted"]] == 1.0 and v[i["rx_datagrams"]] == 1.0
        # the counts live in the record: the source was attached to its rx group
        assert [v[i[f]] for f in RX_FIELDS] == list(src.counters)

        # a NaN pose, one from a sender not allowed and a stale one: none reaches est_x
        a.sendto(P(seq=2, time=50.01, x=NAN, y=1.0), src.address)
        c.sendto(P(seq=3, time=50.02, x=9.0, y=9.0), src.address)
        a.sendto(P(seq=4, time=40.0, x=8.0, y=8.0), src.address)
        tick_until(0.1, 4)
        assert v[i["pose_fresh"]] == 0.0
        assert v[i["est_x"]] == 1.5 and v[i["est_y"]] == 1.0
        assert v[i["pose_invalid"]] == 0.0 and v[i["pose_accepted"]] == 1.0
        assert v[i["rx_non_finite"]] == 1.0 and v[i["rx_not_allowed"]] == 1.0
        assert v[i["rx_stale"]] == 1.0 and v[i["rx_accepted"]] == 1.0

        a.sendto(P(seq=5, time=50.1, x=1.51, y=1.02, theta=0.3), src.address)
        tick_until(0.2, 5)
        assert v[i["pose_fresh"]] == 1.0 and v[i["pose_seq"]] == 5.0
        assert (v[i["est_x"]], v[i["est_y"]]) == (1.51, 1.02)
        assert v[i["pose_accepted"]] == 2.0 and v[i["rx_accepted"]] == 2.0
        assert v[i["rx_datagrams"]] == 5.0

        # a new run: the record's counts are zero and sequence 1 passes again
        p.reset()
        assert [v[i[f]] for f in RX_FIELDS] == [0.0] * len(RX_FIELDS)
        a.sendto(P(seq=1, time=50.2, x=1.25, y=0.5), src.address)
        tick_until(0.0, 1)
        assert (v[i["est_x"]], v[i["est_y"]]) == (1.25, 0.5)
        assert v[i["rx_accepted"]] == 1.0 and v[i["rx_datagrams"]] == 1.0
    finally:
        src.close()
