"""Valve back-ends: one interface, three kinds, chosen by ``actuator.kind``.

An actuator takes a command of n valve duty cycles (percent) followed by the air
bearing (>= 0.5: on) every tick, from the pipeline's "valves" stage (held per PWM
period, minimum on-time applied). It

- drives every output closed when it is made, before anything else happens;
- never blocks and never raises in :meth:`write`; failures are counted
  (:attr:`counters`: frames or changes sent, dropped, errors);
- closes every valve and the air bearing in :meth:`close` (idempotent), which every
  way out of a run calls.

Kinds:

- ``gpio``: rpi-lgpio (RPi.GPIO on lgpio), one PWM output per valve at
  ``actuator.pwm_hz`` (flightsw.io.actuators.gpio);
- ``serial``: a PWM board over pyserial, SPOT's Teensy framing or the checked
  framing (flightsw.io.actuators.serial_board);
- ``udp``: checked frames over UDP, for the HIL shim (flightsw.io.actuators.udp).
"""

from __future__ import annotations

from flightsw.config import FlightConfig

__all__ = ["make_actuator"]


def make_actuator(cfg: FlightConfig, kind: str | None = None):
    """The actuator of ``cfg`` (or of ``kind``), outputs already closed."""
    kind = kind or cfg.actuator.kind
    n = len(cfg.thrusters.nozzle)
    if kind == "gpio":
        from flightsw.io.actuators.gpio import GpioValves

        return GpioValves(cfg.actuator, n)
    if kind == "serial":
        from flightsw.io.actuators.serial_board import SerialValves

        return SerialValves(cfg.actuator.serial, n, cfg.loop.rate_hz)
    if kind == "udp":
        from flightsw.io.actuators.udp import UdpValves

        return UdpValves(cfg.actuator.udp, n, cfg.loop.rate_hz)
    raise ValueError(f"make_actuator: kind: expected 'gpio', 'serial' or 'udp', got {kind!r}")
