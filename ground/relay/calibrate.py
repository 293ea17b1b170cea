"""``ground relay calibrate POINTS_FILE [--units m|mm] [--up y|z] [--json]``: the
mocap -> table transform from a few points whose table coordinates are known.

The points file is TOML (the configuration language of the rest of the station)::

    units = "mm"              # optional: the mocap coordinates' unit (--units wins)
    up = "y"                  # optional: the mocap axis along the table normal (--up wins)

    [[point]]
    name = "corner A"         # optional, named in the residuals
    mocap = [812.4, 3.1, -1204.9]     # as the mocap system reports it (its units, frame)
    table = [0.0, 0.0]        # m, table frame: [x, y] or [x, y, z] (z: 0 if left out)

    [[point]]
    ...

At least 3 points, not all on one line (a marker held at each corner of the table,
read from the mocap software, is what it takes). The best rotation R (det +1) and
offset o with p_table = R @ (s * p_mocap) + o, s fixed by the units, are found by
least squares (Kabsch: the SVD of the points' cross-covariance, the reflection
removed); the scale that would fit best is reported beside it as a check of the
units. Printed: the [relay.transform] section to paste into the ground configuration
(``matrix``, ``offset_m``, ``up``, ``units``) and the residuals (rms, max, per point,
mm); with ``--json`` the same as one JSON object.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from flightsw.schema import ConfigError, read_toml

__all__ = ["add_parser", "main", "solve", "read_points", "Calibration", "section_text"]

COLLINEAR_M = 1e-4          # points within 0.1 mm (rms) of one line: no rotation about it
SCALE_WARN = 0.01           # the best-fit scale 1% off 1: the units are likely wrong
TILT_WARN_DEG = 5.0         # the table normal this far from the mocap's up axis: warn
# Table points mirrored against the mocap's (x and y swapped, one of them negated: a
# left-handed listing) fit exactly when they all lie on the table's plane, by the
# proper rotation that turns the table over, which reverses every heading the relay
# sends. So a fit whose table normal is more than MIRROR_DEG from the mocap's up axis,
# while a mirror would explain the points within MIRROR_TOL_M (rms) as well, is refused;
# with points off the plane the rotation is determined and only warned about.
MIRROR_DEG = 90.0
MIRROR_TOL_M = 1e-3
_A_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class Calibration:
    """The solution: ``rotation`` (3, 3) R, ``offset_m`` (3,) o, ``scale`` s (m per
    source unit), ``residuals_m`` (n,) |R s p + o - t| per point, ``fit_scale`` the
    best-fit s' / s (1 when the units are right), ``tilt_deg`` the angle between the
    table normal and the mocap's ``up`` axis mapped by R, ``yaw_deg`` the rotation about
    the normal once the tilt is taken out, ``names`` the points' names."""

    def __init__(self, rotation, offset_m, scale, residuals_m, fit_scale, tilt_deg,
                 yaw_deg, up, units, names):
        self.rotation, self.offset_m, self.scale = rotation, offset_m, scale
        self.residuals_m, self.fit_scale = residuals_m, fit_scale
        self.tilt_deg, self.yaw_deg = tilt_deg, yaw_deg
        self.up, self.units, self.names = up, units, names

    @property
    def rms_mm(self) -> float:
        return float(math.sqrt(np.mean(self.residuals_m ** 2)) * 1e3)

    @property
    def max_mm(self) -> float:
        return float(np.max(self.residuals_m) * 1e3)

    def as_dict(self) -> dict:
        return {"ok": True, "points": len(self.names),
                "transform": {"up": self.up, "units": self.units,
                              "matrix": [[float(v) for v in r] for r in self.rotation],
                              "offset_m": [float(v) for v in self.offset_m]},
                "residuals_mm": {"rms": self.rms_mm, "max": self.max_mm,
                                 "points": {n: float(r * 1e3)
                                            for n, r in zip(self.names, self.residuals_m)}},
                "fit_scale": self.fit_scale, "tilt_deg": self.tilt_deg,
                "yaw_deg": self.yaw_deg, "warnings": self.warnings()}

    def warnings(self) -> list[str]:
        w = []
        if abs(self.fit_scale - 1.0) > SCALE_WARN:
            w.append(f"the points fit best at {self.fit_scale:.4f} x units = "
                     f"{self.units!r}: are the units right (--units)?")
        if self.tilt_deg > TILT_WARN_DEG:
            w.append(f"the table normal is {self.tilt_deg:.1f} deg from the mocap's "
                     f"{self.up} axis: is up right (--up)?")
        return w


def solve(mocap, table, *, units: str = "m", up: str = "z", names=None) -> Calibration:
    """The transform from ``mocap`` (n, 3) (source units) to ``table`` (n, 3) (m).
    Raises ConfigError (one line) on fewer than 3 points, points on one line, or table
    points that a mirror fits as well as a rotation that turns the table over."""
    p = np.asarray(mocap, dtype=float)
    t = np.asarray(table, dtype=float)
    n = len(p)
    names = list(names) if names is not None else [str(i) for i in range(n)]
    if n < 3:
        raise ConfigError(f"point: expected at least 3 points, got {n}")
    s = 0.001 if units == "mm" else 1.0
    a = s * p
    ca, ct = a.mean(axis=0), t.mean(axis=0)
    da, dt = a - ca, t - ct
    for what, d in (("mocap", da), ("table", dt)):
        sv = np.linalg.svd(d, compute_uv=False)
        spread = sv[1] / math.sqrt(n)       # rms distance from the best line, m
        if spread < COLLINEAR_M:
            raise ConfigError(f"point: expected points not all on one line, got {n} "
                              f"{what} points within {spread * 1e3:.3g} mm of a line")
    h = da.T @ dt                           # cross-covariance (3, 3)
    u, sig, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(vt.T @ u.T) > 0 else -1.0
    dm = np.diag([1.0, 1.0, d])
    r = vt.T @ dm @ u.T                     # the best proper rotation (no mirror)
    o = ct - r @ ca
    resid = np.linalg.norm((a @ r.T + o) - t, axis=1)
    # Umeyama's scale (over s): how far the units' scale is from the points' own
    fit_scale = float(np.sum(sig * np.diag(dm)) / np.sum(da * da))
    ax = _A_Y if up == "y" else np.eye(3)
    normal = r @ ax.T @ np.array([0.0, 0.0, 1.0])   # the mocap's up axis, in table axes
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(normal[2])))))
    r_mirror = vt.T @ np.diag([1.0, 1.0, -d]) @ u.T     # the best improper fit
    rms_mirror = float(np.sqrt(np.mean(np.sum(((a @ r_mirror.T + (ct - r_mirror @ ca)) - t)
                                              ** 2, axis=1))))
    if tilt > MIRROR_DEG and rms_mirror <= float(np.sqrt(np.mean(resid ** 2))) + MIRROR_TOL_M:
        raise ConfigError(f"point: expected table points that are a rotation of the mocap "
                          f"points, got a mirror image (the fit turns the table over: its "
                          f"normal {tilt:.0f} deg from the mocap's {up} axis, every heading "
                          f"reversed); are table x and y swapped or one negated? (or --up)")
    # the yaw: R @ A.T's x axis (the table x of an untilted frame) projected on the table
    m = r @ ax.T @ np.array([1.0, 0.0, 0.0])
    yaw = math.degrees(math.atan2(m[1], m[0]))
    return Calibration(r, o, s, resid, fit_scale, tilt, yaw, up, units, names)


def read_points(path: str | Path) -> tuple[list[str], np.ndarray, np.ndarray, str | None,
                                           str | None]:
    """A points file (the module's docstring): names, mocap (n, 3), table (n, 3) m, and
    its ``units`` and ``up`` (None if not given). ConfigError naming file, key,
    expected and got."""
    path = Path(path)
    src = path.name
    data = read_toml(path)
    unknown = sorted(set(data) - {"units", "up", "point"})
    if unknown:
        raise ConfigError(f"{src}: {unknown[0]}: expected one of units, up, point, "
                          f"got an unknown key")
    units, up = data.get("units"), data.get("up")
    if units is not None and units not in ("m", "mm"):
        raise ConfigError(f"{src}: units: expected one of 'm', 'mm', got {units!r}")
    if up is not None and up not in ("y", "z"):
        raise ConfigError(f"{src}: up: expected one of 'y', 'z', got {up!r}")
    pts = data.get("point", [])
    if not isinstance(pts, list) or not all(isinstance(e, dict) for e in pts):
        raise ConfigError(f"{src}: point: expected an array of tables ([[point]]), "
                          f"got {pts!r}")
    names, mocap, table = [], [], []
    for i, e in enumerate(pts):
        key = f"point[{i}]"
        extra = sorted(set(e) - {"name", "mocap", "table"})
        if extra:
            raise ConfigError(f"{src}: {key}.{extra[0]}: expected one of name, mocap, "
                              f"table, got an unknown key")
        name = e.get("name", str(i))
        if not isinstance(name, str):
            raise ConfigError(f"{src}: {key}.name: expected a string, got {name!r}")
        for k, sizes in (("mocap", (3,)), ("table", (2, 3))):
            v = e.get(k)
            if not (isinstance(v, list) and len(v) in sizes and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                    for x in v)):
                want = " or ".join(str(n) for n in sizes)
                raise ConfigError(f"{src}: {key}.{k}: expected a list of {want} finite "
                                  f"numbers, got {v!r}")
        names.append(name)
        mocap.append([float(x) for x in e["mocap"]])
        tb = [float(x) for x in e["table"]]
        table.append(tb + [0.0] * (3 - len(tb)))
    return names, np.array(mocap).reshape(-1, 3), np.array(table).reshape(-1, 3), units, up


def _num(v: float) -> str:
    # 12 significant digits: a rotation within 1e-11, far inside the config's 1e-6
    v = float(v)
    return f"{0.0 if abs(v) < 1e-14 else v:.12g}"      # no 4e-17 for a zero


def section_text(c: Calibration) -> str:
    """The [relay.transform] section (TOML) of a calibration."""
    rows = ",\n".join(f"    [{', '.join(_num(v) for v in row)}]" for row in c.rotation)
    return (f"[relay.transform]\nup = \"{c.up}\"\nunits = \"{c.units}\"\n"
            f"matrix = [\n{rows},\n]\n"
            f"offset_m = [{', '.join(_num(v) for v in c.offset_m)}]\n")


def report_text(c: Calibration) -> str:
    lines = [section_text(c).rstrip("\n"),
             f"# {len(c.names)} points: residual rms {c.rms_mm:.3f} mm, max {c.max_mm:.3f} mm",
             f"# tilt of the table normal from the mocap's {c.up} axis {c.tilt_deg:.3f} deg, "
             f"yaw {c.yaw_deg:.4f} deg, best-fit scale {c.fit_scale:.6f} x {c.units}"]
    for n, r in zip(c.names, c.residuals_m):
        lines.append(f"#   {n}: {r * 1e3:.3f} mm")
    lines += [f"# warning: {w}" for w in c.warnings()]
    return "\n".join(lines)


def add_parser(rsub, parents=()) -> None:
    """``calibrate`` under ``ground relay``'s subparsers; ``parents``: ``--json`` (and
    ``-c``, unused: the points file is all it reads)."""
    p = rsub.add_parser("calibrate", parents=list(parents),
                        help="the mocap -> table transform from known points",
                        description="Solve the [relay.transform] section (rotation and "
                        "offset) from >= 3 points whose mocap and table coordinates are "
                        "known; the points file is TOML (ground/relay/calibrate.py).")
    p.add_argument("points_file", type=Path, metavar="POINTS_FILE",
                   help="TOML: [[point]] mocap = [x, y, z], table = [x, y] (m)")
    p.add_argument("--units", choices=("m", "mm"), default=None,
                   help="the mocap coordinates' unit (default: the file's, else m)")
    p.add_argument("--up", choices=("y", "z"), default=None,
                   help="the mocap axis along the table normal (default: the file's, else z)")


def main(args) -> int:
    """Run the command; ConfigError (exit 2 in ground's main) on a bad points file."""
    names, mocap, table, units, up = read_points(args.points_file)
    units = args.units or units or "m"
    up = args.up or up or "z"
    c = solve(mocap, table, units=units, up=up, names=names)
    if getattr(args, "json", False):
        print(json.dumps(c.as_dict(), indent=2))
    else:
        print(report_text(c))
    return 0
