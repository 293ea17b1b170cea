"""A stand-in for the ``lgpio`` C layer, so that rpi-lgpio's real Python code runs off a
Pi. Only what RPi.GPIO (rpi-lgpio 0.6) calls is here. Every call that changes an
output is recorded in :data:`CALLS` as a tuple, e.g. ``("tx_pwm", 4, 5.0, 25.0)`` or
``("gpio_write", 4, 0)``; with the environment variable ``FAKE_LGPIO_LOG`` set, each
is also appended to that file as one line (for tests that run flightsw in a
subprocess and kill it).

With ``FAKE_LGPIO_OPEN_ERROR`` set, ``gpiochip_open`` raises :class:`error` with its text
(a chip that cannot be opened: not there, or not this user's).

rpi-lgpio also needs ``RPI_LGPIO_REVISION`` (a board revision code, e.g. "c03111")
and, to skip the sysfs lookup, ``RPI_LGPIO_CHIP`` ("0").
"""

import os

CALLS = []
_LOG = os.environ.get("FAKE_LGPIO_LOG")

SET_ACTIVE_LOW = 4
SET_OPEN_DRAIN = 8
SET_OPEN_SOURCE = 16
SET_PULL_UP = 32
SET_PULL_DOWN = 64
SET_PULL_NONE = 128
SET_BIAS_PULL_UP = SET_PULL_UP
SET_BIAS_PULL_DOWN = SET_PULL_DOWN
SET_BIAS_DISABLE = SET_PULL_NONE
RISING_EDGE = 1
FALLING_EDGE = 2
BOTH_EDGES = 3
GPIO_BUSY = -50

_INPUT, _OUTPUT = 0x100, 0x200
_modes = {}
_levels = {}


class error(Exception):
    pass


def _record(*call):
    CALLS.append(call)
    if _LOG:
        with open(_LOG, "a") as f:
            f.write(" ".join(str(c) for c in call) + "\n")
            f.flush()


def reset():
    CALLS.clear()
    _modes.clear()
    _levels.clear()


def error_text(code):
    return f"fake lgpio error {code}"


def gpiochip_open(n):
    # FAKE_LGPIO_OPEN_ERROR: the chip cannot be opened, raised as the real lgpio raises
    # it (its error, with lgpio's text, e.g. "can not open gpiochip")
    why = os.environ.get("FAKE_LGPIO_OPEN_ERROR")
    if why:
        raise error(why)
    return 7


def gpiochip_close(handle):
    return 0


def gpio_get_chip_info(handle):
    return 0, 54, "gpiochip0", "fake"


def gpio_get_mode(handle, gpio):
    return _modes.get(gpio, 0)


def gpio_claim_output(handle, gpio, level=0, flags=0):
    _modes[gpio] = _OUTPUT
    _levels[gpio] = int(level)
    _record("gpio_claim_output", gpio, int(level))
    return 0


def gpio_claim_input(handle, gpio, flags=0):
    _modes[gpio] = _INPUT
    return 0


def gpio_free(handle, gpio):
    _modes.pop(gpio, None)
    return 0


def gpio_read(handle, gpio):
    return _levels.get(gpio, 0)


def gpio_write(handle, gpio, level):
    _levels[gpio] = int(level)
    _record("gpio_write", gpio, int(level))
    return 0


def tx_pwm(handle, gpio, pwm_frequency, pwm_duty_cycle, pulse_offset=0, pulse_cycles=0):
    _record("tx_pwm", gpio, float(pwm_frequency), float(pwm_duty_cycle))
    return 0


def gpio_claim_alert(handle, gpio, eFlags, lFlags=0, notify_handle=None):
    _modes[gpio] = 0x400
    return 0


def gpio_set_debounce_micros(handle, gpio, debounce_micros):
    return 0


class callback:
    def __init__(self, handle, gpio, edge=RISING_EDGE, func=None):
        self.func = func

    def cancel(self):
        pass
