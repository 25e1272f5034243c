"""Rerun logging of a sample of dataset images with their labelled boxes, for inspection.

Entity layout (timeline ``image``: the image index):
- ``dataset/image``: the RGB image; ``dataset/image/boxes``: labelled boxes with class ids, under the class
  label table (:func:`twin.viz.labels.class_context`, static);
- ``dataset/image/unlabelled``: boxes of instances below the visibility rule, in grey;
- ``dataset/image/mask``: the instance mask (ids = instance index + 1) when the dataset has masks, with
  its own label table per image (:func:`twin.viz.labels.instance_context`: "#k class"), so a mask pixel
  is named after its instance, not after the class whose id happens to equal it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from twin.data.layout import finished_images, mask_path, read_gt
from twin.errors import ConfigError
from twin.seeds import rng_for
from twin.viz.labels import CLASS_COLOURS, class_context, instance_context
from twin.viz.recording import start_recording

__all__ = ["CLASS_COLOURS", "log_dataset_sample", "log_image"]


def log_dataset_sample(root: Path, rrd: Path | None, count: int = 16, *, seed: int, spawn: bool = False) -> dict:
    """Log ``count`` finished images of the dataset at ``root`` (drawn with ``seed``: twin.seeds, its root
    stream) to an .rrd file or viewer.

    Returns:
        A JSON-ready summary: the file, the image indices logged.
    """
    root = Path(root)
    done = sorted(finished_images(root))
    if not done:
        raise ConfigError(f"dataset folder {root} holds no finished images to log")
    if count < 1:
        raise ConfigError(f"the rerun sample needs at least one image, got {count}")
    rng = rng_for(seed)
    sample = sorted(int(i) for i in rng.choice(done, size=min(count, len(done)), replace=False))
    rec = start_recording("twin_dataset", path=rrd, spawn=spawn)
    # boxes only: an instance mask below a class table would take class names for instance ids
    rec.log("dataset/image/boxes", class_context(), static=True)
    for index in sample:
        log_image(rec, root, index)
    rec.flush()
    return {"rrd": str(rrd) if rrd else None, "images": sample}


def log_image(rec: rr.RecordingStream, root: Path, index: int) -> None:
    """Log one dataset image with its labelled and unlabelled boxes."""
    gt = read_gt(root, index)
    rec.set_time("image", sequence=index)
    image_file = Path(root) / gt["image"]
    bgr = cv2.imread(str(image_file), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ConfigError(f"dataset image {image_file} is missing or not an image OpenCV can read")
    rec.log("dataset/image", rr.Image(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    labelled = [i for i in gt["instances"] if i["labelled"]]
    hidden = [i for i in gt["instances"] if not i["labelled"] and i["bbox_xywh"] is not None]
    rec.log(
        "dataset/image/boxes",
        rr.Boxes2D(
            array=np.array([i["bbox_xywh"] for i in labelled], float).reshape(-1, 4),
            array_format=rr.Box2DFormat.XYWH,
            class_ids=[i["class_id"] for i in labelled],
            labels=[f"{i['class']} {i['visible_fraction']:.2f}" for i in labelled],
        ),
    )
    rec.log(
        "dataset/image/unlabelled",
        rr.Boxes2D(
            array=np.array([i["bbox_xywh"] for i in hidden], float).reshape(-1, 4),
            array_format=rr.Box2DFormat.XYWH,
            labels=[f"{i['class']}: {i['reason']}" for i in hidden],
            colors=[(128, 128, 128)] * len(hidden),
        ),
    )
    mask_file = mask_path(root, gt["split"], index)
    if mask_file.exists():
        mask: np.ndarray | None = cv2.imread(str(mask_file), cv2.IMREAD_UNCHANGED)  # uint8 or uint16 ids
        if mask is None:
            raise ConfigError(f"instance mask {mask_file} is not an image OpenCV can read")
        rec.log("dataset/image/mask", instance_context((i["instance"], i["class"]) for i in gt["instances"]))
        rec.log("dataset/image/mask", rr.SegmentationImage(mask))
