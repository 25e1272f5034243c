"""Calibration procedures run through the Controller and Camera interfaces.

- :func:`collect_handeye_samples`: move to each planned pose, capture, detect the marker, and pair
  its pose with the flange pose the robot reports; reject unusable samples with a reason.
- :func:`run_handeye`: solve with every method and keep one.
- :func:`nine_point`: board circle centres in the image paired with the TCP touching them.

Noise realism (:class:`CalibrationNoise`) is applied where a real cell has it: detected corners,
the robot's reported pose (repeatability), the intrinsics the detector believes, depth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.calib.aruco import MarkerDetector, MarkerObservation
from twin.calib.handeye import (
    ALL_METHODS,
    REFINED,
    HandEyeResult,
    check_motion,
    refine_by_reprojection,
    solve_eye_to_hand,
)
from twin.calib.plane import PlaneFit, detect_circle_grid, fit_plane
from twin.calib.planner import PlannedPose
from twin.camera import Camera
from twin.control.controller import Controller
from twin.control.kinematics import flange_pose
from twin.errors import CalibrationError, ConfigError
from twin.geometry import rotation_angle
from twin.seeds import rng_for

#: Samples whose marker reprojection error exceeds this [px] are rejected.
MAX_REPROJECTION_ERROR = 0.6


@dataclass(frozen=True)
class CalibrationNoise:
    """Noise levels of a simulated calibration (all zero = ideal).

    Attributes:
        corner_px: Std. dev. of the detected marker corners / circle centres [px].
        robot_translation: Std. dev. per axis of the reported flange / TCP position [m].
        robot_rotation: Std. dev. of the reported flange rotation angle [rad].
        focal_error: Relative error of the focal lengths the detector believes (e.g. 0.005).
        principal_error: Error of the principal point the detector believes [px].
    """

    corner_px: float = 0.0
    robot_translation: float = 0.0
    robot_rotation: float = 0.0
    focal_error: float = 0.0
    principal_error: float = 0.0

    @classmethod
    def realistic(cls) -> CalibrationNoise:
        """0.3 px corners, 0.1 mm / 0.05 deg robot repeatability (issue 7's reference level)."""
        return cls(corner_px=0.3, robot_translation=1e-4, robot_rotation=np.deg2rad(0.05))

    def believed_K(self, K: np.ndarray) -> np.ndarray:
        """The camera matrix a detector with this intrinsics error would use."""
        Kb = np.array(K, dtype=float)
        Kb[0, 0] *= 1 + self.focal_error
        Kb[1, 1] *= 1 + self.focal_error
        Kb[0, 2] += self.principal_error
        Kb[1, 2] += self.principal_error
        return Kb

    def perturb_pose(self, T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A reported pose: translation and rotation noise added to the true one."""
        out = T.copy()
        out[:3, 3] += rng.normal(0.0, self.robot_translation, 3)
        if self.robot_rotation > 0:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = rng.normal(0.0, self.robot_rotation)
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            out[:3, :3] = (np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K) @ T[:3, :3]
        return out


def _noise_rng(rng: np.random.Generator | None, noise: CalibrationNoise) -> np.random.Generator:
    """``rng``, or, for ideal noise only, a fresh one (all its draws have zero spread, so none of them matters).

    Raises:
        ConfigError: ``noise`` is random (corners or robot repeatability) and no generator was given.
    """
    if rng is not None:
        return rng
    if noise.corner_px or noise.robot_translation or noise.robot_rotation:
        raise ConfigError(f"simulated calibration noise {noise} needs a generator: pass rng=twin.seeds.rng_for(seed)")
    return rng_for(None)


@dataclass
class HandEyeSamples:
    """Paired samples and the poses that were rejected (index, reason)."""

    T_base_flange: list[np.ndarray] = field(default_factory=list)
    observations: list[MarkerObservation] = field(default_factory=list)
    K: np.ndarray | None = None
    marker_length: float = 0.0
    joints: list[np.ndarray] = field(default_factory=list)
    rejected: list[tuple[int, str]] = field(default_factory=list)

    @property
    def T_camera_marker(self) -> list[np.ndarray]:
        return [o.T_camera_marker for o in self.observations]


def collect_handeye_samples(
    controller: Controller,
    camera: Camera,
    poses: Sequence[PlannedPose],
    *,
    marker_id: int,
    marker_length: float,
    noise: CalibrationNoise = CalibrationNoise(),
    rng: np.random.Generator | None = None,
    move_timeout: float = 15.0,
    progress: bool = False,
) -> HandEyeSamples:
    """Visit every pose through the controller and pair what the robot and the camera report.

    ``rng`` draws the simulated noise: needed when ``noise`` has any (corner, robot); None with ideal noise.
    ``progress`` shows a bar over the poses on stderr.
    """
    from tqdm import tqdm

    rng = _noise_rng(rng, noise)
    detector = MarkerDetector(noise.believed_K(camera.intrinsics.K), marker_length)
    samples = HandEyeSamples(K=detector.K, marker_length=marker_length)
    for i, pose in enumerate(tqdm(poses, desc="hand-eye poses", unit="pose", disable=not progress)):
        controller.move_joints(pose.q)
        if not controller.wait_until_reached(move_timeout):
            samples.rejected.append((i, f"the arm did not reach the pose within {move_timeout} s"))
            continue
        frame = camera.capture()
        corners = detector.detect_corners(frame.rgb).get(marker_id)
        if corners is None:
            samples.rejected.append((i, f"marker {marker_id} not seen"))
            continue
        corners = corners + rng.normal(0.0, noise.corner_px, corners.shape)
        observation = detector.estimate_pose(marker_id, corners)
        if observation.reprojection_error > MAX_REPROJECTION_ERROR:
            samples.rejected.append(
                (i, f"reprojection error {observation.reprojection_error:.2f} px > {MAX_REPROJECTION_ERROR} px")
            )
            continue
        q = controller.read_joints()
        T_bf = noise.perturb_pose(flange_pose(q), rng)
        if any(
            np.linalg.norm(T_bf[:3, 3] - T[:3, 3]) < 1e-3
            and rotation_angle(T_bf[:3, :3].T @ T[:3, :3]) < np.deg2rad(0.5)
            for T in samples.T_base_flange
        ):
            samples.rejected.append((i, "near-duplicate of an earlier pose"))
            continue
        samples.T_base_flange.append(T_bf)
        samples.observations.append(observation)
        samples.joints.append(q)
    if len(samples.T_base_flange) < 3:
        reasons = "; ".join(f"pose {i}: {r}" for i, r in samples.rejected) or "no poses given"
        raise CalibrationError(f"only {len(samples.T_base_flange)} usable hand-eye samples (need >= 3): {reasons}")
    return samples


def run_handeye(samples: HandEyeSamples, methods: Sequence[str] = ALL_METHODS + (REFINED,)) -> dict[str, HandEyeResult]:
    """Solve with each method; a method that fails on these data is left out (all failing raises).

    ``REFINED`` starts from the OpenCV solution with the smallest RMS translation residual and
    refines both unknowns on the corners' reprojection error (twin.calib.handeye.refine_by_reprojection).
    """
    check_motion(samples.T_base_flange)
    results: dict[str, HandEyeResult] = {}
    errors = []
    for method in methods:
        if method == REFINED:
            continue
        try:
            results[method] = solve_eye_to_hand(samples.T_base_flange, samples.T_camera_marker, method)
        except (CalibrationError, cv2.error) as exc:  # OpenCV raises cv2.error on degenerate data
            errors.append(f"{method}: {exc}")
    if REFINED in methods:
        if samples.K is None:
            raise CalibrationError(f"the {REFINED} method needs the camera matrix K of the samples; they hold none")
        start = min(results.values(), key=lambda r: r.rms_translation) if results else None
        if start is None:
            start = solve_eye_to_hand(samples.T_base_flange, samples.T_camera_marker, "TSAI")
        results[REFINED] = refine_by_reprojection(
            samples.T_base_flange,
            samples.T_camera_marker,
            [o.corners for o in samples.observations],
            samples.K,
            samples.marker_length,
            start,
        )
    if not results:
        raise CalibrationError("every hand-eye method failed: " + "; ".join(errors))
    return results


@dataclass(frozen=True)
class NinePointData:
    """Circle centres in the image and the plane points the TCP touched, in the same order."""

    pixels: np.ndarray
    touched: np.ndarray


def nine_point(
    rgb: np.ndarray,
    touch,
    model: str = "homography",
    *,
    noise: CalibrationNoise = CalibrationNoise(),
    rng: np.random.Generator | None = None,
) -> tuple[PlaneFit, NinePointData]:
    """Detect the board, get the touched base-frame point of each circle, and fit.

    Args:
        rgb: Camera image of the board.
        touch: Callable (pixels (9, 2)) -> (9, 3) base-frame points where the TCP touched each
            detected circle (an operator jogging the robot; in simulation, the true centres plus
            robot error).
        model: Plane model (see twin.calib.plane).
        noise: ``corner_px`` is added to the detected centres before the fit.
        rng: Draws that noise: needed when ``noise`` has any; None with ideal noise.
    """
    rng = _noise_rng(rng, noise)
    detected = detect_circle_grid(rgb)
    touched = np.asarray(touch(detected), dtype=float)
    if touched.shape != (len(detected), 3):
        raise CalibrationError(f"expected {len(detected)} touched points (x, y, z), got shape {touched.shape}")
    pixels = detected + rng.normal(0.0, noise.corner_px, detected.shape)
    return fit_plane(pixels, touched[:, :2], model), NinePointData(pixels, touched)
