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


def refine_corners_by_edges(gray: np.ndarray, corners: np.ndarray, reach: float = 3.0) -> np.ndarray:
    """Corners (4, 2) [px] re-estimated as intersections of lines fitted to the marker's four edges.

    OpenCV's corner refinements are biased on a convex black square: SUBPIX pulls corners about
    0.2 px into the dark region (measured on rendered markers), CONTOUR nearly 0.9 px. Edges are
    located instead where the intensity profile across each side crosses the midpoint between its
    dark and light levels, which a symmetric blur leaves in place; each side's edge points get a
    total-least-squares line, and adjacent lines intersect at the corners.

    Args:
        gray: Grey image, any numeric dtype.
        corners: Initial corners (4, 2), ArUco order.
        reach: Half-length [px] of the profile sampled across each edge.
    """
    img = gray.astype(np.float32)
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    centre = c.mean(axis=0)
    lines = []
    for k in range(4):
        a, b = c[k], c[(k + 1) % 4]
        length = np.linalg.norm(b - a)
        d = (b - a) / length
        n = np.array([d[1], -d[0]])
        if np.dot(n, (a + b) / 2 - centre) < 0:
            n = -n  # outward normal: dark inside, light outside
        ts = np.linspace(0.15, 0.85, max(8, int(length * 0.7)))
        ss = np.arange(-reach, reach + 1e-9, 0.25)
        base = a[None, :] + ts[:, None] * (b - a)[None, :]
        pts = base[:, None, :] + ss[None, :, None] * n[None, None, :]
        prof = cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR)
        edge_points = []
        for row, p0 in zip(prof, base, strict=True):
            lo, hi = row[: len(row) // 4].mean(), row[-len(row) // 4 :].mean()
            if hi - lo < 30:  # no clear dark-to-light edge here (occluded or blurred)
                continue
            above = np.nonzero(row >= (lo + hi) / 2)[0]
            if above.size == 0 or above[0] == 0:
                continue
            i = above[0]
            frac = ((lo + hi) / 2 - row[i - 1]) / (row[i] - row[i - 1])
            edge_points.append(p0 + (ss[i - 1] + frac * (ss[i] - ss[i - 1])) * n)
        if len(edge_points) < 4:
            return c  # not enough edge evidence: keep the initial corners
        e = np.array(edge_points)
        mu = e.mean(axis=0)
        _, _, vt = np.linalg.svd(e - mu)
        lines.append((mu, vt[0]))
    out = np.empty((4, 2))
    for k in range(4):
        (p1, d1), (p2, d2) = lines[(k - 1) % 4], lines[k]
        A = np.c_[d1, -d2]
        if abs(np.linalg.det(A)) < 1e-6:
            return c
        t = np.linalg.solve(A, p2 - p1)
        out[k] = p1 + t[0] * d1
    if np.max(np.linalg.norm(out - c, axis=1)) > reach:
        return c  # the fit wandered off: distrust it
    return out


class MarkerDetector:
    """Finds one ArUco marker and estimates its pose.

    Args:
        K: 3x3 camera matrix [px].
        marker_length: Side of the black square [m].
        dictionary: Name of a cv2.aruco predefined dictionary, e.g. "DICT_4X4_50".
        dist: Distortion coefficients (None = undistorted images).
    """

    def __init__(
        self, K: npt.ArrayLike, marker_length: float, dictionary: str = "DICT_4X4_50", dist: npt.ArrayLike | None = None
    ):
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
        self._detector = cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params
        )

    def detect_corners(self, rgb: np.ndarray) -> dict[int, np.ndarray]:
        """All markers in an RGB image: id -> (4, 2) subpixel corners (edge-line refined)."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None:
            return {}
        return {
            int(i): refine_corners_by_edges(gray, c.reshape(4, 2)) for i, c in zip(ids.ravel(), corners, strict=True)
        }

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
