"""A NatNet server that behaves as OptiTrack Motive does, for ``hil serve --mocap natnet``.

It streams the simulated platform as a rigid body so that the relay's real NatNet
decoder (the pure-Python ``natnet`` client, PyPI natnet 0.3.0) is what reads it.

**Protocol version: NatNet 3.1** (what Motive 2.1 to 2.3 stream; server version sent
as Motive 2.2.0.0). The client library decodes every field of 3.1; it does not read
4.1's precision timestamp in the frame suffix (it would read that as the frame's
params), so 4.1 is not emulated. Unicast only, as the library's unicast mode expects:
its data socket is bound to an ephemeral port that it never tells the server, so
Motive's unicast frames (and here) go to the address the client's command packets
come from, and the library decodes whatever arrives on its command socket too.

All integers and floats little-endian. Every message: u16 message id, u16 payload
size in bytes, payload.

Command port (``--mocap-port``, default 1510), client -> server:

- NAT_CONNECT (0) "Ping\\0": the client is added (up to MAX_CLIENTS; the oldest goes)
  and answered NAT_SERVERINFO (1): char[256] "Motive" (NUL padded), u8[4] server version
  2.2.0.0, u8[4] NatNet version 3.1.0.0, u64 high-resolution clock frequency (1e9: the
  stamps below are nanoseconds of this host's monotonic clock), u16 data port (1511,
  unused in unicast), u8 multicast (0), u8[4] multicast group 239.255.42.99;
- NAT_REQUEST_MODELDEF (4): answered NAT_MODELDEF (5): u32 dataset count, then per
  dataset u32 type and its description. Per rigid body one marker set (type 0: name
  cstring = the body's name, u32 marker count, marker names cstring "Marker1"...) and
  after them one rigid body (type 1: name cstring, i32 id, i32 parent id (-1: none),
  f32[3] offset (0), u32 marker count, f32[3] per marker (the body's own marker
  positions, source units), i32 active label per marker (0)). The platform's body is
  id 1, the extra body (``--extra-body``) id 2;
- NAT_KEEPALIVE (10): no answer (the library sends one per read in unicast mode);
- NAT_REQUEST (2) "command\\0": answered NAT_RESPONSE (3): "FrameRate" -> f32 the frame
  rate (Hz); TimelinePlay, TimelineStop, LiveMode, SetPlaybackCurrentFrame,N ->
  i32 0 (done: nothing to do in a live stream); anything else (Bitstream among them:
  NatNet 3.1 cannot switch its version) -> i32 1 (refused);
- NAT_REQUEST_FRAMEOFDATA (6): answered with the last frame sent;
- NAT_DISCONNECT (9): the client is dropped;
- any other message id: NAT_UNRECOGNIZED_REQUEST (100), empty. A datagram shorter than
  its header or whose size field disagrees with its length is counted
  (``counters["bad_requests"]``) and not answered.

NAT_FRAMEOFDATA (7), server -> each client, one per tick (``send_frame``):

    u32 frame number
    u32 marker set count; each: name cstring, u32 marker count, f32[3] per marker
    u32 unlabeled ("other") marker count (0)
    u32 rigid body count; each: i32 id, f32[3] position (source units, mocap frame),
        f32[4] quaternion qx qy qz qw, f32 mean marker error (source units),
        i16 params (bit 0: tracking valid)
    u32 skeleton count (0)
    u32 labeled marker count; each: u32 id (body id << 16 | marker number),
        f32[3] position, f32 size, i16 params (0x04|0x08: model solved, has model;
        0x01 occluded when the body is untracked), f32 residual
    u32 force plate count (0), u32 device count (0)
    u32 timecode, u32 timecode subframe (0, 0: no SMPTE timecode source, as Motive
        without one), f64 timestamp (s: the simulated time),
    u64 stamp camera mid-exposure, u64 stamp data received, u64 stamp transmit
        (high-resolution clock ticks, ns of time.monotonic_ns at packing),
    i16 params (bit 1: the tracked model list changed since the last frame),
    u32 end-of-data tag (0)

A body in a dropout is sent with tracking valid clear (its last position and
quaternion, as Motive keeps them); a body lost (``--lose-at``) is absent from the
frame's rigid bodies, marker sets keep its name with no markers.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from hil.wire.udp import server_socket

__all__ = ["NatNetServer", "RigidBody", "NATNET_VERSION", "MOTIVE_VERSION",
           "pack_server_info", "pack_modeldef", "pack_frame", "MAX_CLIENTS"]

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

NATNET_VERSION = (3, 1, 0, 0)
MOTIVE_VERSION = (2, 2, 0, 0)
MAX_CLIENTS = 8
_CLOCK_HZ = 1_000_000_000
_MAX_PAYLOAD = 65_535 - 4

_HEAD = struct.Struct("<HH")
_U32 = struct.Struct("<I")
_I32 = struct.Struct("<i")
_F32 = struct.Struct("<f")
_RB = struct.Struct("<i3f4ffh")           # id, position, quaternion, error, params
_LABELED = struct.Struct("<I3ffhf")       # id, position, size, params, residual
_SUFFIX = struct.Struct("<IId3QhI")       # timecode, sub, timestamp, stamps, params, eod

# three markers of a rigid body, in its own axes (m): a triangle as a marker tree has
_MARKERS_M = np.array([[0.10, 0.0, 0.0], [-0.05, 0.0, 0.08], [-0.05, 0.0, -0.08]])
_MARKER_SIZE_M = 0.014
_MEAN_ERROR_M = 0.0002


def _message(msg_id: int, payload: bytes) -> bytes:
    return _HEAD.pack(msg_id, len(payload)) + payload


def _cstring(s: str) -> bytes:
    return s.encode("utf-8") + b"\0"


@dataclass
class RigidBody:
    """One rigid body of the emulated scene.

    name, id: as the model definitions give them; position: (3,) source units, mocap
    frame; quaternion: (qx, qy, qz, qw); rotation: (3, 3) the same as a matrix (for
    the markers); tracked: tracking valid; present: in the frame at all (False: lost).
    """

    name: str
    id: int
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    rotation: np.ndarray | None = None
    tracked: bool = True
    present: bool = True


def pack_server_info() -> bytes:
    """NAT_SERVERINFO, as Motive 2.2 (NatNet 3.1) answers NAT_CONNECT."""
    name = b"Motive".ljust(256, b"\0")
    payload = (name + bytes(MOTIVE_VERSION) + bytes(NATNET_VERSION)
               + struct.pack("<QHB", _CLOCK_HZ, 1511, 0) + socket.inet_aton("239.255.42.99"))
    return _message(NAT_SERVERINFO, payload)


def pack_modeldef(bodies: list[RigidBody], scale: float = 1.0) -> bytes:
    """NAT_MODELDEF: a marker set and a rigid body description per body. ``scale``:
    metres per source unit (the markers' offsets are in source units)."""
    markers = _MARKERS_M / scale
    parts = [_U32.pack(2 * len(bodies))]
    for b in bodies:
        parts += [_U32.pack(0), _cstring(b.name), _U32.pack(len(markers))]
        parts += [_cstring(f"Marker{i + 1}") for i in range(len(markers))]
    for b in bodies:
        parts += [_U32.pack(1), _cstring(b.name), _I32.pack(b.id), _I32.pack(-1),
                  struct.pack("<3f", 0.0, 0.0, 0.0), _U32.pack(len(markers))]
        parts += [struct.pack("<3f", *m) for m in markers]
        parts += [_I32.pack(0) for _ in markers]
    return _message(NAT_MODELDEF, b"".join(parts))


def pack_frame(number: int, timestamp: float, bodies: list[RigidBody], scale: float = 1.0,
               models_changed: bool = False, stamp_ns: int | None = None) -> bytes:
    """NAT_FRAMEOFDATA (NatNet 3.1) of ``bodies`` at ``timestamp`` (s)."""
    markers = _MARKERS_M / scale
    present = [b for b in bodies if b.present]
    parts = [_U32.pack(number & 0xFFFFFFFF), _U32.pack(len(bodies))]
    positions = {}
    for b in present:
        rot = b.rotation if b.rotation is not None else np.eye(3)
        positions[b.id] = np.asarray(b.position) + markers @ rot.T
    for b in bodies:
        parts.append(_cstring(b.name))
        if b.present:
            parts.append(_U32.pack(len(markers)))
            parts += [struct.pack("<3f", *m) for m in positions[b.id]]
        else:
            parts.append(_U32.pack(0))
    parts.append(_U32.pack(0))                       # unlabeled markers
    parts.append(_U32.pack(len(present)))
    for b in present:
        parts.append(_RB.pack(b.id, *b.position, *b.quaternion, _MEAN_ERROR_M / scale,
                              0x01 if b.tracked else 0x00))
    parts.append(_U32.pack(0))                       # skeletons
    parts.append(_U32.pack(len(present) * len(markers)))
    for b in present:
        params = 0x0C if b.tracked else 0x0D
        for i, m in enumerate(positions[b.id]):
            parts.append(_LABELED.pack((b.id << 16) | (i + 1), *m, _MARKER_SIZE_M / scale,
                                       params, 0.0001 / scale))
    parts.append(_U32.pack(0))                       # force plates
    parts.append(_U32.pack(0))                       # devices
    stamp = time.monotonic_ns() if stamp_ns is None else stamp_ns
    parts.append(_SUFFIX.pack(0, 0, timestamp, stamp, stamp, stamp,
                              0x02 if models_changed else 0x00, 0))
    return _message(NAT_FRAMEOFDATA, b"".join(parts))


_DONE = frozenset(("timelineplay", "timelinestop", "livemode", "setplaybackcurrentframe"))


class NatNetServer:
    """Motive's command port and unicast stream on ``(host, port)`` (port 0: any free;
    ``address`` says which).

    A thread answers the command port (hand-shake, model definitions, commands); the
    caller streams with :meth:`send_frame`. ``counters``: "connects", "keepalives",
    "requests", "bad_requests", "unrecognized", "frames" (sent to at least one
    client), "frames_unsent" (no client yet), "send_errors".
    """

    def __init__(self, host: str, port: int, bodies: list[RigidBody], *, scale: float = 1.0,
                 rate_hz: float = 500.0):
        self.bodies = bodies
        self.scale = scale
        self.rate_hz = rate_hz
        self.sock = server_socket(host, port, "NatNet command port")
        self.address = self.sock.getsockname()
        self.clients: list[tuple[str, int]] = []
        self.counters = dict.fromkeys(("connects", "keepalives", "requests", "bad_requests",
                                       "unrecognized", "frames", "frames_unsent",
                                       "send_errors"), 0)
        self.number = 0
        self.last_frame: bytes | None = None
        self.sent_ns = 0
        self._lock = threading.Lock()
        self._connected = threading.Event()
        self._closed = False
        self._modeldef = pack_modeldef(bodies, scale)
        self._thread = threading.Thread(target=self._serve, name="hil-natnet", daemon=True)
        self._thread.start()

    # -- the command port -----------------------------------------------------------

    def _serve(self) -> None:
        while not self._closed:
            try:
                data, addr = self.sock.recvfrom(65_536)
            except (socket.timeout, BlockingIOError, InterruptedError):
                continue
            except OSError:
                if self._closed:
                    return
                continue
            try:
                reply = self.handle(data, addr)
            except Exception:          # never let one datagram end the server
                self.counters["bad_requests"] += 1
                continue
            if reply is not None:
                self._send(reply, addr)

    def handle(self, data: bytes, addr) -> bytes | None:
        """The answer to one command datagram from ``addr`` (None: none)."""
        if len(data) < 4:
            self.counters["bad_requests"] += 1
            return None
        msg_id, size = _HEAD.unpack_from(data)
        if size != len(data) - 4:
            self.counters["bad_requests"] += 1
            return None
        if msg_id == NAT_KEEPALIVE:
            self.counters["keepalives"] += 1
            return None
        if msg_id == NAT_CONNECT:
            self.counters["connects"] += 1
            with self._lock:
                if addr in self.clients:
                    self.clients.remove(addr)
                self.clients.append(addr)
                del self.clients[:-MAX_CLIENTS]
            self._connected.set()
            return pack_server_info()
        if msg_id == NAT_REQUEST_MODELDEF:
            self.counters["requests"] += 1
            return self._modeldef
        if msg_id == NAT_REQUEST_FRAMEOFDATA:
            self.counters["requests"] += 1
            return self.last_frame
        if msg_id == NAT_DISCONNECT:
            with self._lock:
                if addr in self.clients:
                    self.clients.remove(addr)
            return None
        if msg_id == NAT_REQUEST:
            self.counters["requests"] += 1
            command = bytes(data[4:]).partition(b"\0")[0].decode("utf-8", "replace")
            word = command.partition(",")[0].strip().lower()
            if word == "framerate":
                return _message(NAT_RESPONSE, _F32.pack(self.rate_hz))
            return _message(NAT_RESPONSE, _I32.pack(0 if word in _DONE else 1))
        self.counters["unrecognized"] += 1
        return _message(NAT_UNRECOGNIZED_REQUEST, b"")

    def wait_client(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a client's NAT_CONNECT; True once one came."""
        return self._connected.wait(timeout)

    # -- the stream -----------------------------------------------------------------

    def _send(self, data: bytes, addr) -> bool:
        try:
            self.sock.sendto(data, addr)
            return True
        except OSError:
            self.counters["send_errors"] += 1
            return False

    def send_frame(self, timestamp: float, models_changed: bool = False) -> bool:
        """One NAT_FRAMEOFDATA of the bodies as they are now, stamped ``timestamp``
        (s), to every client; True if it went to at least one."""
        self.number += 1
        self.last_frame = pack_frame(self.number, timestamp, self.bodies, self.scale,
                                     models_changed)
        return self.resend_frame()

    def stream(self, frame: bytes) -> bool:
        """A frame packed beforehand (:func:`pack_frame`) to every client (a benchmark's
        stream: no packing between the frames' deadlines)."""
        self.last_frame = frame
        return self.resend_frame()

    def resend_frame(self) -> bool:
        """The last frame again, byte for byte (the lockstep's first-pose repeat)."""
        with self._lock:
            clients = list(self.clients)
        if not clients or self.last_frame is None:
            self.counters["frames_unsent"] += 1
            return False
        # the send's start on this host's clock (hil bench relay: the chain's latency)
        self.sent_ns = time.perf_counter_ns()
        sent = [self._send(self.last_frame, a) for a in clients]
        if any(sent):
            self.counters["frames"] += 1
        return any(sent)

    def close(self) -> None:
        self._closed = True
        self._thread.join(1.0)
        self.sock.close()
