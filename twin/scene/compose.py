"""Compose the cell model in code with MjSpec: scene + gripper on the flange + any number of parts.

Part instance ``i`` of class ``cls`` becomes the body ``part{i:02d}/{cls}`` with a free joint;
every geom of it is prefixed the same way, so a name tells instance and class.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.assets import asset_path
from twin.errors import AssetError
from twin.scene.catalog import check_class

#: Arm joint names in kinematic order.
ARM_JOINTS: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
ARM_ACTUATORS: tuple[str, ...] = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
GRIPPER_PREFIX = "gripper/"
GRIP_ACTUATOR = GRIPPER_PREFIX + "grip"
TCP_SITE = GRIPPER_PREFIX + "tcp"
CAMERA_NAME = "d435_color"


#: MuJoCo arena of the cell without parts, and what each part adds to it [bytes].
CELL_ARENA_BYTES = 16 << 20
ARENA_BYTES_PER_PART = 4 << 20


def part_prefix(index: int) -> str:
    """Name prefix of part instance ``index``."""
    return f"part{index:02d}/"


@dataclass(frozen=True)
class CellModel:
    """A compiled cell.

    Attributes:
        model: The compiled MjModel.
        part_classes: Class name of each part instance, by instance index.
        home_qpos: Arm joint angles [rad] of the ``home`` keyframe of the arm file.
    """

    model: mujoco.MjModel
    part_classes: tuple[str, ...]
    home_qpos: np.ndarray


def _load_spec(relative: str) -> mujoco.MjSpec:
    path = asset_path(relative)
    try:
        return mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with a parser message
        raise AssetError(f"cannot load model file {path}: {exc}") from exc


def build_cell_spec(part_classes: Sequence[str], *, with_gripper: bool = True) -> tuple[mujoco.MjSpec, np.ndarray]:
    """The cell as an MjSpec, plus the arm's home joint angles.

    Args:
        part_classes: Class of each part instance (instance index = position in the sequence).
        with_gripper: Attach the gripper to the flange.

    Returns:
        (spec, home_qpos): the uncompiled spec (no keyframes: their qpos size changes with the
        parts) and the 6 home joint angles [rad].
    """
    classes = [check_class(c) for c in part_classes]
    spec = _load_spec("scene.xml")
    home = spec.key("home")
    home_qpos = np.array(list(home.qpos), dtype=float)[: len(ARM_JOINTS)]
    for key in list(spec.keys):
        spec.delete(key)
    if with_gripper:
        gripper = _load_spec("gripper.xml")
        spec.site("attachment_site").attach_body(gripper.body("gripper"), GRIPPER_PREFIX, "")
    part_specs: dict[str, mujoco.MjSpec] = {}
    for index, cls in enumerate(classes):
        if cls not in part_specs:
            part_specs[cls] = _load_spec(f"parts/{cls}.xml")
        frame = spec.worldbody.add_frame()
        # A copy per instance: attaching moves the body out of its spec.
        source = part_specs[cls].copy()
        body = frame.attach_body(source.body(cls), part_prefix(index), "")
        body.add_freejoint(name=part_prefix(index) + "free")
    # Arena (contacts, constraints, solver stack) sized for the parts: a dense table spawned as piles makes
    # thousands of constraints in its first steps, more than MuJoCo's default for the model.
    spec.memory = CELL_ARENA_BYTES + ARENA_BYTES_PER_PART * len(classes)
    return spec, home_qpos


def compile_cell(part_classes: Sequence[str], *, with_gripper: bool = True) -> CellModel:
    """Build and compile the cell with the given part instances (see :func:`build_cell_spec`)."""
    spec, home_qpos = build_cell_spec(part_classes, with_gripper=with_gripper)
    try:
        model = spec.compile()
    except Exception as exc:
        raise AssetError(f"the cell model does not compile: {exc}") from exc
    return CellModel(model=model, part_classes=tuple(part_classes), home_qpos=home_qpos)
