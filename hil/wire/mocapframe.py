"""The emulated motion-capture system's frame: where a table pose lies in mocap axes.

The relay turns a rigid body's mocap-frame position and quaternion into a table pose
(docs/interfaces.md, the relay's transform; ground/relay/transform.py). The emulators
of ``hil serve --mocap natnet`` go the other way, with the same formulas, written here
again because hil does not depend on the ground station's code:

    A = [[1,0,0],[0,0,-1],[0,1,0]] for up = "y" (OptiTrack's default), I for up = "z"
    R = Rz(yaw) @ A, or ``matrix`` (a rotation, rows) in its place; s = 1 (m) or 0.001 (mm)
    forward:  p_table = R @ (s * p_mocap) + offset_m;  theta = atan2(m[1], m[0]), m = R @ Rb @ x
    inverse:  p_mocap = R.T @ ([x, y, z] - offset_m) / s;  Rb = R.T @ Rz(theta) @ A

(for up = "y", Rb = R.T @ Rz(theta) @ A keeps the body's own up axis along the mocap's
y, as a rigid body made level on the table in Motive has it).

``hil serve --mocap-frame up=y,units=mm,yaw_deg=30,offset_m=1:2:0[,matrix=9 numbers
separated by ':'][,z_m=0.0]`` (z_m: the body's height above the table, m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MocapFrame", "parse_mocap_frame", "quaternion_of"]

_A_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quaternion_of(rot: np.ndarray) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation matrix (3, 3), qw >= 0 (Shepperd's method: the
    largest of the four squares first, so that no division loses precision)."""
    m = rot
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        w = math.sqrt(1.0 + tr) * 2.0
        q = (0.25 * w, (m[2, 1] - m[1, 2]) / w, (m[0, 2] - m[2, 0]) / w,
             (m[1, 0] - m[0, 1]) / w)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        w = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = ((m[2, 1] - m[1, 2]) / w, 0.25 * w, (m[0, 1] + m[1, 0]) / w,
             (m[0, 2] + m[2, 0]) / w)
    elif m[1, 1] > m[2, 2]:
        w = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = ((m[0, 2] - m[2, 0]) / w, (m[0, 1] + m[1, 0]) / w, 0.25 * w,
             (m[1, 2] + m[2, 1]) / w)
    else:
        w = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = ((m[1, 0] - m[0, 1]) / w, (m[0, 2] + m[2, 0]) / w, (m[1, 2] + m[2, 1]) / w,
             0.25 * w)
    qw, qx, qy, qz = q
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return (qx / n, qy / n, qz / n, qw / n)


@dataclass(frozen=True)
class MocapFrame:
    """The emulated system's axes (the relay's ``[relay.transform]`` keys).

    up: "z" | "y"; units: "m" | "mm"; yaw_deg: deg; offset_m: (3,) m, the table-frame
    position of the mocap origin; matrix: () or 9 numbers (a 3x3 rotation, rows) in
    place of Rz(yaw) @ A; z_m: the body's height above the table (m).
    """

    up: str = "z"
    units: str = "m"
    yaw_deg: float = 0.0
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    matrix: tuple[float, ...] = ()
    z_m: float = 0.0

    @property
    def scale(self) -> float:
        """s: metres per source unit."""
        return 0.001 if self.units == "mm" else 1.0

    @property
    def axes(self) -> np.ndarray:
        """A (3, 3): mocap axes -> table axes before the yaw."""
        return _A_Y if self.up == "y" else np.eye(3)

    @property
    def rotation(self) -> np.ndarray:
        """R (3, 3): mocap frame -> table frame."""
        if self.matrix:
            return np.array(self.matrix, dtype=float).reshape(3, 3)
        return _rz(math.radians(self.yaw_deg)) @ self.axes

    def to_mocap(self, x: float, y: float, theta: float
                 ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """A table pose (x m, y m, theta rad) as the mocap system reports it: position
        (3,) in its units and its frame, quaternion (qx, qy, qz, qw)."""
        r = self.rotation
        p = r.T @ (np.array([x, y, self.z_m]) - np.array(self.offset_m)) / self.scale
        rb = r.T @ _rz(theta) @ self.axes
        return (float(p[0]), float(p[1]), float(p[2])), quaternion_of(rb)

    def body_rotation(self, theta: float) -> np.ndarray:
        """Rb (3, 3) of a body at attitude theta (rad), in the mocap frame."""
        return self.rotation.T @ _rz(theta) @ self.axes


_KEYS = ("up", "units", "yaw_deg", "offset_m", "matrix", "z_m")


def parse_mocap_frame(text: str | None) -> MocapFrame:
    """``up=y,units=mm,yaw_deg=30,offset_m=1:2:0`` -> MocapFrame; ValueError with one
    line naming the key, what was expected and what came."""
    if not text:
        return MocapFrame()
    kw: dict = {}
    for item in text.split(","):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or key not in _KEYS:
            raise ValueError(f"--mocap-frame: expected KEY=VALUE with KEY one of "
                             f"{', '.join(_KEYS)}, got {item!r}")
        if key in kw:
            raise ValueError(f"--mocap-frame: {key}: given twice")
        if key == "up":
            if value not in ("y", "z"):
                raise ValueError(f"--mocap-frame: up: expected 'y' or 'z', got {value!r}")
            kw[key] = value
        elif key == "units":
            if value not in ("m", "mm"):
                raise ValueError(f"--mocap-frame: units: expected 'm' or 'mm', got {value!r}")
            kw[key] = value
        else:
            n = {"yaw_deg": 1, "z_m": 1, "offset_m": 3, "matrix": 9}[key]
            try:
                nums = tuple(float(v) for v in value.split(":"))
            except ValueError:
                nums = ()
            if len(nums) != n or not all(math.isfinite(v) for v in nums):
                raise ValueError(f"--mocap-frame: {key}: expected {n} finite number"
                                 f"{'s separated by :' if n > 1 else ''}, got {value!r}")
            kw[key] = nums[0] if n == 1 else nums
    if "matrix" in kw:
        m = np.array(kw["matrix"]).reshape(3, 3)
        if (not np.allclose(m @ m.T, np.eye(3), atol=1e-6)
                or abs(np.linalg.det(m) - 1.0) > 1e-6):
            raise ValueError(f"--mocap-frame: matrix: expected a rotation (orthonormal, "
                             f"determinant +1), got {kw['matrix']}")
    return MocapFrame(**kw)
