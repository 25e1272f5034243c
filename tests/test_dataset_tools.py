"""`twin dataset` tools: shards and merge, stats, rerun sample, randomisation switches, jpg, background images."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from twin.cli import main
from twin.data import layout
from twin.data.config import DatasetConfig
from twin.data.generate import generate_dataset
from twin.data.merge import merge_shards
from twin.errors import ConfigError
from twin.scene.catalog import PART_CLASSES
from twin.scene.randomize import RANDOMIZERS, RandomizationConfig, SceneRandomizer, build_pool_spec, procedural_texture

NUM, SEED = 8, 5


def files_of(root: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and "stats" not in p.parts:
            data = p.read_bytes()
            if p.name == "data.yaml":
                data = b"\n".join(line for line in data.splitlines() if not line.startswith(b"path:"))
            out[str(p.relative_to(root))] = data
    return out


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("whole") / "ds"
    generate_dataset(out, DatasetConfig(num=NUM, seed=SEED, views_per_scene=2), workers=1, progress=False)
    return out


def test_shards_merge_into_the_unsharded_dataset(whole: Path, tmp_path: Path) -> None:
    config = DatasetConfig(num=NUM, seed=SEED, views_per_scene=2)
    shards = []
    for i in range(3):
        shards.append(tmp_path / f"shard{i}")
        summary = generate_dataset(shards[-1], config, workers=1, progress=False, shard=(i, 3))
        assert summary["complete"] and "splits" not in summary  # shards write no final files
        assert not (shards[-1] / "data.yaml").exists()
    with pytest.raises(ConfigError, match=r"shards \[2\] of 3 are missing"):
        merge_shards(shards[:2], tmp_path / "partial")
    assert main(["dataset", "merge", *map(str, shards), "--out", str(tmp_path / "merged")]) == 0
    assert files_of(tmp_path / "merged") == files_of(whole)
    # merging again finds everything there and changes nothing
    assert merge_shards(shards, tmp_path / "merged")["images_copied"] == 0
    assert files_of(tmp_path / "merged") == files_of(whole)


def test_unfinished_shard_is_refused(tmp_path: Path) -> None:
    config = DatasetConfig(num=NUM, seed=SEED, views_per_scene=2)
    generate_dataset(tmp_path / "s0", config, workers=1, progress=False, shard=(0, 2), max_scenes=1)
    generate_dataset(tmp_path / "s1", config, workers=1, progress=False, shard=(1, 2))
    with pytest.raises(ConfigError, match="unfinished"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m")
    with pytest.raises(ConfigError, match="not a dataset shard"):
        merge_shards([tmp_path / "nothing"], tmp_path / "m")


def test_stats_agree_with_the_labels(whole: Path, tmp_path: Path) -> None:
    assert main(["dataset", "stats", str(whole), "--json", str(tmp_path / "s.json")]) == 0
    stats = json.loads((whole / "stats" / "stats.json").read_text())
    counts = np.zeros(6, int)
    for f in (whole / "labels").rglob("*.txt"):
        for line in f.read_text().splitlines():
            counts[int(line.split()[0])] += 1
    assert stats["class_counts"] == {c: int(n) for c, n in zip(PART_CLASSES, counts, strict=True)}
    assert stats["boxes"] == counts.sum() == sum(s["boxes"] for s in stats["splits"].values())
    assert stats["images"] == NUM
    assert sum(map(sum, stats["box_centre_histogram_10x10"])) == stats["boxes"]
    assert sum(stats["box_area_buckets"].values()) == stats["boxes"]
    for name in ("class_counts.png", "box_sizes.png", "box_centres.png", "visibility.png"):
        assert (whole / "stats" / name).read_bytes()[:4] == b"\x89PNG"
    assert main(["dataset", "stats", str(tmp_path / "none")]) == 2


def test_rerun_sample(whole: Path, tmp_path: Path) -> None:
    from twin.viz.dataset import log_dataset_sample

    summary = log_dataset_sample(whole, tmp_path / "sample.rrd", count=3, seed=1)
    assert len(summary["images"]) == 3 and (tmp_path / "sample.rrd").stat().st_size > 10_000


def test_randomisers_switch_off_and_reset_restores_the_model() -> None:
    spec, _ = build_pool_spec(["valve", "elbow"])
    model = spec.compile()
    compiled = {k: getattr(model, k).copy() for k in ("mat_rgba", "light_dir", "light_active", "cam_pos", "tex_data")}
    on = SceneRandomizer(model, RandomizationConfig())
    drawn = on.apply_view(np.random.default_rng(3))
    assert set(drawn) == {"lights", "textures", "camera"}
    assert not np.array_equal(model.mat_rgba, compiled["mat_rgba"])
    assert 0 < np.linalg.norm(model.cam_pos[on.camera_id] - compiled["cam_pos"][on.camera_id]) <= 0.005 * np.sqrt(3)
    on.reset()
    for k, v in compiled.items():
        np.testing.assert_array_equal(getattr(model, k), v, err_msg=k)
    off = SceneRandomizer(model, RandomizationConfig().without(RANDOMIZERS))
    assert off.apply_view(np.random.default_rng(3)) == {}
    for k, v in compiled.items():
        np.testing.assert_array_equal(getattr(model, k), v, err_msg=k)
    with pytest.raises(ConfigError, match="valid names: lights"):
        RandomizationConfig().without(["fog"])
    image, kind = procedural_texture(np.random.default_rng(0))
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8 and kind
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "distractor00") >= 0


def test_jpg_background_only_and_no_randomisation(tmp_path: Path) -> None:
    config = DatasetConfig(
        num=3,
        seed=1,
        image_format="jpg",
        views_per_scene=3,
        randomization=RandomizationConfig(empty_fraction=1.0).without(RANDOMIZERS),
    )
    generate_dataset(tmp_path / "bg", config, workers=1, progress=False)
    root = tmp_path / "bg"
    assert len(list(root.glob("images/*/*.jpg"))) == 3 and not list(root.glob("images/*/*.png"))
    assert all(f.read_text() == "" for f in root.glob("labels/*/*.txt"))
    gt = json.loads((root / "gt" / "000000.json").read_text())
    assert gt["instances"] == [] and gt["distractors"] == [] and gt["randomization"] == {}
    assert gt["image"].endswith(".jpg")
    coco = json.loads((root / "coco_train.json").read_text())
    assert coco["annotations"] == [] and all(i["file_name"].endswith(".jpg") for i in coco["images"])
    # the same camera pose in every view when camera jitter is off
    poses = [json.loads(f.read_text())["T_base_camera"] for f in sorted((root / "gt").glob("*.json"))]
    assert poses[0] == poses[1] == poses[2]
    assert layout.finished_images(root) == {0, 1, 2}


def test_depth_and_a_class_subset(tmp_path: Path) -> None:
    import cv2

    config = DatasetConfig(
        num=2, seed=2, depth=True, classes=("elbow", "screwdriver"), randomization=RandomizationConfig(max_parts=4)
    )
    assert config.classes == ("screwdriver", "elbow")  # class-id order
    generate_dataset(tmp_path / "d", config, workers=1, progress=False)
    root = tmp_path / "d"
    depth_files = sorted(root.glob("depth/*/*.png"))
    assert len(depth_files) == 2
    depth = cv2.imread(str(depth_files[0]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and 700 < np.median(depth) < 900  # mm: the table 0.8 m below the camera
    ids = {int(line.split()[0]) for f in root.glob("labels/*/*.txt") for line in f.read_text().splitlines()}
    assert ids and ids <= {0, 3}
    for f in root.glob("gt/*.json"):
        gt = json.loads(f.read_text())
        assert 1 <= len(gt["instances"]) <= 4
