"""A part with no free grasp: standing on end, recognised, a free direction found, and pushed over; lying
hemmed in by its neighbours, slid clear of them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from twin.calib.convert import DepthConverter
from twin.cell import placing
from twin.cell.choice import stands_up
from twin.cell.config import CellConfig
from twin.cell.episode import SortingCell
from twin.cell.layout import sim_layout
from twin.cell.perception import Perception
from twin.cell.placing import FALL_HALF_WIDTH, push_direction
from twin.control.sim_backend import SimController
from twin.geometry import make_transform
from twin.scene.catalog import part_info
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell


def test_an_elongated_part_stands_on_end_only_when_its_top_is_high() -> None:
    length = max(part_info("screwdriver").size)
    assert stands_up("screwdriver", 0.9 * length)
    assert not stands_up("screwdriver", 2 * part_info("screwdriver").rest_height)  # lying
    # squat parts never stand on end: pushed, they would only slide
    assert not stands_up("flange_coupling", 0.07) and not stands_up("tee_valve", 0.09)


def _ring(centre: np.ndarray, radius: float, n: int = 60) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return centre[:2] + radius * np.c_[np.cos(a), np.sin(a)]


def test_the_push_goes_where_the_part_falls_on_free_table_inside_the_pick_region() -> None:
    layout, cfg = sim_layout(), CellConfig()
    x0, x1, y0, y1 = layout.pick_region
    p = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.18])
    own = _ring(p, 0.012)  # the standing part's footprint seen from above
    d = push_direction(p, 0.19, own, layout, cfg)
    assert d is not None and np.isclose(np.linalg.norm(d), 1.0)
    # a neighbour in that direction's fall: the push turns elsewhere, onto a corridor with nothing in it
    neighbour = p[:2] + 0.1 * d
    d2 = push_direction(p, 0.19, np.vstack([own, _ring(neighbour, 0.02)]), layout, cfg)
    assert d2 is not None and not np.allclose(d2, d)
    rel = _ring(neighbour, 0.02) - p[:2]
    along, across = rel @ d2, np.abs(rel @ np.array([-d2[1], d2[0]]))
    assert not np.any((along > 0) & (along < 0.19) & (across < FALL_HALF_WIDTH))
    # near the region's edge: the fingers go down and the part falls inside it, never over the edge
    edge = np.array([x0 + 0.02, (y0 + y1) / 2, 0.18])
    d3 = push_direction(edge, 0.19, _ring(edge, 0.012), layout, cfg)
    assert d3 is not None and d3[0] > -0.1
    assert layout.in_pick_region(edge[:2] + 0.19 * d3) and layout.in_pick_region(edge[:2] - cfg.topple_start * d3)
    # every spot where the fingers would go down is taken: no push
    crowded = np.vstack([own, _ring(p, cfg.topple_start, 120)])
    assert push_direction(p, 0.19, crowded, layout, cfg) is None


@pytest.fixture(scope="module")
def standing_screwdriver():
    layout = sim_layout()
    sim = SimCell.build(["screwdriver"], seed=0)
    x0, x1, y0, y1 = layout.pick_region
    xy = [(x0 + x1) / 2, (y0 + y1) / 2]
    length = max(part_info("screwdriver").size)
    for flip in (1.0, -1.0):  # on its handle end: the end it stays standing on
        R = np.array([[0.0, 0.0, -flip], [0.0, 1.0, 0.0], [flip, 0.0, 0.0]])  # part x (its length) up
        sim.set_part_pose(0, make_transform(R, [*xy, layout.table_height + length / 2 + 0.002]))
        sim.settle()
        if sim.part_pose(0)[2, 3] > layout.table_height + 0.4 * length:
            break
    assert sim.part_pose(0)[2, 3] > layout.table_height + 0.4 * length, "the screwdriver does not stand"
    return layout, sim


def test_a_standing_screwdriver_is_pushed_over_and_lies_on_the_table(standing_screwdriver) -> None:
    layout, sim = standing_screwdriver
    with SimController(sim=sim) as ctrl, SimCamera(sim) as cam:
        perception = Perception(DepthConverter(cam.intrinsics.K, cam.T_base_camera), layout.table_height)
        cell = SortingCell(ctrl, cam, None, perception, layout)
        frame = cam.capture()
        points = perception.points(frame)
        p = sim.part_pose(0)[:3, 3]
        mine = np.linalg.norm(points[:, :2] - p[:2], axis=1) < 0.05
        top = float(points[mine, 2].max())
        assert stands_up("screwdriver", top - layout.table_height)  # as the camera sees it
        d = push_direction(p, 0.19, perception.occupied_xy(frame), layout, cell.config)
        assert d is not None
        assert cell.arm.push_over(p, d, top)
        ctrl.advance(1.0)
        after = sim.part_pose(0)
        assert after[2, 3] < layout.table_height + 0.03  # lying down
        assert layout.in_pick_region(after[:2, 3])  # still on the pick region, where the camera sees it
        assert float((after[:2, 3] - p[:2]) @ d) > 0  # fell the way it was pushed
        assert ctrl.read_gripper() > 0.08  # the fingers open again


def _box_cells(centre: np.ndarray, half: tuple[float, float], step: float = 0.004) -> np.ndarray:
    xs = np.arange(-half[0], half[0] + 1e-9, step)
    ys = np.arange(-half[1], half[1] + 1e-9, step)
    return centre[:2] + np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def test_a_part_hemmed_in_at_its_sides_slides_along_them_until_it_has_room_for_a_finger() -> None:
    layout, cfg = sim_layout(), CellConfig()
    x0, x1, y0, y1 = layout.pick_region
    p = np.array([(x0 + x1) / 2 + 0.03, (y0 + y1) / 2, 0.03])
    part = _box_cells(p, (0.04, 0.012))  # lying along x, 80 x 24 mm
    # neighbours 8 mm off both long sides, a little longer than the part: no finger fits beside it
    sides = np.vstack([_box_cells(p + [0, 0.032, 0], (0.05, 0.012)), _box_cells(p - [0, 0.032, 0], (0.05, 0.012))])
    nudge = placing.nudge_direction(p, part, np.vstack([part, sides]), layout, cfg)
    assert nudge is not None
    d = nudge.direction
    assert d[0] < -0.99  # along the neighbours, towards the middle of the pick region
    # the shortest slide after which the part keeps a finger's room from them (about 0.103 m: to the 10 mm)
    assert nudge.slide == pytest.approx(0.11)
    moved = part + nudge.slide * d
    assert cdist(moved, sides).min() >= placing.NUDGE_CLEARANCE
    assert cdist(part + (nudge.slide - placing.NUDGE_STEP) * d, sides).min() < placing.NUDGE_CLEARANCE
    # the fingers go down behind the part's back edge, clear of everything, and travel through to the slide
    start = p[:2] - nudge.start_back * d
    assert cdist([start], np.vstack([part, sides])).min() >= placing.NUDGE_START - placing.NUDGE_GAP
    assert nudge.travel == pytest.approx(nudge.slide + placing.NUDGE_START - placing.NUDGE_GAP)
    # a neighbour across one end, with room for the fingers between: they push the part out of the other end
    end = _box_cells(p - [0.095, 0, 0], (0.01, 0.05))
    nudge = placing.nudge_direction(p, part, np.vstack([part, sides, end]), layout, cfg)
    assert nudge is not None and nudge.direction[0] > 0.99
    # neighbours across both ends: it would run into one or the other before it had room
    other_end = _box_cells(p + [0.095, 0, 0], (0.01, 0.05))
    assert placing.nudge_direction(p, part, np.vstack([part, sides, end, other_end]), layout, cfg) is None
    # nothing near it: a push would not help
    assert placing.nudge_direction(p, part, part, layout, cfg) is None
    # near the pick region's edge the part is never slid off it
    q = np.array([x0 + 0.05, (y0 + y1) / 2, 0.03])
    foot = _box_cells(q, (0.012, 0.04))  # lying along y, hemmed in at its sides (x)
    walls = np.vstack([_box_cells(q + [0.032, 0, 0], (0.012, 0.05)), _box_cells(q - [0.032, 0, 0], (0.012, 0.05))])
    nudge = placing.nudge_direction(q, foot, np.vstack([foot, walls]), layout, cfg)
    if nudge is not None:
        moved = foot + nudge.slide * nudge.direction
        assert all(layout.in_pick_region(c) for c in (moved.min(axis=0), moved.max(axis=0)))


def test_a_flange_coupling_between_two_others_is_slid_out_from_between_them() -> None:
    """Three flange couplings in a row along y, 8 mm apart: the middle one has no room for a finger at its
    sides. The cell slides it along x until it has, and it stays flat on the table; its neighbours stay put."""
    layout = sim_layout()
    sim = SimCell.build(["flange_coupling"] * 3, seed=0)
    x0, x1, y0, y1 = layout.pick_region
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    pitch = part_info("flange_coupling").size[0] + 0.008
    for k, dy in enumerate((0.0, pitch, -pitch)):
        sim.set_part_pose(k, make_transform(np.eye(3), [centre[0], centre[1] + dy, layout.table_height + 0.03]))
    sim.settle()
    before = [sim.part_pose(k) for k in range(3)]
    with SimController(sim=sim) as ctrl, SimCamera(sim) as cam:
        perception = Perception(DepthConverter(cam.intrinsics.K, cam.T_base_camera), layout.table_height)
        cell = SortingCell(ctrl, cam, None, perception, layout)
        frame = cam.capture()
        assert frame.segmentation is not None
        points = perception.points(frame)
        mine = perception.points(dataclasses.replace(frame, depth=np.where(frame.segmentation == 1, frame.depth, 0)))
        p = np.r_[before[0][:2, 3], float(mine[:, 2].max())]
        nudge = placing.nudge_direction(p, mine[:, :2], points[:, :2], layout, cell.config)
        assert nudge is not None and abs(nudge.direction[0]) > 0.99  # out along x, not into a neighbour
        assert cell.arm.nudge(nudge, float(p[2]))
        ctrl.advance(1.0)
        after = [sim.part_pose(k) for k in range(3)]
    moved = after[0][:2, 3] - before[0][:2, 3]
    assert float(moved @ nudge.direction) > 0.8 * nudge.slide  # slid about as far as planned, the way planned
    assert abs(after[0][2, 3] - before[0][2, 3]) < 0.005  # still lying flat
    for k in (1, 2):
        assert np.linalg.norm(after[k][:2, 3] - before[k][:2, 3]) < 0.01
