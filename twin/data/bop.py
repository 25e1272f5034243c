"""BOP export of a finished twin dataset: the BOP-scenewise layout that the BOP toolkit's loaders read
(format: bop_toolkit docs/bop_datasets_format.md; here: docs/dataset.md, "BOP export").

```
OUT/camera.json                                   fx, fy, cx, cy [px], width, height, depth_scale
OUT/twin_bop.json                                 what was exported: source dataset, obj_id -> class, units
OUT/models/obj_OOOOOO.ply                         part model, part frame [mm], vertex normals (ascii PLY)
OUT/models/models_info.json                       per obj_id: diameter, min_x/y/z, size_x/y/z [mm]
OUT/{split}/SSSSSS/rgb/IIIIII.{png,jpg}           hard link (or copy) of images/{split}/IIIIII.*
OUT/{split}/SSSSSS/depth/IIIIII.png               hard link (or copy) of depth/{split}/IIIIII.png (16-bit mm)
OUT/{split}/SSSSSS/mask/IIIIII_GGGGGG.png         full silhouette of the instance (8-bit, 0/255)
OUT/{split}/SSSSSS/mask_visib/IIIIII_GGGGGG.png   visible part of it (8-bit, 0/255)
OUT/{split}/SSSSSS/scene_camera.json              per image: cam_K, depth_scale, cam_R_w2c, cam_t_w2c [mm]
OUT/{split}/SSSSSS/scene_gt.json                  per image: [{obj_id, cam_R_m2c, cam_t_m2c [mm]}]
OUT/{split}/SSSSSS/scene_gt_info.json             per image: bbox_obj, bbox_visib, px_count_*, visib_fract
```

Ids: obj_id = class_id + 1 (OOOOOO); scene SSSSSS = twin scene index (one settled pile and its views:
the objects stand still in the world frame, which is twin's base frame); image id IIIIII = twin image
index (the file names stay those of the dataset); ground-truth id GGGGGG = twin instance index, so
``scene_gt[im_id][k]`` is ``instances[k]`` of ``gt/IIIIII.json`` (every instance, labelled or not).
A scene that the split cuts appears under two splits, each folder holding its own images.

Models sit in the part frame that ``T_base_part`` describes (not re-centred on their bounding box as
BOP's own datasets are), so cam_R_m2c, cam_t_m2c = inverse(T_base_camera) @ T_base_part in mm.

mask_visib is twin's instance mask (the renderer's segmentation, exact); mask is the model's triangles
rasterised at the ground-truth pose (pixel centres inside a triangle; twin does not store silhouettes),
joined with mask_visib so that the visible part lies inside it. scene_gt_info follows the toolkit's
calc_gt_info.py: px_count_all and bbox_obj count the whole silhouette, also the part outside the image
(on a canvas three times the image size), bbox = [x, y, x_max - x, y_max - y] of pixel indices, and
[-1, -1, -1, -1] for an instance with no visible pixel; visib_fract = px_count_visib / px_count_all
(cropping counts as hidden, as in twin's visible_fraction). px_count_valid counts silhouette pixels with
depth > 0.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from twin.data.layout import dataset_names
from twin.data.silhouette import MM, PLY_DECIMALS, PartModel, Silhouette, part_model, silhouette
from twin.errors import ConfigError, OutputError
from twin.fileio import StagedFolder, encode_png, write_bytes_atomic
from twin.geometry import invert

#: Written at the top of every export: marks a folder this module may replace, and says what it holds.
EXPORT_MANIFEST = "twin_bop.json"
#: Depth PNGs are millimetres already (twin's file convention): depth_mm = value * DEPTH_SCALE.
DEPTH_SCALE = 1.0


def object_id(class_id: int) -> int:
    """BOP obj_id of a twin class id (BOP numbers objects from 1)."""
    return class_id + 1


def model_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}.ply"


# ---- part models (twin/data/silhouette.py) -----------------------------------------------------


def ply_bytes(model: PartModel, comment: str) -> bytes:
    """ASCII PLY (the BOP datasets' format): x y z nx ny nz per vertex, triangles as vertex_indices."""
    header = (
        f"ply\nformat ascii 1.0\ncomment {comment}\nelement vertex {len(model.vertices)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        f"element face {len(model.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    lines = [
        f"{x:.{PLY_DECIMALS}f} {y:.{PLY_DECIMALS}f} {z:.{PLY_DECIMALS}f} {nx:.6f} {ny:.6f} {nz:.6f}"
        for (x, y, z), (nx, ny, nz) in zip(model.vertices, model.normals, strict=True)
    ]
    lines += [f"3 {a} {b} {c}" for a, b, c in model.faces]
    return (header + "\n".join(lines) + "\n").encode()


def model_info(vertices: np.ndarray) -> dict[str, float]:
    """BOP models_info entry [mm] (toolkit's calc_model_info.py): 3D box corner and size, and the diameter
    = the largest distance between two vertices (found among the convex hull's vertices: the same value)."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    hull = vertices[ConvexHull(vertices).vertices]
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    info = {f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")}
    info |= {f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")}
    info["diameter"] = float(pdist(hull).max())
    return info


# ---- boxes ---------------------------------------------------------------------------------------


def bop_bbox(mask: np.ndarray, x0: int = 0, y0: int = 0) -> list[int]:
    """[x, y, w, h] as the toolkit's misc.calc_2d_bbox of the mask's pixel indices: w = x_max - x_min
    (one less than twin's bbox_xywh width); [-1, -1, -1, -1] for an empty mask."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min() + x0), int(ys.min() + y0), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


# ---- poses and per-image records ---------------------------------------------------------------


def rotation_translation_mm(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(R row-major 9 values, t [mm] 3 values) of a 4x4 transform with translation in metres."""
    return [float(v) for v in T[:3, :3].ravel()], [float(v) * MM for v in T[:3, 3]]


def image_records(
    gt: dict, instance_masks: np.ndarray, depth: np.ndarray
) -> tuple[dict, list[dict], list[dict], list[tuple[np.ndarray, np.ndarray]]]:
    """BOP records of one twin image: (scene_camera entry, scene_gt list, scene_gt_info list, and per
    instance the (mask, mask_visib) images, uint8 0/255)."""
    K = np.asarray(gt["K"], float)
    width, height = int(gt["width"]), int(gt["height"])
    T_camera_base = invert(np.asarray(gt["T_base_camera"], float))
    R_w2c, t_w2c = rotation_translation_mm(T_camera_base)
    camera = {
        "cam_K": [float(v) for v in K.ravel()],
        "depth_scale": DEPTH_SCALE,
        "cam_R_w2c": R_w2c,
        "cam_t_w2c": t_w2c,
    }
    poses, infos, masks = [], [], []
    for inst in gt["instances"]:
        T_camera_part = T_camera_base @ np.asarray(inst["T_base_part"], float)
        R, t = rotation_translation_mm(T_camera_part)
        poses.append({"obj_id": object_id(int(inst["class_id"])), "cam_R_m2c": R, "cam_t_m2c": t})
        visible = instance_masks == int(inst["instance"]) + 1
        sil = silhouette(part_model(inst["class"]), K, T_camera_part, width, height)
        drawn = sil.in_image(width, height)
        full = drawn | visible  # the renderer's pixels are the object for certain (they differ by <= 1 px)
        px_all = int(sil.mask.sum() + (visible & ~drawn).sum())
        px_visib = int(visible.sum())
        infos.append(
            {
                "bbox_obj": _union_bbox(sil, visible) if px_visib else [-1, -1, -1, -1],  # BOP: -1s if unseen
                "bbox_visib": bop_bbox(visible),
                "px_count_all": px_all,
                "px_count_valid": int((full & (depth > 0)).sum()),
                "px_count_visib": px_visib,
                "visib_fract": px_visib / px_all if px_all else 0.0,
            }
        )
        masks.append((full.astype(np.uint8) * 255, visible.astype(np.uint8) * 255))
    return camera, poses, infos, masks


def _union_bbox(sil: Silhouette, visible: np.ndarray) -> list[int]:
    """BOP box of the canvas silhouette joined with the visible mask (both in image coordinates)."""
    boxes = [b for b in (bop_bbox(sil.mask, sil.x0, sil.y0), bop_bbox(visible)) if b[2] >= 0]
    x, y = min(b[0] for b in boxes), min(b[1] for b in boxes)
    xe, ye = max(b[0] + b[2] for b in boxes), max(b[1] + b[3] for b in boxes)
    return [x, y, xe - x, ye - y]


def bop_json(content: dict[int, Any]) -> bytes:
    """JSON as the toolkit's inout.save_json writes a per-image dict: one key per line, ids in order."""
    rows = [f'  "{k}": {json.dumps(content[k], sort_keys=True)}' for k in sorted(content)]
    return ("{\n" + ",\n".join(rows) + "\n}\n").encode()


# ---- the export --------------------------------------------------------------------------------


def check_dataset(dataset_dir: Path) -> dict:
    """The manifest of a complete, unsharded twin dataset made with depth and masks.

    Raises:
        ConfigError: Not a dataset folder, a shard, made without --depth or --masks, or not finished.
    """
    from twin.data.layout import MANIFEST, check_complete, read_manifest

    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir) if dataset_dir.is_dir() else None
    if manifest is None or "identity" not in manifest:
        raise ConfigError(
            f"{dataset_dir} is not a twin dataset folder (no {MANIFEST}); give the folder 'twin dataset' wrote"
        )
    if manifest.get("shard"):
        raise ConfigError(
            f"{dataset_dir} holds shard {manifest['shard']} of a dataset; merge the shards first "
            "(twin dataset merge SHARD... --out DIR) and export the merged folder"
        )
    identity = manifest["identity"]
    lacking = [flag for flag, key in (("--depth", "depth"), ("--masks", "masks")) if not identity.get(key)]
    if lacking:
        raise ConfigError(
            f"dataset {dataset_dir} was made without {' and '.join(lacking)}: BOP needs depth images and the "
            "instance masks (for mask_visib); generate it again into a new folder with --depth --masks "
            "(or --bop, which implies both)"
        )
    missing = check_complete(dataset_dir, int(identity["num"]))
    if missing:
        raise ConfigError(
            f"dataset {dataset_dir} is not finished ({len(missing)} of {identity['num']} images missing, "
            f"e.g. {missing[0]}); re-run the same 'twin dataset' command to finish it, then export"
        )
    return manifest


def _check_target(out_dir: Path, dataset_dir: Path) -> None:
    """Refuse an output folder that holds anything but an earlier BOP export of twin (it is replaced whole)."""
    real_out, real_ds = Path(os.path.realpath(out_dir)), Path(os.path.realpath(dataset_dir))
    if real_out == real_ds or real_out in real_ds.parents:
        raise OutputError(f"BOP output folder {out_dir} is the dataset folder or holds it; give another folder")
    if real_out.exists() and not real_out.is_dir():
        raise OutputError(f"BOP output path {out_dir} exists and is not a folder; give a folder path")
    if real_out.is_dir() and any(real_out.iterdir()) and not (real_out / EXPORT_MANIFEST).is_file():
        raise OutputError(
            f"BOP output folder {out_dir} is not empty and holds no earlier export ({EXPORT_MANIFEST}); "
            "choose an empty or new folder so nothing in it is overwritten"
        )


def _link_or_copy(src: Path, dst: Path) -> None:
    """Hard-link ``src`` at ``dst`` (a copy across file systems), atomically: twin replaces its files by
    rename, so a link keeps the exported content even if the dataset is re-made."""
    tmp = dst.with_name(f".{dst.name}.link.tmp")
    tmp.unlink(missing_ok=True)
    try:
        try:
            os.link(src, tmp)
        except OSError as exc:
            if exc.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP):
                raise
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot put {src} into the BOP export as {dst}: {exc.strerror}") from exc


def _read_png16(path: Path, gt_file: Path, what: str) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2:
        raise OutputError(
            f"{what} {path} is missing or unreadable; delete {gt_file} and re-run 'twin dataset' to re-make the image"
        )
    return image


def _write_models(root: Path, names: tuple[str, ...]) -> dict[str, dict]:
    (root / "models").mkdir()
    infos = {}
    for class_id, cls in enumerate(names):
        obj = object_id(class_id)
        model = part_model(cls)
        write_bytes_atomic(root / "models" / model_name(obj), ply_bytes(model, f"twin part {cls} [mm]"))
        infos[obj] = model_info(model.vertices)
    write_bytes_atomic(root / "models" / "models_info.json", bop_json(infos))
    return {model_name(object_id(i)): {"class": c, **infos[object_id(i)]} for i, c in enumerate(names)}


def export_bop(dataset_dir: Path, out_dir: Path, *, progress: bool = False) -> dict:
    """Write the BOP export of the twin dataset ``dataset_dir`` into ``out_dir`` (layout: module docstring).

    The export is staged beside ``out_dir`` and swapped in whole (twin.fileio.StagedFolder): ``out_dir``
    is always either the previous export or the complete new one; each file is also written atomically.

    Args:
        dataset_dir: A finished, unsharded twin dataset made with --depth and --masks.
        out_dir: New, empty, or an earlier BOP export of twin (replaced).
        progress: Show a tqdm progress bar on stderr.

    Returns:
        A JSON-ready summary: output folder, images, instances and scenes per split, models.

    Raises:
        ConfigError: ``dataset_dir`` is no such dataset (the message says what to run).
        OutputError: ``out_dir`` holds other files, or a dataset file is missing, or writing fails.
    """
    from twin.data.layout import depth_path, gt_path, mask_path, read_gt

    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    manifest = check_dataset(dataset_dir)
    _check_target(out_dir, dataset_dir)
    _remove_stale_staging(out_dir)
    num = int(manifest["identity"]["num"])
    with StagedFolder(out_dir) as staged:
        root = staged.staging
        models = _write_models(root, dataset_names(dataset_dir))
        scenes: dict[tuple[str, int], dict[str, dict[int, Any]]] = {}
        per_split: dict[str, dict[str, Any]] = {}
        instances = 0
        for index in _progress(range(num), progress):
            gt, gt_file = read_gt(dataset_dir, index), gt_path(dataset_dir, index)
            split, scene = gt["split"], int(gt["scene"])
            folder = root / split / f"{scene:06d}"
            if (split, scene) not in scenes:
                for sub in ("rgb", "depth", "mask", "mask_visib"):
                    (folder / sub).mkdir(parents=True)
                scenes[(split, scene)] = {"scene_camera": {}, "scene_gt": {}, "scene_gt_info": {}}
            instance_masks = _read_png16(mask_path(dataset_dir, split, index), gt_file, "instance mask")
            depth_file = depth_path(dataset_dir, split, index)
            depth = _read_png16(depth_file, gt_file, "depth image")
            image = dataset_dir / gt["image"]
            if not image.is_file():
                raise OutputError(f"image {image} is missing; delete {gt_file} and re-run 'twin dataset' to re-make it")
            _link_or_copy(image, folder / "rgb" / f"{index:06d}{image.suffix}")
            _link_or_copy(depth_file, folder / "depth" / f"{index:06d}.png")
            camera, poses, infos, masks = image_records(gt, instance_masks, depth)
            for k, (full, visible) in enumerate(masks):
                write_bytes_atomic(folder / "mask" / f"{index:06d}_{k:06d}.png", encode_png(full))
                write_bytes_atomic(folder / "mask_visib" / f"{index:06d}_{k:06d}.png", encode_png(visible))
            files = scenes[(split, scene)]
            files["scene_camera"][index], files["scene_gt"][index], files["scene_gt_info"][index] = camera, poses, infos
            per_split.setdefault(split, {"images": 0, "instances": 0, "scenes": set()})
            per_split[split]["images"] += 1
            per_split[split]["instances"] += len(poses)
            per_split[split]["scenes"].add(scene)
            instances += len(poses)
        for (split, scene), files in scenes.items():
            for name, content in files.items():
                write_bytes_atomic(root / split / f"{scene:06d}" / f"{name}.json", bop_json(content))
        first = read_gt(dataset_dir, 0)
        K = np.asarray(first["K"], float)
        camera_json = {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1], "depth_scale": DEPTH_SCALE}
        camera_json |= {"width": int(first["width"]), "height": int(first["height"])}
        write_bytes_atomic(root / "camera.json", (json.dumps(camera_json, indent=2, sort_keys=True) + "\n").encode())
        write_bytes_atomic(root / EXPORT_MANIFEST, _manifest_bytes(dataset_dir, manifest))
    return {
        "command": "dataset bop",
        "dataset": str(dataset_dir),
        "out": str(out_dir),
        "images": num,
        "instances": instances,
        "splits": {s: {**v, "scenes": len(v["scenes"])} for s, v in sorted(per_split.items())},
        "models": models,
    }


def _manifest_bytes(dataset_dir: Path, manifest: dict) -> bytes:
    text = {
        "generator": "twin.data.bop",
        "dataset": str(Path(dataset_dir).resolve()),
        "dataset_identity": manifest["identity"],
        "obj_ids": {str(object_id(i)): c for i, c in enumerate(dataset_names(dataset_dir))},
        "units": {"models": "mm", "cam_t_m2c": "mm", "cam_t_w2c": "mm", "depth": "value * depth_scale = mm"},
        "frames": {"world": "twin base frame", "model": "twin part frame (T_base_part's)", "camera": "OpenCV"},
        "ids": {"scene_id": "twin scene index", "im_id": "twin image index", "gt_id": "twin instance index"},
    }
    return (json.dumps(text, indent=2, sort_keys=True) + "\n").encode()


def _remove_stale_staging(out_dir: Path) -> None:
    """Delete staging folders of this target left by a killed export (``.NAME.*.staging``, StagedFolder's)."""
    real = Path(os.path.realpath(out_dir))
    if real.parent.is_dir():
        for p in real.parent.glob(f".{real.name}.*.staging"):
            shutil.rmtree(p, ignore_errors=True)


def _progress(items: Iterable[int], show: bool) -> Iterable[int]:
    from tqdm import tqdm

    return tqdm(items, unit="img", desc="BOP export", disable=not show, dynamic_ncols=True)
