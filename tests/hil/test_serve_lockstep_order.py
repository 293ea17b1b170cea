"""The lockstep shim's order per tick (hil.wire.serve.Shim._lockstep, its own code on
a stand-in board, plant and relay): the next tick's pose goes out before this tick is
recorded (the record is off the round trip), every tick answered is recorded once,
and a pose send that fails still leaves the tick just flown on record."""

from __future__ import annotations

import types

import numpy as np
import pytest

from hil.wire.serve import Shim


def _shim(events, fail_at=None):
    board = types.SimpleNamespace(frames=0)

    class Relay:
        calls = 0

        def send(self, t, x, y, th):
            Relay.calls += 1
            if Relay.calls == fail_at:
                raise OSError(101, "Network is unreachable")
            events.append(("send", round(t / 0.002)))
            return True

        def in_dropout(self, t):
            return round(t / 0.002) == 2           # tick 2's pose is untracked

    def wait_answer(before, t, resend, timeout=None):
        assert board.frames == before              # counted before its pose went out
        board.frames += 1
        # (the first wait, with its own time-out, is for the flight's closed frame)
        events.append(("start",) if timeout is not None else ("answer", round(t / 0.002)))
        return True

    def record(rec, values, k, t, sent, tracked):
        events.append(("record", k, round(t / 0.002), sent, tracked))

    plant = types.SimpleNamespace(state=[0.0] * 6,
                                  step=lambda t, dt: events.append(("step", round(t / 0.002))))
    return types.SimpleNamespace(board=board, plant=plant, dt=0.002, relay=Relay(),
                                 _stop=False, start_timeout=1.0, _wait_answer=wait_answer,
                                 _apply_board=lambda: None, alive=lambda: True, ticks=0,
                                 _record=record)


def test_the_next_pose_goes_out_before_the_tick_is_recorded():
    events = []
    s = _shim(events)
    k, ended = Shim._lockstep(s, 4, np.zeros((4, 3)), None, None)
    assert (k, ended, s.ticks) == (4, "duration", 4)
    assert events == [
        ("start",), ("send", 0), ("answer", 0), ("step", 0),
        ("send", 1), ("record", 0, 0, True, True), ("answer", 1), ("step", 1),
        ("send", 2), ("record", 1, 1, True, True), ("answer", 2), ("step", 2),
        ("send", 3), ("record", 2, 2, True, False), ("answer", 3), ("step", 3),
        ("record", 3, 3, True, True)]                 # no pose beyond the last tick


def test_a_failed_send_leaves_the_tick_flown_on_record():
    events = []
    s = _shim(events, fail_at=3)                      # tick 2's pose
    with pytest.raises(OSError, match="unreachable"):
        Shim._lockstep(s, 10, np.zeros((10, 3)), None, None)
    assert events[:2] == [("start",), ("send", 0)]
    assert [e[1] for e in events if e[0] == "record"] == [0, 1]
    assert [e[1] for e in events if e[0] == "step"] == [0, 1] and s.ticks == 2
