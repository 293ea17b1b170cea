"""flightsw.tick.kernels: the shared loops write what they say, on every buffer kind."""

from __future__ import annotations

import array

from flightsw.tick.kernels import fill


def test_fill_writes_the_first_n_and_nothing_else():
    for buf in ([1.0] * 5, array.array("d", [1.0] * 5),
                memoryview(array.array("d", [1.0] * 7))[1:6]):
        fill(buf, 3, 0.0)
        assert list(buf) == [0.0, 0.0, 0.0, 1.0, 1.0]
        fill(buf, 5, -2.5)
        assert list(buf) == [-2.5] * 5
        fill(buf, 0, 9.0)
        assert list(buf) == [-2.5] * 5
