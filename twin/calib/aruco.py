"""ArUco marker detection and pose estimation (OpenCV >= 4.7 ArucoDetector + IPPE_SQUARE PnP)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from twin.errors import ConfigError
from twin.geometry import make_transform


@dataclass(frozen=True)
class MarkerObservation:
    """One detected marker.

    Attributes:
        marker_id: The ArUco id.
        corners: (4, 2) pixel corners in ArUco order (top-left, top-right, bottom-right, bottom-left).
        T_camera_marker: 4x4 marker pose in the OpenCV camera frame (x right, y up, z out of the face).
        reprojection_error: RMS distance [px] between the detected and the reprojected corners.
    """

    marker_id: int
    corners: np.ndarray
    T_camera_marker: np.ndarray
    reprojection_error: float


def marker_object_points(length: float) -> np.ndarray:
    """(4, 3) corner coordinates [m] of a square marker of side ``length`` in its own frame."""
    h = length / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


class MarkerDetector:
    """Finds one ArUco marker and estimates its pose.

    Args:
        K: 3x3 camera matrix [px].
        marker_length: Side of the black square [m].
        dictionary: Name of a cv2.aruco predefined dictionary, e.g. "DICT_4X4_50".
        dist: Distortion coefficients (None = undistorted images).
    """

    def __init__(self, K: npt.ArrayLike, marker_length: float, dictionary: str = "DICT_4X4_50", dist: npt.ArrayLike | None = None):
        if not hasattr(cv2.aruco, dictionary):
            choices = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
            raise ConfigError(f"unknown ArUco dictionary {dictionary!r}; valid: {choices}")
        if marker_length <= 0:
            raise ConfigError(f"marker length must be > 0 m, got {marker_length}")
        self.K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.dist = None if dist is None else np.asarray(dist, dtype=np.float64)
        self.marker_length = float(marker_length)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params)

    def detect_corners(self, rgb: np.ndarray) -> dict[int, np.ndarray]:
        """All markers in an RGB image: id -> (4, 2) subpixel corners."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None:
            return {}
        return {int(i): c.reshape(4, 2).astype(np.float64) for i, c in zip(ids.ravel(), corners, strict=True)}

    def estimate_pose(self, marker_id: int, corners: npt.ArrayLike) -> MarkerObservation:
        """Marker pose from its four pixel corners (SOLVEPNP_IPPE_SQUARE)."""
        img = np.asarray(corners, dtype=np.float64).reshape(4, 2)
        obj = marker_object_points(self.marker_length)
        ok, rvec, tvec = cv2.solvePnP(obj, img, self.K, self.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            raise ConfigError(f"pose of marker {marker_id} could not be estimated from corners {img.tolist()}")
        projected, _ = cv2.projectPoints(obj, rvec, tvec, self.K, self.dist)
        rms = float(np.sqrt(np.mean(np.sum((projected.reshape(4, 2) - img) ** 2, axis=1))))
        T = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
        return MarkerObservation(int(marker_id), img, T, rms)

    def observe(self, rgb: np.ndarray, marker_id: int) -> MarkerObservation | None:
        """Detect marker ``marker_id`` in an image and estimate its pose; None when it is not seen."""
        found = self.detect_corners(rgb)
        if marker_id not in found:
            return None
        return self.estimate_pose(marker_id, found[marker_id])
