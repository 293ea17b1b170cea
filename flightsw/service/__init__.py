"""Services: what manages flights on the platform, around the host.

- :mod:`.daemon`: ``flightsw daemon``, the platform's command link to the ground; each
  run a child process it supervises.
- :mod:`.link`: the authenticated command link (msgpack frames, HMAC hand-shake), both
  ends.
- :mod:`.releases`: deployed builds, their install, digest and rollback.
- :mod:`.selftest`, :mod:`.qualify`: what a release must pass before it may fly.
- :mod:`.sdnotify`: systemd's notify protocol and watchdog.
- :mod:`.install`: ``flightsw install-service`` (and ``ground install-service``): the
  systemd unit written for the venv it runs from, its user, groups and folders.
"""

from flightsw.service.install import (FLIGHTSW_SERVICE, InstallError, InstallFailed, Service,
                                      add_install_arguments, install_command,
                                      install_service, render_unit)
from flightsw.service.link import LinkError, client_handshake, new_key, read_key
from flightsw.service.sdnotify import notify, until_stopped, watchdog_interval

__all__ = ["LinkError", "client_handshake", "new_key", "read_key", "until_stopped",
           "notify", "watchdog_interval",
           "FLIGHTSW_SERVICE", "InstallError", "InstallFailed", "Service",
           "add_install_arguments", "install_command", "install_service", "render_unit"]
