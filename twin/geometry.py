"""SE(3) helpers. Transforms are 4x4 float64 matrices ``T_a_b`` = pose of frame b in frame a.

Quaternions are MuJoCo order (w, x, y, z).
"""

from __future__ import annotations

import mujoco
import numpy as np
import numpy.typing as npt


def make_transform(rotation: npt.ArrayLike | None = None, translation: npt.ArrayLike | None = None) -> np.ndarray:
    """4x4 transform from a 3x3 rotation matrix and a translation [m] (identity parts by default)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = np.asarray(rotation, dtype=float).reshape(3, 3)
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=float).reshape(3)
    return T


def invert(T: npt.ArrayLike) -> np.ndarray:
    """Inverse of a rigid transform (uses R^T, never a general matrix inverse)."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def quat_to_mat(quat: npt.ArrayLike) -> np.ndarray:
    """3x3 rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    q = np.asarray(quat, dtype=float).reshape(4)
    q = q / np.linalg.norm(q)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def mat_to_quat(R: npt.ArrayLike) -> np.ndarray:
    """(w, x, y, z) unit quaternion of a 3x3 rotation matrix, with w >= 0."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).reshape(9))
    return q if q[0] >= 0 else -q


def pose_to_transform(pos: npt.ArrayLike, quat: npt.ArrayLike) -> np.ndarray:
    """4x4 transform from a position [m] and a (w, x, y, z) quaternion."""
    return make_transform(quat_to_mat(quat), pos)


def transform_points(T: npt.ArrayLike, points: npt.ArrayLike) -> np.ndarray:
    """Apply ``T`` (4x4) to points of shape (N, 3); returns (N, 3)."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix drawn uniformly from SO(3) (Shoemake's method)."""
    u1, u2, u3 = rng.random(3)
    q = np.array(
        [
            np.sqrt(u1) * np.cos(2 * np.pi * u3),
            np.sqrt(1 - u1) * np.sin(2 * np.pi * u2),
            np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
            np.sqrt(u1) * np.sin(2 * np.pi * u3),
        ]
    )
    return quat_to_mat(q)


def rotation_about_z(angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` [rad] about z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_angle(R: npt.ArrayLike) -> float:
    """Angle [rad] of a rotation matrix (0..pi)."""
    c = (np.trace(np.asarray(R, dtype=float)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
