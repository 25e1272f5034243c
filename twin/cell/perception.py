"""From one RGB-D frame and the detector's boxes to localised parts with a local height map each.

Only what a real cell has is used: the colour image (for the detector), the depth image, the camera
intrinsics and the calibration (pixel + depth -> robot base). In simulation the segmentation and the
part poses exist too; nothing here reads them.

For every detection the pixels of its box, grown by a margin, are deprojected to base-frame points.
Heights above the table give the foreground; the part's own pixels are the foreground component of
the box that fills its middle most (neighbours that reach into the box are other components, unless
they touch). Both are binned into a top-down height map (the highest point per cell), which the grasp
planner searches for finger placements.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from twin.calib.convert import DepthConverter
from twin.camera import Frame
from twin.detect.infer import Detection

#: Height above the table [m] from which a point counts as part, not table (D435 noise at 0.8 m ~ 1 mm).
FOREGROUND_HEIGHT = 0.004
#: Cell size of the height maps [m] (the camera sees about 1.3 mm per pixel on the table).
CELL = 0.002
#: Margin [m] around a part's box that the height map covers (room for the fingers and their clearance).
MAP_MARGIN = 0.05
#: Central fraction of the box whose foreground decides which component is the part.
CORE_FRACTION = 0.5
#: Free-spot search: cell size [m], distance kept from the pick region's edge [m], and the least
#: distance [m] from anything on the table for a spot to count as free.
SPOT_CELL = 0.005
SPOT_EDGE = 0.08
SPOT_CLEARANCE = 0.07


@dataclass(frozen=True)
class HeightMap:
    """Top-down height map of the table around one part.

    Attributes:
        origin: Base-frame (x, y) [m] of cell (row 0, column 0); rows run along +y, columns along +x.
        cell: Cell size [m].
        heights: (R, C) float32 highest point above the table per cell [m] (0 where only table was seen).
        part: (R, C) bool, cells that hold the detected part.
    """

    origin: tuple[float, float]
    cell: float
    heights: np.ndarray
    part: np.ndarray

    def to_base_xy(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Base-frame (x, y) [m] of (fractional) cell coordinates, shape (N, 2)."""
        r, c = np.asarray(rows, dtype=float), np.asarray(cols, dtype=float)
        return np.c_[self.origin[0] + c * self.cell, self.origin[1] + r * self.cell]

    @property
    def part_centroid(self) -> np.ndarray:
        """Base (x, y) [m] of the mean of the part's cells (the centre of mass seen from above)."""
        r, c = np.nonzero(self.part)
        return self.to_base_xy(r, c).mean(axis=0)

    @property
    def part_top(self) -> float:
        """Highest point of the part above the table [m]."""
        return float(self.heights[self.part].max()) if self.part.any() else 0.0


@dataclass(frozen=True)
class PartView:
    """One detection, localised.

    Attributes:
        detection: The detector's box, class and score.
        position: Base-frame point [m] at the top of the part under its centroid (x, y of the part's
            pixels, z of its highest point).
        pixels: Number of image pixels of the part (its foreground component in the box).
        overlap: Largest fraction of this box covered by another detection's box.
        height_map: The local height map (None when the box held no foreground: a false detection).
    """

    detection: Detection
    position: np.ndarray
    pixels: int
    overlap: float
    height_map: HeightMap | None


def box_overlaps(boxes: np.ndarray) -> np.ndarray:
    """For each box (N, 4 xyxy) the largest fraction of its area covered by one of the others."""
    n = len(boxes)
    if n < 2:
        return np.zeros(n)
    x1 = np.maximum(boxes[:, None, 0], boxes[None, :, 0])
    y1 = np.maximum(boxes[:, None, 1], boxes[None, :, 1])
    x2 = np.minimum(boxes[:, None, 2], boxes[None, :, 2])
    y2 = np.minimum(boxes[:, None, 3], boxes[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1e-9)
    frac = inter / area[:, None]
    np.fill_diagonal(frac, 0.0)
    return frac.max(axis=1)


class Perception:
    """Localises detections with depth and the hand-eye calibration.

    Args:
        converter: Pixel + depth -> base conversion (from the hand-eye calibration file).
        table_height: z [m] of the table top in the base frame.
    """

    def __init__(self, converter: DepthConverter, table_height: float = 0.0):
        self.converter = converter
        self.table_height = float(table_height)

    def localise(self, frame: Frame, detections: list[Detection]) -> list[PartView]:
        """A :class:`PartView` for every detection, in the detector's order."""
        boxes = np.array([d.box for d in detections], dtype=float).reshape(-1, 4)
        overlaps = box_overlaps(boxes)
        return [self._view(frame, d, float(o)) for d, o in zip(detections, overlaps, strict=True)]

    def free_spot(self, frame: Frame, layout, exclude: np.ndarray | None = None) -> np.ndarray | None:
        """A free point of the pick region (base frame, z = table) [m]: at least SPOT_CLEARANCE from
        everything on the table; the one nearest ``exclude`` (the part being moved) beyond that clearance
        plus 3 cm, or the freest one without it; None if there is no such spot.

        Args:
            frame: The current frame (its depth shows what lies on the table).
            layout: The cell layout (:class:`~twin.cell.layout.CellLayout`).
        """
        x0, x1, y0, y1 = layout.pick_region
        x0, x1, y0, y1 = x0 + SPOT_EDGE, x1 - SPOT_EDGE, y0 + SPOT_EDGE, y1 - SPOT_EDGE
        shape = (int((y1 - y0) / SPOT_CELL) + 1, int((x1 - x0) / SPOT_CELL) + 1)
        rr, cc = np.nonzero(frame.depth > 0)
        points = self.converter.to_base(np.c_[cc, rr], frame.depth[rr, cc])
        high = points[points[:, 2] - self.table_height > FOREGROUND_HEIGHT]
        ij = np.floor((high[:, :2] - (x0, y0)) / SPOT_CELL).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[0])
        free = np.ones(shape, np.uint8)
        free[ij[inside, 1], ij[inside, 0]] = 0
        if exclude is not None:
            c = np.floor((np.asarray(exclude)[:2] - (x0, y0)) / SPOT_CELL).astype(int)
            if 0 <= c[0] < shape[1] and 0 <= c[1] < shape[0]:
                free[c[1], c[0]] = 0
        free = np.pad(free, 1)  # outside the region counts as taken
        dist = cv2.distanceTransform(free, cv2.DIST_L2, 5)[1:-1, 1:-1] * SPOT_CELL
        ok = dist >= SPOT_CLEARANCE
        if not ok.any():
            return None
        if exclude is None:
            r, c = np.unravel_index(int(np.argmax(dist)), dist.shape)
        else:
            # the free spot nearest the part (a short carry), but far enough to leave its neighbours behind
            rows, cols = np.nonzero(ok)
            xy = np.c_[x0 + (cols + 0.5) * SPOT_CELL, y0 + (rows + 0.5) * SPOT_CELL]
            d = np.linalg.norm(xy - np.asarray(exclude)[:2], axis=1)
            d = np.where(d < SPOT_CLEARANCE + 0.03, np.inf, d)
            if not np.isfinite(d).any():
                return None
            i = int(np.argmin(d))
            r, c = rows[i], cols[i]
        return np.array([x0 + (c + 0.5) * SPOT_CELL, y0 + (r + 0.5) * SPOT_CELL, self.table_height])

    def _view(self, frame: Frame, det: Detection, overlap: float) -> PartView:
        depth = frame.depth
        h, w = depth.shape
        x1, y1, x2, y2 = det.box
        # margin in pixels: MAP_MARGIN at the depth of the box centre
        u, v = int(np.clip((x1 + x2) / 2, 0, w - 1)), int(np.clip((y1 + y2) / 2, 0, h - 1))
        z_ref = float(np.median(depth[max(0, v - 3) : v + 4, max(0, u - 3) : u + 4]))
        fx = float(self.converter.K[0, 0])
        m = int(np.ceil(MAP_MARGIN * fx / z_ref)) if z_ref > 0 else 40
        c0, r0 = max(0, int(x1) - m), max(0, int(y1) - m)
        c1, r1 = min(w, int(np.ceil(x2)) + m), min(h, int(np.ceil(y2)) + m)
        crop = depth[r0:r1, c0:c1]
        rr, cc = np.nonzero(crop > 0)
        if len(rr) == 0:
            return PartView(det, np.full(3, np.nan), 0, overlap, None)
        points = self.converter.to_base(np.c_[cc + c0, rr + r0], crop[rr, cc])
        height = points[:, 2] - self.table_height
        fg = np.zeros(crop.shape, np.uint8)
        fg[rr, cc] = height > FOREGROUND_HEIGHT
        # the part = the foreground component inside the box that fills the box's core most
        bx0, by0 = int(np.floor(x1)) - c0, int(np.floor(y1)) - r0
        bx1, by1 = int(np.ceil(x2)) - c0, int(np.ceil(y2)) - r0
        in_box = np.zeros_like(fg)
        in_box[max(by0, 0) : by1, max(bx0, 0) : bx1] = 1
        n, labels = cv2.connectedComponents(fg & in_box, connectivity=8)
        if n <= 1:
            return PartView(det, np.full(3, np.nan), 0, overlap, None)
        core = np.zeros_like(fg)
        sx, sy = (1 - CORE_FRACTION) / 2 * (bx1 - bx0), (1 - CORE_FRACTION) / 2 * (by1 - by0)
        core[max(int(by0 + sy), 0) : int(by1 - sy) + 1, max(int(bx0 + sx), 0) : int(bx1 - sx) + 1] = 1
        core_counts = np.bincount(labels[core.astype(bool)], minlength=n)[1:]
        all_counts = np.bincount(labels.ravel(), minlength=n)[1:]
        best = int(np.argmax(core_counts if core_counts.max() > 0 else all_counts)) + 1
        part_px = labels[rr, cc] == best
        hm = self._height_map(points, height, part_px)
        top = points[part_px]
        position = np.r_[top[:, :2].mean(axis=0), top[:, 2].max()]
        return PartView(det, position, int(part_px.sum()), overlap, hm)

    def _height_map(self, points: np.ndarray, height: np.ndarray, part_px: np.ndarray) -> HeightMap:
        xy = points[:, :2]
        lo = xy.min(axis=0)
        idx = np.floor((xy - lo) / CELL).astype(int)
        cols, rows = idx[:, 0], idx[:, 1]
        shape = (rows.max() + 1, cols.max() + 1)
        heights = np.full(shape, -1.0, np.float32)  # -1 = not seen
        np.maximum.at(heights, (rows, cols), np.maximum(height, 0.0).astype(np.float32))
        part = np.zeros(shape, np.uint8)
        part[rows[part_px], cols[part_px]] = 1
        # cells no pixel fell into (the map is finer than the pixels in places): take the neighbours' max
        unseen = heights < 0
        filled = cv2.dilate(np.where(unseen, 0.0, heights).astype(np.float32), np.ones((3, 3), np.uint8))
        heights = np.where(unseen, filled, heights).astype(np.float32)
        part = cv2.morphologyEx(part, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
        return HeightMap((float(lo[0] + CELL / 2), float(lo[1] + CELL / 2)), CELL, heights, part)
