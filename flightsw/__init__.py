"""flightsw: flight software for an air-bearing spacecraft platform.

The 500 Hz tick (:mod:`flightsw.tick.pipeline`) reads motion-capture poses, estimates
velocity, runs the guidance, a PD or SAC position controller and an attitude PD, and
allocates force and torque to the nozzles. Configuration: :mod:`flightsw.config`.

``__version__`` tells builds apart: setuptools-scm's version of the commit the code
came from (``0.1.devN+gHASH``, ``.dYYYYMMDD`` added for uncommitted changes; see
``[tool.setuptools_scm]`` in pyproject.toml). Where it comes from, first found:

1. a git checkout (a ``.git`` beside this package's folder) with setuptools-scm
   importable: the checkout's version now, asked of git. An editable install's
   ``_version.py`` was written when pip installed it and goes stale with every
   commit; this is what a wheel built from the checkout would say. Never the case
   on the Pi: its releases are unpacked wheels, without ``.git``.
2. ``_version.py``, written by the build beside this file, so that the code imported
   tells its own version even where another flightsw's metadata is found first on
   the path (a release run from the platform daemon's release folder);
3. the installed metadata; and a tree that was never built says ``0.0.0+unknown``
   rather than pass for a release.

It is computed on first use (a module ``__getattr__``), once: asking git costs about
0.15 s (setuptools-scm's import and three git commands), which a command that never
shows the version or writes a log should not pay.
"""

from pathlib import Path as _Path

__all__ = ["__version__"]


def _checkout_version() -> str | None:
    """The version of the git checkout this package sits in, or None: not a checkout,
    no setuptools-scm, or git cannot say (not installed, a repository it refuses)."""
    top = _Path(__file__).resolve().parent.parent
    if not (top / ".git").exists():           # a directory, or a file (a worktree)
        return None
    try:
        import logging
        import warnings

        import setuptools_scm
    except ImportError:
        return None
    # setuptools-scm warns through logging and warnings (e.g. git missing, a
    # repository of another owner): the caller falls back quietly rather than print
    # on a command's stderr (its --json output promises nothing else there)
    for name in ("setuptools_scm", "vcs_versioning"):
        logging.getLogger(name).addHandler(logging.NullHandler())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # [tool.setuptools_scm]'s schemes are the defaults, and with no tag
            # both count from 0.0; dist_name: the pretend-version variable a build
            # honours. So this says what a build of the tree would. Its
            # fallback_version is left out: without git, raise (and fall back below)
            return setuptools_scm.get_version(root=str(top), dist_name="flightsw")
    except Exception:                          # noqa: BLE001 -- any failure: fall back
        return None


def _find_version() -> str:
    # (not named _version: importing flightsw._version below binds that name in this
    # module to the submodule, and a function of that name would be shadowed by it)
    v = _checkout_version()
    if v is not None:
        return v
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


def __getattr__(name: str):
    # only called for names not in the module: after the first call __version__ is
    if name == "__version__":
        v = globals()["__version__"] = _find_version()
        return v
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
