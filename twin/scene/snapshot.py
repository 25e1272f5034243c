"""Write one labelled camera frame of the cell with its ground truth (the output of ``twin scene``).

Files: ``rgb.png`` (8-bit RGB), ``depth.png`` (16-bit, millimetres, 0 = no reading),
``segmentation.png`` (16-bit instance labels: part instance index + 1, 0 = no part),
``camera.json`` (K, width, height, T_base_camera) and ``parts.json`` (one entry per instance:
instance, class, class_id, T_base_part, ``bbox_xywh`` of the visible pixels, visible pixel count).

Boxes are in pixel edges everywhere in twin (this file, the dataset's gt and COCO files): a box around
pixels 0..9 is x 0, w 10, and x + w is the edge after the last pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from twin.camera import Frame
from twin.fileio import StagedFolder, write_json_atomic, write_png_atomic
from twin.scene.catalog import part_info

#: Largest depth a 16-bit millimetre PNG holds [m].
MAX_DEPTH_PNG = 65.535


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """Metric depth (H, W) float [m] -> uint16 millimetres (rounded; 0 stays 0)."""
    mm = np.round(np.clip(depth, 0.0, MAX_DEPTH_PNG) * 1000.0)
    return mm.astype(np.uint16)


def visible_boxes(segmentation: np.ndarray, n_instances: int) -> list[tuple[list[int] | None, int]]:
    """For each instance: (bbox [x, y, w, h] in pixel edges, or None, pixel count)."""
    out: list[tuple[list[int] | None, int]] = []
    for index in range(n_instances):
        ys, xs = np.nonzero(segmentation == index + 1)
        if xs.size == 0:
            out.append((None, 0))
        else:
            x0, y0 = int(xs.min()), int(ys.min())
            out.append(([x0, y0, int(xs.max()) + 1 - x0, int(ys.max()) + 1 - y0], int(xs.size)))
    return out


def write_snapshot(
    out_dir: Path,
    frame: Frame,
    T_base_camera: np.ndarray,
    part_classes: Sequence[str],
    part_poses: Sequence[np.ndarray],
) -> list[Path]:
    """Write the five files of a scene snapshot into ``out_dir`` (never half-written).

    Returns:
        The paths of the written files inside ``out_dir``.
    """
    seg = frame.segmentation if frame.segmentation is not None else np.zeros(frame.depth.shape, np.uint16)
    boxes = visible_boxes(seg, len(part_classes))
    camera = {**frame.intrinsics.to_json(), "T_base_camera": np.asarray(T_base_camera).tolist()}
    parts = [
        {
            "instance": i,
            "class": cls,
            "class_id": part_info(cls).class_id,
            "T_base_part": np.asarray(T).tolist(),
            "bbox_xywh": box,
            "visible_pixels": pixels,
        }
        for i, (cls, T, (box, pixels)) in enumerate(zip(part_classes, part_poses, boxes, strict=True))
    ]
    names = ["rgb.png", "depth.png", "segmentation.png", "camera.json", "parts.json"]
    with StagedFolder(out_dir) as staged:
        write_png_atomic(staged.path("rgb.png"), frame.rgb)
        write_png_atomic(staged.path("depth.png"), depth_to_png16(frame.depth))
        write_png_atomic(staged.path("segmentation.png"), seg.astype(np.uint16))
        write_json_atomic(staged.path("camera.json"), camera)
        write_json_atomic(staged.path("parts.json"), parts)
    return [Path(out_dir) / n for n in names]
