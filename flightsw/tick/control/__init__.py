"""Position and attitude controllers of the thesis: PD (eq. 4.1), SAC (eqs. 3.4-3.32),
attitude PD (eq. 4.2). Each is a small class that reads the record slices it is given
and writes its output slice; none allocates per tick (see :mod:`flightsw.tick`, the
hot-path rules)."""

from flightsw.tick.control.attitude import AttitudePD
from flightsw.tick.control.pd import PositionPD
from flightsw.tick.control.sac import SAC

__all__ = ["AttitudePD", "PositionPD", "SAC"]
