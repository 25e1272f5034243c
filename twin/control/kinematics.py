"""Forward kinematics of the arm from the UR5e DH table, in plain numpy (no MuJoCo).

This is the arm's kinematics as a controller cabinet knows it: the safety layer uses it to keep the
TCP inside the workspace box, and the tests use it as an FK independent of the MuJoCo model that the
IK optimises on. The tool offset is the gripper's ``tcp`` site: 142 mm along the flange z axis.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: UR5e DH parameters (Universal Robots): d [m], a [m], alpha [rad] of joints 1..6.
UR5E_D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
UR5E_A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
UR5E_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
#: Pose of the gripper TCP in the flange frame (gripper.xml: tcp site 0.142 m along the flange z).
T_FLANGE_TCP = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0.142], [0, 0, 0, 1.0]])
#: Distance [m] from the shoulder (joint 2 axis) beyond which no TCP position is reachable:
#: upper arm + forearm + wrist offsets + tool, a bound used to call a target out of reach at once.
MAX_REACH = float(abs(UR5E_A[1]) + abs(UR5E_A[2]) + np.hypot(UR5E_D[4], UR5E_D[5] + T_FLANGE_TCP[2, 3]) + UR5E_D[3])
#: Position of the shoulder joint in the base frame [m].
SHOULDER = np.array([0.0, 0.0, UR5E_D[0]])


def flange_pose(q: npt.ArrayLike) -> np.ndarray:
    """Pose T_base_flange (4x4) of the flange for joint angles ``q`` (6,) [rad]."""
    q = np.asarray(q, dtype=float).reshape(6)
    T = np.eye(4)
    for theta, d, a, alpha in zip(q, UR5E_D, UR5E_A, UR5E_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        T = T @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]]
        )
    return T


def tcp_pose(q: npt.ArrayLike) -> np.ndarray:
    """Pose T_base_tcp (4x4) of the gripper TCP for joint angles ``q`` (6,) [rad]."""
    return flange_pose(q) @ T_FLANGE_TCP


def tcp_positions(qs: npt.ArrayLike) -> np.ndarray:
    """TCP positions (N, 3) [m] for joint configurations ``qs`` (N, 6) [rad]."""
    qs = np.asarray(qs, dtype=float).reshape(-1, 6)
    n = len(qs)
    T = np.broadcast_to(np.eye(4), (n, 4, 4))
    for j in range(6):  # flange_pose's chain of DH transforms, all configurations at once
        ct, st = np.cos(qs[:, j]), np.sin(qs[:, j])
        ca, sa, a, d = np.cos(UR5E_ALPHA[j]), np.sin(UR5E_ALPHA[j]), UR5E_A[j], UR5E_D[j]
        A = np.zeros((n, 4, 4))
        A[:, 0] = np.stack([ct, -st * ca, st * sa, a * ct], axis=1)
        A[:, 1] = np.stack([st, ct * ca, -ct * sa, a * st], axis=1)
        A[:, 2] = (0.0, sa, ca, d)
        A[:, 3, 3] = 1.0
        T = T @ A
    return (T @ T_FLANGE_TCP)[:, :3, 3]
