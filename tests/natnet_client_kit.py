"""The REAL NatNet client library (PyPI natnet, the relay's decoder) as the tests use it
against hil's Motive emulator: unicast on loopback, its frames and model definitions
kept in lists (tests/hil/test_natnet_emulator.py, tests/e2e/test_serve_vendor.py).

A helper module, not a test module (imported by name, tests/ being on sys.path, as
pty_kit is)."""

from __future__ import annotations

import time

import natnet

__all__ = ["Client"]


class Client:
    """``natnet.NatNetClient`` connected to 127.0.0.1:``port`` in unicast mode, its
    threads running; ``frames`` and ``descs`` fill as they come."""

    def __init__(self, port: int, timeout: float = 5.0):
        self.c = natnet.NatNetClient(server_ip_address="127.0.0.1",
                                     local_ip_address="127.0.0.1", command_port=port,
                                     data_port=0, use_multicast=False)
        self.frames, self.descs = [], []
        self.c.on_data_frame_received_event.handlers.append(self.frames.append)
        self.c.on_data_description_received_event.handlers.append(self.descs.append)
        self.c.connect(timeout)
        self.c.run_async()

    @property
    def address(self):
        """The client's command socket: where a unicast server sends its frames."""
        return self.c._NatNetClient__command_socket.getsockname()

    def wait(self, what: list, n: int, timeout: float = 10.0) -> list:
        end = time.monotonic() + timeout
        while len(what) < n and time.monotonic() < end:
            time.sleep(0.002)
        assert len(what) >= n, (len(what), n)
        return what

    def close(self) -> None:
        self.c.shutdown()
