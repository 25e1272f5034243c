"""Labels from the renderer's instance segmentation: boxes, visibility, the labelling rule, YOLO lines.

Rule (documented in docs/dataset.md): an instance is labelled when
``visible_pixels >= min_pixels``, ``visible_fraction >= min_visible_fraction`` and both sides of its
visible box are >= ``min_box_side`` pixels. ``visible_fraction`` = the share of the instance's whole
silhouette that can be seen: visible pixels / pixels of the same instance rendered alone (nothing in front
of it) at the same pose and camera, times ``in_frame_fraction``, the share of that silhouette inside the
image (twin.data.silhouette; 1 for an instance wholly in view). A part mostly outside the frame is as hidden
as one mostly behind others; this is BOP's visib_fract. ``truncated`` flags a box that touches the border.
Unlabelled instances are dropped from the YOLO and COCO files alike and kept in the per-image ground
truth with ``labelled: false`` and the reason.

Boxes are the tight box of the visible mask: pixel (column, row) covers [x, x + 1) x [y, y + 1), so a
mask spanning columns x0..x1 gives a box from x0 to x1 + 1. ``bbox_xywh`` is COCO's [x, y, w, h] of it;
the YOLO line holds its centre and size divided by the image width and height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class InstanceBox:
    """The visible mask of one instance: label (index + 1), box [x, y, w, h] in pixels, pixel count."""

    label: int
    bbox_xywh: tuple[int, int, int, int] | None
    pixels: int


def mask_boxes(segmentation: np.ndarray, n_labels: int) -> list[InstanceBox]:
    """Tight boxes and pixel counts of labels 1..n_labels in a (H, W) label image."""
    seg = np.asarray(segmentation)
    counts = np.bincount(seg.ravel(), minlength=n_labels + 1)
    slices = ndimage.find_objects(seg.astype(np.int32), max_label=n_labels) if n_labels else []
    out = []
    for label in range(1, n_labels + 1):
        s = slices[label - 1]
        if s is None:
            out.append(InstanceBox(label, None, 0))
            continue
        rows, cols = s
        box = (int(cols.start), int(rows.start), int(cols.stop - cols.start), int(rows.stop - rows.start))
        out.append(InstanceBox(label, box, int(counts[label])))
    return out


def labelling_decision(
    pixels: int,
    alone_pixels: int,
    bbox_xywh: tuple[int, int, int, int] | None,
    *,
    min_pixels: int,
    min_visible_fraction: float,
    min_box_side: int,
    in_frame_fraction: float = 1.0,
) -> tuple[bool, str | None, float]:
    """(labelled, reason when not, visible fraction) for one instance under the labelling rule.

    ``alone_pixels`` and ``pixels`` are counted inside the image; ``in_frame_fraction`` is the share of
    the instance's silhouette that lies inside it (so the visible fraction counts the border as hiding).
    """
    unoccluded = pixels / alone_pixels if alone_pixels > 0 else 0.0
    fraction = unoccluded * in_frame_fraction
    if bbox_xywh is None or pixels == 0:
        return False, "not visible", fraction
    if pixels < min_pixels:
        return False, f"fewer than {min_pixels} visible pixels", fraction
    if fraction < min_visible_fraction:
        if unoccluded >= min_visible_fraction:
            return False, f"less than {min_visible_fraction:g} visible, the rest outside the image", fraction
        return False, f"less than {min_visible_fraction:g} visible", fraction
    if min(bbox_xywh[2], bbox_xywh[3]) < min_box_side:
        return False, f"box side under {min_box_side} px", fraction
    return True, None, fraction


def yolo_line(class_id: int, bbox_xywh: tuple[int, int, int, int], width: int, height: int) -> str:
    """``class cx cy w h`` normalised to the image size, 6 decimals."""
    x, y, w, h = bbox_xywh
    return f"{class_id} {(x + w / 2) / width:.6f} {(y + h / 2) / height:.6f} {w / width:.6f} {h / height:.6f}"


def parse_yolo_line(line: str, width: int, height: int) -> tuple[int, tuple[float, float, float, float]]:
    """Inverse of :func:`yolo_line`: (class id, box [x, y, w, h] in pixels)."""
    c, cx, cy, w, h = line.split()
    bw, bh = float(w) * width, float(h) * height
    return int(c), (float(cx) * width - bw / 2, float(cy) * height - bh / 2, bw, bh)
