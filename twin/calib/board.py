"""The nine-point calibration board composed onto the cell (static, lying on the table)."""

from __future__ import annotations

import mujoco
import numpy as np

from twin.assets import asset_path
from twin.errors import AssetError
from twin.geometry import make_transform, mat_to_quat, rotation_about_z
from twin.scene.compose import CellModel, build_cell_spec

BOARD_PREFIX = "board/"
N_CIRCLES = 9


def compile_cell_with_board(x: float = 0.52, y: float = 0.0, yaw: float = 0.0) -> CellModel:
    """The cell (no parts) with the circle board on the table, its centre at (x, y) [m], turned ``yaw`` [rad]."""
    spec, home = build_cell_spec([])
    path = asset_path("calib_board.xml")
    try:
        board = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:
        raise AssetError(f"cannot load model file {path}: {exc}") from exc
    # The board's top face sits 3 mm above the table top.
    frame = spec.worldbody.add_frame(pos=[x, y, 0.003], quat=mat_to_quat(rotation_about_z(yaw)))
    frame.attach_body(board.body("board"), BOARD_PREFIX, "")
    try:
        model = spec.compile()
    except Exception as exc:
        raise AssetError(f"the cell with the calibration board does not compile: {exc}") from exc
    return CellModel(model=model, part_classes=(), home_qpos=home)


def circle_centres(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """True circle centres (9, 3) [m] in the base frame, row-major as detected by the grid finder."""
    return np.array([data.site_xpos[model.site(f"{BOARD_PREFIX}circle_{i}").id] for i in range(N_CIRCLES)])


def board_pose(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Pose T_base_board (4x4) of the board's top-face centre."""
    b = model.body(BOARD_PREFIX + "board").id
    return make_transform(data.xmat[b].reshape(3, 3), data.xpos[b])
