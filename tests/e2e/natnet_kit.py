"""A small NatNet server in the manner of OptiTrack Motive, for the relay's tests
(tests/e2e/test_relay_natnet.py, tests/e2e/test_ground_relay.py), written from the
NatNet protocol (the SDK's packet layout), not from the relay's decoder.

Unicast: the command port answers NAT_CONNECT with the server info and
NAT_REQUEST_MODELDEF with the rigid bodies' definitions, ignores keep-alives, and
remembers every client; :meth:`MotiveServer.send_frame` sends a frame of data to each,
at the address its requests came from (as Motive does in unicast). Protocol 3.1 by
default (4.1: the dataset sizes and the assets list).

A helper module, imported by path (the tests' folder first on sys.path).
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

__all__ = ["MotiveServer", "quat_from_table", "mocap_from_table"]

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST_MODELDEF, NAT_MODELDEF = 0, 1, 4, 5
NAT_FRAMEOFDATA, NAT_KEEPALIVE = 7, 10


def _msg(mid: int, payload: bytes) -> bytes:
    return struct.pack("<HH", mid, len(payload)) + payload


class MotiveServer:
    """``bodies``: {id: name} of the model definitions; ``version``: NatNet's."""

    def __init__(self, bodies: dict[int, str], version=(3, 1, 0, 0)):
        self.bodies = dict(bodies)
        self.version = tuple(version)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.clients: list[tuple] = []
        self.requests: list[int] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _v41(self) -> bool:
        return self.version[:2] >= (4, 1)

    def server_info(self) -> bytes:
        return _msg(NAT_SERVERINFO, b"Motive".ljust(256, b"\0") + bytes([3, 1, 0, 0])
                    + bytes(self.version))

    def modeldef(self) -> bytes:
        out = struct.pack("<I", len(self.bodies))
        for bid, name in self.bodies.items():
            d = name.encode() + b"\0" + struct.pack("<II3f", bid, 0xFFFFFFFF, 0, 0, 0)
            if self.version[:2] >= (4, 2):
                d += struct.pack("<4f", 0, 0, 0, 1)
            d += struct.pack("<I", 0)                   # no markers
            out += struct.pack("<I", 1) + (struct.pack("<I", len(d)) if self._v41() else b"") + d
        return _msg(NAT_MODELDEF, out)

    def frame(self, number: int, timestamp: float, rigid_bodies, models_changed=False) -> bytes:
        """``rigid_bodies``: [(id, (x, y, z), (qx, qy, qz, qw), tracking_valid)]."""
        def lst(count: int, body: bytes) -> bytes:
            return struct.pack("<I", count) + (struct.pack("<I", len(body)) if self._v41()
                                               else b"") + body
        rbs = b"".join(struct.pack("<I3f4ffH", i, *p, *q, 0.0001, 1 if ok else 0)
                       for i, p, q, ok in rigid_bodies)
        out = struct.pack("<I", number) + lst(0, b"") + lst(0, b"") + lst(len(rigid_bodies), rbs)
        out += lst(0, b"")                              # skeletons
        if self._v41():
            out += lst(0, b"")                          # assets
        out += lst(0, b"") + lst(0, b"") + lst(0, b"")  # labeled markers, plates, devices
        out += struct.pack("<IId", 0, 0, timestamp) + struct.pack("<QQQ", 0, 0, 0)
        out += struct.pack("<H", 2 if models_changed else 0)
        return _msg(NAT_FRAMEOFDATA, out)

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            if len(data) < 4:
                continue
            mid = struct.unpack_from("<H", data)[0]
            self.requests.append(mid)
            if addr not in self.clients:
                self.clients.append(addr)
            if mid == NAT_CONNECT:
                self.sock.sendto(self.server_info(), addr)
            elif mid == NAT_REQUEST_MODELDEF:
                self.sock.sendto(self.modeldef(), addr)

    def send_raw(self, data: bytes) -> None:
        for addr in list(self.clients):
            self.sock.sendto(data, addr)

    def send_frame(self, number: int, timestamp: float, rigid_bodies, **kw) -> None:
        self.send_raw(self.frame(number, timestamp, rigid_bodies, **kw))

    def wait_client(self, timeout: float = 20.0) -> None:
        """Until a client has asked for the model definitions (it is then streaming)."""
        end = time.monotonic() + timeout
        while NAT_REQUEST_MODELDEF not in self.requests:
            if time.monotonic() > end:
                raise AssertionError(f"no client asked for the model definitions "
                                     f"(requests: {self.requests})")
            time.sleep(0.01)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        self.sock.close()


# The emulator's inverse of the relay's transform (docs/interfaces.md, the relay: the
# mocap frame), written again here as the spec gives it: a table pose -> mocap.

def _mat(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _rz(t):
    c, s = math.cos(t), math.sin(t)
    return [[c, -s, 0], [s, c, 0], [0, 0, 1]]


def _axes(up: str):
    return [[1, 0, 0], [0, 0, -1], [0, 1, 0]] if up == "y" else [[1, 0, 0], [0, 1, 0], [0, 0, 1]]


def mocap_from_table(x, y, theta, *, up="z", units="m", yaw_deg=0.0, offset=(0, 0, 0), z=0.0):
    """((px, py, pz) in source units, (qx, qy, qz, qw)) of the table pose (x, y, theta)."""
    A = _axes(up)
    R = _mat(_rz(math.radians(yaw_deg)), A)
    s = 0.001 if units == "mm" else 1.0
    d = [x - offset[0], y - offset[1], z - offset[2]]
    p = tuple(sum(R[k][i] * d[k] for k in range(3)) / s for i in range(3))     # R.T @ d / s
    Rt = [[R[j][i] for j in range(3)] for i in range(3)]
    Rb = _mat(_mat(Rt, _rz(theta)), A)
    return p, quat_from_table(Rb)


def quat_from_table(m):
    """(qx, qy, qz, qw), qw >= 0, of the rotation matrix ``m``."""
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = ((m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, 0.25 * s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2
        q = (0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s, (m[2][1] - m[1][2]) / s)
    elif m[1][1] > m[2][2]:
        s = math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2
        q = ((m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s, (m[0][2] - m[2][0]) / s)
    else:
        s = math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2
        q = ((m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s, (m[1][0] - m[0][1]) / s)
    return q if q[3] >= 0 else tuple(-v for v in q)
