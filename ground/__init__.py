"""ground: the ground station (daemon and CLI) that deploys builds to platforms, starts
and aborts runs, receives telemetry and collects logs.

    cli.py         the ``ground`` command; talks to the daemon over its Unix socket
    daemon.py      ``ground daemon``: the wiring, the CLI's requests served
    collector.py   live telemetry routed to runs, onboard logs collected
    link.py        the link to one platform: connect, authenticate, reconnect, ping
    runs.py        a run's record, its states and their changes; the runs directory
    config.py      ground.toml
    report.py      ``ground report``: what a collected run shows
    figstyle.py    the figures' one style, ground report's and hil's (matplotlib lazily)

Each imports only those below it (cli > daemon > collector > link | runs > config;
import-linter, the contract "ground-layers" in pyproject.toml); report and figstyle
stand beside the layers, figstyle importing no other ground module.
"""
