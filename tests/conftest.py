"""Shared fixtures. Nothing here reads outside the repository."""

from __future__ import annotations

import array

import pytest

from flightsw.config import default_config


@pytest.fixture(scope="session")
def cfg():
    return default_config()


def buf(n: int) -> memoryview:
    """A zeroed caller-owned buffer of ``n`` doubles, as the tick record provides."""
    return memoryview(array.array("d", bytes(8 * n)))
