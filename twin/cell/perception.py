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
from twin.camera import CameraIntrinsics, Frame
from twin.detect.infer import Detection
from twin.errors import CameraError

#: Height above the table [m] from which a point counts as part, not table (D435 noise at 0.8 m ~ 1 mm).
FOREGROUND_HEIGHT = 0.004
#: Cell size of the height maps [m] (the camera sees about 1.3 mm per pixel on the table).
CELL = 0.002
#: Margin [m] around a part's box that the height map covers (room for the fingers and their clearance).
MAP_MARGIN = 0.05
#: Central fraction of the box whose foreground decides which component is the part.
CORE_FRACTION = 0.5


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


def check_frame(frame: Frame | None, intrinsics: CameraIntrinsics) -> None:
    """CameraError saying what is wrong when ``frame`` is missing, not the announced size, or has no depth."""
    if frame is None or frame.rgb is None or frame.depth is None or frame.rgb.size == 0:
        raise CameraError("the camera returned no frame; check its cable and that no other program holds it")
    intr = intrinsics
    if frame.rgb.shape[:2] != (intr.height, intr.width) or frame.depth.shape != (intr.height, intr.width):
        raise CameraError(
            f"the camera returned a {frame.rgb.shape[1]}x{frame.rgb.shape[0]} frame, "
            f"announced {intr.width}x{intr.height}"
        )
    if not np.any(frame.depth > 0):
        raise CameraError("the camera's depth image is empty (no depth reading at all): check the depth stream")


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

    def points(self, frame: Frame) -> np.ndarray:
        """Base-frame points [m] (N, 3) of every depth pixel higher than FOREGROUND_HEIGHT above the table."""
        rr, cc = np.nonzero(frame.depth > 0)
        points = self.converter.to_base(np.c_[cc, rr], frame.depth[rr, cc])
        return points[points[:, 2] - self.table_height > FOREGROUND_HEIGHT]

    def occupied_xy(self, frame: Frame) -> np.ndarray:
        """Base-frame (x, y) [m] (N, 2) of every depth pixel higher than FOREGROUND_HEIGHT above the table:
        where something lies (the free-spot search, :func:`twin.cell.placing.free_spot`)."""
        return self.points(frame)[:, :2]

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
