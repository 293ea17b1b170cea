"""OptiTrack Motive's NatNet stream through the pure-Python ``natnet`` package (PyPI
natnet >= 0.3): its client does the command-port hand-shake (NAT_CONNECT ->
server info, the model definitions) and owns the sockets; its decoders
(``DataFrame``, ``DataDescriptions``, ``ServerInfo``) read the bytes.

What the library leaves to us, done here:

- **Every datagram passes through :class:`NatNetDecoder`**, so that bad bytes are
  counted (``decode_errors``), never raised: the client's own dispatch
  (``NatNetClient.__process_message``) lets a decoder's exception out of
  ``update_sync`` and prints warnings on stdout. The client subclass below replaces
  that one (private, name-mangled) method; the datagram's bytes are then ours too,
  kept as :attr:`Frame.raw` for a recording. Only the server-info answer is also
  handed to the library's method, so that its ``connect()`` sees the server.
- **The library's reads are bounded** (:class:`_BoundedBuffer`): a count field of 2**32
  would otherwise make it build a format string of 4 GB (``read_float32_array``) or
  read four billion empty strings past the end (``read_string``).
- **Waiting without spinning**: :meth:`NatNetSource.next_frame` waits in select() on
  the client's two sockets; the library's ``update_sync`` would send a keep-alive
  with every call (500 a second at 500 Hz); we send one a second (unicast).
- rigid-body id -> name from the model definitions (asked again when a frame says the
  tracked models changed), tracking_valid (NatNet >= 2.6; always tracked before),
  frame-number gaps counted as ``drops``, a frame older than the last dropped
  (``out_of_order``).

Unicast (``multicast = false``) is what the tests use; Motive then sends its frames to
the client's command socket, the address its NAT_CONNECT came from.
"""

from __future__ import annotations

import collections
import math
import select
import socket
import struct
import time

from ground.relay.frames import Body, Frame, SourceError

__all__ = ["NatNetDecoder", "NatNetSource", "import_natnet"]

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_KEEPALIVE = 10
_HEAD = struct.Struct("<HH")

KEEPALIVE_S = 1.0        # unicast: Motive drops a client it has not heard from
MODELDEF_RETRY_S = 1.0   # asked again this often until it comes
SILENCE_S = 2.0          # no datagram for this long: NAT_CONNECT again (Motive restarted)
RESTART_FRAMES = 1000    # a frame number this far below the last: a new stream
QUEUE = 64               # frames decoded and not yet taken (older ones dropped)


def import_natnet():
    """The ``natnet`` package, or SourceError naming the extra that installs it."""
    try:
        import natnet
        import natnet.data_descriptions
        import natnet.data_frame
        import natnet.packet_buffer
        import natnet.server_info
        import natnet.version
    except ImportError:
        raise SourceError("relay.source = 'natnet' needs the natnet package: "
                          "pip install 'flightsw[relay]'") from None
    return natnet


def _bounded_buffer_class(natnet):
    class _BoundedBuffer(natnet.packet_buffer.PacketBuffer):
        """PacketBuffer whose reads cannot run away on a corrupt count."""

        def read_float32_array(self, count: int):
            if count < 0 or 4 * count > len(self.data) - self.pointer:
                raise struct.error(f"{count} floats past the end of the datagram")
            return super().read_float32_array(count)

        def read_string(self, max_length=None, static_length=False):
            if self.pointer >= len(self.data):
                raise struct.error("a string past the end of the datagram")
            return super().read_string(max_length, static_length)

    return _BoundedBuffer


class NatNetDecoder:
    """NatNet datagrams -> :class:`Frame`: the decoder of the live source and of a
    replay (``NatNetDecoder.from_description(source.describe())``).

    ``counters``: the source's counter dict, updated in place ("decode_errors",
    "drops", "frame_jumps" (a frame number RESTART_FRAMES or more ahead: corrupt or a
    restarted server, one event), "out_of_order", "before_server_info",
    "other_messages", "modeldefs").
    :meth:`feed` never raises.
    """

    def __init__(self, counters: dict[str, int], version: tuple[int, ...] | None = None,
                 names: dict[int, str] | None = None):
        self._nn = import_natnet()
        self._Buffer = _bounded_buffer_class(self._nn)
        self.counters = counters
        for k in ("frames", "decode_errors", "drops", "frame_jumps", "out_of_order",
                  "before_server_info",
                  "other_messages", "modeldefs"):
            counters.setdefault(k, 0)
        self.version = None if version is None else self._nn.version.Version(*version)
        self.names: dict[int, str] = dict(names or {})
        self.have_modeldef = names is not None
        self.names_stale = False        # distrust_names(): bodies untracked until a modeldef
        self.last_number = -1
        self.models_changed = False     # a frame said so: ask for the definitions again
        self.server: dict | None = None

    def distrust_names(self) -> None:
        """The id -> name map is no longer known to hold (the models changed, or the
        server went silent and may have restarted with other ids): until the next
        model definitions every body is untracked (an id may now be another body: its
        pose under the old name would go to the wrong platform as tracked)."""
        self.names_stale = True
        self.have_modeldef = False

    @classmethod
    def from_description(cls, desc: dict, counters: dict[str, int] | None = None):
        """A decoder for raw frames recorded with ``describe()`` = ``desc``."""
        names = {int(k): str(v) for k, v in (desc.get("names") or {}).items()}
        version = tuple(desc["protocol_version"]) if desc.get("protocol_version") else None
        return cls({} if counters is None else counters, version, names)

    def describe(self) -> dict:
        return {"protocol_version": (list(self.version.components)
                                     if self.version is not None else None),
                "names": {str(k): v for k, v in sorted(self.names.items())},
                "server": self.server}

    def message_id(self, data) -> int | None:
        """The message id of a well-formed datagram (its size field right), else None."""
        if len(data) < 4:
            return None
        mid, size = _HEAD.unpack_from(data)
        return mid if size == len(data) - 4 else None

    def feed(self, data: bytes, arrival: float, arrival_ns: int) -> Frame | None:
        """Decode one datagram; a frame of rigid bodies, or None (a server-info or
        model-definition message, or bad bytes, counted)."""
        mid = self.message_id(data)
        if mid is None:
            self.counters["decode_errors"] += 1
            return None
        try:
            buf = self._Buffer(data)
            buf.pointer = 4
            if mid == NAT_SERVERINFO:
                info = self._nn.server_info.ServerInfo.read_from_buffer(buf, self.version)
                self.version = info.nat_net_protocol_version
                self.server = {"application": info.application_name,
                               "version": list(info.server_version.components)}
                return None
            if mid not in (NAT_MODELDEF, NAT_FRAMEOFDATA):
                self.counters["other_messages"] += 1
                return None
            if self.version is None:
                self.counters["before_server_info"] += 1
                return None
            if mid == NAT_MODELDEF:
                descs = self._nn.data_descriptions.DataDescriptions.read_from_buffer(
                    buf, self.version)
                names = {}
                for rb in descs.rigid_bodies:
                    names[int(rb.id_num)] = rb.name if rb.name else str(rb.id_num)
                self.names = names
                self.have_modeldef = True
                self.names_stale = False
                self.counters["modeldefs"] += 1
                return None
            df = self._nn.data_frame.DataFrame.read_from_buffer(buf, self.version)
            if df.suffix.tracked_models_changed:
                # ids may be other bodies from this frame on (its own included)
                self.distrust_names()
                self.models_changed = True
            bodies = []
            for rb in df.rigid_bodies or ():
                tracked = ((True if rb.tracking_valid is None else bool(rb.tracking_valid))
                           and not self.names_stale)
                bodies.append(Body(self.names.get(rb.id_num, str(rb.id_num)), tracked,
                                   tuple(rb.pos), tuple(rb.rot), None,
                                   1.0 if tracked else 0.0))
            number = int(df.prefix.frame_number)
            t = float(df.suffix.timestamp)
        except Exception:        # the library's decoders raise anything on bad bytes
            self.counters["decode_errors"] += 1
            return None
        last = self.last_number
        if last >= 0 and number <= last and last - number < RESTART_FRAMES:
            self.counters["out_of_order"] += 1       # never send an older pose after a newer
            return None
        if last >= 0 and number > last + 1:
            if number - last - 1 < RESTART_FRAMES:
                self.counters["drops"] += number - last - 1
            else:               # a corrupt or restarted frame number, not lost frames:
                self.counters["frame_jumps"] += 1       # one event, not billions

        self.last_number = number
        self.counters["frames"] += 1
        return Frame(arrival, arrival_ns, t if math.isfinite(t) else math.nan, number,
                     bodies, bytes(data))


class NatNetSource:
    """The NatNet source (``relay.source = "natnet"``), from a [relay.natnet] section
    (ground.config.NatNetSection)."""

    kind = "natnet"

    def __init__(self, section, connect_timeout_s: float = 2.0):
        self.section = section
        self.connect_timeout_s = connect_timeout_s
        self.counters: dict[str, int] = {"frames": 0, "decode_errors": 0, "drops": 0,
                                         "socket_errors": 0, "reconnects": 0, "overruns": 0,
                                         "foreign": 0}
        self.client = None
        self.decoder: NatNetDecoder | None = None
        self._queue: collections.deque[Frame] = collections.deque()
        self._last_heard = 0.0
        self._last_keepalive = 0.0
        self._last_modeldef_ask = 0.0
        self._last_connect = 0.0

    # -- the client, its dispatch replaced -----------------------------------------

    def _make_client(self):
        nn = import_natnet()
        source = self
        original = getattr(nn.NatNetClient, "_NatNetClient__process_message", None)
        if original is None:
            raise SourceError(f"natnet {getattr(nn, '__version__', '?')}: no "
                              f"NatNetClient.__process_message to route datagrams through "
                              f"(this relay knows natnet 0.3); pip install 'natnet>=0.3,<0.4'")

        try:        # only Motive's datagrams are taken (its host; any of its ports)
            server_ip = socket.gethostbyname(self.section.server)
        except OSError as exc:
            raise SourceError(f"natnet: relay.natnet.server: expected a host name or "
                              f"address, got {self.section.server!r} ({exc})") from None

        class _Client(nn.NatNetClient):
            def _NatNetClient__process_socket(self, in_socket, recv_buffer_size=64 * 1024,
                                              send_keep_alive=False):
                # the library's own, but a datagram from another host than the server's
                # is counted and dropped (stray senders on the network, a second
                # Motive on the same multicast group; not a forger: NatNet has no
                # authentication)
                if send_keep_alive:
                    self.send_request(self.NAT_KEEPALIVE)
                try:
                    data, addr = in_socket.recvfrom(recv_buffer_size)
                except (BlockingIOError, socket.timeout):
                    return False
                if not data:
                    return False
                if addr[0] != server_ip:
                    source.counters["foreign"] += 1
                    return True
                self._NatNetClient__process_message(nn.packet_buffer.PacketBuffer(data))
                return True

            def _NatNetClient__process_message(self, buffer):
                data = bytes(buffer.data)
                source._datagram(data)
                if source.decoder.message_id(data) == NAT_SERVERINFO:
                    try:        # the library's state: connect() waits for its server info
                        original(self, nn.packet_buffer.PacketBuffer(data))
                    except Exception:
                        pass    # counted by our decoder already

        s = self.section
        return _Client(server_ip_address=s.server, local_ip_address=s.local,
                       multicast_address=s.multicast_group, command_port=s.command_port,
                       data_port=s.data_port, use_multicast=s.multicast)

    def _datagram(self, data: bytes) -> None:
        arrival, arrival_ns = time.time(), time.perf_counter_ns()
        self._last_heard = time.monotonic()
        frame = self.decoder.feed(data, arrival, arrival_ns)
        if frame is None:
            return
        if not self.decoder.have_modeldef:
            self.counters["before_modeldef"] = self.counters.get("before_modeldef", 0) + 1
        if len(self._queue) >= QUEUE:
            self._queue.popleft()
            self.counters["overruns"] += 1
        self._queue.append(frame)

    def _sockets(self):
        c = self.client
        return [s for s in (getattr(c, "_NatNetClient__data_socket", None),
                            getattr(c, "_NatNetClient__command_socket", None)) if s is not None]

    def _send(self, command: int) -> None:
        try:
            self.client.send_request(command)
        except OSError:
            self.counters["socket_errors"] += 1

    # -- Source ---------------------------------------------------------------------------

    def open(self) -> None:
        nn = import_natnet()
        s = self.section
        where = f"{s.server}:{s.command_port} ({'multicast ' + s.multicast_group if s.multicast else 'unicast'})"
        self.decoder = NatNetDecoder(self.counters)
        try:
            self.client = self._make_client()
            self.client.connect(timeout=self.connect_timeout_s)
        except TimeoutError:
            self.close()
            raise SourceError(f"natnet: no answer from Motive at {where} within "
                              f"{self.connect_timeout_s:g} s (streaming on? unicast/multicast "
                              f"as in relay.natnet?)") from None
        except (nn.exceptions.NatNetError, OSError) as exc:
            self.close()
            raise SourceError(f"natnet: {where}: {str(exc).splitlines()[0] if str(exc) else exc!r}"
                              ) from None
        now = time.monotonic()
        self._last_heard = self._last_keepalive = self._last_connect = now
        self._ask_modeldef(now)
        # the names first: a frame before them would name its bodies by id
        deadline = now + self.connect_timeout_s
        while not self.decoder.have_modeldef and time.monotonic() < deadline:
            self._pump(min(0.05, max(0.0, deadline - time.monotonic())))
        self._queue.clear()

    def _ask_modeldef(self, now: float) -> None:
        self._last_modeldef_ask = now
        self.decoder.models_changed = False
        self._send(4)       # NAT_REQUEST_MODELDEF

    def _pump(self, timeout: float) -> None:
        socks = self._sockets()
        if not socks:
            return
        try:
            ready, _, _ = select.select(socks, [], [], timeout)
        except (OSError, ValueError):
            self.counters["socket_errors"] += 1
            return
        process = self.client._NatNetClient__process_socket
        for sock in ready:
            for _ in range(QUEUE):          # what is there now, not forever
                try:
                    if not process(sock):
                        break
                except OSError:             # e.g. ICMP port unreachable: Motive not there
                    self.counters["socket_errors"] += 1
                    break

    def _housekeeping(self, now: float) -> None:
        if not self.section.multicast and now - self._last_keepalive >= KEEPALIVE_S:
            self._last_keepalive = now
            self._send(NAT_KEEPALIVE)
        if ((not self.decoder.have_modeldef and now - self._last_modeldef_ask >= MODELDEF_RETRY_S)
                or self.decoder.models_changed):
            self._ask_modeldef(now)
        if now - self._last_heard >= SILENCE_S and now - self._last_connect >= SILENCE_S:
            self._last_connect = now
            self.counters["reconnects"] += 1
            # a server silent this long may come back restarted: other rigid-body ids
            # (the old names would put one body's pose on another platform) and frame
            # numbers from 1 again (all "out of order" under the old last number)
            self.decoder.distrust_names()
            self.decoder.last_number = -1
            self._send(NAT_CONNECT)

    def next_frame(self, timeout: float) -> Frame | None:
        if self.client is None:
            raise SourceError("natnet: not open")
        deadline = time.monotonic() + timeout
        while True:
            if self._queue:
                return self._queue.popleft()
            now = time.monotonic()
            self._housekeeping(now)
            if now >= deadline:
                return None
            self._pump(min(deadline - now, KEEPALIVE_S / 2))

    def close(self) -> None:
        c, self.client = self.client, None
        if c is not None:
            try:
                c.shutdown()
            except Exception:
                pass

    def describe(self) -> dict:
        d = self.decoder.describe() if self.decoder is not None else {
            "protocol_version": None, "names": {}, "server": None}
        return d
