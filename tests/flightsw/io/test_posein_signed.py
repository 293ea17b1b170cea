"""SIGN-1..6: signed pose packets at the pose input (flightsw.io.posein, flightsw.io.hmac256),
over real sockets on 127.0.0.1, with real key files.

SIGN-1 a signed packet with any byte of its tag changed, or a byte of its signed part,
is rejected as rx_bad_tag, and changes no state of the stream; SIGN-2 a replayed
packet (the same bytes again, or an older counter) is rx_replayed; SIGN-3 an unsigned
packet where a tag is required is rx_unsigned; SIGN-4 a valid signed packet delivers
exactly the pose sent; without a key a signed packet is taken on its pose; SIGN-5
configuration errors (require_signed without a key, require_allow with no allow-list,
a key file unreadable, readable by others, not a key) are one line naming the key,
what was expected and what was found; SIGN-6 the tag checked through libcrypto equals
hmac's (HMAC-1) and allocates nothing (HMAC-2; the tick with signed packets:
tests/flightsw/tick/test_hot_path.py).

Every test runs in the three ways the source can read: the kernel's steering with an
allow-list ("kernel"), without one ("none") and the Python fallback ("python",
``kernel_filter=False``); the checks on both tag back-ends where it matters.
"""

from __future__ import annotations

import array
import dataclasses
import gc
import hashlib
import hmac
import os
import select
import socket
import subprocess
import sys
import time
import tracemalloc

import pytest

from flightsw.config import ConfigError, PoseLimits, default_config, load_config_text
from flightsw.host.allocprobe import AllocProbe
from flightsw.host.rt import gc_paused
from flightsw.io.hmac256 import TagChecker, libcrypto
from flightsw.io.posein import RX_FIELDS, UdpPoseSource, pose_signing_key
from flightsw.keyfile import new_key, read_key
from flightsw.wire import POSE_SIGNED_SIZE, pack_pose, pose_key, pose_tag, sign_pose

BODY = default_config().pose.body_id
MODES = ("kernel", "none", "python")
RX = {name: i for i, name in enumerate(RX_FIELDS)}
D = RX["rx_datagrams"]
T0 = 1_700_000_000_000_000          # a counter: microseconds since the epoch


def write_key(path, key: bytes, mode=0o600):
    path.write_text(key.hex() + "\n", encoding="ascii")
    os.chmod(path, mode)
    return path


@pytest.fixture
def link_key(tmp_path):
    key = new_key()
    return key, write_key(tmp_path / "red.key", key)


def T(seq):
    return 10.0 + 0.002 * seq


def P(seq=1, x=1.25, y=0.75, theta=-0.5, quality=0.9, **kw) -> bytes:
    return pack_pose(BODY, seq, T(seq), x, y, theta, quality, **kw)


def S(key, seq=1, counter=None, **kw) -> bytes:
    """A signed packet of pose ``P(seq, ...)``, counter T0 + seq unless told."""
    return sign_pose(P(seq, **kw), key, T0 + seq if counter is None else counter)


def values(seq=1, x=1.25, y=0.75, theta=-0.5, quality=0.9, fresh=1.0):
    return (fresh, float(seq), T(seq), x, y, theta, quality)


class Clock:
    def __call__(self):
        return 10.0


@pytest.fixture(scope="module")
def sender():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    yield s
    s.close()


@pytest.fixture
def make():
    """``make(mode, **pose)``: an open UdpPoseSource bound to 127.0.0.1, closed after."""
    made = []

    def _make(mode, native_tags=True, **kw):
        kw.setdefault("bind", "127.0.0.1")
        kw.setdefault("port", 0)
        kw["allow"] = () if mode == "none" else ("127.0.0.1",)
        cfg = dataclasses.replace(default_config().pose, **kw)
        limits = dataclasses.replace(PoseLimits.of(cfg), speed_max=float("inf"),
                                     rate_max=float("inf"))
        src = UdpPoseSource(cfg, Clock(), kernel_filter=(mode != "python"), limits=limits,
                            native_tags=native_tags)
        made.append(src)
        assert src.filtering == mode
        assert src.steering == (mode != "python")
        return src

    yield _make
    for src in made:
        src.close()


def counts(src) -> dict:
    return {k: v for k, v in zip(RX_FIELDS, src.counters) if v}


def send_poll(src, sender, datagrams):
    """Send ``datagrams``, then poll until every one has been read (the rejecting
    queues too); the poses delivered, as tuples."""
    out = memoryview(array.array("d", bytes(56)))
    want = src.counters[D] + len(datagrams)
    for d in datagrams:
        sender.sendto(d, src.address)
    got = []
    deadline = time.monotonic() + 5.0
    k = 0
    while src.counters[D] < want or k < 8:      # 8 polls: one drains the rejects
        src.poll(out)
        if out[0]:
            got.append(tuple(out))
        k += 1
        assert time.monotonic() < deadline, counts(src)
        time.sleep(0.0002)
    return got


# ----------------------------------------------------------------------------------
# SIGN-4: valid signed packets


@pytest.mark.parametrize("mode", MODES)
def test_a_signed_packet_delivers_the_pose_sent(make, sender, link_key, mode):
    key, path = link_key
    src = make(mode, key_file=str(path))
    assert src.signing_backend == "libcrypto"
    pk = pose_key(key)
    sent = [S(pk, seq=k, x=0.5 + 0.01 * k, y=1e-300 * k, theta=0.1 * k) for k in (1, 2, 3)]
    assert all(len(d) == POSE_SIGNED_SIZE for d in sent)
    got = []
    for d in sent:                    # one per poll: each is delivered
        got += send_poll(src, sender, [d])
    assert got == [values(k, 0.5 + 0.01 * k, 1e-300 * k, 0.1 * k) for k in (1, 2, 3)]
    assert counts(src) == {"rx_datagrams": 3.0, "rx_accepted": 3.0}


@pytest.mark.parametrize("mode", MODES)
def test_without_a_key_a_signed_packet_is_taken_on_its_pose(make, sender, mode):
    src = make(mode)
    assert src.signing_backend == "off"
    forged = bytearray(S(bytes(32), seq=4))
    forged[70] ^= 0xFF                          # no key: nothing checks the tag
    got = send_poll(src, sender, [bytes(forged)])
    got += send_poll(src, sender, [S(bytes(32), seq=5, counter=1)])  # nor the counter
    got += send_poll(src, sender, [P(seq=6)])    # unsigned, as before
    assert got == [values(4), values(5), values(6)]
    assert counts(src) == {"rx_datagrams": 3.0, "rx_accepted": 3.0}


@pytest.mark.parametrize("mode", MODES)
def test_with_a_key_unsigned_packets_pass_unless_required(make, sender, link_key, mode):
    key, path = link_key
    src = make(mode, key_file=str(path))
    got = send_poll(src, sender, [P(seq=1)])
    got += send_poll(src, sender, [S(pose_key(key), seq=2)])
    assert got == [values(1), values(2)]
    assert counts(src) == {"rx_datagrams": 2.0, "rx_accepted": 2.0}


# ----------------------------------------------------------------------------------
# SIGN-1: a tag or a signed byte changed


@pytest.mark.parametrize("native", [True, False], ids=["libcrypto", "hashlib"])
@pytest.mark.parametrize("mode", MODES)
def test_any_byte_of_the_tag_changed_is_rejected_as_bad_tag(make, sender, link_key, mode,
                                                            native):
    key, path = link_key
    src = make(mode, key_file=str(path), native_tags=native)
    assert src.signing_backend == ("libcrypto" if native else "hashlib")
    pk = pose_key(key)
    good = S(pk, seq=1)
    assert send_poll(src, sender, [good]) == [values(1)]
    n = 0
    # every byte of the tag (each with two changes: one bit, all bits), and bytes of
    # the signed part: the pose, the sequence, the flags, the counter
    for offset, xor in [(i, x) for i in range(64, 72) for x in (0x01, 0xFF)] + [
            (24, 0x01), (8, 0x01), (5, 0x01), (56, 0x01), (63, 0x80)]:
        bad = bytearray(S(pk, seq=2, x=2.0))
        bad[offset] ^= xor
        assert send_poll(src, sender, [bytes(bad)]) == [], (offset, xor)
        n += 1
        assert counts(src) == {"rx_datagrams": 1.0 + n, "rx_accepted": 1.0,
                               "rx_bad_tag": float(n)}, (offset, xor)
    # the wrong key altogether
    assert send_poll(src, sender, [S(pose_key(new_key()), seq=2)]) == []
    # ... and the link key itself (not the derived pose key)
    assert send_poll(src, sender, [S(key, seq=2)]) == []
    assert src.counters[RX["rx_bad_tag"]] == n + 2
    # nothing of the stream moved: seq 2, counter T0 + 2 are still good, and continue
    assert send_poll(src, sender, [S(pk, seq=2, x=2.0)]) == [values(2, x=2.0)]
    assert counts(src) == {"rx_datagrams": n + 4.0, "rx_accepted": 2.0,
                           "rx_bad_tag": n + 2.0}


@pytest.mark.parametrize("mode", MODES)
def test_forged_packets_never_start_a_new_stream(make, sender, link_key, mode):
    """Consistent forged packets (a stream of their own, which unsigned would be
    followed after 5 with the real one silent) are all refused by their tags."""
    key, path = link_key
    src = make(mode, key_file=str(path))
    pk = pose_key(key)
    assert send_poll(src, sender, [S(pk, seq=1)]) == [values(1)]
    wrong = pose_key(new_key())
    got = []
    for k in range(100, 130):          # silence of the real stream: 30 polls and more
        got += send_poll(src, sender, [S(wrong, seq=k, x=3.0)])
    assert got == []
    assert counts(src) == {"rx_datagrams": 31.0, "rx_accepted": 1.0, "rx_bad_tag": 30.0}


# ----------------------------------------------------------------------------------
# SIGN-2: replays


@pytest.mark.parametrize("mode", MODES)
def test_a_replayed_packet_is_rejected_as_replayed(make, sender, link_key, mode):
    key, path = link_key
    src = make(mode, key_file=str(path))
    pk = pose_key(key)
    first = S(pk, seq=1)
    assert send_poll(src, sender, [first]) == [values(1)]
    assert send_poll(src, sender, [first]) == []                    # the same bytes
    assert counts(src) == {"rx_datagrams": 2.0, "rx_accepted": 1.0, "rx_replayed": 1.0}
    # a newer pose under an older counter, and under the same counter: replays too
    # (a sequence that would continue the stream does not help)
    assert send_poll(src, sender, [S(pk, seq=2, counter=T0)]) == []
    assert send_poll(src, sender, [S(pk, seq=2, counter=T0 + 1)]) == []
    assert counts(src) == {"rx_datagrams": 4.0, "rx_accepted": 1.0, "rx_replayed": 3.0}
    # a counter one above: accepted
    assert send_poll(src, sender, [S(pk, seq=2, counter=T0 + 2)]) == [values(2)]
    # a verified packet rejected later (another body) still advances the counter
    other = sign_pose(pack_pose(BODY + 1, 3, T(3), 1.25, 0.75, -0.5, 0.9), pk, T0 + 10)
    assert send_poll(src, sender, [other]) == []
    assert send_poll(src, sender, [S(pk, seq=3, counter=T0 + 9)]) == []
    assert counts(src) == {"rx_datagrams": 7.0, "rx_accepted": 2.0, "rx_replayed": 4.0,
                           "rx_other_body": 1.0}


@pytest.mark.parametrize("mode", MODES)
def test_replays_of_a_burst_within_one_tick(make, sender, link_key, mode):
    """Ten packets in one poll, then the ten again: the first ten are taken (the
    newest delivered), the second ten all replays; a new run (reset) keeps the last
    counter, so the ten replayed after it are refused as well."""
    key, path = link_key
    src = make(mode, key_file=str(path))
    pk = pose_key(key)
    burst = [S(pk, seq=k) for k in range(1, 11)]
    for d in burst:
        sender.sendto(d, src.address)
    select.select([src.sock], [], [], 1.0)
    time.sleep(0.005)
    out = memoryview(array.array("d", bytes(56)))
    src.poll(out)
    assert tuple(out) == values(10)
    assert send_poll(src, sender, burst) == []
    assert counts(src) == {"rx_datagrams": 20.0, "rx_accepted": 1.0, "rx_superseded": 9.0,
                           "rx_replayed": 10.0}
    src.reset()
    assert send_poll(src, sender, burst) == []
    assert counts(src) == {"rx_datagrams": 10.0, "rx_replayed": 10.0}
    assert send_poll(src, sender, [S(pk, seq=11)]) == [values(11)]


def test_a_counter_is_read_to_the_microsecond(make, sender, link_key):
    """The u64 counter is assembled in floats: exact for microseconds since the epoch
    (below 2**53), so a counter one microsecond above the last passes and the same
    fails, also across each byte's carry."""
    key, path = link_key
    src = make("kernel", key_file=str(path))
    pk = pose_key(key)
    seq = 1
    for c in (1, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**40 + 7, 2**48 - 1, 2**48,
              T0 + 123456, 2**53 - 2):
        assert send_poll(src, sender, [S(pk, seq=seq, counter=c)]) == [values(seq)], c
        assert send_poll(src, sender, [S(pk, seq=seq + 1, counter=c)]) == [], c
        seq += 2
    assert counts(src) == {"rx_datagrams": 24.0, "rx_accepted": 12.0, "rx_replayed": 12.0}


# ----------------------------------------------------------------------------------
# SIGN-3: unsigned where a tag is required


@pytest.mark.parametrize("mode", MODES)
def test_an_unsigned_packet_where_required_is_rejected_as_unsigned(make, sender, link_key,
                                                                   mode):
    key, path = link_key
    src = make(mode, key_file=str(path), require_signed=True)
    pk = pose_key(key)
    assert send_poll(src, sender, [P(seq=1)]) == []
    assert counts(src) == {"rx_datagrams": 1.0, "rx_unsigned": 1.0}
    assert send_poll(src, sender, [S(pk, seq=2)]) == [values(2)]
    # an unsigned packet that continues the stream: still refused, and moves nothing
    assert send_poll(src, sender, [P(seq=3, x=9.0)]) == []
    assert send_poll(src, sender, [S(pk, seq=3)]) == [values(3)]
    assert counts(src) == {"rx_datagrams": 4.0, "rx_accepted": 2.0, "rx_unsigned": 2.0}


@pytest.mark.parametrize("mode", ["kernel", "none"])
def test_the_kernel_steers_72_byte_datagrams_to_the_accepting_socket(make, sender, mode):
    """The steering program passes 56 and 72 bytes to socket 0; 71 and 73 to 2."""
    import fcntl
    import termios

    src = make(mode)
    accepting, _, bad_size, _ = src._socks

    def pending(sock):
        b = bytearray(4)
        fcntl.ioctl(sock.fileno(), termios.FIONREAD, b, True)
        return int.from_bytes(b, "little")

    sender.sendto(S(bytes(32), seq=1), src.address)
    deadline = time.monotonic() + 5.0
    while pending(accepting) != POSE_SIGNED_SIZE:
        assert time.monotonic() < deadline
        time.sleep(0.0005)
    assert pending(bad_size) == 0
    got = send_poll(src, sender, [S(bytes(32), seq=2)[:71], S(bytes(32), seq=2) + b"\0"])
    assert got == [values(1)]
    assert counts(src) == {"rx_datagrams": 3.0, "rx_accepted": 1.0, "rx_bad_size": 2.0}


# ----------------------------------------------------------------------------------
# SIGN-5: configuration


def pose_text(**kv) -> str:
    """The shipped configuration with [pose] keys set (TOML values as text)."""
    from flightsw.config import default_config_text

    text = default_config_text()
    head, rest = text.split("[pose]", 1)
    lines = rest.split("\n")
    for k, v in kv.items():
        lines = [ln for ln in lines if not ln.startswith(f"{k} ")]
        lines.insert(1, f"{k} = {v}")
    return head + "[pose]" + "\n".join(lines)


def test_the_shipped_pose_section_has_no_key_and_requires_nothing():
    p = default_config().pose
    assert (p.key_file, p.require_signed, p.require_allow) == ("", False, False)


def test_require_signed_without_a_key_file_is_a_configuration_error():
    with pytest.raises(ConfigError) as e:
        load_config_text(pose_text(require_signed="true"), "platform.toml")
    assert e.value.errors == ["platform.toml: pose.require_signed: expected false without "
                              "pose.key_file (no key to check a tag with), got true"]
    load_config_text(pose_text(require_signed="true", key_file='"/k"'))      # fine


def test_require_allow_with_an_empty_allow_list_is_a_configuration_error():
    with pytest.raises(ConfigError) as e:
        load_config_text(pose_text(require_allow="true"), "platform.toml")
    assert e.value.errors == ["platform.toml: pose.allow: expected at least one sender "
                              "(pose.require_allow is true), got []"]
    load_config_text(pose_text(require_allow="true", allow='["10.0.0.2"]'))
    with pytest.raises(ConfigError, match=r"pose.require_signed: expected true or false, "
                                          r"got 'yes'"):
        load_config_text(pose_text(require_signed='"yes"'))
    with pytest.raises(ConfigError, match=r"pose.key_file: expected a string, got 1"):
        load_config_text(pose_text(key_file="1"))


def test_a_source_made_in_code_is_held_to_the_same_rules():
    base = dataclasses.replace(default_config().pose, bind="127.0.0.1", port=0)
    with pytest.raises(ConfigError, match=r"^pose.require_signed: expected false without "
                                          r"pose.key_file"):
        UdpPoseSource(dataclasses.replace(base, require_signed=True), Clock())
    with pytest.raises(ConfigError, match=r"^pose.allow: expected at least one sender"):
        UdpPoseSource(dataclasses.replace(base, require_allow=True), Clock())


@pytest.mark.parametrize("case", ["absent", "mode-0644", "mode-0660", "not-hex", "short",
                                  "binary", "directory"])
def test_a_key_file_that_cannot_be_used_is_one_line_naming_the_key(tmp_path, case):
    path = tmp_path / "red.key"
    expect = {
        "absent": "expected a readable key file, got: No such file or directory",
        "mode-0644": "expected mode 0600 or stricter (the key readable by its owner "
                     f"only), got 0644; chmod 600 {path}",
        "mode-0660": "expected mode 0600 or stricter (the key readable by its owner "
                     f"only), got 0660; chmod 600 {path}",
        "not-hex": "expected a key of 64 hex digits, got something else",
        "short": "expected a key of 64 hex digits, got 62 characters",
        "binary": "expected a key of 64 hex digits, got binary data",
        "directory": "expected a readable key file, got: Is a directory",
    }[case]
    if case == "mode-0644":
        write_key(path, new_key(), 0o644)
    elif case == "mode-0660":
        write_key(path, new_key(), 0o660)
    elif case == "not-hex":
        path.write_text("zz" * 32)
        os.chmod(path, 0o600)
    elif case == "short":
        path.write_text("ab" * 31)
        os.chmod(path, 0o600)
    elif case == "binary":
        path.write_bytes(b"\xff" * 64)
        os.chmod(path, 0o600)
    elif case == "directory":
        path.mkdir(mode=0o700)
    cfg = dataclasses.replace(default_config().pose, bind="127.0.0.1", port=0,
                              key_file=str(path))
    with pytest.raises(ConfigError) as e:
        pose_signing_key(cfg)
    assert str(e.value) == f"pose.key_file: {path}: {expect}"
    with pytest.raises(ConfigError) as e2:
        UdpPoseSource(cfg, Clock())
    assert str(e2.value) == str(e.value)


def test_the_pose_key_is_derived_from_the_link_key_file(link_key):
    key, path = link_key
    cfg = dataclasses.replace(default_config().pose, key_file=str(path))
    assert read_key(path) == key
    assert pose_signing_key(cfg) == pose_key(key) == hmac.new(
        key, b"flightsw pose signing v1", hashlib.sha256).digest()
    assert pose_signing_key(default_config().pose) is None


def test_flightsw_run_refuses_a_bad_key_file_in_one_line(tmp_path):
    """``flightsw run`` with a key file others can read: one line on stderr, exit 2,
    before anything moves (no traceback)."""
    path = write_key(tmp_path / "red.key", new_key(), 0o644)
    cfg = tmp_path / "platform.toml"
    cfg.write_text(pose_text(key_file=f'"{path}"', require_signed="true", bind='"127.0.0.1"')
                   .replace('kind = "gpio"', 'kind = "udp"'), encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "flightsw", "run", "--config", str(cfg),
                        "--no-log", "--no-realtime", "--duration", "1"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"flightsw: pose.key_file: {path}: expected mode 0600 or stricter (the key "
        f"readable by its owner only), got 0644; chmod 600 {path}"]


# ----------------------------------------------------------------------------------
# SIGN-6: the tag through libcrypto (HMAC-1, HMAC-2)


def test_libcrypto_is_found_and_agrees_with_hmac():
    found = libcrypto()
    assert found is not None, "no libcrypto: the pose input would allocate per packet"
    assert "libcrypto" in found[0]
    buf = bytearray(512)
    for i in range(300):
        key = os.urandom(32)
        data = os.urandom(72)
        buf[:72] = data
        for native in (True, False):
            tc = TagChecker(key, buf, native=native)
            assert tc.backend == ("libcrypto" if native else "hashlib")
            assert tc.check() == (pose_tag(key, data) == data[64:72])
        buf[64:72] = pose_tag(key, data)
        assert TagChecker(key, buf).check() and TagChecker(key, buf, False).check()
        # one bit anywhere in the 72 bytes: refused
        j = i % 72
        buf[j] ^= 1 << (i % 8)
        assert not TagChecker(key, buf).check()
        assert not TagChecker(key, buf, False).check()


def test_a_tag_check_through_libcrypto_allocates_nothing():
    key = os.urandom(32)
    buf = bytearray(512)
    good = S(key, seq=1)
    buf[:72] = good
    tc = TagChecker(key, buf)
    assert tc.backend == "libcrypto" and tc.check()
    bad = bytearray(good)
    bad[71] ^= 1
    results = array.array("d", bytes(8 * 2))

    def one(ok):
        if tc.check():
            results[0] = results[0] + 1.0
        else:
            results[1] = results[1] + 1.0

    args = [1.0] * 3000
    probe = AllocProbe()
    with gc_paused():
        base = probe.baseline(args)
        seen = probe.run(one, args)
    assert AllocProbe.within(seen, base), (sorted(seen)[-3:], sorted(base))
    assert results[0] == 3000.0 + 3000.0 * 0     # every check done, and true
    buf[:72] = bad
    with gc_paused():
        seen = probe.run(one, args)
    assert AllocProbe.within(seen, base), (sorted(seen)[-3:], sorted(base))
    assert results[1] == 3000.0
    # the fallback does allocate (the probe sees it)
    slow = TagChecker(key, buf, native=False)
    with gc_paused():
        seen = probe.run(lambda _: slow.check(), args)
    assert not AllocProbe.within(seen, base)
    # and tracemalloc's peak, as the tick's tests measure it
    buf[:72] = good

    def peak(fn):
        tracemalloc.start()
        try:
            for a in args[:100]:
                fn(a)
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            for a in args:
                fn(a)
            return tracemalloc.get_traced_memory()[1] - before
        finally:
            tracemalloc.stop()

    def empty(a):
        pass

    with gc_paused():
        base_peak = peak(empty)
        assert peak(one) <= base_peak
    assert results[0] == 3000.0 + 3100.0


# ----------------------------------------------------------------------------------
# the simulator's relay signs (hil.wire.mocap.Relay, sign_key)


@pytest.mark.parametrize("mode", MODES)
def test_the_simulators_relay_signs_what_the_platform_accepts(make, link_key, mode):
    from hil.wire.mocap import Relay

    key, path = link_key
    src = make(mode, key_file=str(path), require_signed=True)
    relay = Relay(src.address, BODY, sign_key=pose_key(key))
    stranger = Relay(src.address, BODY, sign_key=pose_key(new_key()))
    plain = Relay(src.address, BODY)
    out = memoryview(array.array("d", bytes(56)))
    try:
        counters = []
        got = []
        for k in range(1, 21):
            assert relay.send(T(k), 1.0 + 0.001 * k, 0.75, 0.25)
            counters.append(relay.counter)
            assert len(relay._last) == POSE_SIGNED_SIZE
            assert int.from_bytes(relay._last[56:64], "little") == relay.counter
            stranger.send(T(k), 2.0, 2.0, 0.0)
            plain.send(T(k), 2.0, 2.0, 0.0)
            deadline = time.monotonic() + 5.0
            while src.counters[D] < 3 * k:
                src.poll(out)
                if out[0]:
                    got.append((out[1], out[3]))
                assert time.monotonic() < deadline
        relay.resend_last()                       # byte for byte: a replay
        deadline = time.monotonic() + 5.0
        while src.counters[D] < 61:
            src.poll(out)
            assert out[0] == 0.0 and time.monotonic() < deadline
        # strictly increasing, microseconds since the epoch (now, give or take)
        assert all(b > a for a, b in zip(counters, counters[1:]))
        assert abs(counters[0] / 1e6 - time.time()) < 60.0
        assert got == [(float(k), 1.0 + 0.001 * k) for k in range(1, 21)]
        c = counts(src)
        assert c["rx_accepted"] == 20.0 and c["rx_bad_tag"] == 20.0
        assert c["rx_unsigned"] == 20.0 and c.get("rx_replayed", 0.0) == 1.0
        with pytest.raises(ValueError, match="sign_key: expected a 32-byte pose key, got 16"):
            Relay(src.address, BODY, sign_key=bytes(16))
    finally:
        for r in (relay, stranger, plain):
            r.close()

