"""Top-down grasp poses from a part's height map: finger placements scored for collision and stability.

The parallel gripper approaches straight down and closes along one horizontal axis. A candidate is a
closing direction (every 15 degrees), a row across the part and a grasp height. Along that row, within
the fingers' width, everything taller than the finger tips is an obstacle; the fingers close on the
run of obstacle cells through the part, so that run must

* belong to the detected part (a run that takes in a neighbour would squeeze both),
* fit between the open fingers with clearance, and within the class rule's width range,
* have free space beside it for both fingers (their thickness plus clearance, down to the tip height),
* stand higher than the pad centre, so the pads squeeze the part and not just graze a lip,
* rise to the pad centre at both ends, so the pads press on flanks, not on a surface sloping away,
* meet the pads over most of their width (a face, not a corner squeezed across its diagonal),
* leave the palm above the fingers clear of anything taller (a part on a pile next to it),
* leave the marker plate beside the gripper body clear of anything in the whole frame (a part standing on
  end next to it), with the gripper one way round or the other.

Among valid candidates the planner takes the one nearest the part's centroid seen from above (least
torque on the pads), then the one with the most pad contact, then the narrowest; a grasp that already
failed on the part (it slipped, closed on nothing, or its descent was blocked) comes last, so a retry
tries the part another way. Per-class rules (the catalog's ``grasp_rule``) keep the fingers where the
shape demands: the screwdriver by its handle (not the 6 mm shaft), the elbow across the pipe (not across
both legs of the L).

Units: metres and radians; the grasp pose is ``T_base_tcp`` with the tool pointing down.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from twin.cell.perception import HeightMap
from twin.control.ik import top_down_pose
from twin.geometry import rotation_about_z
from twin.scene.catalog import part_info
from twin.sim.robot_spec import robot_spec

#: Gripper geometry [m] (assets/mjcf/gripper.xml): finger extent along the jaw, finger thickness along
#: the closing axis, finger tips below the TCP, half height of the pads around the TCP, widest opening.
FINGER_WIDTH = 0.024
FINGER_THICKNESS = 0.012
TIP_BELOW_TCP = 0.010
PAD_HALF_HEIGHT = 0.0095
MAX_OPENING = robot_spec().gripper_max_opening
#: The palm (collision box of the gripper body): half extents along the jaw and along the closing axis,
#: and the height of its underside above the TCP.
PALM_HALF_JAW = 0.030
PALM_HALF_CLOSING = 0.050
PALM_ABOVE_TCP = 0.070
#: The ArUco marker plate the hand-eye calibration sees (a collision box of the gripper body): its centre
#: along the tool x axis, its half side, and the height of its underside above the TCP [m]. It reaches 126 mm
#: out from the tool axis, past a part's height map, so it is checked against the whole frame: a part standing
#: on end beside the grasp (a screwdriver on its handle, 190 mm tall) would meet it on the way down.
MARKER_PLATE_OFFSET = 0.085
MARKER_PLATE_HALF = 0.041
MARKER_PLATE_ABOVE_TCP = 0.130
#: Depth points inside the plate's column, taller than its underside less CLEARANCE, that block it (fewer are
#: stray depth noise).
MARKER_PLATE_MIN_POINTS = 5
#: Clearance [m] between an open finger and the part, and below the finger tips.
CLEARANCE = 0.008
TIP_CLEARANCE = 0.002
#: Lowest TCP height above the table [m] (the tips stay 3 mm above it).
MIN_GRASP_HEIGHT = 0.013
#: The part's flanks under the pads must stand at least this close [m] to the pad centre's height:
#: squeezing a surface that falls away below the pads (a dome, a tilted disc) pushes the part out.
FLANK_TOLERANCE = 0.003
#: The pads must meet the part over this share of their width, FACE_DEPTH [m] in from the part's edge.
MIN_FACE_FILL = 0.6
FACE_DEPTH = 0.006
#: Smallest share of a squeezed run that must be the detected part.
MIN_PART_SHARE = 0.8
#: Least height [m] of the finger tips, at the point the straight descent starts from, above anything on the
#: table within APPROACH_RADIUS [m] of the grasp (the reach of the palm and the fingers about the TCP).
APPROACH_TIP_CLEARANCE = 0.02
APPROACH_RADIUS = float(np.hypot(PALM_HALF_CLOSING, PALM_HALF_JAW))
#: Closing directions tried [rad] (the gripper is symmetric under a half turn).
ANGLES = np.deg2rad(np.arange(0.0, 180.0, 15.0))
#: A candidate within AVOID_RADIUS [m] and AVOID_ANGLE [rad] of a grasp that already failed on the part is
#: the same grasp: the planner takes it only when nothing else is valid.
AVOID_RADIUS = 0.015
AVOID_ANGLE = np.deg2rad(20.0)
#: What being such a grasp adds to a candidate's ranking key (more than any centroid distance in the map).
AVOID_PENALTY = 1e4


@dataclass(frozen=True)
class GraspRule:
    """Width range [m] of what the fingers may close on, per class."""

    min_width: float = 0.008
    max_width: float = MAX_OPENING - 2 * CLEARANCE


def catalog_rule(cls: str) -> GraspRule:
    """The width rule of class ``cls`` from its catalog entry (``grasp_rule``; the default where it gives none)."""
    info = part_info(cls)
    default = GraspRule()
    return GraspRule(
        min_width=default.min_width if info.grasp_min_width is None else info.grasp_min_width,
        max_width=default.max_width if info.grasp_max_width is None else info.grasp_max_width,
    )


@dataclass(frozen=True)
class Grasp:
    """A planned top-down grasp.

    Attributes:
        T_base_tcp: TCP pose at the grasp (4x4), tool down.
        width: Width of the part across the fingers [m].
        opening: Finger opening for the approach [m].
        closing_angle: Direction of the closing axis in the base xy plane [rad].
        height: TCP height above the table [m].
        centroid_distance: Distance [m] from the part's centroid seen from above.
        contact: Pad contact fraction in [0, 1] (how far the part reaches up the pads).
    """

    T_base_tcp: np.ndarray
    width: float
    opening: float
    closing_angle: float
    height: float
    centroid_distance: float
    contact: float

    def to_dict(self) -> dict:
        return {
            "position_mm": [round(float(v) * 1000, 2) for v in self.T_base_tcp[:3, 3]],
            "closing_angle_deg": round(float(np.degrees(self.closing_angle)), 1),
            "width_mm": round(self.width * 1000, 1),
            "opening_mm": round(self.opening * 1000, 1),
            "height_mm": round(self.height * 1000, 1),
            "centroid_distance_mm": round(self.centroid_distance * 1000, 1),
            "contact": round(self.contact, 2),
        }


def approach_clearance(hm: HeightMap, grasp: Grasp, minimum: float) -> float:
    """Height [m] above the grasp of the point where the joint-space approach hands over to the straight
    descent: ``minimum``, or higher where something in ``hm`` within APPROACH_RADIUS of the grasp stands so
    tall that the finger tips there would not clear it by APPROACH_TIP_CLEARANCE (a pile beside the part,
    which the end of a curved approach could sweep into). The straight descent below that point keeps to
    the column the planner found free."""
    rows, cols = np.indices(hm.heights.shape)
    xy = hm.to_base_xy(rows.ravel(), cols.ravel())
    near = np.linalg.norm(xy - grasp.T_base_tcp[:2, 3], axis=1) <= APPROACH_RADIUS
    top = float(hm.heights.ravel()[near].max()) if near.any() else 0.0
    return max(minimum, top + APPROACH_TIP_CLEARANCE + TIP_BELOW_TCP - grasp.height)


def marker_plate_clear(T_base_tcp: np.ndarray, points: np.ndarray) -> bool:
    """Whether the marker plate clears the scene ``points`` (N, 3) [m] in the base frame (the whole frame's
    foreground, :meth:`~twin.cell.perception.Perception.points`) with the TCP at ``T_base_tcp``, tool down
    (:func:`marker_plate_hits`)."""
    yaw = float(np.arctan2(T_base_tcp[1, 0], T_base_tcp[0, 0]))  # of the tool x axis, along which the plate sits
    hits = marker_plate_hits(T_base_tcp[:2, 3], float(T_base_tcp[2, 3]), yaw, points)
    return bool(hits[0] < MARKER_PLATE_MIN_POINTS)


def marker_plate_hits(xy: np.ndarray, tcp_z: float, yaw: float, points: np.ndarray) -> np.ndarray:
    """For TCP positions ``xy`` (N, 2) [m] at height ``tcp_z`` [m] (base frame), tool down with its x axis at
    ``yaw`` [rad]: how many of ``points`` (M, 3) [m] lie in the marker plate's column (its square grown by
    CLEARANCE) higher than its underside less CLEARANCE (N,). The straight descent keeps the plate in that
    column, so a plate clear at the grasp is clear all the way down."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    pts = pts[pts[:, 2] >= tcp_z + MARKER_PLATE_ABOVE_TCP - CLEARANCE]
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros(len(xy), int)
    x_dir = np.array([np.cos(yaw), np.sin(yaw)])
    y_dir = np.array([-x_dir[1], x_dir[0]])
    rel = pts[None, :, :2] - xy[:, None, :]  # (N, M, 2)
    half = MARKER_PLATE_HALF + CLEARANCE
    inside = (np.abs(rel @ x_dir - MARKER_PLATE_OFFSET) <= half) & (np.abs(rel @ y_dir) <= half)
    return inside.sum(axis=1)


def half_turned(T: np.ndarray) -> np.ndarray:
    """``T`` turned half a turn about the tool axis: the same grasp for the symmetric fingers, the marker
    plate on the other side."""
    flipped = T.copy()
    flipped[:3, :3] = T[:3, :3] @ rotation_about_z(np.pi)
    return flipped


def same_grasp(grasp: Grasp, xy: np.ndarray, closing_angle: float) -> np.ndarray:
    """Which of the finger placements at base-frame points ``xy`` (N, 2) [m], closing along ``closing_angle``
    [rad], are ``grasp`` again: within AVOID_RADIUS of it and AVOID_ANGLE of its closing direction (modulo a
    half turn: the gripper is symmetric)."""
    turn = abs(float(np.angle(np.exp(2j * (closing_angle - grasp.closing_angle))))) / 2
    near = np.linalg.norm(np.asarray(xy, dtype=float).reshape(-1, 2) - grasp.T_base_tcp[:2, 3], axis=1) <= AVOID_RADIUS
    return near & (turn <= AVOID_ANGLE)


def gripper_yaw(closing_angle: float) -> float:
    """Yaw [rad] of :func:`top_down_pose` whose finger closing axis points along ``closing_angle``."""
    # top_down_pose flips y: the closing (gripper y) axis of yaw t is (sin t, -cos t)
    return float(np.mod(closing_angle + np.pi / 2 + np.pi / 2, np.pi) - np.pi / 2)


def _rotate(img: np.ndarray, angle: float, size: int, interp: int) -> np.ndarray:
    """Resample ``img`` on a size x size grid whose columns run along ``angle`` (centres aligned)."""
    h, w = img.shape
    c, s = np.cos(angle), np.sin(angle)
    cs, cd = np.array([(w - 1) / 2, (h - 1) / 2]), np.array([(size - 1) / 2] * 2)
    R = np.array([[c, -s], [s, c]])
    M = np.c_[R, cs - R @ cd]
    return cv2.warpAffine(img, M, (size, size), flags=interp | cv2.WARP_INVERSE_MAP, borderValue=0)


def _runs(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, first and last columns of every run of True cells in each row of ``occ`` (R, C)."""
    padded = np.pad(occ.astype(np.int8), ((0, 0), (1, 1)))
    d = np.diff(padded, axis=1)
    r_start, c_start = np.nonzero(d == 1)
    _, c_end = np.nonzero(d == -1)
    return r_start, c_start, c_end - 1


class GraspPlanner:
    """Searches a :class:`HeightMap` for the best top-down grasp of the part in it.

    Args:
        rules: Per-class width rules (default: each class's catalog rule, :func:`catalog_rule`).
    """

    def __init__(self, rules: dict[str, GraspRule] | None = None):
        self.rules = dict(rules) if rules is not None else None

    def plan(
        self,
        hm: HeightMap,
        cls: str,
        table_height: float = 0.0,
        avoid: Sequence[Grasp] = (),
        scene_points: np.ndarray | None = None,
    ) -> Grasp | None:
        """The best grasp of the part in ``hm``, or None when no finger placement is free and valid.

        ``avoid``: grasps that failed on this part (they slipped, the fingers closed on nothing, or the descent
        was blocked): a candidate in the same place with the same closing direction (:func:`same_grasp`) is taken only
        when no other is valid, so that a retry tries the part another way.
        ``scene_points``: the whole frame's foreground (N, 3) [m], base frame: a candidate is valid only where
        the marker plate clears it (:func:`marker_plate_hits`) with the gripper one way round or the other.
        """
        if not hm.part.any():
            return None
        rule = catalog_rule(cls) if self.rules is None else self.rules.get(cls, GraspRule())
        top = hm.part_top
        levels = sorted({max(MIN_GRASP_HEIGHT, round(z, 3)) for z in (top - 0.012, top - 0.02, 0.55 * top)})
        levels = [z for z in levels if z <= top - 0.004]
        if not levels:
            return None
        centroid = hm.part_centroid
        size = int(np.ceil(np.hypot(*hm.heights.shape))) + 1
        k = int(np.ceil(FINGER_WIDTH / 2 / hm.cell))  # strip half width in cells
        strip = np.ones((2 * k + 1, 1), np.uint8)
        palm = np.ones(
            (2 * int(np.ceil(PALM_HALF_JAW / hm.cell)) + 1, 2 * int(np.ceil(PALM_HALF_CLOSING / hm.cell)) + 1), np.uint8
        )
        tall = None
        if scene_points is not None:
            pts = np.asarray(scene_points, dtype=float).reshape(-1, 3)
            tall = pts[pts[:, 2] >= table_height + min(levels) + MARKER_PLATE_ABOVE_TCP - CLEARANCE]
            # only what the plate can reach from a grasp on this map
            rows, cols = hm.heights.shape
            lo, hi = np.array(hm.origin), np.array(hm.origin) + hm.cell * np.array([cols, rows])
            reach = MARKER_PLATE_OFFSET + np.sqrt(2) * (MARKER_PLATE_HALF + CLEARANCE)
            tall = tall[np.all((tall[:, :2] >= lo - reach) & (tall[:, :2] <= hi + reach), axis=1)]
        best_key, best = None, None
        for angle in ANGLES:
            heights = _rotate(hm.heights, angle, size, cv2.INTER_NEAREST)
            part = _rotate(hm.part.astype(np.uint8), angle, size, cv2.INTER_NEAREST)
            h_strip = cv2.dilate(heights, strip)  # highest point under the finger's width
            part_strip = cv2.dilate(part, strip).astype(np.int32)
            part_cum = np.pad(np.cumsum(part_strip, axis=1), ((0, 0), (1, 0)))
            for z in levels:
                cand = self._candidates(h_strip, part_cum, z, rule, hm.cell, heights, strip)
                if cand is None:
                    continue
                rows, mids, widths, contact = cand
                palm_hit = cv2.dilate((heights > z + PALM_ABOVE_TCP - CLEARANCE).astype(np.uint8), palm)
                free = palm_hit[rows, np.round(mids).astype(int)] == 0
                if not free.any():
                    continue
                rows, mids, widths, contact = rows[free], mids[free], widths[free], contact[free]
                xy = self._unrotate(hm, angle, size, rows, mids)
                dist = np.linalg.norm(xy - centroid, axis=1)
                # nearest the centroid first (2 mm bins), then pad contact, then narrow
                key = np.round(dist / 0.002) - contact * 0.5 + widths / 0.2
                for g in avoid:
                    key = key + AVOID_PENALTY * same_grasp(g, xy, angle)
                if tall is not None and len(tall):
                    yaw = gripper_yaw(angle)
                    hits = np.minimum(
                        marker_plate_hits(xy, table_height + z, yaw, tall),
                        marker_plate_hits(xy, table_height + z, yaw + np.pi, tall),
                    )
                    key = np.where(hits < MARKER_PLATE_MIN_POINTS, key, np.inf)
                    if not np.isfinite(key).any():
                        continue
                i = int(np.argmin(key))
                if best_key is None or key[i] < best_key:
                    best_key = key[i]
                    best = (angle, z, xy[i], widths[i], contact[i], dist[i])
        if best is None:
            return None
        angle, z, xy, width, contact, dist = best
        T = top_down_pose([xy[0], xy[1], table_height + z], gripper_yaw(angle))
        opening = min(MAX_OPENING, width + 2 * CLEARANCE)
        return Grasp(T, float(width), float(opening), float(angle), float(z), float(dist), float(contact))

    @staticmethod
    def _candidates(h_strip, part_cum, z, rule, cell, heights, strip):
        """Valid runs at TCP height ``z``: (rows, centre columns, widths [m], contact) or None."""
        tip = z - TIP_BELOW_TCP - TIP_CLEARANCE
        occ = h_strip > max(tip, 0.0)
        rows, a, b = _runs(occ)
        if len(rows) == 0:
            return None
        n_cols = occ.shape[1]
        width = (b - a + 1) * cell
        opening = np.minimum(MAX_OPENING, width + 2 * CLEARANCE)
        need = np.ceil(((opening - width) / 2 + FINGER_THICKNESS) / cell).astype(int)
        # free space beside the run for each finger: the previous / next run in the same row is far enough
        same_prev = np.r_[False, rows[1:] == rows[:-1]]
        same_next = np.r_[rows[:-1] == rows[1:], False]
        prev_end = np.where(same_prev, np.r_[-1, b[:-1]], -1)
        next_start = np.where(same_next, np.r_[a[1:], n_cols], n_cols)
        free_left = (a - prev_end - 1 >= need) & (a - need >= 0)
        free_right = (next_start - b - 1 >= need) & (b + need <= n_cols - 1)
        share = (part_cum[rows, b + 1] - part_cum[rows, a]) / (b - a + 1)
        flat = np.r_[h_strip.ravel(), 0.0]
        run_top = np.maximum.reduceat(flat, np.c_[rows * n_cols + a, rows * n_cols + b + 1].ravel())[::2]
        # the part's flanks where the pads land: the outermost two cells at each end
        inner_a, inner_b = np.minimum(a + 1, b), np.maximum(b - 1, a)
        # how much of each pad's width meets the part a few mm in from the run's ends: a flat face or a
        # wide curve fills it, a corner squeezed across its diagonal does not (and slips)
        rows_filled = cv2.filter2D(
            (heights > max(tip, 0.0)).astype(np.float32), -1, strip.astype(np.float32) / strip.size
        )
        d = int(round(FACE_DEPTH / cell))
        ca, cb = np.minimum(a + d, b), np.maximum(b - d, a)
        face = np.minimum(rows_filled[rows, ca], rows_filled[rows, cb])
        flank = np.minimum(
            np.maximum(flat[rows * n_cols + a], flat[rows * n_cols + inner_a]),
            np.maximum(flat[rows * n_cols + b], flat[rows * n_cols + inner_b]),
        )
        ok = (
            (width >= rule.min_width)
            & (width <= rule.max_width)
            & (opening <= MAX_OPENING)
            & free_left
            & free_right
            & (share >= MIN_PART_SHARE)
            & (run_top >= z + 0.002)
            & (flank >= z - FLANK_TOLERANCE)
            & (face >= MIN_FACE_FILL)
        )
        if not ok.any():
            return None
        contact = np.clip((run_top - (z - PAD_HALF_HEIGHT)) / (2 * PAD_HALF_HEIGHT), 0.0, 1.0)
        return rows[ok], (a[ok] + b[ok]) / 2.0, width[ok], contact[ok]

    @staticmethod
    def _unrotate(hm: HeightMap, angle: float, size: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        h, w = hm.heights.shape
        c, s = np.cos(angle), np.sin(angle)
        du, dv = cols - (size - 1) / 2, rows - (size - 1) / 2
        src_c = (w - 1) / 2 + c * du - s * dv
        src_r = (h - 1) / 2 + s * du + c * dv
        return hm.to_base_xy(src_r, src_c)
