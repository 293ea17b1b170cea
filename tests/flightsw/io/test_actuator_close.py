"""close() from another thread while the loop writes (flightsw.io.actuators): the serial
back-end (FramedValves, against a real pseudo-terminal) and the GPIO back-end
(rpi-lgpio's real code on the stand-in lgpio C layer, tests/fake_lgpio).

The tick watchdog calls ``close()`` from its own thread while the loop may be inside
``write()``. What must hold, whatever the interleaving:

- a frame (or duty change) in flight when close() comes is finished before the valves
  are closed, so the closing frames (the low pins) are the last thing sent (the
  ``_busy`` lock);
- a write that takes the lock after close() began sends nothing (the ``_closed``
  check under the lock);
- a second close() waits until the first is done (the ``_closing`` lock);
- nothing is sent by a write after close().

Each interleaving is forced, not left to chance: the back-end's transport (its
``os.write``, lgpio's ``tx_pwm``) and its locks are wrapped so that a thread stops at
a known point until the other has reached another. A lock stand-in (:class:`Gate`)
records when a bounded wait found it held, and lets that wait last long enough for
the write in flight to finish (what the 50 ms bound is for). No time is asserted;
the waits only keep a broken back-end from hanging the suite.
"""

from __future__ import annotations

import array
import binascii
import os
import struct
import sys
import threading
import time
import tty
from pathlib import Path

import pytest

from flightsw.io.actuators import make_actuator
from flightsw.io.actuators.serial_board import SerialValves
from flightsw.config import default_config, with_overrides

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))   # tests/, for gpio_kit

from pty_kit import read_all  # noqa: E402
from gpio_kit import (ALL_GPIOS, VALVE_GPIOS, close_sequence, is_low, last_call,
                      stand_in_lgpio)  # noqa: E402

N = 8
LOOP_HZ = 500.0
LIMIT = 10.0          # the longest any thread here is held: a broken back-end fails


def wait_any(events, limit: float = LIMIT) -> bool:
    """Wait until one of ``events`` is set (at most ``limit``)."""
    deadline = time.monotonic() + limit
    while not any(e.is_set() for e in events):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.0005)
    return True


class Gate:
    """A stand-in for a ``threading.Lock`` that says how it is used.

    - ``acquire(False)`` (a write): when it gets the lock, ``on_take()`` runs first
      (the test holds the writer there, lock in hand);
    - ``acquire(timeout=...)`` (close's bounded wait for a write in flight): if the
      lock is held, ``waited`` is set and the wait is made long enough for the holder
      to finish (a write in flight finishes within the bound);
    - ``with`` (the closing lock): if it is held, ``waited`` is set, then it waits.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self.waited = threading.Event()
        self.on_take = None

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        if self._lock.acquire(False):
            if not blocking and self.on_take is not None:
                self.on_take()
            return True
        if not blocking:
            return False
        self.waited.set()
        return self._lock.acquire(timeout=LIMIT)

    def release(self) -> None:
        self._lock.release()

    def locked(self) -> bool:
        return self._lock.locked()

    def __enter__(self):
        if not self.acquire(timeout=LIMIT):
            raise AssertionError("the lock was never released")
        return self

    def __exit__(self, *exc):
        self.release()


def run_threads(*fns):
    """Start each of ``fns`` in a thread, in order, each once the previous one's
    ``ready`` event (the second item of a pair) is set; join them all."""
    threads = []
    for fn, ready in fns:
        t = threading.Thread(target=fn, daemon=True)
        t.start()
        threads.append(t)
        if ready is not None:
            assert ready.wait(LIMIT), f"{fn.__name__} never got where the test holds it"
    for t in threads:
        t.join(3 * LIMIT)
        assert not t.is_alive(), "a thread did not return"


def watch_shut_down(v, events: list, hold=None):
    """Wrap ``v._shut_down`` (the instance's): record each call's start and end in
    ``events``; ``hold(n)`` runs before the n-th call does its work. Returns the
    event set when the first call has ended."""
    real = v._shut_down
    done = threading.Event()
    calls = [0]

    def shut_down():
        calls[0] += 1
        n = calls[0]
        events.append(("shut_down", n))
        if hold is not None:
            hold(n)
        try:
            real()
        finally:
            events.append(("shut_down_done", n))
            done.set()

    v._shut_down = shut_down
    return done


# ----------------------------------------------------------------------------------
# The serial back-end on a pseudo-terminal


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    state = {"master": master, "path": os.ttyname(slave), "valves": []}
    yield state
    for v in state["valves"]:
        try:
            v.close()
        except Exception:
            pass
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


SIZE = {"spot": 37, "checked": 44}
CLOSED = [0.0] * N
DUTIES = [12.5, 25.0, 37.5, 50.0, 62.5, 75.0, 87.5, 100.0]      # exact in float32


def frame(framing: str, duties, air: bool, seq: int) -> bytes:
    """A frame by hand (flightsw/wire.py)."""
    if framing == "spot":
        return b"\xaa" + struct.pack("<9f", *duties, 1.0 if air else 0.0)
    body = struct.pack(f"<BBH{len(duties)}ff", 1, len(duties), seq % 65536, *duties,
                       1.0 if air else 0.0)
    return b"\xa5\x5a" + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


def closed_frames(framing: str, first_seq: int) -> bytes:
    return b"".join(frame(framing, CLOSED, False, s) for s in range(first_seq, first_seq + 3))


def open_serial(pty_pair, framing: str) -> SerialValves:
    cfg = with_overrides(default_config(), **{"actuator.serial.device": pty_pair["path"],
                                              "actuator.serial.framing": framing})
    v = SerialValves(cfg.actuator.serial, n=N, loop_rate_hz=LOOP_HZ)
    pty_pair["valves"].append(v)
    # the closed frame of the start, and the first write() sends (decimation)
    assert read_all(pty_pair["master"], quiet=0.2) == frame(framing, CLOSED, False, 0)
    assert v._count == v._every - 1
    return v


def command(duties=DUTIES, air=1.0):
    c = array.array("d", bytes(8 * (N + 1)))
    c[:N] = array.array("d", duties)
    c[N] = air
    return c


def assert_nothing_after_close(v, master: int, sent: float) -> None:
    for k in range(10):
        v.write(command([float(k)] * N))
    assert read_all(master, quiet=0.05) == b""
    assert list(v.counters) == [sent, 0.0, 0.0]


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_serial_close_waits_for_the_frame_in_flight_then_closes_every_valve(pty_pair,
                                                                            framing):
    """The loop is inside ``os.write`` of an open frame when close() comes from another
    thread: the frame goes out whole, then the three closed frames, the port closed;
    nothing of the write comes after them. Without ``_busy`` (on either side) the
    port is shut under the writer, whose frame then fails (counted) or lands last."""
    v = open_serial(pty_pair, framing)
    m = pty_pair["master"]
    busy = v._busy = Gate()
    events: list = []
    shut = watch_shut_down(v, events)
    in_write = threading.Event()
    real_write = v._write

    def held_write(fd, data):
        in_write.set()
        # in flight until close waits for it (or has shut the port without waiting)
        wait_any([busy.waited, shut])
        events.append(("frame", bytes(data)))
        return real_write(fd, data)

    v._write = held_write
    cmd = command()
    run_threads((lambda: v.write(cmd), in_write), (v.close, None))
    v._write = real_write
    sent = frame(framing, DUTIES, True, 1)
    assert events == [("frame", sent), ("shut_down", 1), ("shut_down_done", 1)]
    assert list(v.counters) == [5.0, 0.0, 0.0]          # start, the frame, 3 closed
    # On the wire: the closed frames last. (The frame before them was written whole,
    # but close's tcflush may discard what the pty had not passed on yet: stale
    # commands are dropped on purpose. Whatever of it is left comes before them.)
    data = read_all(m, quiet=0.2)
    closed = closed_frames(framing, 2)
    assert data.endswith(closed) and sent.startswith(data[:-len(closed)]), data
    assert not v.port.is_open
    assert_nothing_after_close(v, m, 5.0)


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_serial_a_write_taking_the_lock_after_close_began_sends_nothing(pty_pair, framing):
    """The write has passed its first ``_closed`` check and holds ``_busy`` when close()
    begins: it must look again under the lock and send nothing; the closed frames are
    all that follows the start."""
    v = open_serial(pty_pair, framing)
    m = pty_pair["master"]
    busy = v._busy = Gate()
    holding = threading.Event()

    def hold():                 # the writer, lock in hand, until close waits for it
        holding.set()
        wait_any([busy.waited])

    busy.on_take = hold
    events: list = []
    watch_shut_down(v, events)
    real_write = v._write

    def write(fd, data):
        events.append(("frame", bytes(data)))
        return real_write(fd, data)

    v._write = write
    cmd = command()
    run_threads((lambda: v.write(cmd), holding), (v.close, None))
    v._write = real_write
    assert busy.waited.is_set()
    assert events == [("shut_down", 1), ("shut_down_done", 1)]     # no frame written
    assert list(v.counters) == [4.0, 0.0, 0.0]
    assert read_all(m, quiet=0.2) == closed_frames(framing, 1)
    assert not v.port.is_open
    assert_nothing_after_close(v, m, 4.0)


@pytest.mark.parametrize("framing", ["spot", "checked"])
def test_serial_a_second_close_waits_for_the_first(pty_pair, framing):
    """Two closes at once (the watchdog's and the loop's own): the second returns only
    once the first has closed everything, and does not close again: three closed
    frames, once."""
    v = open_serial(pty_pair, framing)
    m = pty_pair["master"]
    closing = v._closing = Gate()
    events: list = []
    first_in, second_in = threading.Event(), threading.Event()

    def hold(n):
        if n == 1:
            first_in.set()
            wait_any([closing.waited, second_in])   # the second close is under way
        else:
            second_in.set()

    watch_shut_down(v, events, hold)

    def second():
        v.close()
        events.append("second returned")

    run_threads((v.close, first_in), (second, None))
    assert events == [("shut_down", 1), ("shut_down_done", 1), "second returned"]
    assert closing.waited.is_set()                      # (the second did wait)
    assert list(v.counters) == [4.0, 0.0, 0.0]
    assert read_all(m, quiet=0.2) == closed_frames(framing, 1)
    assert not v.port.is_open
    assert_nothing_after_close(v, m, 4.0)


# ----------------------------------------------------------------------------------
# The GPIO back-end: rpi-lgpio's real code, the lgpio C layer stood in for


@pytest.fixture
def lgpio(monkeypatch):
    """A new stand-in lgpio in sys.modules["lgpio"] and no cached RPi.GPIO, so that
    GpioValves' ``import RPi.GPIO`` runs rpi-lgpio's real module against it (as in
    tests/flightsw/io/test_gpio.py)."""
    yield from stand_in_lgpio(monkeypatch)


@pytest.fixture
def gpio(lgpio, cfg):
    assert cfg.actuator.kind == "gpio" and cfg.actuator.pwm_hz == 5.0
    v = make_actuator(cfg)
    assert type(v).__name__ == "GpioValves" and v.GPIO.lgpio is lgpio
    yield v
    v.close()


OPEN_CALLS = [("tx_pwm", g, 5.0, d) for g, d in zip(VALVE_GPIOS, DUTIES)] + [
    ("gpio_write", 5, 1)]


def assert_all_low(lgpio) -> None:
    for g in ALL_GPIOS:
        assert is_low(last_call(lgpio.CALLS, g)), g


def assert_gpio_nothing_after_close(v, lgpio) -> None:
    mark = len(lgpio.CALLS)
    for k in range(1, 5):
        v.write(command([10.0 * k] * N, air=1.0))
    assert lgpio.CALLS[mark:] == []


def test_gpio_close_waits_for_the_write_in_flight_then_drives_every_pin_low(gpio, lgpio):
    """The loop is inside lgpio's ``tx_pwm`` of the first valve when close() comes:
    the write finishes (every duty and the air bearing), then the whole close
    sequence; every output's last call is low. Without ``_busy`` the pins are driven
    low under the writer, which then opens a valve and the air bearing after them."""
    v = gpio
    busy = v._busy = Gate()
    events: list = []
    shut = watch_shut_down(v, events)
    in_write = threading.Event()
    real_tx = lgpio.tx_pwm
    armed = [True]

    def held_tx(handle, g, freq, duty, *rest):
        if armed[0] and duty > 0.0:
            armed[0] = False
            in_write.set()
            wait_any([busy.waited, shut])
        return real_tx(handle, g, freq, duty, *rest)

    lgpio.tx_pwm = held_tx
    mark = len(lgpio.CALLS)
    cmd = command()
    run_threads((lambda: v.write(cmd), in_write), (v.close, None))
    lgpio.tx_pwm = real_tx
    assert lgpio.CALLS[mark:] == OPEN_CALLS + close_sequence()
    assert events == [("shut_down", 1), ("shut_down_done", 1)]
    assert list(v.counters) == [8.0, 0.0, 0.0]
    assert_all_low(lgpio)
    assert_gpio_nothing_after_close(v, lgpio)


def test_gpio_a_write_taking_the_lock_after_close_began_sends_nothing(gpio, lgpio):
    v = gpio
    busy = v._busy = Gate()
    holding = threading.Event()

    def hold():
        holding.set()
        wait_any([busy.waited])

    busy.on_take = hold
    mark = len(lgpio.CALLS)
    cmd = command()
    run_threads((lambda: v.write(cmd), holding), (v.close, None))
    assert busy.waited.is_set()
    assert lgpio.CALLS[mark:] == close_sequence()
    assert list(v.counters) == [0.0, 0.0, 0.0]
    assert_all_low(lgpio)
    assert_gpio_nothing_after_close(v, lgpio)


def test_gpio_a_second_close_waits_for_the_first_then_drives_low_again(gpio, lgpio):
    """The second close() starts while the first is driving the pins low: it waits,
    then drives every pin low once more; the two close sequences never interleave."""
    v = gpio
    v.write(command())
    mark = len(lgpio.CALLS)
    closing = v._closing = Gate()
    events: list = []
    first_in, second_in = threading.Event(), threading.Event()

    def hold(n):
        if n == 1:
            first_in.set()
            wait_any([closing.waited, second_in])
        else:
            second_in.set()

    watch_shut_down(v, events, hold)

    def second():
        v.close()
        events.append("second returned")

    run_threads((v.close, first_in), (second, None))
    assert events == [("shut_down", 1), ("shut_down_done", 1), ("shut_down", 2),
                      ("shut_down_done", 2), "second returned"]
    assert closing.waited.is_set()                      # (the second did wait)
    assert lgpio.CALLS[mark:] == close_sequence() * 2
    assert_all_low(lgpio)
    assert_gpio_nothing_after_close(v, lgpio)
