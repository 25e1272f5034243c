"""Pixel -> robot base conversion used by the cell, behind one interface.

- :class:`DepthConverter` (hand-eye result): pixel + depth -> camera frame -> base frame.
- :class:`PlaneConverter` (nine-point fit): pixel -> (x, y) on the calibrated plane, at its height.
"""

from __future__ import annotations

import abc

import numpy as np
import numpy.typing as npt

from twin.calib.plane import PlaneFit
from twin.errors import CalibrationError


class PixelToBase(abc.ABC):
    """Turns image pixels into points in the robot base frame [m]."""

    @abc.abstractmethod
    def to_base(self, pixels: npt.ArrayLike, depth: npt.ArrayLike | None = None) -> np.ndarray:
        """Base-frame points (N, 3) of pixels (N, 2), with their depths (N,) [m] where the method needs them."""


class DepthConverter(PixelToBase):
    """Deprojects with the intrinsics and maps through the hand-eye camera pose.

    Args:
        K: 3x3 camera matrix [px].
        T_base_camera: 4x4 camera pose in the base frame (OpenCV camera frame).
    """

    def __init__(self, K: npt.ArrayLike, T_base_camera: npt.ArrayLike):
        self.K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.T_base_camera = np.asarray(T_base_camera, dtype=np.float64).reshape(4, 4)

    def to_base(self, pixels: npt.ArrayLike, depth: npt.ArrayLike | None = None) -> np.ndarray:
        if depth is None:
            raise CalibrationError("the hand-eye conversion needs a depth for every pixel")
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth, dtype=np.float64).reshape(-1)
        if len(z) != len(uv):
            raise CalibrationError(f"got {len(uv)} pixels but {len(z)} depths")
        if np.any(~np.isfinite(z) | (z <= 0)):
            raise CalibrationError(
                "a pixel has no valid depth (0, negative or not finite): pick a pixel with a depth reading"
            )
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        points = np.c_[(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z]
        return points @ self.T_base_camera[:3, :3].T + self.T_base_camera[:3, 3]


class PlaneConverter(PixelToBase):
    """Maps pixels onto the calibrated work plane (depth is ignored).

    Args:
        fit: The nine-point fit (pixel -> base x, y).
        plane_height: z [m] of the calibrated plane in the base frame.
    """

    def __init__(self, fit: PlaneFit, plane_height: float):
        self.fit = fit
        self.plane_height = float(plane_height)

    def to_base(self, pixels: npt.ArrayLike, depth: npt.ArrayLike | None = None) -> np.ndarray:
        xy = self.fit.apply(pixels)
        return np.c_[xy, np.full(len(xy), self.plane_height)]
