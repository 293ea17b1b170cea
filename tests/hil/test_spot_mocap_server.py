"""hil's SPOT motion-capture server (hil.wire.spot_server, hil.wire.vendor.SpotRelay):
the answer's bytes for each request (13 float64 LE: time, red x y theta, black x y
theta, six arm joints), the platform as red or black, requests refused and counted,
a dropout's answer (the time moves on, the pose does not)."""

from __future__ import annotations

import socket
import struct

import pytest

from hil.wire.spot_server import SpotServer, spot_index
from hil.wire.vendor import SpotRelay


def ask(port: int, request: bytes = b"\x01") -> bytes | None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(0.5)
    try:
        s.sendto(request, ("127.0.0.1", port))
        try:
            return s.recv(4096)
        except socket.timeout:
            return None
    finally:
        s.close()


def test_the_answer_bytes():
    srv = SpotServer("127.0.0.1", 0, index=0, other=(0.5, 0.25, -1.0))
    try:
        port = srv.address[1]
        assert ask(port) is None                          # no frame yet: no answer
        srv.set(1.25, 1.0, 2.0, 0.5)
        want = struct.pack("<13d", 1.25, 1.0, 2.0, 0.5, 0.5, 0.25, -1.0, *[0.0] * 6)
        assert ask(port) == want
        assert ask(port, b"x" * 64) == want                 # any 1..64 bytes
        assert ask(port, b"") is None and ask(port, b"x" * 65) is None
        assert srv.counters == {"requests": 3, "answers": 2, "unanswered": 1,
                                "bad_requests": 2, "send_errors": 0}
    finally:
        srv.close()


def test_black_and_the_names():
    assert [spot_index(n) for n in ("red", "0", "Black", "1", "platform")] == [0, 0, 1, 1, 0]
    with pytest.raises(ValueError, match="--rigid-body: expected 'red'"):
        spot_index("blue")
    srv = SpotServer("127.0.0.1", 0, index=1)
    try:
        srv.set(0.5, 3.0, 4.0, -0.25)
        assert ask(srv.address[1]) == struct.pack("<13d", 0.5, 0, 0, 0, 3.0, 4.0, -0.25,
                                                  *[0.0] * 6)
    finally:
        srv.close()


def test_a_dropout_and_a_loss_keep_the_pose_and_move_the_time():
    r = SpotRelay("127.0.0.1", 0, index=0, lose_at=0.008)
    r.set_imperfections(dropouts=[(0.002, 0.002)], period_s=0.002)
    try:
        got = []
        for k in range(6):
            r.send(0.002 * k, 1.0 + k, 2.0, 0.1 * k)
            got.append(struct.unpack("<13d", ask(r.address[1]))[:4])
        assert got == [(0.0, 1.0, 2.0, 0.0), (0.002, 1.0, 2.0, 0.0),
                       (0.004, 3.0, 2.0, 0.2), (0.006, 4.0, 2.0, 0.30000000000000004),
                       (0.008, 4.0, 2.0, 0.30000000000000004),
                       (0.01, 4.0, 2.0, 0.30000000000000004)]
        assert (r.sent, r.untracked) == (6, 3)
    finally:
        r.close()
