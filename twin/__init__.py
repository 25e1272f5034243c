"""twin: a simulation-first digital twin of a vision-guided robotic sorting cell.

The flat public API is imported lazily (``twin.SimCell`` loads MuJoCo on first use), so that
``MUJOCO_GL`` is set before MuJoCo is imported and ``import twin`` stays cheap.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

# Headless rendering by default; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

_API = {
    "TwinError": "twin.errors",
    "AssetError": "twin.errors",
    "ConfigError": "twin.errors",
    "SceneError": "twin.errors",
    "OutputError": "twin.errors",
    "PART_CLASSES": "twin.scene.catalog",
    "PartInfo": "twin.scene.catalog",
    "part_info": "twin.scene.catalog",
    "compile_cell": "twin.scene.compose",
    "SimCell": "twin.sim.cell",
    "SimCamera": "twin.sim.camera",
    "DepthNoise": "twin.sim.depth_noise",
    "Camera": "twin.camera",
    "CameraIntrinsics": "twin.camera",
    "Frame": "twin.camera",
    "ArmIK": "twin.control.ik",
    "Controller": "twin.control.controller",
    "make_controller": "twin.control.controller",
    "SimController": "twin.control.sim_backend",
    "MotionLimits": "twin.control.safety",
    "JointTrajectory": "twin.control.trajectory",
    "DatasetConfig": "twin.data.config",
    "generate_dataset": "twin.data.generate",
    "MarkerDetector": "twin.calib.aruco",
    "solve_eye_to_hand": "twin.calib.handeye",
    "fit_plane": "twin.calib.plane",
    "CellLogger": "twin.viz",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'twin' has no attribute {name!r}")
