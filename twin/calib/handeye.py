"""Eye-to-hand hand-eye calibration: the fixed camera's pose in the robot base frame.

Data: for each robot pose i, the flange pose ``T_base_flange[i]`` (from the robot) and the pose of
the flange-mounted marker in the camera, ``T_camera_marker[i]`` (from the image). Unknowns:
``T_base_camera`` and ``T_flange_marker``, linked by
``T_base_camera @ T_camera_marker[i] = T_base_flange[i] @ T_flange_marker``.

OpenCV conventions (see shared/REFERENCE.md section 6):
- cv2.calibrateHandEye (TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS) is written for eye-in-hand; for
  eye-to-hand the inverted robot poses (base -> flange) go in the gripper2base slots, and the result
  is camera -> base, i.e. T_base_camera.
- cv2.calibrateRobotWorldHandEye (SHAH, LI) solves both unknowns from absolute poses: with
  world2cam = T_marker_camera and base2gripper = T_flange_base it returns base2world = T_camera_base
  and gripper2cam = T_marker_flange.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from twin.errors import CalibrationError
from twin.geometry import invert, make_transform, rotation_angle

HAND_EYE_METHODS: tuple[str, ...] = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
ROBOT_WORLD_METHODS: tuple[str, ...] = ("SHAH", "LI")
ALL_METHODS: tuple[str, ...] = HAND_EYE_METHODS + ROBOT_WORLD_METHODS
#: Joint reprojection refinement started from the best OpenCV solution (see refine_by_reprojection).
REFINED = "REFINED"

#: Two robot poses closer than this count as one (repeated) pose: [m] and [rad].
DUPLICATE_TRANSLATION = 1e-3
DUPLICATE_ROTATION = np.deg2rad(0.5)
#: The relative rotations must exceed this angle [rad] and span two axes.
MIN_ROTATION = np.deg2rad(5.0)
MIN_AXIS_SPREAD = 0.1


@dataclass(frozen=True)
class HandEyeResult:
    """One method's solution.

    Attributes:
        method: OpenCV method name.
        T_base_camera: 4x4 camera pose (OpenCV camera frame) in the robot base frame.
        T_flange_marker: 4x4 marker pose in the flange frame.
        residual_translation: Per-sample distance [m] between T_base_camera @ T_camera_marker and
            T_base_flange @ T_flange_marker.
        residual_rotation: Per-sample angle [rad] between the same two poses.
        reprojection_rms: RMS corner reprojection error [px] (REFINED only).
    """

    method: str
    T_base_camera: np.ndarray
    T_flange_marker: np.ndarray
    residual_translation: np.ndarray = field(repr=False)
    residual_rotation: np.ndarray = field(repr=False)
    reprojection_rms: float | None = None

    @property
    def rms_translation(self) -> float:
        """RMS translation residual [m]."""
        return float(np.sqrt(np.mean(self.residual_translation**2)))

    @property
    def rms_rotation(self) -> float:
        """RMS rotation residual [rad]."""
        return float(np.sqrt(np.mean(self.residual_rotation**2)))


def mean_rotation(rotations: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotation matrices (projection of their sum onto SO(3))."""
    U, _, Vt = np.linalg.svd(np.sum(rotations, axis=0))
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def check_motion(T_base_flange: Sequence[np.ndarray]) -> None:
    """Refuse robot pose sets that determine no unique hand-eye solution.

    Raises:
        CalibrationError: fewer than 3 distinct poses, (near) pure translations, or rotations about
            a single axis only.
    """
    n = len(T_base_flange)
    if n < 3:
        raise CalibrationError(f"hand-eye calibration needs at least 3 robot poses, got {n}")
    for i in range(n):
        for j in range(i + 1, n):
            dt = np.linalg.norm(T_base_flange[i][:3, 3] - T_base_flange[j][:3, 3])
            dr = rotation_angle(T_base_flange[i][:3, :3].T @ T_base_flange[j][:3, :3])
            if dt < DUPLICATE_TRANSLATION and dr < DUPLICATE_ROTATION:
                raise CalibrationError(
                    f"robot poses {i} and {j} repeat each other ({dt * 1000:.2f} mm, {np.degrees(dr):.2f} deg apart); "
                    "give distinct poses"
                )
    axes, angles = [], []
    for i in range(1, n):
        R = T_base_flange[0][:3, :3].T @ T_base_flange[i][:3, :3]
        rvec = cv2.Rodrigues(R)[0].ravel()
        angle = np.linalg.norm(rvec)
        angles.append(angle)
        if angle > MIN_ROTATION:
            axes.append(rvec / angle)
    if max(angles) < MIN_ROTATION:
        raise CalibrationError(
            f"the robot poses differ by at most {np.degrees(max(angles)):.2f} deg of rotation: pure translations leave "
            f"the hand-eye rotation undetermined; rotate the flange by >= {np.degrees(MIN_ROTATION):.0f} deg about two "
            "different axes"
        )
    spread = np.linalg.svd(np.array(axes), compute_uv=False)
    if len(axes) < 2 or spread[1] / spread[0] < MIN_AXIS_SPREAD:
        raise CalibrationError(
            "all robot rotations are about one axis: rotate the flange about at least two different axes"
        )


def _residuals(T_base_flange, T_camera_marker, T_base_camera, T_flange_marker) -> tuple[np.ndarray, np.ndarray]:
    dt, dr = [], []
    for Tbf, Tcm in zip(T_base_flange, T_camera_marker, strict=True):
        seen = T_base_camera @ Tcm
        carried = Tbf @ T_flange_marker
        dt.append(np.linalg.norm(seen[:3, 3] - carried[:3, 3]))
        dr.append(rotation_angle(seen[:3, :3].T @ carried[:3, :3]))
    return np.array(dt), np.array(dr)


def solve_eye_to_hand(
    T_base_flange: Sequence[npt.ArrayLike], T_camera_marker: Sequence[npt.ArrayLike], method: str = "TSAI"
) -> HandEyeResult:
    """Solve for the fixed camera's pose from paired robot and marker poses.

    Args:
        T_base_flange: Flange poses (4x4) reported by the robot.
        T_camera_marker: Marker poses (4x4) measured by the camera, same order.
        method: One of ALL_METHODS.
    """
    method = method.upper()
    if method not in ALL_METHODS:
        raise CalibrationError(f"unknown hand-eye method {method!r}; valid: {', '.join(ALL_METHODS)}")
    Tbf = [np.asarray(T, dtype=np.float64) for T in T_base_flange]
    Tcm = [np.asarray(T, dtype=np.float64) for T in T_camera_marker]
    if len(Tbf) != len(Tcm):
        raise CalibrationError(f"got {len(Tbf)} robot poses but {len(Tcm)} marker poses; they must pair up")
    check_motion(Tbf)
    Tfb = [invert(T) for T in Tbf]
    if method in HAND_EYE_METHODS:
        R, t = cv2.calibrateHandEye(
            [T[:3, :3] for T in Tfb],
            [T[:3, 3:4] for T in Tfb],
            [T[:3, :3] for T in Tcm],
            [T[:3, 3:4] for T in Tcm],
            method=getattr(cv2, f"CALIB_HAND_EYE_{method}"),
        )
        T_base_camera = make_transform(R, t.ravel())
        # The marker offset follows from each sample; average them.
        offsets = [Tfb_i @ T_base_camera @ Tcm_i for Tfb_i, Tcm_i in zip(Tfb, Tcm, strict=True)]
        T_flange_marker = make_transform(
            mean_rotation([T[:3, :3] for T in offsets]), np.mean([T[:3, 3] for T in offsets], axis=0)
        )
    else:
        Tmc = [invert(T) for T in Tcm]
        R_cb, t_cb, R_mf, t_mf = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in Tmc],
            [T[:3, 3:4] for T in Tmc],
            [T[:3, :3] for T in Tfb],
            [T[:3, 3:4] for T in Tfb],
            method=getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method}"),
        )
        T_base_camera = invert(make_transform(R_cb, t_cb.ravel()))
        T_flange_marker = invert(make_transform(R_mf, t_mf.ravel()))
    if not np.all(np.isfinite(T_base_camera)):
        raise CalibrationError(f"method {method} returned no finite solution for these {len(Tbf)} poses")
    dt, dr = _residuals(Tbf, Tcm, T_base_camera, T_flange_marker)
    return HandEyeResult(method, T_base_camera, T_flange_marker, dt, dr)


def pose_error(T_estimate: np.ndarray, T_truth: np.ndarray) -> tuple[float, float]:
    """(translation error [m], rotation error [rad]) between two poses."""
    return float(np.linalg.norm(T_estimate[:3, 3] - T_truth[:3, 3])), rotation_angle(
        T_estimate[:3, :3].T @ T_truth[:3, :3]
    )


def _pose_vector(T: np.ndarray) -> np.ndarray:
    return np.r_[cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]]


def _pose_matrix(v: np.ndarray) -> np.ndarray:
    return make_transform(cv2.Rodrigues(v[:3])[0], v[3:])


def refine_by_reprojection(
    T_base_flange: Sequence[npt.ArrayLike],
    T_camera_marker: Sequence[npt.ArrayLike],
    corners: Sequence[npt.ArrayLike],
    K: npt.ArrayLike,
    marker_length: float,
    initial: HandEyeResult,
    *,
    loss_scale: float = 1.0,
) -> HandEyeResult:
    """Refine T_base_camera and T_flange_marker together by minimising the marker corners' reprojection error.

    The OpenCV solvers work on per-image marker poses, whose rotation is poorly determined for a small,
    nearly fronto-parallel marker (IPPE's two solutions are close and noise can flip them). Here the 12
    unknowns are fitted to all 4N detected corners directly (Levenberg-Marquardt style trust region,
    soft-L1 loss with ``loss_scale`` [px] so that a stray corner cannot dominate), which is the maximum
    likelihood estimate under pixel noise.

    Args:
        T_base_flange: Flange poses (4x4) reported by the robot.
        T_camera_marker: The per-image marker poses (for residuals comparable with the other methods).
        corners: Detected (4, 2) corners per sample, ArUco order.
        K: Camera matrix used for detection.
        marker_length: Marker side [m].
        initial: Starting point (an OpenCV method's result).
    """
    from scipy.optimize import least_squares

    from twin.calib.aruco import marker_object_points

    Tbf = [np.asarray(T, dtype=np.float64) for T in T_base_flange]
    observed = np.array([np.asarray(c, dtype=np.float64).reshape(4, 2) for c in corners])
    K = np.asarray(K, dtype=np.float64)
    obj = np.c_[marker_object_points(marker_length), np.ones(4)]

    def residuals(x: np.ndarray) -> np.ndarray:
        T_camera_base = invert(_pose_matrix(x[:6]))
        T_fm = _pose_matrix(x[6:])
        out = []
        for T, uv in zip(Tbf, observed, strict=True):
            p = (T_camera_base @ T @ T_fm @ obj.T)[:3].T
            proj = p @ K.T
            out.append((proj[:, :2] / proj[:, 2:3] - uv).ravel())
        return np.concatenate(out)

    x0 = np.r_[_pose_vector(initial.T_base_camera), _pose_vector(initial.T_flange_marker)]
    fit = least_squares(residuals, x0, loss="soft_l1", f_scale=loss_scale, x_scale="jac")
    T_base_camera, T_flange_marker = _pose_matrix(fit.x[:6]), _pose_matrix(fit.x[6:])
    measured = [np.asarray(T, dtype=np.float64) for T in T_camera_marker]
    dt, dr = _residuals(Tbf, measured, T_base_camera, T_flange_marker)
    rms_px = float(np.sqrt(np.mean(residuals(fit.x) ** 2) * 2))  # per corner (two coordinates)
    return HandEyeResult(REFINED, T_base_camera, T_flange_marker, dt, dr, reprojection_rms=rms_px)
