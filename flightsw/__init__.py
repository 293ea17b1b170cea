"""flightsw: flight software for an air-bearing spacecraft platform.

The 500 Hz tick (:mod:`flightsw.tick.pipeline`) reads motion-capture poses, estimates
velocity, runs the guidance, a PD or SAC position controller and an attitude PD, and
allocates force and torque to the nozzles. Configuration: :mod:`flightsw.config`.

``__version__`` tells builds apart: setuptools-scm's version of the commit the build
came from (``0.1.devN+gHASH``, ``.dYYYYMMDD`` added for uncommitted changes; see
``[tool.setuptools_scm]`` in pyproject.toml). It is read from ``_version.py``, which
the build writes beside this file, so that the code imported tells its own version
even where another flightsw's metadata is found first on the path (a release run
from the platform daemon's release folder); then from the installed metadata; and a
tree that was never built says ``0.0.0+unknown`` rather than pass for a release.
"""


def _version() -> str:
    try:
        from flightsw._version import version
        return version
    except ImportError:             # a source tree never built or installed
        pass
    from importlib.metadata import PackageNotFoundError, version as dist_version

    try:
        return dist_version("flightsw")
    except PackageNotFoundError:
        return "0.0.0+unknown"


__version__ = _version()
