"""ground.relay.spot_source: SPOT's request/response protocol on real loopback sockets,
against hil's SPOT server and against a scripted server (wrong sizes, no answer, an
unchanged time, a late answer): every request ends in exactly one counter, bodies by
index under the platforms' names, next_frame within its timeout."""

from __future__ import annotations

import math
import socket
import threading
import time
from types import SimpleNamespace

import pytest

from flightsw.wire import pack_spot_mocap
from ground.config import SpotSection
from ground.relay.frames import SourceError
from ground.relay.spot_source import SpotDecoder, SpotSource, spot_bodies
from hil.wire.spot_server import SpotServer


def answer(t, red=(0.0, 0.0, 0.0), black=(0.0, 0.0, 0.0)):
    return pack_spot_mocap([t, *red, *black] + [0.0] * 6)


class Scripted:
    """A server answering request k with ``script(k)``: bytes, or None (no answer), or
    ("late", bytes, s) sent s seconds later."""

    def __init__(self, script):
        self.script = script
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.requests = 0
        self.closed = False
        self.thread = threading.Thread(target=self.serve, daemon=True)
        self.thread.start()

    def serve(self):
        while not self.closed:
            try:
                data, addr = self.sock.recvfrom(2048)
            except (socket.timeout, OSError):
                continue
            k = self.requests
            self.requests += 1
            a = self.script(k)
            if a is None:
                continue
            if isinstance(a, tuple):
                threading.Timer(a[2], self.sock.sendto, (a[1], addr)).start()
                continue
            self.sock.sendto(a, addr)

    def close(self):
        self.closed = True
        self.thread.join(1)
        self.sock.close()


def section(port, rate_hz=500.0, timeout_s=0.02):
    return SpotSection(server="127.0.0.1", port=port, rate_hz=rate_hz, timeout_s=timeout_s)


def collect(src, n, limit_s=10.0):
    frames, end = [], time.monotonic() + limit_s
    while len(frames) < n and time.monotonic() < end:
        f = src.next_frame(0.05)
        if f is not None:
            frames.append(f)
    return frames


def test_against_hil_spot_server_by_index():
    srv = SpotServer("127.0.0.1", 0, index=1, other=(0.5, 0.25, -1.0))   # sim'd: black
    try:
        srv.set(12.5, 1.25, -0.75, 0.3)
        names = spot_bodies([SimpleNamespace(relay_body="0"), SimpleNamespace(relay_body="black")])
        assert names == {0: "0", 1: "black"}
        src = SpotSource(section(srv.address[1]), names)
        src.open()
        f = collect(src, 1)[0]
        assert f.source_time == 12.5 and f.number == -1 and len(f.raw) == 104
        assert [(b.name, b.tracked, b.planar, b.position, b.quaternion) for b in f.bodies] == [
            ("0", True, (0.5, 0.25, -1.0), None, None),
            ("black", True, (1.25, -0.75, 0.3), None, None)]
        # the same answer again is no new frame: nothing within 0.1 s, counted unchanged
        assert src.next_frame(0.1) is None
        assert src.counters["unchanged"] >= 10 and src.counters["frames"] == 1
        srv.set(12.502, 1.3, -0.7, 0.31)
        f2 = collect(src, 1)[0]
        assert f2.bodies[1].planar == (1.3, -0.7, 0.31) and f2.bodies[1].tracked
        # the other body's values bit for bit again under a new time: one repeat is
        # let through (a plant at rest), the second in a row is a body not seen
        assert f2.bodies[0].planar == (0.5, 0.25, -1.0) and f2.bodies[0].tracked
        assert src.counters["repeated"] == 1
        srv.set(12.504, 1.35, -0.7, 0.31)
        f3 = collect(src, 1)[0]
        assert f3.bodies[0].planar == (0.5, 0.25, -1.0) and not f3.bodies[0].tracked
        assert f3.bodies[0].quality == 0.0 and src.counters["repeated"] == 2
        assert f3.bodies[1].tracked
        src.close()
    finally:
        srv.close()


def test_every_request_counted_once():
    # per 6 requests: a frame, an unchanged time, a short answer, a long one, none,
    # a frame again (times increase by cycle)
    def script(k):
        c, r = divmod(k, 6)
        t = 100.0 + c
        return [answer(t), answer(t), b"\0" * 103, b"\0" * 105, None, answer(t + 0.5)][r]

    srv = Scripted(script)
    try:
        src = SpotSource(section(srv.port, rate_hz=1000.0, timeout_s=0.05), None)
        src.open()
        start = dict(src.counters)
        frames = collect(src, 40)
        src.close()
        c = {k: v - start[k] for k, v in src.counters.items()}
        assert len(frames) == 40 == c["frames"]
        times = [f.source_time for f in frames]
        # open()'s probe took request 0 and forgot its time: request 1's is new again
        assert times[:4] == [100.0, 100.5, 101.0, 101.5]
        assert all(b > a for a, b in zip(times, times[1:])) and all(2 * t == int(2 * t) for t in times)
        assert all(f.bodies[0].name == "red" and f.bodies[1].name == "black" for f in frames)
        # each request is one of frame, unchanged, decode error, drop (one may be
        # waiting at the end: asked, not yet answered)
        ended = c["frames"] + c["unchanged"] + c["decode_errors"] + c["drops"]
        assert c["requests"] - ended in (0, 1)
        assert c["decode_errors"] == pytest.approx(c["requests"] / 3, abs=3)
        assert c["drops"] == pytest.approx(c["requests"] / 6, abs=2)
        assert c["unchanged"] == pytest.approx(c["requests"] / 6, abs=2)
    finally:
        srv.close()


def test_late_answer_thrown_away():
    # request 1's answer comes after its timeout, with a newer time than request 2's:
    # never taken as request 2's
    def script(k):
        if k == 1:
            return ("late", answer(999.0), 0.06)
        return answer(float(k))

    srv = Scripted(script)
    try:
        src = SpotSource(section(srv.port, rate_hz=20.0, timeout_s=0.03), None)
        src.open()                       # request 0
        frames = collect(src, 3)         # requests 1 (late), 2, 3, 4
        src.close()
        assert [f.source_time for f in frames] == [2.0, 3.0, 4.0]
        assert src.counters["late"] == 1 and src.counters["drops"] == 1
    finally:
        srv.close()


def test_no_server_open_refused_one_line():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                          # nothing there: ICMP port unreachable
    src = SpotSource(section(port), None, connect_timeout_s=0.3)
    with pytest.raises(SourceError) as e:
        src.open()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"spot: no answer from 127.0.0.1:{port} within 0.3 s")
    assert src.sock is None and src.counters["frames"] == 0


def test_silent_server_drops_and_timeout_kept():
    srv = Scripted(lambda k: answer(float(k)) if k == 0 else None)
    try:
        src = SpotSource(section(srv.port, rate_hz=200.0, timeout_s=0.01), None)
        src.open()
        t0 = time.monotonic()
        assert src.next_frame(0.2) is None
        took = time.monotonic() - t0
        assert took < 1.0                    # a safety net, not a timing assertion
        assert src.counters["drops"] >= 5 and src.counters["requests"] >= 5
        src.close()
    finally:
        srv.close()


def test_bodies_config_errors():
    with pytest.raises(SourceError, match=r"platform\[1\].rigid_body: expected 'red', 'black', "
                       r"'0' or '1' \(relay.source = 'spot'\), got 'chaser'"):
        spot_bodies([SimpleNamespace(relay_body="red"), SimpleNamespace(relay_body="chaser")])
    with pytest.raises(SourceError, match=r"platform\[1\].rigid_body: expected a SPOT body no "
                       r"other platform uses, got '0'"):
        spot_bodies([SimpleNamespace(relay_body="red"), SimpleNamespace(relay_body="0")])


def test_decoder_nan_time_and_description():
    c = {}
    d = SpotDecoder(c, {1: "black"})
    f = d.feed(answer(math.nan, black=(1.0, 2.0, 3.0)), 5.0, 7)
    assert math.isnan(f.source_time) and [b.name for b in f.bodies] == ["black"]
    assert d.feed(answer(math.nan), 5.0, 7) is not None      # NaN never equals: new
    assert d.feed(b"", 0, 0) is None
    assert c == {"frames": 2, "decode_errors": 1, "unchanged": 0, "repeated": 0}
    # hil's dropout: the time moves on, the platform's values stay: the second repeat
    # in a row is untracked, and so is every one after it until the values change
    tracked = [d.feed(answer(t, black=(0.0, 0.0, 0.0)), 5.0, 7).bodies[0].tracked
               for t in (7.0, 7.002, 7.004)]
    assert tracked == [True, False, False] and c["repeated"] == 3
    f = d.feed(answer(7.006, black=(0.0, 0.0, 1e-9)), 5.0, 7)
    assert f.bodies[0].tracked and c["repeated"] == 3
    assert d.feed(answer(7.008, black=(0.0, 0.0, 1e-9)), 5.0, 7).bodies[0].tracked
    d2 = SpotDecoder.from_description(d.describe())
    assert d2.names == {1: "black"} and d2.lost_after == 2
    # lost_after = 1: the first repeat is a loss; 0: never (values taken as they come)
    for n, want in ((1, [False, False]), (0, [True, True])):
        d3 = SpotDecoder({}, {0: "red"}, lost_after=n)
        d3.feed(answer(1.0, red=(1.0, 1.0, 0.0)), 0.0, 0)
        assert [d3.feed(answer(t, red=(1.0, 1.0, 0.0)), 0.0, 0).bodies[0].tracked
                for t in (1.002, 1.004)] == want
