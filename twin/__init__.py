"""twin: a simulation-first digital twin of a vision-guided robotic sorting cell.

The flat public API is imported lazily (``twin.SimCell`` loads MuJoCo on first use), so that
``MUJOCO_GL`` is set before MuJoCo is imported and ``import twin`` stays cheap. Type checkers read the
same names from the ``TYPE_CHECKING`` imports below; ``_API`` maps each name to its module at run time
(tests/test_flat_api.py keeps the two in step).
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

# Headless rendering by default; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from twin._version import __version__ as __version__  # re-exported

if TYPE_CHECKING:
    from twin.calib.aruco import MarkerDetector
    from twin.calib.handeye import solve_eye_to_hand
    from twin.calib.plane import fit_plane
    from twin.camera import Camera, CameraIntrinsics, Frame
    from twin.cell.config import CellConfig
    from twin.cell.episode import SortingCell
    from twin.cell.layout import CellLayout, sim_layout
    from twin.cell.perception import Perception
    from twin.cell.records import EpisodeObserver, EpisodeRecord, PickRecord
    from twin.cell.simulated import SimEpisode, run_sim_episode
    from twin.control.controller import Controller, make_controller
    from twin.control.ik import ArmIK
    from twin.control.safety import MotionLimits
    from twin.control.sim_backend import SimController
    from twin.control.trajectory import JointTrajectory
    from twin.data.config import DatasetConfig
    from twin.data.generate import generate_dataset
    from twin.detect import SHIPPED_WEIGHTS
    from twin.detect.config import ModelConfig
    from twin.detect.export import OnnxDetector, export_onnx
    from twin.detect.infer import BaseDetector, Detection, Detector, load_detector
    from twin.detect.model import YOLOv5
    from twin.errors import AssetError, ConfigError, OutputError, SceneError, TwinError
    from twin.scene.catalog import PART_CLASSES, Catalog, PartInfo, active_catalog, part_classes, part_info
    from twin.scene.compose import compile_cell
    from twin.sim.camera import SimCamera
    from twin.sim.cell import SimCell
    from twin.sim.depth_noise import DepthNoise
    from twin.viz import CellLogger

_API = {
    "TwinError": "twin.errors",
    "AssetError": "twin.errors",
    "ConfigError": "twin.errors",
    "SceneError": "twin.errors",
    "OutputError": "twin.errors",
    "PART_CLASSES": "twin.scene.catalog",
    "PartInfo": "twin.scene.catalog",
    "part_info": "twin.scene.catalog",
    "part_classes": "twin.scene.catalog",
    "active_catalog": "twin.scene.catalog",
    "Catalog": "twin.scene.catalog",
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
    # the sorting cell
    "SortingCell": "twin.cell.episode",
    "CellConfig": "twin.cell.config",
    "CellLayout": "twin.cell.layout",
    "sim_layout": "twin.cell.layout",
    "Perception": "twin.cell.perception",
    "EpisodeObserver": "twin.cell.records",
    "EpisodeRecord": "twin.cell.records",
    "PickRecord": "twin.cell.records",
    "SimEpisode": "twin.cell.simulated",
    "run_sim_episode": "twin.cell.simulated",
    # the detector
    "SHIPPED_WEIGHTS": "twin.detect",
    "ModelConfig": "twin.detect.config",
    "YOLOv5": "twin.detect.model",
    "BaseDetector": "twin.detect.infer",
    "Detection": "twin.detect.infer",
    "Detector": "twin.detect.infer",
    "load_detector": "twin.detect.infer",
    "OnnxDetector": "twin.detect.export",
    "export_onnx": "twin.detect.export",
}

__all__ = [
    "PART_CLASSES",
    "Catalog",
    "active_catalog",
    "part_classes",
    "SHIPPED_WEIGHTS",
    "ArmIK",
    "AssetError",
    "BaseDetector",
    "Camera",
    "CameraIntrinsics",
    "CellConfig",
    "CellLayout",
    "CellLogger",
    "ConfigError",
    "Controller",
    "DatasetConfig",
    "DepthNoise",
    "Detection",
    "Detector",
    "EpisodeObserver",
    "EpisodeRecord",
    "Frame",
    "JointTrajectory",
    "MarkerDetector",
    "ModelConfig",
    "MotionLimits",
    "OnnxDetector",
    "OutputError",
    "PartInfo",
    "Perception",
    "PickRecord",
    "SceneError",
    "SimCamera",
    "SimCell",
    "SimController",
    "SimEpisode",
    "SortingCell",
    "TwinError",
    "YOLOv5",
    "compile_cell",
    "export_onnx",
    "fit_plane",
    "generate_dataset",
    "load_detector",
    "make_controller",
    "part_info",
    "run_sim_episode",
    "sim_layout",
    "solve_eye_to_hand",
]

if not TYPE_CHECKING:  # to a type checker the names above are the whole API (no catch-all attribute)

    def __getattr__(name: str) -> Any:
        if name in _API:
            return getattr(importlib.import_module(_API[name]), name)
        raise AttributeError(f"module 'twin' has no attribute {name!r}")
