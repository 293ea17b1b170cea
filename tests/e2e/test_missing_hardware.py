"""Missing hardware, as a user meets it: ``flightsw run`` and ``flightsw valves-off``
in their own processes, the valves' device absent, not a serial port, a directory, held
by another process (busy), not this user's, or a GPIO chip that cannot be opened. Each is one line on stderr naming the
configuration key, the device and the reason, and exit status 2 (it was a traceback
and exit status 1).

The GPIO cases run rpi-lgpio's real code on the stand-in lgpio (tests/fake_lgpio),
whose ``gpiochip_open`` raises lgpio's error as the real one does when asked to
(``FAKE_LGPIO_OPEN_ERROR``)."""

from __future__ import annotations

import os
import pty
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests/, for gpio_kit

from gpio_kit import subprocess_env  # noqa: E402

from flightsw.config import default_config_text  # noqa: E402


def config(tmp_path, device: str) -> Path:
    text = default_config_text()
    assert 'device = "/dev/ttyUSB0"' in text
    cfg = tmp_path / "platform.toml"
    cfg.write_text(text.replace('device = "/dev/ttyUSB0"', f'device = "{device}"'))
    return cfg


def flightsw(*args, env=None, preexec_fn=None, cwd=None):
    p = subprocess.run([sys.executable, "-m", "flightsw", *args], capture_output=True,
                       text=True, timeout=120, env=env, preexec_fn=preexec_fn, cwd=cwd)
    return p.returncode, p.stdout, p.stderr


def one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("flightsw: "), err
    return lines[0]


COMMANDS = {
    "valves-off": lambda cfg: ["valves-off", "--config", str(cfg), "--actuator", "serial"],
    "run": lambda cfg: ["run", "--config", str(cfg), "--actuator", "serial", "--no-log",
                        "--no-realtime", "--duration", "1"],
}


@pytest.mark.parametrize("command", COMMANDS)
def test_a_serial_device_that_is_not_there(tmp_path, command):
    cfg = config(tmp_path, str(tmp_path / "ttyUSB0"))
    code, out, err = flightsw(*COMMANDS[command](cfg))
    line = one_line(err)
    assert code == 2, err
    assert line == (f"flightsw: actuator.serial.device: cannot open "
                    f"'{tmp_path / 'ttyUSB0'}': no such device (is the PWM board plugged "
                    f"in? ls /dev/ttyUSB* /dev/ttyACM*)")


@pytest.mark.parametrize("command", COMMANDS)
def test_a_serial_device_that_is_not_a_serial_port(tmp_path, command):
    plain = tmp_path / "not-a-tty"
    plain.write_bytes(b"")
    code, out, err = flightsw(*COMMANDS[command](config(tmp_path, str(plain))))
    line = one_line(err)
    assert code == 2 and plain.read_bytes() == b"", err        # nothing written to it
    assert line == (f"flightsw: actuator.serial.device: cannot open '{plain}': not a "
                    f"serial port (a terminal device is expected)")


def _without_dac_override() -> None:
    """(In the child, before exec.) Root without CAP_DAC_OVERRIDE and
    CAP_DAC_READ_SEARCH, dropped from the bounding set: file modes bind it as they
    bind anyone."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2):                     # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
        if libc.prctl(24, cap, 0, 0, 0) != 0:       # PR_CAPBSET_DROP
            raise OSError(ctypes.get_errno(), "PR_CAPBSET_DROP")


def test_a_serial_port_this_user_may_not_open(tmp_path):
    """A real terminal device (a pty) of mode 000: not this user's to open (root runs
    the command without the capability to override file modes)."""
    master, slave = pty.openpty()
    try:
        device = os.ttyname(slave)
        os.chmod(device, 0o000)
        cfg = config(tmp_path, device)
        try:
            code, out, err = flightsw("valves-off", "--config", str(cfg), "--actuator",
                                      "serial", preexec_fn=_without_dac_override
                                      if os.geteuid() == 0 else None)
        except subprocess.SubprocessError as exc:
            pytest.skip(f"cannot drop CAP_DAC_OVERRIDE here: {exc}")
        line = one_line(err)
        assert code == 2, err
        assert line == (f"flightsw: actuator.serial.device: cannot open '{device}': "
                        f"permission denied (the dialout group, or root; README: "
                        f"Permissions)")
    finally:
        os.close(slave)
        os.close(master)


@pytest.mark.parametrize("command", COMMANDS)
def test_a_serial_device_that_is_a_directory(tmp_path, command):
    """EISDIR: the configured device a folder (a path typed one level short)."""
    folder = tmp_path / "dev"
    folder.mkdir()
    code, out, err = flightsw(*COMMANDS[command](config(tmp_path, str(folder))))
    line = one_line(err)
    assert code == 2, err
    assert line == (f"flightsw: actuator.serial.device: cannot open '{folder}': a "
                    f"directory, not a serial port")
    assert list(folder.iterdir()) == []


def _without_sys_admin() -> None:
    """(In the child, before exec.) Root without CAP_SYS_ADMIN (dropped from the
    bounding set): a terminal's exclusive mode (TIOCEXCL) binds it as it binds anyone."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(24, 21, 0, 0, 0) != 0:             # PR_CAPBSET_DROP, CAP_SYS_ADMIN
        raise OSError(ctypes.get_errno(), "PR_CAPBSET_DROP")


@pytest.mark.parametrize("command", COMMANDS)
def test_a_serial_port_another_process_holds(tmp_path, command):
    """EBUSY: a real terminal device (a pty) held in exclusive mode (TIOCEXCL, as
    pyserial's exclusive=True or a terminal program sets it): a further open is busy."""
    import fcntl
    import termios

    master, slave = pty.openpty()
    try:
        fcntl.ioctl(slave, termios.TIOCEXCL)
        device = os.ttyname(slave)
        cfg = config(tmp_path, device)
        try:
            code, out, err = flightsw(*COMMANDS[command](cfg), preexec_fn=_without_sys_admin
                                      if os.geteuid() == 0 else None)
        except subprocess.SubprocessError as exc:
            pytest.skip(f"cannot drop CAP_SYS_ADMIN here: {exc}")
        line = one_line(err)
        assert code == 2, err
        assert line == (f"flightsw: actuator.serial.device: cannot open '{device}': busy "
                        f"(another process has it open)")
        os.set_blocking(master, False)
        with pytest.raises(BlockingIOError):
            os.read(master, 100)                     # nothing was written to it
    finally:
        os.close(slave)
        os.close(master)


@pytest.mark.parametrize("command", ["valves-off", "run"])
def test_a_gpio_chip_that_cannot_be_opened(tmp_path, command):
    env = subprocess_env(tmp_path / "lgpio.log")
    env["FAKE_LGPIO_OPEN_ERROR"] = "can not open gpiochip"
    cfg = tmp_path / "platform.toml"
    cfg.write_text(default_config_text())          # the shipped one: actuator.kind gpio
    args = (["valves-off", "--config", str(cfg)] if command == "valves-off" else
            ["run", "--config", str(cfg), "--no-log", "--no-realtime", "--duration", "1"])
    code, out, err = flightsw(*args, env=env)
    line = one_line(err)
    assert code == 2, err
    assert line.startswith("flightsw: actuator.kind: 'gpio': cannot open the GPIO chip "
                           "/dev/gpiochip0 (can not open gpiochip): "), line
    assert not (tmp_path / "lgpio.log").exists()    # no pin was touched


@pytest.mark.skipif(Path("/proc/device-tree/system/linux,revision").exists(),
                    reason="a Raspberry Pi: rpi-lgpio accepts it")
def test_gpio_on_a_machine_that_is_not_a_pi(tmp_path):
    """rpi-lgpio (on the stand-in lgpio) with no board revision to read: it refuses
    the machine at import."""
    env = subprocess_env(tmp_path / "lgpio.log")
    del env["RPI_LGPIO_REVISION"]
    cfg = tmp_path / "platform.toml"
    cfg.write_text(default_config_text())
    code, out, err = flightsw("valves-off", "--config", str(cfg), env=env)
    line = one_line(err)
    assert code == 2, err
    assert line.startswith("flightsw: actuator.kind: 'gpio': rpi-lgpio refuses this "
                           "machine (This module can only be run on a Raspberry Pi!)"), line
