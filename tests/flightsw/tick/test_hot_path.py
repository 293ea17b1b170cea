"""PIPE-3: the tick allocates nothing (tracemalloc) and the GC stays out of a run.

These tests enforce the hot-path rules (flightsw/tick/record.py, "the hot path"): nothing
made per tick, not even a tuple from a free list (flightsw/host/allocprobe.py empties them, so
that whatever a tick makes is seen, to the byte, with no slack against an empty
function); the sensitivity tests show that the probe catches each kind of object a
tick could make by mistake.

Allocation is deterministic, so it is asserted; time is not.
"""

from __future__ import annotations

import array
import gc
import math
import tracemalloc

import pytest

from flightsw.host.allocprobe import AllocProbe
from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import LockstepPoses, PoseSourceBase
from flightsw.host.rt import gc_paused

N = 10_000


def _poses(n):
    xs, ys, ths, ts = [], [], [], []
    for k in range(n):
        t = k * 0.002
        phi = -math.pi / 2 + 2 * math.pi * t / 180.0
        ts.append(t)
        # 3 mm outside the circle plus a wobble, so every branch of the kernels runs
        r = 0.803 + 0.002 * math.sin(7 * t)
        xs.append(1.752 + r * math.cos(phi))
        ys.append(1.206 + r * math.sin(phi))
        ths.append(math.remainder(phi + math.pi + 0.05 * math.sin(3 * t), 2 * math.pi))
    return ts, xs, ys, ths


class ReplayPoses(PoseSourceBase):
    """A pose source that replays prepared poses, one per poll, allocating nothing:
    rows are ``array('d')`` made beforehand and walked with one iterator."""

    def __init__(self, rows):
        self._rows = rows
        self._it = iter(rows)

    def rewind(self, start: int) -> None:
        self._it = iter(self._rows[start:])

    def poll(self, out) -> None:
        row = next(self._it)
        out[0] = 1.0
        out[1] = row[0]
        out[2] = row[1]
        out[3] = row[2]
        out[4] = row[3]
        out[5] = row[4]
        out[6] = 1.0


def _peak(fn, times, settle) -> int:
    """tracemalloc's peak above the start while ``fn(t)`` runs for every t in
    ``times``, after ``fn`` has run for every t in ``settle`` under tracing.

    The harness allocates nothing per call (one list iterator for the whole loop), so
    a single transient object inside ``fn`` raises the peak.
    """
    tracemalloc.start()
    try:
        for t in settle:
            fn(t)
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        for t in times:
            fn(t)
        return tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("controller", ["pd", "sac"])
def test_tick_peak_is_no_higher_than_an_empty_function(cfg, controller):
    ts, xs, ys, ths = _poses(2000 + N)
    rows = [array.array("d", (k + 1, ts[k], xs[k], ys[k], ths[k])) for k in range(len(ts))]
    poses = ReplayPoses(rows)
    p = Pipeline(cfg, poses, controller=controller)
    for t in ts[:1500]:   # warm-up: the run starts, SAC adapts, caches fill
        p.tick(t)
    settle, timed = ts[1500:1800], ts[1800:1800 + N]

    def empty(t):
        pass

    with gc_paused():
        base = _peak(empty, timed, settle)
        poses.rewind(1500)
        peak = _peak(p.tick, timed, settle)
    assert peak <= base, (peak, base)
    # and the tick did real work in that time
    assert p.values[p.layout.index["pose_accepted"]] == 1800 + N


@pytest.mark.parametrize("controller", ["pd", "sac"])
def test_a_tick_makes_nothing_not_even_a_tuple_with_no_slack(cfg, controller):
    """The zero-slack probe (flightsw/host/allocprobe.py): every tick's (kept, dropped) bytes
    no higher than an empty function's, with the free lists of tuples, dicts and
    lists emptied before each, over 10,000 ticks."""
    ts, xs, ys, ths = _poses(2000 + N)
    rows = [array.array("d", (k + 1, ts[k], xs[k], ys[k], ths[k])) for k in range(len(ts))]
    poses = ReplayPoses(rows)
    p = Pipeline(cfg, poses, controller=controller)
    for t in ts[:1800]:
        p.tick(t)
    probe = AllocProbe()
    timed = ts[1800:1800 + N]
    with gc_paused():
        base = probe.baseline(timed)
        seen = probe.run(p.tick, timed)
    assert AllocProbe.within(seen, base), (sorted(seen)[-3:], sorted(base))
    assert p.values[p.layout.index["pose_accepted"]] == 1800 + N


class _Obj:
    x = 1.5
    y = 2.5
    buf = [0.0] * 4

    def method(self):
        pass


_o = _Obj()
_ST = __import__("struct").Struct("<dd")
_B = bytearray(16)
LEAKS = {
    "a 2-tuple": lambda t: (_o.x, _o.y),
    "a 1-tuple": lambda t: (_o.x,),
    "tuple unpacking of a call": lambda t: divmod(t, 7.0),
    "a small list": lambda t: [_o.x, _o.y],
    "an empty list": lambda t: [],
    "a dict": lambda t: {"t": t},
    "an int above 256": lambda t: 1000 + int(t),
    "struct.unpack": lambda t: _ST.unpack_from(_B, 0),
    "an f-string": lambda t: f"{t}",
    "a bound method": lambda t: _o.method,
    "a closure": lambda t: (lambda: t),
}


@pytest.mark.parametrize("leak", LEAKS)
def test_the_probe_sees_every_kind_of_transient_object(leak):
    """Mutation testing found that a tuple or a small list made per tick slipped under
    "peak <= base": each kind of object is caught here, in every call."""
    fn = LEAKS[leak]
    args = [float(k) for k in range(300)]
    probe = AllocProbe()
    with gc_paused():
        base = probe.baseline(args)
        seen = probe.run(fn, args)
    assert not AllocProbe.within(seen, base), (leak, seen, base)
    # ... and not by chance: every single call shows it
    kept = max(k for k, _ in base)
    dropped = max(d for _, d in base)
    assert all(k > kept or d > dropped for k, d in seen), (leak, sorted(seen)[:3], base)


def test_the_probe_sees_nothing_in_float_arithmetic_on_prepared_buffers():
    def clean(t):
        b = _o.buf
        b[0] = t * 2.0
        b[1] = b[0] + _o.x
        b[2] = b[1] if b[1] > b[0] else b[0]

    args = [float(k) for k in range(300)]
    probe = AllocProbe()
    with gc_paused():
        assert AllocProbe.within(probe.run(clean, args), probe.baseline(args))


def test_the_harness_sees_one_transient_object(cfg):
    """The measurement is sensitive: a tick that makes one int > 256 is caught."""
    ts, xs, ys, ths = _poses(600)
    rows = [array.array("d", (k + 1, ts[k], xs[k], ys[k], ths[k])) for k in range(len(ts))]
    poses = ReplayPoses(rows)
    p = Pipeline(cfg, poses)
    for t in ts[:300]:
        p.tick(t)
    real = p._s_guidance

    def leaky(t):
        real(t)
        return 1000 + int(t)       # one transient int object

    p._s_guidance = leaky

    def empty(t):
        pass

    with gc_paused():
        base = _peak(empty, ts[400:600], ts[300:400])
        poses.rewind(300)
        peak = _peak(p.tick, ts[400:600], ts[300:400])
    assert peak > base


def test_tick_with_saturation_and_bad_poses_allocates_nothing(cfg):
    """The rare paths too: saturated allocation, missing, repeated, NaN poses."""
    poses = LockstepPoses()
    p = Pipeline(cfg, poses, controller="sac")
    nan = float("nan")

    def feed(k):
        t = k * 0.002
        m = k % 10
        if m == 3:
            return t           # missing
        if m == 5:
            poses.put(k, t, nan, 0.0, 0.0)   # non-finite
        elif m == 7:
            poses.put(1, t, 1.0, 1.0, 0.0)   # repeated (old sequence)
        else:
            # far from the circle: the force saturates
            poses.put(k + 10, t, 1.0 + 0.001 * math.sin(k), 0.5, 0.2 * math.sin(0.01 * k))
        return t

    for k in range(1, 2000):
        p.tick(feed(k))

    def empty(t):
        pass

    def loop(fn, start):
        ks = list(range(start - 200, start + N))   # made before tracing starts
        tracemalloc.start()
        try:
            for k in ks[:200]:
                fn(feed(k))
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            for k in ks[200:]:
                fn(feed(k))
            return tracemalloc.get_traced_memory()[1] - before
        finally:
            tracemalloc.stop()

    with gc_paused():
        base = loop(empty, 2200)
        peak = loop(p.tick, 2400)
    assert peak <= base, (peak, base)
    i = p.layout.index
    assert p.values[i["sat_force"]] > 1000
    assert p.values[i["pose_invalid"]] > 1000 and p.values[i["pose_repeated"]] > 1000
    assert p.values[i["pose_missing"]] > 1000


def test_gc_does_not_run_during_a_simulated_run(cfg, monkeypatch):
    """RUN-3 (hil.lockstep.runner): no collection while the runner's loop runs, with a
    threshold low enough that any container it made would trigger one."""
    import contextlib

    import hil.lockstep.runner
    from hil.model.scenario import builtin_scenarios

    inside = []
    events = []
    real = hil.lockstep.runner.gc_paused

    @contextlib.contextmanager
    def marked():
        with real():
            inside.append(True)        # after its explicit collect
            try:
                yield
            finally:
                inside.append(False)

    def watch(phase, info):
        if inside and inside[-1]:
            events.append((phase, info.get("generation")))

    monkeypatch.setattr(hil.lockstep.runner, "gc_paused", marked)
    # A low threshold makes collections likely if the loop created containers.
    old = gc.get_threshold()
    gc.set_threshold(10, 1, 1)
    gc.callbacks.append(watch)
    try:
        res = hil.lockstep.runner.run_scenario(cfg, builtin_scenarios()["nominal"], "sac",
                                      duration_s=20.0)
    finally:
        gc.callbacks.remove(watch)
        gc.set_threshold(*old)
    assert inside == [True, False]
    assert events == []
    assert gc.isenabled()
    assert len(res.t) == 10_000


def test_gc_paused_restores_state():
    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0
    gc.disable()
    try:
        with gc_paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_tick_with_udp_poses_and_real_valves_allocates_nothing(cfg, tmp_path):
    """The issue's extension: pose in over a real UDP socket, valves out over a real
    pseudo-terminal (serial board) and a real UDP socket, telemetry to a live socket and
    the log: the tick's peak is no higher than an empty function's."""
    import os
    import socket
    import threading
    import time
    import tty

    from flightsw.io.actuators.serial_board import SerialValves
    from flightsw.io.actuators.udp import UdpValves
    from flightsw.config import with_overrides
    from flightsw.io.posein import UdpPoseSource
    from flightsw.tick.record import RecordLayout
    from flightsw.io.telemetry import LiveStream, LogWriter, Telemetry
    from flightsw.wire import pack_pose

    master, slave = os.openpty()
    tty.setraw(master)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    c = with_overrides(cfg, **{
        "pose.bind": "127.0.0.1", "pose.port": 29431, "pose.allow": ["127.0.0.1"],
        "actuator.serial.device": os.ttyname(slave), "actuator.serial.framing": "checked",
        "actuator.serial.rate_hz": 250.0, "actuator.udp.host": "127.0.0.1",
        "actuator.udp.port": sink.getsockname()[1]})
    layout = RecordLayout(8)
    poses = UdpPoseSource(c.pose, lambda: 0.0)
    assert poses.filtering == "kernel"
    stop = threading.Event()

    board = [bytearray(256)]

    def drain_master():
        # The board reads whatever comes. tracemalloc sees this thread too, so it
        # allocates nothing either: blocking reads into one buffer, counts <= 256.
        while not stop.is_set():
            try:
                os.readv(master, board)
            except OSError:        # the slave side closed: the test is over
                return

    reader = threading.Thread(target=drain_master, daemon=True)
    reader.start()
    for valves in (SerialValves(c.actuator.serial, 8, 500.0), UdpValves(c.actuator.udp, 8, 500.0)):
        log = LogWriter(tmp_path / f"{type(valves).__name__}.fswlog", layout, {},
                        block_records=250, ring=32)
        gate, waiting = threading.Event(), threading.Event()
        real = log._write_block

        def gated(i, fd, real=real, gate=gate, waiting=waiting):
            waiting.set()
            gate.wait(60.0)       # the writer thread waits here while we measure (bounded)
            real(i, fd)

        log._write_block = gated
        telemetry = Telemetry(LiveStream(layout, "127.0.0.1", sink.getsockname()[1], 50.0,
                                         500.0), log)
        p = Pipeline(c, poses, valves, telemetry, controller="sac")
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        n = 3000
        packets = []
        for k in range(n):
            t = k * 0.002
            phi = -math.pi / 2 + 2 * math.pi * t / 180.0
            packets.append(pack_pose(1, k + 1, t, 1.752 + 0.803 * math.cos(phi),
                                     1.206 + 0.803 * math.sin(phi),
                                     math.remainder(phi + math.pi, 2 * math.pi)))
        times = [k * 0.002 for k in range(n)]
        address = poses.address
        send = tx.sendto

        def one(k, tick):
            send(packets[k], address)
            # the datagram is on loopback before the tick looks
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            tick(times[k])
            return tracemalloc.get_traced_memory()[1] - before

        def empty(t):
            pass

        ks = list(range(n))
        for k in ks[:1000]:
            send(packets[k], address)
            p.tick(times[k])
        # tracemalloc sees every thread: the log writer must already be parked at the
        # gate (entering it allocates a lock) before the measurement starts
        assert waiting.wait(5.0)
        time.sleep(0.05)          # ... and blocked in it
        with gc_paused():
            tracemalloc.start()
            try:
                for k in ks[1000:1400]:      # settle under tracing, not measured
                    send(packets[k], address)
                    p.tick(times[k])
                worst_empty = max(one(k, empty) for k in ks[1400:1500])
                p.tick(times[1499])          # take the datagrams the empty run left
                worst = 0
                for k in ks[1500:]:
                    worst = max(worst, one(k, p.tick))
            finally:
                tracemalloc.stop()
        assert worst <= worst_empty, (type(valves).__name__, worst, worst_empty)
        i = p.layout.index
        assert p.values[i["rx_accepted"]] >= n - 200
        assert valves.counters[0] > 100 and valves.counters[2] == 0
        gate.set()
        valves.close()
        telemetry.close()
    stop.set()
    os.close(slave)
    reader.join(timeout=5)
    poses.close()
    os.close(master)
    sink.close()


@pytest.mark.parametrize("path", ["kernel", "fallback"])
def test_tick_with_signed_udp_poses_allocates_nothing(cfg, tmp_path, path):
    """POSE-3 with signed packets (issue 11): every tick gets a signed pose over a real
    socket on 127.0.0.1 whose tag is checked (libcrypto), and every 10 ticks a forged
    copy (one tag byte changed: rx_bad_tag), a replay of the same bytes (rx_replayed)
    and an unsigned pose (pose.require_signed: rx_unsigned) arrive beside it. Through
    the kernel's steering (allow-list in the kernel) and the single-socket fallback
    (``kernel_filter=False``, no allow-list: recv_into). Measured both ways: the tick's
    tracemalloc peak is no higher than an empty function's, and the zero-slack probe
    sees nothing made, not even a tuple."""
    import dataclasses
    import os
    import socket

    from flightsw.io.posein import UdpPoseSource
    from flightsw.keyfile import new_key
    from flightsw.wire import pack_pose, pose_key, sign_pose

    link = new_key()
    key_path = tmp_path / "red.key"
    key_path.write_text(link.hex())
    os.chmod(key_path, 0o600)
    pose = dataclasses.replace(
        cfg.pose, bind="127.0.0.1", port=0, key_file=str(key_path), require_signed=True,
        allow=("127.0.0.1",) if path == "kernel" else ())
    poses = UdpPoseSource(pose, lambda: 0.0, kernel_filter=(path == "kernel"),
                          limits=cfg.pose_limits)
    assert poses.steering == (path == "kernel")
    assert poses.filtering == ("kernel" if path == "kernel" else "none")
    assert poses.signing_backend == "libcrypto"
    pk = pose_key(link)
    n = 2000 + 3 * N // 2
    t0 = 1_700_000_000_000_000
    good, extra = [], []
    for k in range(n):
        t = k * 0.002
        phi = -math.pi / 2 + 2 * math.pi * t / 180.0
        plain = pack_pose(1, k + 1, t, 1.752 + 0.803 * math.cos(phi),
                          1.206 + 0.803 * math.sin(phi),
                          math.remainder(phi + math.pi, 2 * math.pi))
        signed = sign_pose(plain, pk, t0 + k)
        # (send's arguments as tuples made here: socket.send takes a tuple, and the
        # probe would see one made per call)
        good.append((signed,))
        m = k % 10
        if m == 3:                      # a forged copy first: its last tag byte
            forged = bytearray(signed)
            forged[71] ^= 0x5A
            extra.append(((bytes(forged),), None))
        elif m == 5:                    # the same bytes again, after the good one
            extra.append((None, (signed,)))
        elif m == 7:                    # unsigned, first
            extra.append(((plain,), None))
        else:
            extra.append((None, None))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.connect(poses.address)           # send(): no address to parse per datagram
    send = tx.send
    p = Pipeline(cfg, poses, controller="sac")
    times = [k * 0.002 for k in range(n)]

    def deliver(k):
        before, after = extra[k]
        if before is not None:
            send(*before)
        send(*good[k])
        if after is not None:
            send(*after)

    def one(k, tick):
        deliver(k)                      # on loopback before the tick looks
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        tick(times[k])
        return tracemalloc.get_traced_memory()[1] - before

    def probed(k):
        deliver(k)
        p.tick(times[k])

    def empty(t):
        pass

    ks = list(range(n))
    sent = []                           # the ranges of ks sent
    try:
        for k in ks[:1500]:
            deliver(k)
            p.tick(times[k])
        with gc_paused():
            tracemalloc.start()
            try:
                for k in ks[1500:1800]:      # settle under tracing, not measured
                    deliver(k)
                    p.tick(times[k])
                worst_empty = max(one(k, empty) for k in ks[1800:1850])
                for _ in range(4):           # take the datagrams the empty run left
                    p.tick(times[1849])
                worst = max(one(k, p.tick) for k in ks[1850:2000])
            finally:
                tracemalloc.stop()
        assert worst <= worst_empty, (path, worst, worst_empty)
        probe = AllocProbe()
        timed = ks[2000:2000 + N]
        with gc_paused():
            base = probe.baseline(timed)
            seen = probe.run(probed, timed)
        assert AllocProbe.within(seen, base), (path, sorted(seen)[-3:], sorted(base))
        sent = ks[:2000 + N]
        # every check really ran: the forged, replayed and unsigned packets all
        # refused and counted, every good one taken (or superseded by a newer one)
        i = p.layout.index
        v = p.values
        assert v[i["rx_bad_tag"]] == sum(1 for k in sent if k % 10 == 3)
        assert v[i["rx_replayed"]] == sum(1 for k in sent if k % 10 == 5)
        assert v[i["rx_unsigned"]] == sum(1 for k in sent if k % 10 == 7)
        assert v[i["rx_datagrams"]] == len(sent) + 3 * len(sent) // 10
        assert v[i["rx_accepted"]] + v[i["rx_superseded"]] == len(sent)
        assert v[i["rx_accepted"]] >= len(sent) - 60
        assert v[i["pose_accepted"]] == v[i["rx_accepted"]]
    finally:
        tx.close()
        poses.close()


@pytest.mark.parametrize("tolerance_m", [0.001, 1.0])
def test_the_hold_and_its_monitor_make_nothing_with_no_slack(cfg, tolerance_m):
    """The hold guidance (its move and, through the monitor, ``arrived``: never with
    1 mm, every tick with 1 m and 90 deg) under the zero-slack probe."""
    from flightsw.config import with_overrides
    from flightsw.tick.safety import State

    c = with_overrides(cfg, **{"guidance.kind": "hold", "guidance.hold_position_m": [1.752, 1.206],
                               "guidance.hold_attitude_deg": 100.0,
                               "guidance.hold_tolerance_m": tolerance_m,
                               "guidance.hold_tolerance_deg": 90.0 if tolerance_m == 1.0 else 1.0,
                               "guidance.hold_settle_s": 600.0})
    m = _monitored_zero_slack(c, "pd", warm=1800, total=2000 + N)
    assert m.state == State.RUNNING
    assert (m.t_arrived is not None) == (tolerance_m == 1.0)


@pytest.mark.parametrize("controller", ["pd", "sac"])
def test_the_tick_with_its_safety_monitor_makes_nothing_with_no_slack(cfg, controller):
    """The monitor runs in every flown tick: the zero-slack probe over ticks past 30 s
    (the steady-state statistics run), with the monitor set."""
    from flightsw.tick.safety import State

    m = _monitored_zero_slack(cfg, controller, warm=15000, total=15000 + N)
    assert m.state == State.RUNNING and m.err_steady_n == N


def _monitored_zero_slack(cfg, controller, warm: int, total: int):
    """A pipeline with its safety monitor set, fed ``total`` replayed poses: ``warm``
    ticks flown, then N under the zero-slack probe (asserted); the monitor back."""
    from flightsw.tick.safety import SafetyMonitor

    ts, xs, ys, ths = _poses(total)
    rows = [array.array("d", (k + 1, ts[k], xs[k], ys[k], ths[k])) for k in range(len(ts))]
    p = Pipeline(cfg, ReplayPoses(rows), controller=controller)
    m = SafetyMonitor(cfg, p, None)
    p.set_monitor(m)
    for t in ts[:warm]:
        p.tick(t)
    probe = AllocProbe()
    timed = ts[warm:warm + N]
    with gc_paused():
        base = probe.baseline(timed)
        seen = probe.run(p.tick, timed)
    assert AllocProbe.within(seen, base), (sorted(seen)[-3:], sorted(base))
    return m
