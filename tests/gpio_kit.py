"""What tests/flightsw/io/test_gpio.py and tests/e2e/test_gpio_signals.py share: the wiring of the
shipped configuration in BCM numbers, the stand-in lgpio (tests/fake_lgpio), and
readers of the calls it records (in memory, or one line per call in FAKE_LGPIO_LOG).

A call is a tuple as the fake records it: ("gpio_claim_output", gpio, level),
("tx_pwm", gpio, frequency, duty) or ("gpio_write", gpio, level).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
FAKE_DIR = TESTS / "fake_lgpio"

# The shipped actuator.gpio: board pins, and the BCM gpios rpi-lgpio maps them to.
VALVE_PINS = (7, 12, 13, 15, 16, 18, 22, 23)
VALVE_GPIOS = (4, 18, 27, 22, 23, 24, 25, 11)
AIR_PIN = 29
AIR_GPIO = 5
ALL_GPIOS = VALVE_GPIOS + (AIR_GPIO,)

# A board revision rpi-lgpio accepts (Pi 4 Model B) and the chip, so that it reads
# neither the device tree nor sysfs.
RPI_ENV = {"RPI_LGPIO_REVISION": "c03111", "RPI_LGPIO_CHIP": "0"}


def load_fake_lgpio():
    """A new instance of the stand-in lgpio module (its own CALLS), named "lgpio"."""
    spec = importlib.util.spec_from_file_location("lgpio", FAKE_DIR / "lgpio.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def subprocess_env(log_path) -> dict:
    """The environment for a flightsw subprocess on the stand-in lgpio."""
    env = dict(os.environ)
    old = env.get("PYTHONPATH")
    env["PYTHONPATH"] = str(FAKE_DIR) + (os.pathsep + old if old else "")
    env.update(RPI_ENV)
    env["FAKE_LGPIO_LOG"] = str(log_path)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def parse_line(line: str) -> tuple:
    """One FAKE_LGPIO_LOG line ("tx_pwm 4 5.0 25.0", "gpio_write 4 0") as a call."""
    parts = line.split()
    name = parts[0]
    if name == "tx_pwm":
        return (name, int(parts[1]), float(parts[2]), float(parts[3]))
    return (name, int(parts[1]), int(parts[2]))


def read_log(path) -> list[tuple]:
    """Every complete line of a FAKE_LGPIO_LOG file, as calls."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return []
    lines = text.split("\n")
    # the last element is "" after a complete line, or a line being written
    return [parse_line(s) for s in lines[:-1] if s.strip()]


def last_call(calls, gpio: int):
    """The last call on ``gpio`` that sets its output, or None."""
    for c in reversed(calls):
        if c[0] in ("tx_pwm", "gpio_write") and c[1] == gpio:
            return c
    return None


def open_calls(calls) -> list[tuple]:
    """The tx_pwm calls that open a valve (duty > 0)."""
    return [c for c in calls if c[0] == "tx_pwm" and c[3] > 0.0]


def is_low(call) -> bool:
    """A call that leaves its output closed."""
    if call[0] == "tx_pwm":
        return call[3] == 0.0
    return call[2] == 0


def close_sequence(valves=VALVE_GPIOS, air=AIR_GPIO) -> list[tuple]:
    """What GpioValves.close() sends: each PWM stopped (rpi-lgpio's PWM.stop:
    tx_pwm(g, 0, 0) then gpio_write(g, 0)), then every valve and the air bearing
    written low."""
    out = []
    for g in valves:
        out += [("tx_pwm", g, 0.0, 0.0), ("gpio_write", g, 0)]
    out += [("gpio_write", g, 0) for g in valves]
    if air:
        out.append(("gpio_write", air, 0))
    return out


def open_sequence(pwm_hz: float = 5.0, valves=VALVE_GPIOS, air=AIR_GPIO) -> list[tuple]:
    """What constructing GpioValves sends: every output claimed low, valves first,
    then the air bearing; then each valve's PWM started at 0 %."""
    out = [("gpio_claim_output", g, 0) for g in valves]
    if air:
        out.append(("gpio_claim_output", air, 0))
    out += [("tx_pwm", g, float(pwm_hz), 0.0) for g in valves]
    return out


def stand_in_lgpio(monkeypatch):
    """The body of an ``lgpio`` fixture (``yield from stand_in_lgpio(monkeypatch)``): a
    new stand-in lgpio in sys.modules["lgpio"], and no cached RPi.GPIO, so that
    GpioValves' ``import RPi.GPIO`` runs rpi-lgpio's real module against it, with module
    state (_chip, _mode, _pwms) of its own; the modules of before put back after."""
    for key, value in RPI_ENV.items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("FAKE_LGPIO_LOG", raising=False)
    names = ("RPi", "RPi.GPIO", "lgpio")
    saved = {k: sys.modules.pop(k) for k in names if k in sys.modules}
    fake = load_fake_lgpio()
    sys.modules["lgpio"] = fake
    try:
        yield fake
    finally:
        for k in names:
            sys.modules.pop(k, None)
        sys.modules.update(saved)
