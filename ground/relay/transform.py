"""The motion-capture frame -> the table frame (docs/interfaces.md, the relay's
transform; the spec's formulas, the same as hil/wire/mocapframe.py's emulator):

    A = [[1,0,0],[0,0,-1],[0,1,0]] for up = "y" (OptiTrack's default: x_t = x_m,
        y_t = -z_m, z_t = y_m), I for up = "z"
    R = Rz(yaw) @ A, or ``matrix`` (a rotation, rows; ``ground relay calibrate``'s)
    s = 1 (units = "m") or 0.001 ("mm")
    forward:  p_table = R @ (s * p_mocap) + offset_m
              theta = atan2(m[1], m[0]), m = R @ Rb @ [1, 0, 0] (Rb: the body's
              rotation from its quaternion), theta in (-pi, pi]
    inverse:  p_mocap = R.T @ ([x, y, z_t] - offset_m) / s;  Rb = R.T @ Rz(theta) @ A,
              its quaternion with qw >= 0

:class:`Transform` is built once (numpy for the checks), and its per-frame
:meth:`Transform.planar` is plain float arithmetic on the nine precomputed entries:
for 3-vectors that is several times faster than numpy's per-call overhead, and the
relay calls it for every rigid body of every frame.

The inverse (:meth:`Transform.to_mocap`) is for tests and simulators. hil may import
ground (import-linter forbids only ground -> hil), and this module imports nothing of
the relay's vendor libraries; hil's own emulator keeps its copy of the formulas
(hil/wire/mocapframe.py) and tests/ground/test_relay_transform.py checks that the two
agree.
"""

from __future__ import annotations

import math

import numpy as np

from flightsw.schema import ConfigError

__all__ = ["Transform", "axes", "rz", "quaternion_of", "rotation_of", "ORTHONORMAL_TOL"]

ORTHONORMAL_TOL = 1e-6      # |R @ R.T - I| entries and |det R - 1|: a rotation within this
_A_Y = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))
_KEY = "relay.transform"


def axes(up: str) -> np.ndarray:
    """A (3, 3): the mocap axes -> the table axes before the yaw ("y": Y-up, "z": I)."""
    return np.array(_A_Y) if up == "y" else np.eye(3)


def rz(angle: float) -> np.ndarray:
    """Rz (3, 3): a rotation by ``angle`` (rad) about z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_of(q) -> np.ndarray:
    """Rb (3, 3) of a quaternion (qx, qy, qz, qw), normalised first."""
    qx, qy, qz, qw = (float(v) for v in q)
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    return np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])


def quaternion_of(rot) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation matrix (3, 3), qw >= 0, unit length (Shepperd:
    the largest of the four squares first, so no division loses precision)."""
    m = np.asarray(rot, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        w = math.sqrt(1.0 + tr) * 2.0
        qw, qx, qy, qz = 0.25 * w, (m[2, 1] - m[1, 2]) / w, (m[0, 2] - m[2, 0]) / w, \
            (m[1, 0] - m[0, 1]) / w
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        w = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        qw, qx, qy, qz = (m[2, 1] - m[1, 2]) / w, 0.25 * w, (m[0, 1] + m[1, 0]) / w, \
            (m[0, 2] + m[2, 0]) / w
    elif m[1, 1] > m[2, 2]:
        w = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        qw, qx, qy, qz = (m[0, 2] - m[2, 0]) / w, (m[0, 1] + m[1, 0]) / w, 0.25 * w, \
            (m[1, 2] + m[2, 1]) / w
    else:
        w = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        qw, qx, qy, qz = (m[1, 0] - m[0, 1]) / w, (m[0, 2] + m[2, 0]) / w, \
            (m[1, 2] + m[2, 1]) / w, 0.25 * w
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return (float(qx / n), float(qy / n), float(qz / n), float(qw / n))


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class Transform:
    """The [relay.transform] section, checked, with R, s and the offset precomputed.

    ``up``: "z" | "y"; ``units``: "m" | "mm"; ``yaw_deg``: deg; ``offset_m``: (3,) m,
    the table-frame position of the mocap origin; ``matrix``: () or 3 rows of 3 (a
    rotation in place of Rz(yaw) @ A). Raises ConfigError("relay.transform.KEY:
    expected ..., got ...") on a bad value.
    """

    def __init__(self, up: str = "z", units: str = "m", yaw_deg: float = 0.0,
                 offset_m=(0.0, 0.0, 0.0), matrix=()):
        if up not in ("z", "y"):
            raise ConfigError(f"{_KEY}.up: expected one of 'z', 'y', got {up!r}")
        if units not in ("m", "mm"):
            raise ConfigError(f"{_KEY}.units: expected one of 'm', 'mm', got {units!r}")
        if not _finite(yaw_deg):
            raise ConfigError(f"{_KEY}.yaw_deg: expected a finite number (deg), got {yaw_deg!r}")
        off = tuple(offset_m) if isinstance(offset_m, (list, tuple)) else None
        if off is None or len(off) != 3 or not all(_finite(v) for v in off):
            raise ConfigError(f"{_KEY}.offset_m: expected a list of 3 finite numbers (m), "
                              f"got {offset_m!r}")
        self.up, self.units, self.yaw_deg = up, units, float(yaw_deg)
        self.offset_m = tuple(float(v) for v in off)
        self.scale = 0.001 if units == "mm" else 1.0
        self.axes = axes(up)
        if matrix is None or (isinstance(matrix, (list, tuple)) and len(matrix) == 0):
            self.matrix: tuple = ()
            self.rotation = rz(math.radians(self.yaw_deg)) @ self.axes
        else:
            self.matrix = self._check_matrix(matrix)
            self.rotation = np.array(self.matrix)
        r = self.rotation
        # the per-frame path's constants: rows of s * R for positions, R for directions
        s = self.scale
        (self._p00, self._p01, self._p02), (self._p10, self._p11, self._p12) = \
            [tuple(float(s * v) for v in row) for row in r[:2]]
        (self._r00, self._r01, self._r02), (self._r10, self._r11, self._r12) = \
            [tuple(float(v) for v in row) for row in r[:2]]
        self._ox, self._oy = self.offset_m[0], self.offset_m[1]

    @staticmethod
    def _check_matrix(matrix) -> tuple:
        rows_ok = (isinstance(matrix, (list, tuple)) and len(matrix) == 3 and all(
            isinstance(r, (list, tuple)) and len(r) == 3 and all(_finite(v) for v in r)
            for r in matrix))
        if not rows_ok:
            raise ConfigError(f"{_KEY}.matrix: expected [] or 3 rows of 3 finite numbers, "
                              f"got {matrix!r}")
        m = np.array(matrix, dtype=float)
        worst = float(np.max(np.abs(m @ m.T - np.eye(3))))
        det = float(np.linalg.det(m))
        if worst > ORTHONORMAL_TOL or abs(det - 1.0) > ORTHONORMAL_TOL:
            raise ConfigError(f"{_KEY}.matrix: expected a rotation (orthonormal rows within "
                              f"{ORTHONORMAL_TOL:g}, determinant +1), got "
                              f"max |R R^T - I| {worst:.3g}, determinant {det:.9g}")
        return tuple(tuple(float(v) for v in r) for r in m)

    @classmethod
    def from_section(cls, section) -> "Transform":
        """From ground.config.TransformSection (or anything with its five attributes)."""
        return cls(section.up, section.units, section.yaw_deg, section.offset_m,
                   section.matrix)

    # -- the per-frame path ----------------------------------------------------------

    def planar(self, position, quaternion) -> tuple[float, float, float]:
        """(x m, y m, theta rad in (-pi, pi]) in the table frame from a rigid body's
        position (3,) (source units, mocap frame) and quaternion (qx, qy, qz, qw) (mocap
        frame, normalised here). A zero quaternion gives theta NaN (the relay sends a
        non-finite pose as untracked)."""
        px, py, pz = position
        qx, qy, qz, qw = quaternion
        n2 = qx * qx + qy * qy + qz * qz + qw * qw
        if not n2 > 0.0:
            th = math.nan
        else:
            # the body's x axis in the mocap frame: Rb's first column (over |q|^2, so
            # that an unnormalised quaternion needs no square root; atan2 ignores scale)
            bx = n2 - 2.0 * (qy * qy + qz * qz)
            by = 2.0 * (qx * qy + qz * qw)
            bz = 2.0 * (qx * qz - qy * qw)
            th = math.atan2(self._r10 * bx + self._r11 * by + self._r12 * bz,
                            self._r00 * bx + self._r01 * by + self._r02 * bz)
            if th == -math.pi:          # (-pi, pi]
                th = math.pi
        return (self._p00 * px + self._p01 * py + self._p02 * pz + self._ox,
                self._p10 * px + self._p11 * py + self._p12 * pz + self._oy, th)

    __call__ = planar

    # -- the inverse (simulators, tests) -----------------------------------------------

    def to_mocap(self, x: float, y: float, theta: float, z: float = 0.0
                 ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """A table pose (x m, y m, theta rad) at height ``z`` (m) as the mocap system
        reports it: position (3,) in source units, mocap frame, and quaternion (qx, qy,
        qz, qw) with qw >= 0."""
        r = self.rotation
        p = r.T @ (np.array([x, y, z]) - np.array(self.offset_m)) / self.scale
        rb = r.T @ rz(theta) @ self.axes
        return (float(p[0]), float(p[1]), float(p[2])), quaternion_of(rb)

    def table_point(self, position) -> np.ndarray:
        """(3,) m: a mocap-frame point (source units) in the table frame, z included."""
        return self.rotation @ (self.scale * np.asarray(position, dtype=float)) \
            + np.array(self.offset_m)
