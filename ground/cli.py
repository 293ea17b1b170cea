"""``ground``: the ground-station command line.

The command link to the platforms, deploys, runs, live telemetry and log collection
arrive with the ground daemon; until then the command reports its version only.
"""

from __future__ import annotations

import argparse
import sys

from flightsw import __version__

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ground", description="Ground station for flightsw platforms.")
    p.add_argument("--version", action="version", version=f"ground (flightsw) {__version__}")
    p.parse_args(argv)
    p.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
