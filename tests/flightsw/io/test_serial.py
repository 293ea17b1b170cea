"""The serial PWM-board back-end against a real pseudo-terminal, and the UDP back-end
against a real UDP socket on 127.0.0.1.

The back-end opens the pty's slave by its path through pyserial (which must make it
raw: the slave is left in the pty's default, cooked, mode here); the test reads what
reaches the master. Expected bytes are built by hand with ``struct`` from the
layouts of flightsw/wire.py. No wall-clock time is asserted: timeouts only keep a
broken back-end from hanging the run.
"""

from __future__ import annotations

import binascii
import os
import select
import socket
import struct
import sys
import termios
import threading
import time
import tty
from pathlib import Path

import pytest

from flightsw.io.actuators import make_actuator
from flightsw.io.actuators.serial_board import SerialValves
from flightsw.io.actuators.udp import UdpValves
from flightsw.config import default_config, with_overrides
from flightsw.wire import CheckedReader, SpotReader, ValveFrame

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))   # tests/, for pty_kit
from pty_kit import read_all  # noqa: E402

LOOP_HZ = 500.0
N = 8


# ----------------------------------------------------------------------------------
# Expected bytes, by hand


def spot(duties, air: bool) -> bytes:
    return b"\xaa" + struct.pack("<9f", *duties, 1.0 if air else 0.0)


def checked(duties, air: bool, seq: int) -> bytes:
    body = struct.pack(f"<BBH{len(duties)}ff", 1, len(duties), seq % 65536, *duties,
                       1.0 if air else 0.0)
    return b"\xa5\x5a" + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


def frame(framing: str, duties, air: bool, seq: int) -> bytes:
    return spot(duties, air) if framing == "spot" else checked(duties, air, seq)


CLOSED = [0.0] * N
SIZE = {"spot": 37, "checked": 44}


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def command(k: int):
    """Distinct command k: 8 duties (exact in float32) and the air bearing."""
    duties = [f32(((k * 8 + i) * 1.37) % 100.0) for i in range(N)]
    air = k % 3 != 2
    return duties, air, duties + [1.0 if air else 0.0]


# ----------------------------------------------------------------------------------
# The pty and reading from it


def read_exact(fd: int, n: int, timeout: float = 3.0) -> bytes:
    """Up to ``n`` bytes from ``fd``, waiting at most ``timeout`` for them."""
    data = bytearray()
    deadline = time.monotonic() + timeout
    while len(data) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        ready, _, _ = select.select([fd], [], [], left)
        if not ready:
            break
        try:
            chunk = os.read(fd, n - len(data))
        except BlockingIOError:
            continue
        except OSError:       # EIO: the other side is gone and nothing is left
            break
        if not chunk:
            break
        data += chunk
    return bytes(data)


def _pty(raw: bool):
    master, slave = os.openpty()
    if raw:
        # On Linux a termios call on the master acts on the slave: this makes the
        # slave raw before the back-end opens it (the master side is raw already)
        tty.setraw(master)
    os.set_blocking(master, False)
    state = {"master": master, "slave": slave, "path": os.ttyname(slave), "valves": []}
    yield state
    for v in state["valves"]:
        try:
            v.close()
        except Exception:
            pass
    for fd in (state["master"], slave):
        try:
            os.close(fd)
        except OSError:
            pass


@pytest.fixture
def pty_pair():
    yield from _pty(raw=True)


@pytest.fixture
def cooked_pty():
    """A pty left as openpty() makes it (echo, canonical input, output processing),
    so that only the back-end's own port set-up (pyserial) can make it raw."""
    yield from _pty(raw=False)


def serial_cfg(path: str, framing: str, **more):
    over = {"actuator.serial.device": path, "actuator.serial.framing": framing}
    over.update({f"actuator.serial.{k}": v for k, v in more.items()})
    return with_overrides(default_config(), **over)


def open_valves(pty_pair, framing: str, **more) -> SerialValves:
    cfg = serial_cfg(pty_pair["path"], framing, **more)
    v = SerialValves(cfg.actuator.serial, n=N, loop_rate_hz=LOOP_HZ)
    pty_pair["valves"].append(v)
    return v


def counters(v) -> list[int]:
    return [int(c) for c in v.counters]


def run_bounded(fn, master: int, timeout: float = 10.0):
    """Run ``fn`` in a thread; if it is still running after ``timeout`` (a blocked
    write), unblock it by draining the master and fail."""
    box = {}

    def target():
        try:
            box["result"] = fn()
        except BaseException as e:      # pragma: no cover - reported below
            box["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        for _ in range(100):
            read_all(master, quiet=0.05)
            t.join(0.1)
            if not t.is_alive():
                break
        pytest.fail(f"{fn.__name__} did not return: a write blocked")
    if "error" in box:
        raise box["error"]
    return box.get("result")


def attempt(v, cmd) -> None:
    """write() until the back-end tries to send one frame (decimation)."""
    c = v.counters
    before = c[0] + c[1] + c[2]
    for _ in range(1000):
        v.write(cmd)
        if c[0] + c[1] + c[2] != before:
            return
    raise AssertionError("write() never tried to send")


def fill(v, cmd) -> None:
    """Write until the pty takes no more, and stays full (the kernel moves bytes to
    the master's side asynchronously, so wait and try again until the first try after
    a pause is dropped too)."""
    for _ in range(100):
        for _ in range(200_000):
            dropped = v.counters[1]
            attempt(v, cmd)
            if v.counters[1] > dropped:
                break
        else:
            raise AssertionError("the pty never filled up")
        time.sleep(0.02)
        dropped = v.counters[1]
        attempt(v, cmd)
        if v.counters[1] > dropped:
            return
    raise AssertionError("the pty never stayed full")


# ----------------------------------------------------------------------------------
# Construction, writes, close


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_construction_sends_one_closed_frame(pty_pair, framing):
    v = open_valves(pty_pair, framing)
    m = pty_pair["master"]
    expected = frame(framing, CLOSED, False, 0)
    if framing == "spot":
        assert expected == b"\xaa" + b"\x00" * 36
    else:
        assert expected[:6] == b"\xa5\x5a\x01\x08\x00\x00" and len(expected) == 44
        assert expected[6:42] == b"\x00" * 36
    assert read_exact(m, SIZE[framing]) == expected
    assert read_all(m, quiet=0.05) == b""            # one frame, nothing else
    assert counters(v) == [1, 0, 0]


def test_back_end_makes_the_slave_raw(cooked_pty):
    slave = cooked_pty["slave"]
    iflag, oflag, cflag, lflag = termios.tcgetattr(slave)[:4]
    assert oflag & termios.OPOST and lflag & termios.ICANON   # the pty's default: cooked
    open_valves(cooked_pty, "spot")
    iflag, oflag, cflag, lflag = termios.tcgetattr(slave)[:4]
    assert not oflag & (termios.OPOST | termios.ONLCR)
    assert not lflag & (termios.ICANON | termios.ECHO | termios.ISIG | termios.IEXTEN)
    assert not iflag & (termios.IXON | termios.ICRNL | termios.INLCR)
    assert cflag & termios.CSIZE == termios.CS8


@pytest.mark.parametrize("framing", ["spot", "checked"])
@pytest.mark.parametrize("rate_hz,every", [(250.0, 2), (500.0, 1), (125.0, 4), (100.0, 5)])
def test_writes_are_decimated_to_rate_hz(pty_pair, framing, rate_hz, every):
    """k = round(loop / rate): writes 1, 1 + k, 1 + 2k, ... send (the first at once);
    the others send nothing."""
    v = open_valves(pty_pair, framing, rate_hz=rate_hz)
    m = pty_pair["master"]
    size = SIZE[framing]
    assert read_exact(m, size) == frame(framing, CLOSED, False, 0)
    expected = b""
    seq = 1
    for k in range(40):
        duties, air, cmd = command(k)
        v.write(cmd)
        if k % every == 0:
            expected += frame(framing, duties, air, seq)
            seq += 1
            # the frame is out as soon as write() returns, and alone
            assert read_exact(m, size) == frame(framing, duties, air, seq - 1), k
        assert read_all(m, quiet=0.002) == b"", k
    sent = (40 + every - 1) // every
    assert seq - 1 == sent
    assert counters(v) == [1 + sent, 0, 0]


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_frames_match_the_documented_bytes(pty_pair, framing):
    v = open_valves(pty_pair, framing)          # rate_hz 250 at 500 Hz: every 2nd
    m = pty_pair["master"]
    expected = frame(framing, CLOSED, False, 0)
    seq = 1
    for k in range(300):
        duties, air, cmd = command(k)
        v.write(cmd)
        if k % 2 == 0:
            expected += frame(framing, duties, air, seq)
            seq += 1
    data = read_exact(m, len(expected))
    assert len(data) == len(expected) == SIZE[framing] * (1 + 150)
    assert data == expected
    assert read_all(m, quiet=0.05) == b""
    assert counters(v) == [151, 0, 0]


# floats whose bytes are those a cooked tty would change or act on: LF, CR, XON,
# XOFF, DEL, ^C, ^D, ^Z, ^\, ^U, ^R, ^W, ^O, ^V, NUL, 0xff
CONTROL_BYTES = [b"\x11\x0d\x0a\x42", b"\x13\x7f\x0d\x41", b"\x0a\x0a\x0a\x42",
                 b"\x0d\x0d\x0d\x40", b"\x7f\x11\x13\x42", b"\x03\x04\x1a\x41",
                 b"\x1c\x15\x12\x3f", b"\x00\xff\x16\x3e"]


@pytest.mark.parametrize("framing", ["spot", "checked"])
@pytest.mark.parametrize("raw", [True, False], ids=["raw-pty", "cooked-pty"])
def test_control_bytes_pass_unchanged(pty_pair, cooked_pty, framing, raw):
    """Raw pty, and a cooked one that only the back-end makes raw."""
    pty_pair = pty_pair if raw else cooked_pty
    duties = [struct.unpack("<f", b)[0] for b in CONTROL_BYTES]
    assert b"".join(struct.pack("<f", d) for d in duties) == b"".join(CONTROL_BYTES)
    assert all(0.0 <= d <= 100.0 for d in duties)
    v = open_valves(pty_pair, framing)
    m = pty_pair["master"]
    assert read_exact(m, SIZE[framing]) == frame(framing, CLOSED, False, 0)
    v.write(duties + [1.0])
    v.write(duties + [1.0])                     # decimated away
    v.write(duties[::-1] + [0.0])
    expected = frame(framing, duties, True, 1) + frame(framing, duties[::-1], False, 2)
    data = read_exact(m, len(expected))
    assert data == expected
    assert b"".join(CONTROL_BYTES) in data
    assert read_all(m, quiet=0.05) == b""


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_close_sends_three_closed_frames(pty_pair, framing):
    v = open_valves(pty_pair, framing)
    m = pty_pair["master"]
    for k in range(5):
        v.write(command(k)[2])                  # writes 0, 2, 4 send: seq 1, 2, 3
    before = read_exact(m, SIZE[framing] * 4)
    assert before[-SIZE[framing]:] == frame(framing, *command(4)[:2], 3)
    v.close()
    expected = b"".join(frame(framing, CLOSED, False, s) for s in (4, 5, 6))
    assert read_exact(m, len(expected)) == expected
    assert not v.port.is_open
    assert counters(v) == [7, 0, 0]
    v.close()                                   # harmless
    v.write(command(9)[2])                      # ignored once closed
    v.write(command(9)[2])
    assert read_all(m, quiet=0.05) == b""
    assert counters(v) == [7, 0, 0]


def test_checked_reader_decodes_everything_written(pty_pair):
    v = open_valves(pty_pair, "checked")
    m = pty_pair["master"]
    expected = [ValveFrame(tuple(CLOSED), False, 0)]
    reader = CheckedReader(N)
    frames = []
    for k in range(1000):
        duties, air, cmd = command(k)
        v.write(cmd)
        if k % 2 == 0:
            expected.append(ValveFrame(tuple(duties), air, len(expected)))
        if k % 100 == 99:           # read as a board would, before the pty fills up
            frames += reader.feed(read_exact(m, 44 * len(expected) - 44 * len(frames)))
    v.close()
    expected += [ValveFrame(tuple(CLOSED), False, s) for s in range(501, 504)]
    frames += reader.feed(read_exact(m, 44 * 3))
    assert frames == expected
    assert [f.seq for f in frames] == list(range(504))
    assert (reader.bad_frames, reader.skipped_bytes) == (0, 0)
    assert counters(v) == [504, 0, 0] == [len(frames), 0, 0]


def test_make_actuator_serial_opens_the_pty(pty_pair):
    cfg = with_overrides(default_config(), **{"actuator.kind": "serial",
                                              "actuator.serial.device": pty_pair["path"]})
    v = make_actuator(cfg)
    pty_pair["valves"].append(v)
    assert isinstance(v, SerialValves) and v.framing == "spot"
    assert read_exact(pty_pair["master"], 37) == spot(CLOSED, False)


# ----------------------------------------------------------------------------------
# A full driver buffer


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_writes_never_block_and_count_dropped_frames(pty_pair, framing):
    v = open_valves(pty_pair, framing)
    m = pty_pair["master"]
    duties, air, cmd = command(1)
    run_bounded(lambda: fill(v, cmd), m)        # nobody reads the master meanwhile
    sent, dropped, errors = counters(v)
    assert dropped > 0 and errors == 0 and sent > 1
    more_before = run_bounded(lambda: [v.write(cmd) for _ in range(100)], m)
    assert more_before is not None
    assert counters(v)[1] == dropped + 50       # still full: every attempt dropped
    data = read_all(m)                          # drain
    assert len(data) >= SIZE[framing] * sent
    # a frame the full driver took only part of is finished first, then new ones flow
    rest = v._frame.size - v._rest_off if v._rest_off else 0
    after_duties, after_air, after_cmd = command(7)
    for _ in range(20):
        v.write(after_cmd)
    assert counters(v)[0] == sent + (1 if rest else 0) + 10
    tail = read_exact(m, rest + SIZE[framing] * 10)
    if framing == "spot":
        assert tail[rest:] == spot(after_duties, after_air) * 10
        reader = SpotReader()
        frames = reader.feed(data + tail)
        assert reader.bad_frames == 0 and len(frames) == counters(v)[0]
    else:
        reader = CheckedReader(N)
        frames = reader.feed(data + tail)
        # every frame counted as sent is decoded, nothing else
        assert reader.bad_frames == 0
        assert len(frames) == counters(v)[0]
        assert frames[0] == ValveFrame(tuple(CLOSED), False, 0)
        assert all(f.duties == tuple(duties) for f in frames[1:sent])
        assert [f.duties for f in frames[-10:]] == [tuple(after_duties)] * 10
        seqs = [f.seq for f in frames]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_a_full_buffer_puts_only_whole_frames_on_the_wire(pty_pair, framing):
    v = open_valves(pty_pair, framing)
    m = pty_pair["master"]
    duties, air, cmd = command(3)
    data = b""
    for _ in range(3):
        run_bounded(lambda: fill(v, cmd), m)
        data += read_all(m)
    for _ in range(10):
        v.write(cmd)
    data += read_all(m)
    sent = counters(v)[0]
    assert len(data) == SIZE[framing] * sent
    if framing == "spot":
        assert data == spot(CLOSED, False) + spot(duties, air) * (sent - 1)
    else:
        reader = CheckedReader(N)
        assert len(reader.feed(data)) == sent
        assert (reader.bad_frames, reader.skipped_bytes) == (0, 0)


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_close_gets_a_closed_frame_out_of_a_full_buffer(pty_pair, framing):
    v = open_valves(pty_pair, framing)
    m = pty_pair["master"]
    duties, air, cmd = command(4)
    assert any(duties) and air
    run_bounded(lambda: fill(v, cmd), m)
    t = threading.Thread(target=v.close, daemon=True)
    t.start()
    t.join(0.5)                  # a close() that waits for room is given it from now
    data = bytearray()
    for _ in range(100):
        data += read_all(m, quiet=0.05)
        if not t.is_alive():
            break
        t.join(0.05)
    data += read_all(m, quiet=0.2)
    t.join(5.0)
    assert not t.is_alive(), "close() hung"
    assert not v.port.is_open
    size = SIZE[framing]
    if framing == "spot":
        assert data[-size:] == spot(CLOSED, False)
    else:
        frames = CheckedReader(N).feed(bytes(data))
        assert frames[-1].duties == tuple(CLOSED) and frames[-1].air_bearing is False


def test_frame_rate_never_exceeds_rate_hz(pty_pair):
    cfg = with_overrides(default_config(), **{
        "actuator.kind": "serial", "actuator.serial.device": pty_pair["path"],
        "actuator.serial.baud": 57600, "actuator.serial.rate_hz": 150.0})
    v = SerialValves(cfg.actuator.serial, N, cfg.loop.rate_hz)
    pty_pair["valves"].append(v)
    m = pty_pair["master"]
    read_exact(m, 37)
    ticks = 1000                                     # 2 s of the 500 Hz loop
    cmd = command(1)[2]
    for _ in range(ticks):
        v.write(cmd)
    frames = counters(v)[0] - 1
    assert len(read_all(m)) == 37 * frames
    seconds = ticks / cfg.loop.rate_hz
    assert frames <= cfg.actuator.serial.rate_hz * seconds
    assert frames * 37 / seconds <= cfg.actuator.serial.baud / 10


def test_write_never_raises_on_a_hung_up_port(pty_pair):
    v = open_valves(pty_pair, "checked")
    read_exact(pty_pair["master"], 44)
    os.close(pty_pair["master"])                     # the board is gone: EIO
    pty_pair["master"] = -1
    for k in range(10):
        v.write(command(k)[2])
    sent, dropped, errors = counters(v)
    assert sent == 1 and errors + dropped == 5 and errors > 0
    v.close()                                        # counted, not raised
    assert counters(v)[0] == 1 and sum(counters(v)[1:]) == 8
    assert not v.port.is_open
    v.close()


# ----------------------------------------------------------------------------------
# UDP back-end


@pytest.fixture
def udp_rx():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(3.0)
    yield sock
    sock.close()


def udp_valves(udp_rx, rate_hz=None):
    over = {"actuator.udp.host": "127.0.0.1",
            "actuator.udp.port": udp_rx.getsockname()[1]}
    if rate_hz is not None:
        over["actuator.udp.rate_hz"] = rate_hz
    cfg = with_overrides(default_config(), **over)
    return UdpValves(cfg.actuator.udp, N, LOOP_HZ)


def recv(sock) -> bytes:
    data, addr = sock.recvfrom(2048)
    assert addr[0] == "127.0.0.1"
    return data


def assert_nothing_more(sock):
    sock.settimeout(0.05)
    with pytest.raises(socket.timeout):
        sock.recvfrom(2048)
    sock.settimeout(3.0)


@pytest.mark.parametrize("rate_hz,every", [(500.0, 1), (250.0, 2), (100.0, 5)])
def test_udp_frames_are_checked_frames(udp_rx, rate_hz, every):
    v = udp_valves(udp_rx, rate_hz)
    try:
        assert recv(udp_rx) == checked(CLOSED, False, 0)
        seq = 1
        for k in range(30):
            duties, air, cmd = command(k)
            v.write(cmd)
            if k % every == 0:
                assert recv(udp_rx) == checked(duties, air, seq), k
                seq += 1
        assert_nothing_more(udp_rx)
        assert counters(v) == [seq, 0, 0]
        v.close()
        for s in (seq, seq + 1, seq + 2):
            assert recv(udp_rx) == checked(CLOSED, False, s)
        assert counters(v) == [seq + 3, 0, 0]
        v.close()                                    # harmless
        v.write(command(1)[2])
        assert_nothing_more(udp_rx)
        assert counters(v) == [seq + 3, 0, 0]
    finally:
        v.close()


def test_udp_default_config_sends_every_tick_and_decodes(udp_rx):
    v = udp_valves(udp_rx)                           # actuator.udp.rate_hz = 500
    try:
        expected = [ValveFrame(tuple(CLOSED), False, 0)]
        for k in range(200):
            duties, air, cmd = command(k)
            v.write(cmd)
            expected.append(ValveFrame(tuple(duties), air, k + 1))
        v.close()
        expected += [ValveFrame(tuple(CLOSED), False, s) for s in (201, 202, 203)]
        reader = CheckedReader(N)
        got = []
        for _ in expected:
            d = recv(udp_rx)
            assert len(d) == 44
            got += reader.feed(d)
        assert got == expected
        assert counters(v) == [204, 0, 0]
    finally:
        v.close()


def test_make_actuator_udp(udp_rx):
    cfg = with_overrides(default_config(), **{
        "actuator.kind": "udp", "actuator.udp.port": udp_rx.getsockname()[1]})
    v = make_actuator(cfg)
    try:
        assert isinstance(v, UdpValves)
        assert recv(udp_rx) == checked(CLOSED, False, 0)
    finally:
        v.close()
