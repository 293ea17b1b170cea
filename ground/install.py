"""``ground install-service``: the ground station's systemd unit (ground.service)
written for the venv it runs from, with its user (flightsw-ground) and folders;
flightsw's installer (flightsw.service.install) with the ground's unit."""

from __future__ import annotations

from flightsw.service import Service, add_install_arguments, install_command

__all__ = ["GROUND_SERVICE", "add_arguments", "main"]

GROUND_SERVICE = Service("ground.service", "ground", "flightsw-ground",
                         "/etc/flightsw/ground.toml")


def add_arguments(parser) -> None:
    add_install_arguments(parser, GROUND_SERVICE)


def main(args) -> int:
    """Exit status 0, 1 (a step failed) or 2 (refused), as flightsw install-service."""
    return install_command(GROUND_SERVICE, args)
