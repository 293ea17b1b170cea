"""The simulator's UDP servers' one way to open their port (the Motive emulator's
command port, SPOT's server): bound to ``(host, port)`` (port 0: any free), a 0.1 s
timeout so that their serving threads see a close, and a bind failure said in one
line naming the port."""

from __future__ import annotations

import socket

__all__ = ["server_socket"]


def server_socket(host: str, port: int, what: str) -> socket.socket:
    """A UDP socket bound to ``(host, port)``; OSError("WHAT HOST:PORT: why") if not."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"{what} {host}:{port}: {exc.strerror or exc}") from None
    sock.settimeout(0.1)
    return sock
