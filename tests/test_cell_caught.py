"""A part caught on the open gripper: seen in the depth frame from the check pose, put down on the table."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from twin.calib.convert import DepthConverter
from twin.cell.caught import MIN_CAUGHT_POINTS, SELF_MARGIN, catch_volume_points, is_caught
from twin.cell.config import CellConfig
from twin.cell.episode import SortingCell
from twin.cell.grasp import FINGER_THICKNESS, TIP_BELOW_TCP
from twin.cell.layout import sim_layout
from twin.cell.perception import Perception
from twin.cell.records import EpisodeRecord
from twin.control.ik import top_down_pose
from twin.control.sim_backend import SimController
from twin.geometry import make_transform, rotation_about_z
from twin.scene.catalog import PART_CLASSES
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell

AWAY = make_transform(np.eye(3), [0.5, 0.0, -0.5])  # under the floor: out of every frame


def test_catch_volume_counts_what_is_between_and_beside_the_fingers_not_the_fingers() -> None:
    T = top_down_pose([0.5, 0.0, 0.25], yaw=0.3)
    opening = 0.06

    def at(local):  # tool-frame points (x jaw, y closing, z towards the tips) into the base frame
        return np.asarray(local, dtype=float) @ T[:3, :3].T + T[:3, 3]

    between = at([[0.0, 0.0, 0.0], [0.01, 0.02, -0.03]])
    on_a_finger = at([[0.0, opening / 2 + FINGER_THICKNESS / 2, 0.0], [0.0, -opening / 2, -0.05]])
    hooked_outside = at([[0.0, opening / 2 + FINGER_THICKNESS + SELF_MARGIN + 0.01, 0.0]])
    below_the_tips = at([[0.0, 0.0, TIP_BELOW_TCP + 0.02]])
    far_below = at([[0.0, 0.0, TIP_BELOW_TCP + 0.08]])  # on the table under the gripper
    found = catch_volume_points(
        np.vstack([between, on_a_finger, hooked_outside, below_the_tips, far_below]), T, opening
    )
    assert len(found) == 4  # between (2), hooked outside, hanging under the tips; not the fingers, not the table
    assert not is_caught(np.repeat(between, MIN_CAUGHT_POINTS // 2 - 1, axis=0), T, opening)
    assert is_caught(np.repeat(between, MIN_CAUGHT_POINTS // 2, axis=0), T, opening)


@pytest.fixture(scope="module")
def cell_at_check_pose():
    """Every part class in a cell whose arm holds the open gripper at the layout's check pose."""
    layout = sim_layout()
    sim = SimCell.build(list(PART_CLASSES), seed=0)
    with SimController(sim=sim) as ctrl, SimCamera(sim) as cam:
        perception = Perception(DepthConverter(cam.intrinsics.K, cam.T_base_camera), layout.table_height)
        cell = SortingCell(ctrl, cam, None, perception, layout)
        ctrl.open_gripper()
        ctrl.move_joints(cell.arm.check_move(ctrl.read_joints()))
        assert ctrl.wait_until_reached(10.0, tolerance=1e-3)
        yield sim, ctrl, cam, perception, cell


def test_from_the_check_pose_a_caught_part_shows_and_the_empty_gripper_does_not(cell_at_check_pose) -> None:
    sim, ctrl, cam, perception, _ = cell_at_check_pose
    T, opening = ctrl.read_tcp_pose(), ctrl.read_gripper()
    for i in range(len(sim.parts)):
        sim.set_part_pose(i, AWAY)
    mujoco.mj_forward(sim.model, sim.data)
    assert len(catch_volume_points(perception.points(cam.capture()), T, opening)) == 0
    seen = 0
    offsets = [[0, 0, 0], [0, 0, 0.03], [0, -opening / 2 - 0.01, 0.02], [0, opening / 2 + 0.01, 0.02]]
    offsets.append([0.02, -opening / 2 - 0.015, 0.04])
    for i in range(len(sim.parts)):  # wedged between, hanging under, hooked on either finger; turned or not
        for offset in offsets:
            for turn in (0.0, np.pi / 2):
                P = np.eye(4)
                P[:3, :3] = T[:3, :3] @ rotation_about_z(turn)
                P[:3, 3] = T[:3, :3] @ np.asarray(offset) + T[:3, 3]
                sim.set_part_pose(i, P)
                mujoco.mj_forward(sim.model, sim.data)
                seen += is_caught(perception.points(cam.capture()), T, opening)
        sim.set_part_pose(i, AWAY)
    assert seen >= 58  # of 60: a single view cannot see behind every finger (59 when chosen)


def test_a_caught_part_is_put_down_on_the_table_and_then_the_gripper_is_clear(cell_at_check_pose) -> None:
    sim, ctrl, cam, perception, cell = cell_at_check_pose
    cell.config = CellConfig()
    T = ctrl.read_tcp_pose()
    valve = [p.cls for p in sim.parts].index("valve")
    P = np.eye(4)
    P[:3, :3] = T[:3, :3]
    P[:3, 3] = T[:3, 3]
    ctrl.close_gripper(5.0)  # wedged between the fingers (a part that stays there when they open)
    for _ in range(60):  # held there while the fingers close on it at the gripper's speed
        sim.set_part_pose(valve, P)
        mujoco.mj_forward(sim.model, sim.data)
        ctrl.advance(0.01)
    ctrl.advance(0.3)
    assert ctrl.read_gripper() > 0.01
    rec = EpisodeRecord()
    assert cell._gripper_clear(rec)
    assert rec.caught >= 1 and rec.gripper_checks == rec.caught + 1  # found, put down, then seen clear
    assert sim.part_pose(valve)[2, 3] < 0.05  # on the table
    assert cell.layout.in_pick_region(sim.part_pose(valve)[:2, 3])
