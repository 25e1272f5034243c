"""Where a held part goes (twin.cell.placing): bins filling, release and set-aside poses, carry heights,
the free spot. Pure functions of a hand-made layout: no camera, no arm, no physics; milliseconds each."""

from __future__ import annotations

import numpy as np
import pytest

from twin.cell.config import CellConfig
from twin.cell.layout import Bin, CellLayout
from twin.cell.placing import (
    BinFill,
    bin_release_poses,
    carry_clearances,
    carry_height,
    free_spot,
    is_square,
    layer_slots,
    pile_height,
    release_offset,
    release_poses,
    release_position,
    set_aside_poses,
)
from twin.control.ik import top_down_pose
from twin.scene.catalog import part_info

CFG = CellConfig()
BINS = {
    "valve": Bin("valve", (0.4, -0.5, 0.008), (0.1, 0.1), 0.08),
    "screwdriver": Bin("screwdriver", (0.2, -0.5, 0.008), (0.1, 0.1), 0.08),
    "elbow": Bin("elbow", (0.4, 0.5, 0.008), (0.1, 0.1), 0.06),
}
LAYOUT = CellLayout(pick_region=(0.2, 0.8, -0.3, 0.3), table_height=0.0, bins=BINS)


def fill_with(cls: str, n: int, fill: BinFill | None = None) -> BinFill:
    fill = fill or BinFill()
    for _ in range(n):
        fill = fill.with_part(cls, LAYOUT)
    return fill


def yaw_of(T: np.ndarray) -> float:
    """Direction [rad] of the fingers' closing axis (the tool's y axis) in the base xy plane."""
    return float(np.arctan2(T[1, 1], T[0, 1]))


# ---- the bins filling --------------------------------------------------------------------------------


def test_bin_fill_counts_and_piles_without_changing_the_old_value():
    empty = BinFill()
    one = empty.with_part("valve", LAYOUT)
    assert empty.count("valve") == 0 and empty.pile("valve") == 0.0
    assert one.count("valve") == 1 and one.count("elbow") == 0
    # valves (118 x 49 x 40 mm) lie four to a 20 cm floor: one 40 mm layer for the first four, two for five
    assert layer_slots("valve", BINS["valve"]) == (1, 4)
    assert one.pile("valve") == pytest.approx(0.040)
    assert fill_with("valve", 4).pile("valve") == pytest.approx(0.040)
    assert fill_with("valve", 5).pile("valve") == pytest.approx(0.080)


def test_a_part_that_fills_the_floor_alone_piles_a_layer_each():
    # the six-port valve (132 x 126 x 81 mm) in a 20 cm square bin: one per layer, a wall's height each
    square = BINS["valve"]
    assert layer_slots("six_port_valve", square) == (1, 1)
    assert [pile_height("six_port_valve", square, n) for n in (1, 2, 3)] == pytest.approx([0.081, 0.162, 0.243])
    # a bin 32 cm long holds two side by side, with their sides along the bin's, one in each half
    long = Bin("six_port_valve", (0.4, 0.5, 0.008), (0.1, 0.16), 0.08)
    assert layer_slots("six_port_valve", long) == (1, 2)
    assert [pile_height("six_port_valve", long, n) for n in (1, 2, 3)] == pytest.approx([0.081, 0.081, 0.162])
    assert is_square("six_port_valve") and not is_square("valve")
    slots = [release_offset("six_port_valve", long, k) for k in range(3)]
    assert slots[0][1] == pytest.approx(-0.08) and slots[1][1] == pytest.approx(0.08)
    assert np.allclose(slots[2], slots[0])  # the next layer starts over
    size = sorted(part_info("six_port_valve").size)
    for off in slots[:2]:  # each valve inside the walls and the two apart
        assert abs(off[1]) + size[2] / 2 <= long.half_size[1]
    assert abs(slots[1][1] - slots[0][1]) >= size[2]


def test_bins_fill_spread_over_the_floor():
    b, size = BINS["valve"], max(part_info("valve").size)
    fill, spots = BinFill(), []
    for _ in range(6):
        spots.append(release_position(LAYOUT, fill, "valve", 0.02, CFG)[:2] - b.centre[:2])
        fill = fill.with_part("valve", LAYOUT)
    first_five = np.array(spots[:5])
    assert np.allclose(first_five[0], 0.0)  # the middle first
    assert len({(np.sign(x), np.sign(y)) for x, y in first_five[1:]}) == 4  # then one quadrant each
    gaps = [np.linalg.norm(p - q) for i, p in enumerate(first_five) for q in first_five[i + 1 :]]
    assert min(gaps) > 0.03  # no two parts dropped on one spot
    # the part's longest extent stays inside the walls
    assert np.all(np.abs(first_five) + size / 2 <= np.array(b.half_size) + 1e-12)
    assert np.allclose(spots[5], spots[0])  # then round again


def test_release_height_is_above_the_walls_then_above_the_pile():
    b = BINS["valve"]
    floor = b.centre[2]
    hang = 0.03
    z = release_position(LAYOUT, BinFill(), "valve", hang, CFG)[2]
    assert z - hang - floor == pytest.approx(b.wall_height + CFG.release_clearance)  # just over the walls
    full = fill_with("valve", 20)
    assert full.pile("valve") > b.wall_height  # the pile tops the walls
    z_full = release_position(LAYOUT, full, "valve", hang, CFG)[2]
    assert z_full - hang - floor == pytest.approx(full.pile("valve") + CFG.release_clearance)
    # a part held very high up hangs at most max_hang below the TCP
    z_long = release_position(LAYOUT, BinFill(), "valve", 0.5, CFG)[2]
    assert z_long == pytest.approx(floor + b.wall_height + CFG.release_clearance + CFG.max_hang)


def test_release_poses_lay_the_part_along_a_diagonal_with_the_least_wrist_turn():
    T_held = top_down_pose([0.5, 0.0, 0.2], 0.3)
    poses = bin_release_poses(LAYOUT, BinFill(), "valve", 0.02, T_held, CFG)
    assert len(poses) == 4
    held = yaw_of(T_held)
    turns = [abs(np.angle(np.exp(1j * (yaw_of(T) - held)))) for T in poses]
    assert turns == sorted(turns) and turns[0] <= np.pi / 4 + 1e-9
    for T in poses:
        assert np.allclose(T[:3, 3], release_position(LAYOUT, BinFill(), "valve", 0.02, CFG))
        assert T[2, 2] == pytest.approx(-1.0)  # tool down
        # the closing axis at 45 degrees to the bin's sides: the part's long axis along a diagonal
        assert np.cos(4 * yaw_of(T)) == pytest.approx(-1.0)
    assert np.allclose(release_poses(poses[0][:3, 3], T_held)[0], poses[0])


def test_a_square_part_is_released_with_its_sides_along_the_bins():
    T_held = top_down_pose([0.5, 0.0, 0.2], 0.3)
    poses = bin_release_poses(LAYOUT, BinFill(), "elbow", 0.02, T_held, CFG)
    assert len(poses) == 4
    for T in poses:
        assert np.cos(4 * yaw_of(T)) == pytest.approx(1.0)  # the closing axis along a side
    assert np.allclose(poses[0], release_poses(poses[0][:3, 3], T_held, diagonal=False)[0])


def test_set_aside_poses_put_the_part_down_on_the_spot_a_quarter_turn_round():
    T_grasp = top_down_pose([0.45, 0.05, 0.015], 0.2)
    spot = np.array([0.6, -0.1, 0.0])
    poses = set_aside_poses(T_grasp, spot, CFG)
    turns = [np.angle(np.exp(1j * (yaw_of(T) - yaw_of(T_grasp)))) for T in poses]
    assert turns == pytest.approx([np.pi / 2, -np.pi / 2, 0.0])
    for T in poses:
        assert np.allclose(T[:2, 3], spot[:2])
        assert T[2, 3] == pytest.approx(0.015 + CFG.set_aside_lift)  # let go just above where it lay
        assert T[2, 2] == pytest.approx(-1.0)


# ---- carrying over the bins ---------------------------------------------------------------------------


def test_carry_height_clears_every_bin_and_its_pile():
    hang = 0.04
    walls = max(b.centre[2] + b.wall_height for b in BINS.values())
    assert carry_height(LAYOUT, BinFill(), hang, CFG) == pytest.approx(walls + CFG.carry_clearance + hang)
    full = fill_with("elbow", 30)  # the elbow bin's pile over its (lower) walls and over the others'
    pile_top = BINS["elbow"].centre[2] + full.pile("elbow")
    assert pile_top > walls
    assert carry_height(LAYOUT, full, hang, CFG) == pytest.approx(pile_top + CFG.carry_clearance + hang)
    assert carry_height(LAYOUT, BinFill(), 1.0, CFG) == pytest.approx(walls + CFG.carry_clearance + CFG.max_hang)


def test_carry_arrives_high_over_the_bin_first_then_lower():
    place_z = 0.1
    assert carry_clearances(None, place_z, CFG) == [CFG.retreat_height]
    low_top = carry_clearances(0.1, place_z, CFG)  # the walls are low: still the transfer height
    assert low_top == pytest.approx([CFG.transfer_height - place_z, CFG.retreat_height])
    high_top = carry_clearances(0.3, place_z, CFG)
    assert high_top == pytest.approx([0.3 - place_z, CFG.retreat_height])
    assert carry_clearances(0.1, 0.19, CFG)[0] == CFG.retreat_height  # never lower than the retreat


# ---- the free spot -----------------------------------------------------------------------------------


def disc(x: float, y: float, r: float = 0.03, step: float = 0.002) -> np.ndarray:
    """Base-frame (x, y) points [m] of a round part of radius ``r`` seen from above."""
    g = np.arange(-r, r + step / 2, step)
    xx, yy = np.meshgrid(g, g)
    inside = xx**2 + yy**2 <= r * r
    return np.c_[xx[inside] + x, yy[inside] + y]


def test_free_spot_is_clear_of_everything_on_the_table():
    rng = np.random.default_rng(0)
    for _ in range(20):
        centres = rng.uniform([0.25, -0.25], [0.75, 0.25], size=(int(rng.integers(2, 8)), 2))
        occupied = np.vstack([disc(x, y) for x, y in centres])
        spot = free_spot(occupied, LAYOUT, CFG)
        if spot is None:
            continue
        assert spot[2] == LAYOUT.table_height and LAYOUT.in_pick_region(spot)
        x0, x1, y0, y1 = LAYOUT.pick_region
        e = CFG.spot_edge
        assert x0 + e <= spot[0] <= x1 - e and y0 + e <= spot[1] <= y1 - e
        # 7 cm from every point of every part, to within the search grid's cell
        assert np.min(np.linalg.norm(occupied - spot[:2], axis=1)) >= CFG.spot_clearance - CFG.spot_cell


def test_free_spot_for_a_part_is_near_it_but_leaves_its_neighbours_behind():
    part, neighbour = np.array([0.45, 0.0, 0.03]), np.array([0.50, 0.0])
    occupied = np.vstack([disc(*part[:2]), disc(*neighbour)])
    spot = free_spot(occupied, LAYOUT, CFG, exclude=part)
    freest = free_spot(occupied, LAYOUT, CFG)
    away = np.linalg.norm(spot[:2] - part[:2])
    assert away >= CFG.spot_clearance + CFG.spot_leave
    assert away < np.linalg.norm(freest[:2] - part[:2])  # a short carry, not the far corner
    assert np.min(np.linalg.norm(occupied - spot[:2], axis=1)) >= CFG.spot_clearance - CFG.spot_cell


def test_no_free_spot_on_a_full_table():
    xs, ys = np.meshgrid(np.arange(0.2, 0.8, 0.05), np.arange(-0.3, 0.3, 0.05))
    assert free_spot(np.c_[xs.ravel(), ys.ravel()], LAYOUT, CFG) is None
    assert free_spot(np.empty((0, 2)), LAYOUT, CFG) is not None  # an empty table has room
