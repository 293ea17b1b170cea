"""Checked valve frames over UDP (flightsw.wire), for the HIL shim standing in for the
valves. One datagram per frame at ``actuator.udp.rate_hz``; a closed frame goes out at
start-up and three on close. Sending never blocks (a full socket buffer drops the
frame, counted) and never allocates.
"""

from __future__ import annotations

import socket

from flightsw.io.actuators.framed import FramedValves

__all__ = ["UdpValves"]


class UdpValves(FramedValves):
    def __init__(self, cfg, n: int, loop_rate_hz: float):
        super().__init__("checked", n, loop_rate_hz, cfg.rate_hz)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.address = (cfg.host, cfg.port)
        self._sendto = self.sock.sendto
        self._send(self._closed_cmd)

    def _send(self, command) -> None:
        frame = self._frame
        frame.fill(command, command[self.n] >= 0.5)
        try:
            self._sendto(frame.buffer, self.address)
        except BlockingIOError:
            self.counters[1] = self.counters[1] + 1.0
            return
        except OSError:
            self.counters[2] = self.counters[2] + 1.0
            return
        self.counters[0] = self.counters[0] + 1.0

    def _shut_down(self) -> None:
        for _ in range(3):
            self._send(self._closed_cmd)
        self.sock.close()
