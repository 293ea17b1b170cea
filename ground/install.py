"""``ground install-service``: the ground station's systemd unit (ground.service)
written for the venv it runs from, with its user (flightsw-ground) and folders;
flightsw's installer (flightsw.service.install) with the ground's unit."""

from __future__ import annotations

from flightsw.service import Service, add_install_arguments, install_command

__all__ = ["GROUND_SERVICE", "RELAY_SERVICE", "add_arguments", "main"]

GROUND_SERVICE = Service("ground.service", "ground", "flightsw-ground",
                         "/etc/flightsw/ground.toml")
# the motion-capture relay: the same user (the platforms' keys, the clock file) and
# configuration (its [relay] section)
RELAY_SERVICE = Service("ground-relay.service", "ground", "flightsw-ground",
                        "/etc/flightsw/ground.toml")


def add_arguments(parser, service: Service = GROUND_SERVICE) -> None:
    add_install_arguments(parser, service)


def main(args, service: Service = GROUND_SERVICE) -> int:
    """Exit status 0, 1 (a step failed) or 2 (refused), as flightsw install-service."""
    return install_command(service, args)
