"""Merge the shard folders of one dataset (``twin dataset --shard I/N`` runs, perhaps on other machines)
into one dataset folder, then write its data.yaml and COCO files.

Image indices and split assignment are global (they depend on the seed only), so merging is a union
of files; each image is copied with its gt file last, so an interrupted merge resumes like a generator run.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from twin.data.config import DatasetConfig
from twin.data.generate import check_complete_for_shard
from twin.data.layout import (
    depth_path,
    finished_images,
    gt_path,
    image_path,
    label_path,
    mask_path,
    prepare_folder,
    read_gt,
    read_manifest,
    remove_stale_temporaries,
    write_file,
    write_final_files,
)
from twin.data.splits import assign_splits
from twin.errors import ConfigError, OutputError


def merge_shards(shards: Sequence[Path], out: Path) -> dict:
    """Copy every image of the complete shard folders into ``out`` and write the final files.

    Raises:
        ConfigError: A folder is not a shard, the shards belong to different datasets, a shard is
            missing or given twice, or a shard is unfinished.
    """
    shards = [Path(s) for s in shards]
    manifests = []
    for s in shards:
        manifest = read_manifest(s)
        if manifest is None or manifest.get("shard") is None:
            raise ConfigError(f"{s} is not a dataset shard folder (made with twin dataset --shard I/N)")
        manifests.append(manifest)
    identity = manifests[0]["identity"]
    for s, manifest in zip(shards, manifests, strict=True):
        if manifest["identity"] != identity:
            raise ConfigError(f"shard {s} belongs to another dataset than {shards[0]} (other seed or settings)")
    n = manifests[0]["shard"][1]
    given = [m["shard"][0] for m in manifests]
    if any(m["shard"][1] != n for m in manifests) or len(set(given)) != len(given):
        raise ConfigError(f"shards must be distinct parts I/{n} of one split; got {[m['shard'] for m in manifests]}")
    missing_shards = sorted(set(range(n)) - set(given))
    if missing_shards:
        raise ConfigError(f"shards {missing_shards} of {n} are missing; give every shard folder")
    config = DatasetConfig.from_identity(identity)
    for s, manifest in zip(shards, manifests, strict=True):
        left = check_complete_for_shard(s, config, tuple(manifest["shard"]))
        if left:
            raise ConfigError(f"shard {s} is unfinished ({len(left)} images missing); resume it first")
    prepare_folder(out, config, None)
    remove_stale_temporaries(out)
    splits = assign_splits(config.num, config.views_per_scene, config.split, config.seed)
    done = finished_images(out)
    copied = 0
    for s in shards:
        for index in sorted(finished_images(s) - done):
            split = splits[index]
            files = (
                [image_path, label_path]
                + ([depth_path] if config.depth else [])
                + ([mask_path] if config.masks else [])
            )
            _copy(image_path(s, split, index, config.image_format), image_path(out, split, index, config.image_format))
            for path_of in files[1:]:
                _copy(path_of(s, split, index), path_of(out, split, index))
            read_gt(s, index)  # a readable gt file, or a clear error
            _copy(gt_path(s, index), gt_path(out, index))
            copied += 1
    counts = write_final_files(out, splits, config.masks)
    return {
        "command": "dataset merge",
        "out": str(out),
        "shards": [str(s) for s in shards],
        "images_copied": copied,
        "images_already_there": len(done),
        "splits": counts,
        "data_yaml": str(Path(out) / "data.yaml"),
    }


def _copy(src: Path, dst: Path) -> None:
    try:
        data = src.read_bytes()
    except OSError as exc:
        raise OutputError(f"cannot read shard file {src}: {exc.strerror}") from exc
    write_file(dst, data)
