"""sd_notify never blocks the daemon's event loop: a notify socket nobody reads fills
up (a unix datagram socket queues net.unix.max_dgram_qlen datagrams, 10 by default),
and then notifications are dropped, not waited for."""

from __future__ import annotations

import socket
import threading

from flightsw.service import sdnotify


def test_a_notify_socket_nobody_reads_drops_instead_of_blocking(tmp_path, monkeypatch):
    path = str(tmp_path / "notify")
    reader = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    reader.bind(path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    sent: list[bool] = []

    def send_many():
        for _ in range(50):
            sent.append(sdnotify.notify("WATCHDOG=1"))

    t = threading.Thread(target=send_many, daemon=True)
    t.start()
    t.join(30)          # not a timing assertion: without MSG_DONTWAIT it never returns
    try:
        assert not t.is_alive(), f"notify blocked after {len(sent)} datagrams"
        assert len(sent) == 50
        assert sent[0] is True and sent[-1] is False      # queued, then dropped
        queued = sent.count(True)
        # what was queued is what the reader gets, each datagram whole
        reader.setblocking(False)
        got = []
        while True:
            try:
                got.append(reader.recv(64))
            except BlockingIOError:
                break
        assert got == [b"WATCHDOG=1"] * queued
    finally:
        reader.close()


def test_outside_systemd_nothing_is_sent(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sdnotify.notify("READY=1") is False
