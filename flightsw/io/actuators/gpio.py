"""Valves on the Raspberry Pi's GPIO through rpi-lgpio (the RPi.GPIO API on lgpio,
which works on every Pi including the 5).

One output per valve (board pin numbers, SPOT's wiring by default: 7, 12, 13, 15, 16,
18, 22, 23) with ``GPIO.PWM`` at ``actuator.pwm_hz``, and the air-bearing valve as a
plain output. The pins are claimed as outputs driven low before anything else.

Frequency trade-off: lgpio's PWM is timed in software by its own thread. At 5 Hz
(SPOT's default) a valve opens at most five times a second, which spares the
solenoids and suits their 2-5 ms opening time, but the command is held for 200 ms;
at 50 Hz the command is finer in time, but a 5 ms minimum on-time is a quarter of
the period, so small duties are coarser. ``flightsw run`` and ``hil bench-run``
report what each costs in tracking error.

A duty is sent to lgpio only when it changes (at most once per PWM period, since the
valves stage holds it for a period): ``ChangeDutyCycle`` -> ``lgpio.tx_pwm``.
On close: every PWM stopped (``tx_pwm(.., 0, 0)``), every valve and the air bearing
written low (``gpio_write(.., 0)``). The pins stay outputs: ``GPIO.cleanup`` would
make them floating inputs.
"""

from __future__ import annotations

import array
import threading

from flightsw.schema import ConfigError
from flightsw.tick.ports import ActuatorBase

__all__ = ["GpioValves"]


def _chip_device(GPIO) -> str:
    """The GPIO chip rpi-lgpio opens (/dev/gpiochipN), for a message: its own choice
    ($RPI_LGPIO_CHIP, or the Pi's driver in sysfs), through a private function of
    rpi-lgpio's that may change: "/dev/gpiochip*" when it cannot say."""
    try:
        return f"/dev/gpiochip{int(GPIO._get_gpiochip_num())}"
    except Exception:         # noqa: BLE001 - only a message
        return "/dev/gpiochip*"


class GpioValves(ActuatorBase):
    def __init__(self, cfg, n: int):
        try:
            import RPi.GPIO as GPIO   # rpi-lgpio: only on a Pi (or with a stand-in lgpio)
        except ImportError as exc:
            # One line and exit status 2 (the CLI's ConfigError), not a traceback.
            raise ConfigError(
                f"actuator.kind: 'gpio' needs rpi-lgpio, which does not import here "
                f"({type(exc).__name__}: {exc}): install it with pip install "
                f"'flightsw[pi]' (README: Flying a real platform), or use the 'serial' or "
                f"'udp' actuator") from None
        except (RuntimeError, NotImplementedError) as exc:
            # rpi-lgpio reads the board's revision at import: not a Pi (or a Pi it
            # does not know)
            raise ConfigError(
                f"actuator.kind: 'gpio': rpi-lgpio refuses this machine ({exc}); on a "
                f"machine that is not a Raspberry Pi use the 'serial' or 'udp' "
                f"actuator") from None

        g = cfg.gpio
        if len(g.pins) != n:
            raise ValueError(f"GpioValves: pins: expected {n}, got {len(g.pins)}")
        self.GPIO = GPIO
        self.n = n
        self.pins = tuple(g.pins)
        self.air_pin = g.air_bearing_pin
        GPIO.setwarnings(False)
        # lgpio's own error, or RuntimeError from rpi-lgpio's checks of its codes
        gpio_errors = (getattr(getattr(GPIO, "lgpio", None), "error", RuntimeError),
                       RuntimeError, OSError)
        try:
            GPIO.setmode(GPIO.BOARD)              # opens the GPIO chip
        except gpio_errors as exc:
            raise ConfigError(
                f"actuator.kind: 'gpio': cannot open the GPIO chip {_chip_device(GPIO)} "
                f"({exc}): is this a Raspberry Pi, and may this user use it (the gpio "
                f"group, or root; README: Permissions)? $RPI_LGPIO_CHIP chooses "
                f"another chip") from None
        # Closed before anything else: claimed as outputs, driven low.
        try:
            GPIO.setup(list(self.pins), GPIO.OUT, initial=GPIO.LOW)
            if self.air_pin:
                GPIO.setup(self.air_pin, GPIO.OUT, initial=GPIO.LOW)
        except gpio_errors as exc:
            raise ConfigError(
                f"actuator.gpio.pins: cannot claim pins {list(self.pins)} "
                f"(air bearing {self.air_pin}) as outputs on {_chip_device(GPIO)} ({exc}): "
                f"another process holds them?") from None
        self._pwm = [GPIO.PWM(pin, cfg.pwm_hz) for pin in self.pins]
        for p in self._pwm:
            p.start(0.0)
        self._change = [p.ChangeDutyCycle for p in self._pwm]
        self._last = [0.0] * n
        self._air = False
        self._output = GPIO.output
        # close() may come from the tick watchdog's thread while the loop writes:
        # _closed stops new writes, _busy lets one in flight finish first.
        self._closed = False
        self._busy = threading.Lock()
        self._closing = threading.Lock()
        # sent (duty changes), dropped (none: lgpio does not refuse), errors
        self.counters = array.array("d", bytes(24))

    def write(self, command) -> None:
        if self._closed:
            return
        busy = self._busy
        if not busy.acquire(False):       # being closed: nothing more goes out
            return
        try:
            if not self._closed:
                self._write(command)
        finally:
            busy.release()

    def _write(self, command) -> None:
        last = self._last
        change = self._change
        i = 0
        n = self.n
        while i < n:
            d = command[i]
            if d != last[i]:
                try:
                    change[i](d)
                    last[i] = d
                    self.counters[0] = self.counters[0] + 1.0
                except (RuntimeError, ValueError):
                    self.counters[2] = self.counters[2] + 1.0
            i += 1
        air = command[n] >= 0.5
        if air != self._air and self.air_pin:
            try:
                self._output(self.air_pin, self.GPIO.HIGH if air else self.GPIO.LOW)
                self._air = air
            except RuntimeError:
                self.counters[2] = self.counters[2] + 1.0

    def close(self) -> None:
        """Every valve and the air bearing low. Idempotent and thread-safe: from any
        thread, while the loop writes; a second call waits for the first, then drives
        every pin low once more."""
        self._closed = True
        with self._closing:
            # (done again on a second call: driving a pin low twice costs nothing)
            got = self._busy.acquire(timeout=0.05)    # a write in flight: bounded wait
            try:
                self._shut_down()
            finally:
                if got:
                    self._busy.release()

    def _shut_down(self) -> None:
        GPIO = self.GPIO
        for p in self._pwm:
            try:
                p.stop()              # tx_pwm(.., 0, 0), then gpio_write(.., 0)
            except Exception:
                pass
        for pin in self.pins + ((self.air_pin,) if self.air_pin else ()):
            try:
                GPIO.output(pin, GPIO.LOW)
            except Exception:
                pass
        self._last = [0.0] * self.n
        self._air = False
        # The PWM objects are kept (their __del__ would stop them once more): rpi-lgpio
        # allows one per pin per process, and a process drives one set of valves.
