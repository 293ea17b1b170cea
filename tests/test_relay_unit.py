"""ground-relay.service: what it must say (read as systemd reads it, with
install-service's reader), that the checked-in systemd/ground-relay.service is what
``ground relay install-service`` renders for /opt/flightsw/venv, and that
systemd-analyze verifies it."""

from __future__ import annotations

import dataclasses
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from flightsw.service.install import unit_settings

REPO = Path(__file__).resolve().parents[1]
VENV = "/opt/flightsw/venv"


def test_the_relay_unit_says_what_it_must():
    d = unit_settings((REPO / "systemd" / "ground-relay.service").read_text())
    last = {k: v[-1] for k, v in d.items()}
    assert last["Service.ExecStart"].split()[1:] == ["--config", "/etc/flightsw/ground.toml",
                                                    "relay", "run"]
    assert last["Service.ExecStart"].startswith(f"{VENV}/bin/ground ")
    assert (last["Service.Type"], last["Service.NotifyAccess"]) == ("notify", "main")
    assert int(last["Service.WatchdogSec"]) > 0 and last["Service.Restart"] == "on-failure"
    # the ground daemon's user (keys, clock file) and its run folder, kept by either
    ground = unit_settings((REPO / "systemd" / "ground.service").read_text())
    assert last["Service.User"] == ground["Service.User"][-1] == "flightsw-ground"
    assert last["Service.RuntimeDirectory"] == ground["Service.RuntimeDirectory"][-1]
    assert last["Service.RuntimeDirectoryPreserve"] == "yes"
    assert ground["Service.RuntimeDirectoryPreserve"][-1] == "yes"     # either may restart
    from ground.config import GroundSection, RelaySection

    status = {f.name: f.default for f in dataclasses.fields(RelaySection)}["status_file"]
    clock = {f.name: f.default for f in dataclasses.fields(GroundSection)}["clock_file"]
    for path in (status, clock):
        assert path.startswith(f"/run/{last['Service.RuntimeDirectory']}/")
    # priority above the machine's other work, round-robin, no raising itself further
    assert last["Service.CPUSchedulingPolicy"] == "rr"
    assert 1 <= int(last["Service.CPUSchedulingPriority"]) <= 50
    assert last["Service.RestrictRealtime"] == "yes"
    # hardened as the ground daemon is
    for key in ("NoNewPrivileges", "ProtectSystem", "PrivateDevices", "ProtectHome",
                "SystemCallFilter", "CapabilityBoundingSet", "MemoryDenyWriteExecute"):
        assert last[f"Service.{key}"] == ground[f"Service.{key}"][-1], key
    assert last["Install.WantedBy"] == "multi-user.target"
    assert "Installing the services" in (REPO / "systemd" / "ground-relay.service").read_text(
        ).split("[Unit]")[0]


def _heredoc(text: str, head: str) -> str:
    m = re.search(re.escape(head) + r" <<'UNIT'\n(.*?)\nUNIT\n", text, re.S)
    assert m, text
    return m.group(1) + "\n"


def test_the_checked_in_relay_unit_is_what_install_service_renders():
    p = subprocess.run([sys.executable, "-m", "ground", "relay", "install-service", "--dry-run",
                        "--prefix", VENV], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert _heredoc(p.stdout, "cat > /etc/systemd/system/ground-relay.service") == \
        (REPO / "systemd" / "ground-relay.service").read_text()
    assert "@PREFIX@" in (REPO / "flightsw/data/systemd/ground-relay.service").read_text()


def test_the_relay_unit_verifies(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (.ci/run installs it)")
    text = (REPO / "systemd" / "ground-relay.service").read_text()
    unit = tmp_path / "ground-relay.service"
    unit.write_text(text.replace(f"{VENV}/bin/", f"{Path(sys.executable).parent}/"))
    p = subprocess.run([tool, "verify", str(unit)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "Unknown" not in p.stderr and "Ignoring" not in p.stderr, p.stderr
