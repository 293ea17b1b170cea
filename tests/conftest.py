"""Shared fixtures and options. Nothing here reads outside the repository.

``--fuzz N``: inputs per decoder in the fuzz tests (tests/fuzz; default 10,000, the
figure CI runs; ``--fuzz 100000`` for a deeper run on demand).
"""

from __future__ import annotations

import array

import pytest

from flightsw.config import default_config


FUZZ_DEFAULT = 10_000


def pytest_addoption(parser):
    parser.addoption("--fuzz", type=int, default=FUZZ_DEFAULT, metavar="N",
                     help=f"inputs per decoder in the fuzz tests (default {FUZZ_DEFAULT})")


@pytest.fixture(scope="session")
def fuzz_n(request) -> int:
    """How many inputs each fuzz test feeds its decoder (``--fuzz N``)."""
    n = request.config.getoption("--fuzz")
    if n < 1:
        raise pytest.UsageError(f"--fuzz: expected an integer >= 1, got {n}")
    return n


@pytest.fixture(scope="session")
def cfg():
    return default_config()


def buf(n: int) -> memoryview:
    """A zeroed caller-owned buffer of ``n`` doubles, as the tick record provides."""
    return memoryview(array.array("d", bytes(8 * n)))
