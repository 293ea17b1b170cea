"""The simulator's motion capture in a vendor's protocol (``hil serve --mocap natnet|spot``).

The shim (:mod:`hil.wire.serve`) drives these as it drives :class:`hil.wire.mocap.Relay`
(``send`` once a tick, ``resend_last``, ``in_dropout``, ``sent``/``untracked``/``dropped``,
``close``), but what goes out is what a motion-capture system sends: NatNet frames
(:mod:`hil.wire.natnet`, the plant through the inverse of the relay's transform,
:mod:`hil.wire.mocapframe`) or SPOT's answers (:mod:`hil.wire.spot_server`). The pose
packets are then the ground relay's to make.

The imperfections are the pose relay's (latency, noise, random drops in real time,
dropouts), drawn in the same order from the same seeded generator:

- a dropout (``--dropout``): NatNet sends the body with tracking valid clear (its last
  tracked position, as Motive keeps it); SPOT answers with the time moving on and the
  platform's values unchanged (the last tracked ones, bit for bit: SPOT's server has no
  tracking flag and repeats what it last saw);
- ``lose_at`` (``--lose-at``): from that simulated time on the body is gone: absent from
  NatNet's frames (the tracked-models-changed bit set in the first frame without it);
  for SPOT a dropout to the end;
- ``extra`` (``--extra-body``): NatNet only, a second rigid body (id 2) standing still
  at ``extra_pose`` (x, y, theta in the table frame), tracked, that no platform flies.

Lockstep: NatNet sends one frame a tick to the connected client (``wait_client``: the
shim waits for its NAT_CONNECT); SPOT's server answers every request with the tick's
frame, which ``send`` replaces after the flight's valve frame has answered the last.
"""

from __future__ import annotations

from hil.wire.mocap import ImperfectMocap
from hil.wire.mocapframe import MocapFrame
from hil.wire.natnet import NatNetServer, RigidBody
from hil.wire.spot_server import SpotServer

__all__ = ["VendorRelay", "NatNetRelay", "SpotRelay"]

class VendorRelay(ImperfectMocap):
    """The imperfections shared by both vendors: :class:`hil.wire.mocap.ImperfectMocap`
    (``lose_at`` among them); a vendor's output in ``_emit``."""


class NatNetRelay(VendorRelay):
    """A Motive emulator on ``(host, port)`` streaming the platform as ``rigid_body``
    (id 1) and, with ``extra``, a second body (id 2) at ``extra_pose``."""

    def __init__(self, host: str, port: int, frame: MocapFrame, *, rigid_body: str = "platform",
                 extra: str | None = None,
                 extra_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 rate_hz: float = 500.0, **kw):
        super().__init__(**kw)
        self.frame = frame
        self.body = RigidBody(rigid_body, 1)
        self._place(self.body, 0.0, 0.0, 0.0)
        bodies = [self.body]
        if extra:
            other = RigidBody(extra, 2)
            self._place(other, *extra_pose)
            bodies.append(other)
        self.server = NatNetServer(host, port, bodies, scale=frame.scale, rate_hz=rate_hz)
        self.address = self.server.address
        self._was_present = True
        self._last_t = 0.0

    def _place(self, body: RigidBody, x: float, y: float, theta: float) -> None:
        body.position, body.quaternion = self.frame.to_mocap(x, y, theta)
        body.rotation = self.frame.body_rotation(theta)

    def _emit(self, t, stamp, x, y, theta, tracked):
        b = self.body
        b.present = not self.lost(t)
        b.tracked = tracked
        if tracked:          # untracked: Motive's last solved pose, flagged
            self._place(b, x, y, theta)
        changed = b.present != self._was_present
        self._was_present = b.present
        self._last_t = t
        return self.server.send_frame(t, models_changed=changed)

    def resend_last(self) -> None:
        # The lockstep's first-pose repeat: the same bodies and time in a frame of a new
        # number, as Motive's stream goes on (a relay drops a frame number it has seen:
        # the same bytes again would never reach a flight that was not listening yet);
        # the flight's lockstep clock drops the copies it does not need by their time.
        self.server.send_frame(self._last_t)

    def wait_client(self, timeout: float) -> bool:
        return self.server.wait_client(timeout)

    def close(self) -> None:
        self.server.close()


class SpotRelay(VendorRelay):
    """SPOT's server on ``(host, port)`` with the platform as body ``index`` (0 red,
    1 black), the other body still at ``other``."""

    def __init__(self, host: str, port: int, *, index: int = 0,
                 other: tuple[float, float, float] = (0.0, 0.0, 0.0), **kw):
        super().__init__(**kw)
        self.server = SpotServer(host, port, index, other)
        self.address = self.server.address
        self._last = None

    def _emit(self, t, stamp, x, y, theta, tracked):
        if tracked or self._last is None:
            self._last = (x, y, theta)
        self.server.set(t, *self._last)     # the time moves on; an untracked pose does not
        return True

    def wait_client(self, timeout: float) -> bool:
        return self.server.wait_request(timeout)

    def close(self) -> None:
        self.server.close()
