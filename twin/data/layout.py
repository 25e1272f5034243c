"""The dataset folder: where every file goes, the manifest that names the dataset, per-image writes,
the scan of finished images (resume), and the final files (data.yaml, coco_{split}.json).

```
DIR/dataset.json              manifest: settings (identity), shard, counts
DIR/images/{split}/NNNNNN.png RGB
DIR/labels/{split}/NNNNNN.txt YOLO: class cx cy w h (normalised), one line per labelled instance
DIR/depth/{split}/NNNNNN.png  16-bit depth [mm] (with --depth)
DIR/masks/{split}/NNNNNN.png  16-bit instance masks: instance index + 1 (with --masks)
DIR/gt/NNNNNN.json            ground truth: K, T_base_camera, every instance (labelled or not)
DIR/coco_{split}.json         COCO detection annotations of the split (category ids 1..6; RLE masks with --masks)
DIR/data.yaml                 ultralytics: train, val, test, nc, names (no path: the file's own folder)
```
An image is finished when its ``gt`` file exists: it is written last, after the image, depth and
label files, each of which is written to a temporary name and renamed.
"""

from __future__ import annotations

import contextlib
import errno
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from twin.data.config import JPEG_QUALITY, SPLITS, DatasetConfig
from twin.data.render import RenderedImage
from twin.errors import ConfigError, OutputError
from twin.fileio import encode_png, write_bytes_atomic, write_json_atomic
from twin.scene.catalog import SHIPPED_CLASSES, part_classes
from twin.scene.snapshot import depth_to_png16

MANIFEST = "dataset.json"


def image_name(index: int) -> str:
    """File stem of image ``index``."""
    return f"{index:06d}"


def image_path(root: Path, split: str, index: int, image_format: str = "png") -> Path:
    return Path(root) / "images" / split / f"{image_name(index)}.{image_format}"


def label_path(root: Path, split: str, index: int) -> Path:
    return Path(root) / "labels" / split / f"{image_name(index)}.txt"


def depth_path(root: Path, split: str, index: int) -> Path:
    return Path(root) / "depth" / split / f"{image_name(index)}.png"


def mask_path(root: Path, split: str, index: int) -> Path:
    return Path(root) / "masks" / split / f"{image_name(index)}.png"


def gt_path(root: Path, index: int) -> Path:
    return Path(root) / "gt" / f"{image_name(index)}.json"


def write_file(path: Path, data: bytes) -> None:
    """Atomic write that turns an OS failure (full disk, permissions) into an OutputError."""
    try:
        write_bytes_atomic(path, data)
    except OSError as exc:
        hint = " (disk full)" if exc.errno == errno.ENOSPC else ""
        raise OutputError(
            f"cannot write {path}: {exc.strerror}{hint}; finished images are kept, re-run the same command to resume"
        ) from exc


def make_folders(root: Path, depth: bool, masks: bool = False) -> None:
    kinds = ["images", "labels"] + (["depth"] if depth else []) + (["masks"] if masks else [])
    try:
        for kind in kinds:
            for split in SPLITS:
                (Path(root) / kind / split).mkdir(parents=True, exist_ok=True)
        (Path(root) / "gt").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the dataset folders in {root}: {exc.strerror}") from exc


def encode_image(rgb: np.ndarray, image_format: str) -> bytes:
    """RGB (H, W, 3) uint8 as PNG or JPEG (quality JPEG_QUALITY) bytes."""
    if image_format == "png":
        return encode_png(rgb)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise OutputError(f"JPEG encoding failed for an image of shape {rgb.shape}")
    return buf.tobytes()


def write_image(root: Path, split: str, image: RenderedImage, masks: bool = False, image_format: str = "png") -> None:
    """Write one image's files; the gt file goes last and marks the image finished."""
    write_file(image_path(root, split, image.index, image_format), encode_image(image.rgb, image_format))
    if image.depth is not None:
        write_file(depth_path(root, split, image.index), encode_png(depth_to_png16(image.depth)))
    if masks:
        write_file(mask_path(root, split, image.index), encode_png(image.segmentation.astype(np.uint16)))
    write_file(label_path(root, split, image.index), "".join(line + "\n" for line in image.yolo_lines).encode())
    gt = {"image": f"images/{split}/{image_name(image.index)}.{image_format}", "split": split, **image.gt}
    write_file(gt_path(root, image.index), (json.dumps(gt, indent=1, sort_keys=True) + "\n").encode())


def finished_images(root: Path) -> set[int]:
    """Indices of the images whose gt file exists."""
    folder = Path(root) / "gt"
    if not folder.is_dir():
        return set()
    return {int(p.stem) for p in folder.glob("[0-9]*.json") if p.stem.isdigit()}


def remove_stale_temporaries(root: Path) -> int:
    """Delete temporary files left by a killed run (``.NAME.*.tmp``); returns how many."""
    count = 0
    for p in Path(root).rglob(".*.tmp"):
        p.unlink(missing_ok=True)
        count += 1
    return count


# ---- the manifest -----------------------------------------------------------------------------


def dataset_names(root: Path) -> tuple[str, ...]:
    """Class names by class id of the dataset in ``root``: from its manifest (a dataset made beside user parts
    records them), else the shipped six."""
    manifest = read_manifest(root) or {}
    return tuple(manifest.get("identity", {}).get("names", SHIPPED_CLASSES))


def read_manifest(root: Path) -> dict | None:
    path = Path(root) / MANIFEST
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise OutputError(f"the dataset manifest {path} is unreadable ({exc}); use another output folder") from exc


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Keys whose values differ between two nested settings dicts, as 'key: a -> b'."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += differences(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}: {va!r} -> {vb!r}")
    return out


def prepare_folder(root: Path, config: DatasetConfig, shard: tuple[int, int] | None) -> None:
    """Make ``root`` ready for this dataset: new, or holding this very dataset (resume).

    Raises:
        ConfigError: The folder holds a different dataset (other seed or settings) or another shard.
        OutputError: The folder holds other files, or cannot be written.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise OutputError(f"output path {root} exists and is not a folder; give a folder path")
    manifest = read_manifest(root)
    wanted: dict[str, Any] = {"identity": config.identity(), "shard": list(shard) if shard else None}
    if manifest is None:
        if root.exists() and any(root.iterdir()):
            raise OutputError(
                f"output folder {root} is not empty and holds no dataset manifest ({MANIFEST}); "
                "choose an empty or new folder so nothing in it is overwritten"
            )
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"cannot create output folder {root}: {exc.strerror}") from exc
        write_json_atomic(root / MANIFEST, {**wanted, "generator": "twin dataset"})
    else:
        existing = manifest.get("identity", {})
        with contextlib.suppress(ConfigError, KeyError, TypeError):  # settings added since: their defaults
            existing = DatasetConfig.from_identity(existing).identity()
        diff = differences(existing, wanted["identity"])
        if diff:
            raise ConfigError(
                f"output folder {root} holds a different dataset (settings differ: {'; '.join(diff)}); "
                "use the same settings to resume it, or choose another folder"
            )
        if manifest.get("shard") != wanted["shard"]:
            raise ConfigError(
                f"output folder {root} holds shard {manifest.get('shard')} of this dataset, not {wanted['shard']}; "
                "give the same --shard to resume it, or choose another folder"
            )
    make_folders(root, config.depth, config.masks)


# ---- final files ------------------------------------------------------------------------------


def read_gt(root: Path, index: int) -> dict:
    path = gt_path(root, index)
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise OutputError(f"ground-truth file {path} is unreadable ({exc}); delete it and resume") from exc


#: COCO category id of class id 0 (YOLO labels count classes from 0, COCO files from 1, as COCO's own do).
COCO_FIRST_CATEGORY_ID = 1


def coco_categories(names: Sequence[str] | None = None) -> list[dict]:
    """COCO categories of the classes (default: the active catalog's): id = class id + COCO_FIRST_CATEGORY_ID."""
    names = part_classes() if names is None else names
    return [{"id": i + COCO_FIRST_CATEGORY_ID, "name": n, "supercategory": "part"} for i, n in enumerate(names)]


def _rle(mask: np.ndarray) -> dict:
    """COCO run-length encoding of a boolean (H, W) mask (pycocotools' mask API), counts as text for JSON."""
    from pycocotools import mask as mask_api

    rle = mask_api.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}


def coco_split(root: Path, indices: Iterable[int], masks: bool = False) -> dict:
    """COCO detection dict of the given images: labelled instances only, category id = class id +
    COCO_FIRST_CATEGORY_ID, bbox [x, y, w, h] of the visible mask in pixel edges (a box around pixels 0..9 is
    x 0, w 10), area = visible pixel count (COCO's definition: the area of the annotation's mask, which the
    AP size buckets use). With ``masks`` (a dataset made with --masks) every annotation also has its visible
    mask as RLE ``segmentation``, whose area equals ``area``."""
    images: list[dict] = []
    annotations: list[dict] = []
    for index in sorted(indices):
        gt = read_gt(root, index)
        images.append({"id": index, "file_name": gt["image"], "width": gt["width"], "height": gt["height"]})
        instance_masks = None
        if masks:
            path = mask_path(root, gt["split"], index)
            instance_masks = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if instance_masks is None:
                raise OutputError(
                    f"instance mask {path} is missing or unreadable; delete {gt_path(root, index)} and resume"
                )
        for inst in gt["instances"]:
            if not inst["labelled"]:
                continue
            ann = {
                "id": len(annotations) + 1,
                "image_id": index,
                "category_id": inst["class_id"] + COCO_FIRST_CATEGORY_ID,
                "bbox": inst["bbox_xywh"],
                "area": inst["visible_pixels"],
                "iscrowd": 0,
            }
            if instance_masks is not None:
                ann["segmentation"] = _rle(instance_masks == inst["instance"] + 1)
            annotations.append(ann)
    return {
        "info": {"description": "twin synthetic sorting-cell dataset"},
        "images": images,
        "annotations": annotations,
        "categories": coco_categories(),
    }


def write_final_files(root: Path, splits: Sequence[str], masks: bool = False) -> dict[str, int]:
    """Write coco_{split}.json for every split (with RLE segmentations when ``masks``) and data.yaml; returns
    the image count per split.

    data.yaml names no ``path``: ultralytics and twin then both read the folder the file is in, so a copied or
    moved dataset reads its own images (an absolute path would silently point at the original)."""
    root = Path(root)
    by_split: dict[str, list[int]] = {s: [] for s in SPLITS}
    for index, split in enumerate(splits):
        by_split[split].append(index)
    for split, indices in by_split.items():
        coco = coco_split(root, indices, masks)
        write_file(root / f"coco_{split}.json", (json.dumps(coco, separators=(",", ":")) + "\n").encode())
    data = {
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "nc": len(part_classes()),
        "names": dict(enumerate(part_classes())),
    }
    write_file(root / "data.yaml", yaml.safe_dump(data, sort_keys=False).encode())
    return {s: len(v) for s, v in by_split.items()}


def check_complete(root: Path, num: int) -> list[int]:
    """Indices 0..num-1 that are not finished in ``root``."""
    done = finished_images(root)
    return [i for i in range(num) if i not in done]


def config_of(root: Path) -> DatasetConfig:
    """The DatasetConfig a dataset folder was made with (from its manifest)."""
    manifest = read_manifest(root)
    if manifest is None:
        raise ConfigError(f"{root} is not a twin dataset: it has no {MANIFEST}")
    return DatasetConfig.from_identity(manifest["identity"])
