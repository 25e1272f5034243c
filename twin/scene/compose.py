"""Compose the cell model in code with MjSpec: scene + gripper on the flange + any number of parts.

Part instance ``i`` of class ``cls`` becomes the body ``part{i:02d}/{cls}`` with a free joint;
every geom of it is prefixed the same way, so a name tells instance and class.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from twin.assets import asset_path
from twin.errors import AssetError, ConfigError
from twin.scene.catalog import SHIPPED_CLASSES, part_info
from twin.scene.catalog import part_classes as part_classes_default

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


#: Floor centres (x, y) [m] of the bins the simulated cell adds for classes beyond the six of scene.xml:
#: behind the robot, out of the camera's view and away from the observe position; 19.4 cm square bins like
#: scene.xml's.
EXTRA_BIN_SLOTS: tuple[tuple[float, float], ...] = ((-0.25, -0.30), (-0.25, 0.30), (-0.32, 0.0))
#: Bin geometry of scene.xml [m]: floor half size, wall half thickness, wall half height.
BIN_HALF, BIN_WALL, BIN_WALL_HALF_HEIGHT = 0.105, 0.004, 0.045
#: Label colours (RGBA) of added bins, in turn.
EXTRA_BIN_COLOURS = ((0.95, 0.95, 0.95, 1.0), (0.1, 0.75, 0.75, 1.0), (0.85, 0.4, 0.6, 1.0))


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
    return _load_part_spec(asset_path(relative))


def _load_part_spec(path: Path) -> mujoco.MjSpec:
    if not path.is_file():
        raise AssetError(f"model file {path} is missing; re-add the part (twin parts add) or reinstall twin")
    try:
        return mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with a parser message
        raise AssetError(f"cannot load model file {path}: {exc}") from exc


def _add_bin(spec: mujoco.MjSpec, cls: str, slot: int) -> None:
    """A bin for ``cls`` at EXTRA_BIN_SLOTS[slot], built like scene.xml's (the labelled wall faces the robot)."""
    x, y = EXTRA_BIN_SLOTS[slot]
    label = spec.add_material(name=f"label_{cls}", rgba=list(EXTRA_BIN_COLOURS[slot % len(EXTRA_BIN_COLOURS)]))
    body = spec.worldbody.add_body(name=f"bin_{cls}", pos=[x, y, 0.0])
    h, t, w = BIN_HALF, BIN_WALL, BIN_WALL_HALF_HEIGHT
    walls = [
        ([h, h, t], [0, 0, t], None),
        ([h, t, w], [0, -(h - t), w], None),
        ([h, t, w], [0, h - t, w], None),
        ([t, h - 2 * t, w], [-(h - t), 0, w], None),
        ([t, h - 2 * t, w], [h - t, 0, w], label.name),
    ]
    bin_class = spec.find_default("bin")
    for size, pos, material in walls:
        geom = body.add_geom(bin_class, type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos)
        if material is not None:
            geom.material = material
    body.add_site(name=f"bin_{cls}", pos=[0, 0, 2 * t], size=[0.01, 0.01, 0.01], group=5)


def _set_bins(spec: mujoco.MjSpec, bin_classes: Sequence[str]) -> None:
    """Keep scene.xml's bins of the shipped classes in ``bin_classes``, add one for each other class."""
    for cls in SHIPPED_CLASSES:
        if cls not in bin_classes:
            spec.delete(spec.body(f"bin_{cls}"))
    extra = [c for c in bin_classes if c not in SHIPPED_CLASSES]
    if len(extra) > len(EXTRA_BIN_SLOTS):
        raise ConfigError(
            f"the simulated cell holds {len(SHIPPED_CLASSES) + len(EXTRA_BIN_SLOTS)} bins: the six shipped classes' "
            f"and {len(EXTRA_BIN_SLOTS)} more; {len(extra)} other classes were given ({', '.join(extra)})"
        )
    for slot, cls in enumerate(extra):
        _add_bin(spec, cls, slot)


def build_cell_spec(
    part_classes: Sequence[str], *, with_gripper: bool = True, bin_classes: Sequence[str] | None = None
) -> tuple[mujoco.MjSpec, np.ndarray]:
    """The cell as an MjSpec, plus the arm's home joint angles.

    Args:
        part_classes: Class of each part instance (instance index = position in the sequence).
        with_gripper: Attach the gripper to the flange.
        bin_classes: The classes that get a bin (default: every class of the active catalog). The shipped
            six keep scene.xml's bins; others get one of EXTRA_BIN_SLOTS, in order.

    Returns:
        (spec, home_qpos): the uncompiled spec (no keyframes: their qpos size changes with the
        parts) and the 6 home joint angles [rad].
    """
    infos = [part_info(c) for c in part_classes]
    classes = [i.name for i in infos]
    spec = _load_spec("scene.xml")
    home = spec.key("home")
    home_qpos = np.array(list(home.qpos), dtype=float)[: len(ARM_JOINTS)]
    for key in list(spec.keys):
        spec.delete(key)
    if with_gripper:
        gripper = _load_spec("gripper.xml")
        spec.site("attachment_site").attach_body(gripper.body("gripper"), GRIPPER_PREFIX, "")
    _set_bins(spec, [part_info(c).name for c in (part_classes_default() if bin_classes is None else bin_classes)])
    part_specs: dict[str, mujoco.MjSpec] = {}
    for index, (cls, info) in enumerate(zip(classes, infos, strict=True)):
        if cls not in part_specs:
            part_specs[cls] = _load_part_spec(info.mjcf) if info.mjcf is not None else _load_spec(f"parts/{cls}.xml")
        frame = spec.worldbody.add_frame()
        # A copy per instance: attaching moves the body out of its spec.
        source = part_specs[cls].copy()
        body = frame.attach_body(source.body(cls), part_prefix(index), "")
        body.add_freejoint(name=part_prefix(index) + "free")
    # Arena (contacts, constraints, solver stack) sized for the parts: a dense table spawned as piles makes
    # thousands of constraints in its first steps, more than MuJoCo's default for the model.
    spec.memory = CELL_ARENA_BYTES + ARENA_BYTES_PER_PART * len(classes)
    return spec, home_qpos


def compile_cell(
    part_classes: Sequence[str], *, with_gripper: bool = True, bin_classes: Sequence[str] | None = None
) -> CellModel:
    """Build and compile the cell with the given part instances (see :func:`build_cell_spec`)."""
    spec, home_qpos = build_cell_spec(part_classes, with_gripper=with_gripper, bin_classes=bin_classes)
    try:
        model = spec.compile()
    except Exception as exc:
        raise AssetError(f"the cell model does not compile: {exc}") from exc
    return CellModel(model=model, part_classes=tuple(part_classes), home_qpos=home_qpos)
