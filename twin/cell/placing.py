"""Where a held part goes: release poses over its bin as the bin fills, the free spot and poses where an
unsure part is set aside, and how high the arm carries a part over the bins.

Pure functions of the layout (:class:`~twin.cell.layout.CellLayout`), the settings
(:class:`~twin.cell.config.CellConfig`) and what the cell has put into its bins so far (:class:`BinFill`):
no camera, arm or physics. Poses are 4x4 base-frame TCP poses [m], tool pointing down.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from twin.cell.config import CellConfig
from twin.cell.layout import Bin, CellLayout
from twin.cell.records import DROPPED, PLACED, PickRecord
from twin.control.ik import top_down_pose
from twin.geometry import rotation_about_z
from twin.scene.catalog import part_info


@dataclass(frozen=True)
class BinFill:
    """What the cell has put into its bins (it cannot see into them, so it keeps count).

    Attributes:
        counts: Parts counted into each bin, by class.
        piles: Estimated pile height [m] above each bin's floor, by class.
    """

    counts: dict[str, int] = field(default_factory=dict)
    piles: dict[str, float] = field(default_factory=dict)

    def count(self, cls: str) -> int:
        return self.counts.get(cls, 0)

    def pile(self, cls: str) -> float:
        return self.piles.get(cls, 0.0)

    def with_part(self, cls: str, layout: CellLayout) -> BinFill:
        """The fill after one more part of class ``cls`` went into its bin."""
        n = self.count(cls) + 1
        return BinFill({**self.counts, cls: n}, {**self.piles, cls: pile_height(cls, layout.bin_for(cls), n)})

    def after(self, pick: PickRecord, layout: CellLayout) -> BinFill:
        """The fill after ``pick``: the part counts into the bin it was let go over (the one it was rerouted to
        when the check found another part in the fingers), not into a bin it never reached (set aside, let go
        on the table, or put back down when the way was blocked). A part lost on the way counts into the bin
        it was carried to: it may have fallen in, and a pile taken too high costs less than one taken too
        low."""
        into_bin = pick.outcome == PLACED and pick.set_aside_to is None
        lost_on_the_way = pick.outcome == DROPPED and pick.stage == "transfer"
        return self.with_part(pick.held_class or pick.cls, layout) if into_bin or lost_on_the_way else self


#: A part at least this wide for its length (footprint lying on its largest face) is "square": turned to a
#: diagonal it would take more room, not less, so it is released with its sides along the bin's.
SQUARE_ASPECT = 0.8


def is_square(cls: str) -> bool:
    """Whether a part of class ``cls`` lies about as wide as long (:data:`SQUARE_ASPECT`)."""
    _, width, length = sorted(part_info(cls).size)
    return width >= SQUARE_ASPECT * length


def layer_slots(cls: str, bin_: Bin) -> tuple[int, int]:
    """How many parts of class ``cls``, each on its largest face with its sides along the bin's, lie side by
    side on ``bin_``'s floor along x and along y: the better of the two ways to turn them (at least 1 x 1)."""
    _, width, length = sorted(part_info(cls).size)
    fx, fy = 2 * bin_.half_size[0], 2 * bin_.half_size[1]
    ways = [(int(fx // length), int(fy // width)), (int(fx // width), int(fy // length))]
    nx, ny = max(ways, key=lambda w: w[0] * w[1])
    return max(1, nx), max(1, ny)


def pile_height(cls: str, bin_: Bin, count: int) -> float:
    """Estimated height [m] of the pile of ``count`` parts of class ``cls`` in ``bin_``: whole layers of
    :func:`layer_slots` parts, each as high as the part's smallest extent (a started layer counts whole: the
    part lands anywhere on it). A six-port valve (132 x 126 x 81 mm) fills a 19.4 cm square floor alone."""
    if count <= 0:
        return 0.0
    nx, ny = layer_slots(cls, bin_)
    return -(-count // (nx * ny)) * sorted(part_info(cls).size)[0]


def release_offset(cls: str, bin_: Bin, count: int) -> np.ndarray:
    """Offset [m] from ``bin_``'s middle of the release point for the ``count``-th part of class ``cls``: a
    square part (:func:`is_square`) goes to the slots of a layer (:func:`layer_slots`) in turn, where the
    floor holds more than one; any other part to the quadrants in turn (:meth:`Bin.release_offset`)."""
    nx, ny = layer_slots(cls, bin_)
    if not is_square(cls) or nx * ny == 1:
        return bin_.release_offset(count, max(part_info(cls).size))
    k = count % (nx * ny)
    i, j = k % nx, k // nx
    hx, hy = bin_.half_size
    return np.array([-hx + (2 * i + 1) * hx / nx, -hy + (2 * j + 1) * hy / ny, 0.0])


def release_position(
    layout: CellLayout, fill: BinFill, cls: str, grasp_height: float, config: CellConfig
) -> np.ndarray:
    """TCP position [m] where the gripper opens over the bin of ``cls`` for the next part: low (the held
    part's underside ``config.release_clearance`` above the walls or the pile, a short fall, no bounce
    out), spread over the floor as the bin fills. ``grasp_height`` [m] is how far above the table the
    part was gripped: how far it hangs below the TCP, at most ``config.max_hang``."""
    bin_ = layout.bin_for(cls)
    hang = min(grasp_height, config.max_hang)
    above = bin_.release_position(hang, fill.pile(cls), config.release_clearance)
    return above + release_offset(cls, bin_, fill.count(cls))


def release_poses(position: np.ndarray, T_held: np.ndarray, *, diagonal: bool = True) -> list[np.ndarray]:
    """Tool poses at ``position`` [m] over a bin, best first: the fingers' closing axis at 45 degrees to the
    bin's sides, so the part's long axis (across the closing axis) lies along a diagonal, the longest line
    in the bin (or, without ``diagonal``, along the bin's sides: a square part takes least room so); the
    four such yaws ordered by how far the wrist turns from the yaw of ``T_held``."""
    closing = T_held[:2, 1]
    now = np.arctan2(closing[1], closing[0])
    first = np.pi / 4 if diagonal else 0.0
    diff = np.angle(np.exp(1j * (first + np.arange(4) * np.pi / 2 - now)))
    poses = []
    for d in diff[np.argsort(np.abs(diff))]:
        T = top_down_pose(position, 0.0)
        # turn the tool about its axis from the held pose's yaw by d (keeps the wrist's sense)
        T[:3, :3] = rotation_about_z(d) @ T_held[:3, :3]
        poses.append(T)
    return poses


def bin_release_poses(
    layout: CellLayout, fill: BinFill, cls: str, grasp_height: float, T_held: np.ndarray, config: CellConfig
) -> list[np.ndarray]:
    """Release poses over the bin of ``cls`` (:func:`release_position`, :func:`release_poses`: a square part
    with its sides along the bin's)."""
    position = release_position(layout, fill, cls, grasp_height, config)
    return release_poses(position, T_held, diagonal=not is_square(cls))


def set_aside_poses(T_grasp: np.ndarray, spot: np.ndarray, config: CellConfig) -> list[np.ndarray]:
    """Where an unsure part picked at ``T_grasp`` is put down, best first: over the free ``spot`` [m],
    ``config.set_aside_lift`` higher than it was held, turned a quarter turn about the vertical (the
    detector then sees it in another orientation, not only without neighbours) one way or the other, or
    unturned where the wrist cannot turn further."""
    poses = []
    for turn in (np.pi / 2, -np.pi / 2, 0.0):
        T = T_grasp.copy()
        T[:3, :3] = rotation_about_z(turn) @ T[:3, :3]
        T[:2, 3] = spot[:2]
        T[2, 3] += config.set_aside_lift
        poses.append(T)
    return poses


def carry_height(layout: CellLayout, fill: BinFill, grasp_height: float, config: CellConfig) -> float:
    """Lowest TCP height [m] at which a part gripped ``grasp_height`` [m] above the table clears every
    bin's walls or pile by ``config.carry_clearance``."""
    tops = [b.centre[2] + max(b.wall_height, fill.pile(c)) for c, b in layout.bins.items()]
    return max(tops, default=layout.table_height) + config.carry_clearance + min(grasp_height, config.max_hang)


def carry_clearances(carry_top: float | None, place_z: float, config: CellConfig) -> list[float]:
    """Heights [m] above a place pose at TCP height ``place_z`` [m] that the carry may arrive at, first
    choice first: with ``carry_top`` (:func:`carry_height`), at least that high (over the other bins'
    piles) or ``config.transfer_height`` if higher; else, or where that is out of reach,
    ``config.retreat_height``."""
    heights = [config.retreat_height]
    if carry_top is not None:
        heights.insert(0, max(config.retreat_height, max(config.transfer_height, carry_top) - place_z))
    return heights


def free_spot(
    occupied_xy: np.ndarray, layout: CellLayout, config: CellConfig, exclude: np.ndarray | None = None
) -> np.ndarray | None:
    """A free point of the pick region to set a part aside on (base frame, z = table) [m], or None.

    ``occupied_xy`` (N, 2) [m] are the base-frame points where something lies on the table
    (:meth:`~twin.cell.perception.Perception.occupied_xy`). A spot is free at least
    ``config.spot_clearance`` from all of them and ``config.spot_edge`` inside the region's edge. With
    ``exclude`` (where the part being moved lies, which counts as occupied) the free spot nearest it but
    at least ``spot_clearance + spot_leave`` away (a short carry that leaves its neighbours behind);
    without it the freest spot.
    """
    cell = config.spot_cell
    x0, x1, y0, y1 = layout.pick_region
    x0, x1, y0, y1 = x0 + config.spot_edge, x1 - config.spot_edge, y0 + config.spot_edge, y1 - config.spot_edge
    shape = (int((y1 - y0) / cell) + 1, int((x1 - x0) / cell) + 1)
    ij = np.floor((np.asarray(occupied_xy, dtype=float).reshape(-1, 2) - (x0, y0)) / cell).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[0])
    free = np.ones(shape, np.uint8)
    free[ij[inside, 1], ij[inside, 0]] = 0
    if exclude is not None:
        e = np.floor((np.asarray(exclude)[:2] - (x0, y0)) / cell).astype(int)
        if 0 <= e[0] < shape[1] and 0 <= e[1] < shape[0]:
            free[e[1], e[0]] = 0
    free = np.pad(free, 1)  # outside the region counts as taken
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 5)[1:-1, 1:-1] * cell
    ok = dist >= config.spot_clearance
    if not ok.any():
        return None
    if exclude is None:
        r, c = np.unravel_index(int(np.argmax(dist)), dist.shape)
    else:
        # the free spot nearest the part (a short carry), but far enough to leave its neighbours behind
        rows, cols = np.nonzero(ok)
        xy = np.c_[x0 + (cols + 0.5) * cell, y0 + (rows + 0.5) * cell]
        d = np.linalg.norm(xy - np.asarray(exclude)[:2], axis=1)
        d = np.where(d < config.spot_clearance + config.spot_leave, np.inf, d)
        if not np.isfinite(d).any():
            return None
        i = int(np.argmin(d))
        r, c = rows[i], cols[i]
    return np.array([x0 + (c + 0.5) * cell, y0 + (r + 0.5) * cell, layout.table_height])


#: Directions a standing part may be pushed in (every 45 degrees) and the half-width [m] of the corridor it
#: falls along (wider than the parts are thick lying down).
PUSH_DIRECTIONS = 8
FALL_HALF_WIDTH = 0.03


def _push_directions() -> list[np.ndarray]:
    """The PUSH_DIRECTIONS horizontal unit directions a push may take, counter-clockwise from +x."""
    angles = [2 * np.pi * k / PUSH_DIRECTIONS for k in range(PUSH_DIRECTIONS)]
    return [np.array([np.cos(a), np.sin(a)]) for a in angles]


def _towards_middle(xy: np.ndarray, layout: CellLayout) -> np.ndarray:
    """Horizontal unit direction from ``xy`` [m] to the middle of the pick region (a push's tie-break)."""
    x0, x1, y0, y1 = layout.pick_region
    middle = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    return (middle - xy) / max(float(np.linalg.norm(middle - xy)), 1e-9)


def push_direction(
    position: np.ndarray, length: float, occupied_xy: np.ndarray, layout: CellLayout, config: CellConfig
) -> np.ndarray | None:
    """The horizontal unit direction in which to push over a part standing at ``position`` [m] (base frame)
    that is ``length`` [m] long, or None when no direction will do.

    The push starts ``config.topple_start`` before the part, where the closed fingers go down: that spot
    must lie in the pick region and be free (no point of ``occupied_xy`` (N, 2) [m] within
    ``FALL_HALF_WIDTH``, the part's own points excepted) and the part's length along the direction must
    stay in the pick region. Of those, the direction whose fall corridor (``FALL_HALF_WIDTH`` either side,
    from the part's foot to its length) holds the fewest points, and among equals the one towards the
    middle of the pick region (the part falls onto free table, not against its neighbours or out of reach).
    """
    p = np.asarray(position, dtype=float)[:2]
    pts = np.asarray(occupied_xy, dtype=float).reshape(-1, 2)
    towards_middle = _towards_middle(p, layout)
    rel = pts - p
    own = np.linalg.norm(rel, axis=1) < config.topple_start - FALL_HALF_WIDTH  # the part's own footprint
    best: tuple[tuple[int, float], np.ndarray] | None = None
    for d in _push_directions():
        start, end = p - d * config.topple_start, p + d * length
        if not (layout.in_pick_region(start) and layout.in_pick_region(end)):
            continue
        if np.any(~own & (np.linalg.norm(pts - start, axis=1) < FALL_HALF_WIDTH)):
            continue
        along, across = rel @ d, np.abs(rel @ np.array([-d[1], d[0]]))
        in_fall = int(np.sum(~own & (along > 0) & (along < length) & (across < FALL_HALF_WIDTH)))
        key = (in_fall, -float(d @ towards_middle))
        if best is None or key < best[0]:
            best = (key, d)
    return None if best is None else best[1]


#: A lying part with no free grasp is slid until its footprint keeps NUDGE_CLEARANCE [m] from every other point
#: above the table (room for a finger beside it), at most ``nudge_max``, in steps of NUDGE_STEP [m], its footprint
#: passing no closer than NUDGE_CONTACT [m] to another point on the way; the closed fingers (a block about
#: 24 mm across) go down NUDGE_START [m] behind its back edge, on a spot with no point within
#: NUDGE_START - NUDGE_GAP of it.
NUDGE_CLEARANCE = 0.015
NUDGE_CONTACT = 0.004
NUDGE_STEP = 0.01
NUDGE_START = 0.025
NUDGE_GAP = 0.005
#: The finger tips stay at least this high [m] above the table while they push (a low part is pushed low).
NUDGE_TIP_ABOVE_TABLE = 0.004
#: Points within this distance [m] of the part's footprint cells are the part's own.
OWN_POINT_RADIUS = 0.006


@dataclass(frozen=True)
class Nudge:
    """A push that slides a lying part across the table: the closed fingers go down ``start_back`` [m]
    behind its centre ``position`` (base frame [m]) and travel ``travel`` [m] along the horizontal unit
    ``direction``, which slides the part ``slide`` [m]."""

    position: np.ndarray
    direction: np.ndarray
    start_back: float
    travel: float
    slide: float


def nudge_direction(
    position: np.ndarray,
    footprint_xy: np.ndarray,
    occupied_xy: np.ndarray,
    layout: CellLayout,
    config: CellConfig,
) -> Nudge | None:
    """How to slide a lying part hemmed in by its neighbours into free table, or None when no way will do.

    ``footprint_xy`` (M, 2) [m] are the part's cells seen from above (its height map), ``occupied_xy``
    (N, 2) [m] every foreground point above the table, the part's own among them. Along each of
    PUSH_DIRECTIONS the slide is the shortest (in NUDGE_STEP, up to ``config.nudge_max``) after which the
    footprint keeps NUDGE_CLEARANCE from every other point; the way must keep NUDGE_CONTACT from them and the
    moved footprint stay in the pick region, and the spot where the fingers go down must be free. A part
    lying beside another is so slid along it until it is past. Of the directions that will do, the one with
    the shortest slide (the least disturbance), among equals the one towards the middle of the pick region.
    """
    p = np.asarray(position, dtype=float)
    foot = np.asarray(footprint_xy, dtype=float).reshape(-1, 2)
    pts = np.asarray(occupied_xy, dtype=float).reshape(-1, 2)
    if len(foot) == 0:
        return None
    if len(pts):
        own_d, _ = cKDTree(foot).query(pts, distance_upper_bound=OWN_POINT_RADIUS)
        others = pts[~np.isfinite(own_d)]
    else:
        others = pts
    if len(others) == 0:
        return None  # nothing hems it in: its grasp is blocked by something a push does not change
    tree = cKDTree(others)
    towards_middle = _towards_middle(p[:2], layout)
    rel = foot - p[:2]
    steps = np.arange(NUDGE_STEP, config.nudge_max + 1e-9, NUDGE_STEP)
    best: tuple[tuple[float, float], Nudge] | None = None
    for d in _push_directions():
        start_back = float(np.max(-(rel @ d))) + NUDGE_START
        start = p[:2] - d * start_back
        if not layout.in_pick_region(start) or np.min(np.linalg.norm(pts - start, axis=1)) < NUDGE_START - NUDGE_GAP:
            continue
        slide = None
        for t in steps:
            moved = foot + t * d
            lo, hi = moved.min(axis=0), moved.max(axis=0)
            corners = (lo, hi, np.array([lo[0], hi[1]]), np.array([hi[0], lo[1]]))  # its box (bins are boxes)
            gap, _ = tree.query(moved, distance_upper_bound=NUDGE_CLEARANCE)
            if np.min(gap) < NUDGE_CONTACT or not all(layout.in_pick_region(c) for c in corners):
                break  # it would run into a neighbour or off the pick region on the way
            if not np.isfinite(gap).any():
                slide = float(t)
                break
        if slide is None:
            continue
        key = (slide, -float(d @ towards_middle))
        if best is None or key < best[0]:
            travel = NUDGE_START - NUDGE_GAP + slide  # to the part's back edge, then the slide
            best = (key, Nudge(p.copy(), d, start_back, travel, slide))
    return None if best is None else best[1]
