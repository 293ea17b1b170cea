"""What the three command lines (``flightsw``, ``hil``, ``ground``) share about errors.

One rule: an error is one line on stderr (``PROG: message``) with exit status 2 for
a command line or configuration refused, 1 for a command that failed; with ``--json``
anywhere on the command line the same error is one JSON object on stdout instead,
``{"ok": false, "error": MESSAGE, "code": CODE}``, with the same exit status, so a
script reading JSON never has to parse prose.

argparse prints its own refusals and exits before the command knows ``--json`` was
asked for: :class:`Parser` raises :class:`UsageError` instead, and
:func:`usage_error` says it either way.
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["Parser", "UsageError", "Version", "error", "usage_error", "wants_json"]


class UsageError(SystemExit):
    """A command line argparse refuses: exit 2. Raised instead of printing, so that
    ``main`` can say it as JSON when ``--json`` was asked for."""

    def __init__(self, message: str, usage: str, prog: str):
        super().__init__(2)
        self.message = message
        self.usage = usage
        self.prog = prog


class Parser(argparse.ArgumentParser):
    """argparse's parser, its errors raised (UsageError), its subparsers the same
    (add_subparsers makes them of the parser's own class)."""

    def error(self, message: str):
        raise UsageError(message, self.format_usage(), self.prog)


class Version(argparse.Action):
    """``--version``: prints ``version`` (``{}`` stands for flightsw.__version__) and
    exits. argparse's own action needs the string when the parser is built, which
    would ask git for the version on every command run from a checkout (flightsw's
    docstring); this asks only when ``--version`` is given."""

    def __init__(self, option_strings, version: str, dest=argparse.SUPPRESS,
                 default=argparse.SUPPRESS, help="show the version and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)
        self.version = version

    def __call__(self, parser, namespace, values, option_string=None):
        import flightsw

        print(self.version.format(flightsw.__version__), flush=True)
        parser.exit()


def wants_json(argv: list[str]) -> bool:
    """``--json`` anywhere before a ``--`` (used where parsing stopped at an error,
    so the parsed namespace cannot say)."""
    return "--json" in (argv[:argv.index("--")] if "--" in argv else argv)


def error(prog: str, as_json: bool, message: str, code: str, status: int) -> int:
    """Say a command's error (every line of ``message`` prefixed on stderr; one JSON
    object on stdout with ``as_json``) and return the exit status."""
    if as_json:
        print(json.dumps({"ok": False, "error": message, "code": code}), flush=True)
    else:
        for line in message.splitlines() or [""]:
            print(f"{prog}: {line}", file=sys.stderr)
    return status


def usage_error(exc: UsageError, argv: list[str]) -> int:
    """A refused command line, as argparse says it (usage, then the reason), or as JSON."""
    if wants_json(argv):
        return error(exc.prog, True, exc.message, "usage", 2)
    print(exc.usage, end="", file=sys.stderr)
    print(f"{exc.prog}: error: {exc.message}", file=sys.stderr)
    return 2
