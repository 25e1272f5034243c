"""`twin dataset`: determinism, labels that match the masks, YOLO = COCO, splits, resume, bad input."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.cli import main
from twin.data import layout
from twin.data.config import DatasetConfig
from twin.data.generate import generate_dataset
from twin.data.labels import labelling_decision, mask_boxes, parse_yolo_line, yolo_line
from twin.data.splits import assign_splits, split_counts
from twin.errors import ConfigError, OutputError, SceneError
from twin.scene.catalog import part_info

NUM, SEED = 12, 3


def small_config(**changes) -> DatasetConfig:
    return DatasetConfig(**{"num": NUM, "seed": SEED, "masks": True, **changes})


def dataset_files(root: Path) -> dict[str, bytes]:
    """Every file of a dataset by relative path."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "ds"
    summary = generate_dataset(out, small_config(), workers=1, progress=False)
    assert summary["complete"] and summary["images_written"] == NUM
    return out


def test_layout_and_ultralytics_files(reference: Path) -> None:
    data = yaml.safe_load((reference / "data.yaml").read_text())
    assert "path" not in data  # the file's own folder, for ultralytics and twin alike
    assert (data["train"], data["val"], data["test"]) == ("images/train", "images/val", "images/test")
    assert data["names"] == {
        0: "screwdriver",
        1: "valve",
        2: "tee_valve",
        3: "elbow",
        4: "six_port_valve",
        5: "flange_coupling",
    }
    for split in ("train", "val", "test"):
        images = sorted(p.stem for p in (reference / "images" / split).glob("*.png"))
        labels = sorted(p.stem for p in (reference / "labels" / split).glob("*.txt"))
        assert images == labels  # ultralytics pairs images/X/N.png with labels/X/N.txt
    rgb = cv2.imread(str(next((reference / "images" / "train").glob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert not list(reference.rglob(".*.tmp"))


def test_split_sizes_follow_the_ratio(reference: Path) -> None:
    counts = {s: len(list((reference / "images" / s).glob("*.png"))) for s in ("train", "val", "test")}
    assert counts == {"train": 8, "val": 2, "test": 2}
    assert split_counts(4068, (4, 1, 1)) == (2712, 678, 678)
    assert split_counts(10, (1, 1, 1)) == (4, 3, 3)
    assert split_counts(7, (1, 0, 0)) == (7, 0, 0)


@settings(max_examples=60, deadline=None)
@given(
    num=st.integers(1, 500),
    views=st.integers(1, 8),
    ratio=st.tuples(st.integers(0, 9), st.integers(0, 9), st.integers(0, 9)).filter(lambda r: sum(r) > 0),
    seed=st.integers(0, 2**20),
)
def test_split_assignment_is_exact_and_seeded(num: int, views: int, ratio: tuple, seed: int) -> None:
    splits = assign_splits(num, views, ratio, seed)
    counts = split_counts(num, ratio)
    assert [splits.count(s) for s in ("train", "val", "test")] == list(counts)
    assert all(abs(c - num * r / sum(ratio)) < 1 for c, r in zip(counts, ratio, strict=True))
    assert splits == assign_splits(num, views, ratio, seed)
    # scenes are kept together except where a split boundary cuts one: at most two scenes straddle
    scenes = {}
    for i, s in enumerate(splits):
        scenes.setdefault(i // views, set()).add(s)
    assert sum(len(v) > 1 for v in scenes.values()) <= 2


def test_every_label_box_matches_its_mask(reference: Path) -> None:
    checked = 0
    for gt_file in sorted((reference / "gt").glob("*.json")):
        gt = json.loads(gt_file.read_text())
        split, stem = gt["split"], gt_file.stem
        mask = cv2.imread(str(reference / "masks" / split / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        lines = (reference / "labels" / split / f"{stem}.txt").read_text().splitlines()
        labelled = [inst for inst in gt["instances"] if inst["labelled"]]
        assert len(lines) == len(labelled)
        for line, inst in zip(lines, labelled, strict=True):
            ys, xs = np.nonzero(mask == inst["instance"] + 1)
            tight = [xs.min(), ys.min(), xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()]
            assert inst["bbox_xywh"] == [int(v) for v in tight]
            assert inst["visible_pixels"] == xs.size
            cls, box = parse_yolo_line(line, gt["width"], gt["height"])
            assert cls == inst["class_id"]
            np.testing.assert_allclose(box, tight, atol=1e-3)
            checked += 1
        for inst in gt["instances"]:
            assert 0 <= inst["visible_pixels"] <= inst["alone_pixels"] or inst["visible_pixels"] == 0
            assert (inst["visible_pixels"] >= 20 and inst["visible_fraction"] >= 0.15) or not inst["labelled"]
            if not inst["labelled"]:
                assert inst["reason"]
        assert np.array(gt["K"]).shape == (3, 3) and np.array(gt["T_base_camera"]).shape == (4, 4)
    assert checked > 20


def test_yolo_and_coco_agree(reference: Path) -> None:
    for split in ("train", "val", "test"):
        coco = json.loads((reference / f"coco_{split}.json").read_text())
        assert [c["name"] for c in coco["categories"]] == list(DatasetConfig(num=1).classes)
        assert [c["id"] for c in coco["categories"]] == [1, 2, 3, 4, 5, 6]  # COCO counts from 1, YOLO from 0
        by_image: dict[int, list] = {}
        for ann in coco["annotations"]:
            by_image.setdefault(ann["image_id"], []).append(ann)
        assert len({a["id"] for a in coco["annotations"]}) == len(coco["annotations"])
        for image in coco["images"]:
            stem = Path(image["file_name"]).stem
            assert (reference / image["file_name"]).exists() and image["file_name"].startswith(f"images/{split}/")
            lines = (reference / "labels" / split / f"{stem}.txt").read_text().splitlines()
            anns = by_image.get(image["id"], [])
            assert len(lines) == len(anns)
            for line, ann in zip(lines, anns, strict=True):
                cls, box = parse_yolo_line(line, image["width"], image["height"])
                assert cls + 1 == ann["category_id"]
                np.testing.assert_allclose(box, ann["bbox"], atol=1e-3)


def test_same_seed_same_bytes_any_worker_count_and_other_seed_differs(reference: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    generate_dataset(again, small_config(), workers=2, progress=False)
    assert dataset_files(again) == dataset_files(reference)
    other = tmp_path / "other"
    generate_dataset(other, small_config(seed=SEED + 1, num=4), workers=1, progress=False)
    assert (other / "gt" / "000000.json").read_bytes() != (reference / "gt" / "000000.json").read_bytes()


def test_resume_after_killing_the_generator_gives_the_same_dataset(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "twin.cli", "dataset", "--out", str(out), "--num", str(NUM), "--seed", str(SEED)]
    cmd += ["--masks", "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(layout.finished_images(out)) < 3 and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = layout.finished_images(out)
    assert 0 < len(done) < NUM, "the generator should have been killed mid-run"
    assert not (out / "data.yaml").exists()
    summary = generate_dataset(out, small_config(), workers=1, progress=False)
    assert summary["images_skipped"] == len(done) and summary["images_written"] == NUM - len(done)
    assert dataset_files(out) == dataset_files(reference)


def test_full_disk_keeps_finished_images_and_resumes(reference: Path, tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "full"
    real_write = layout.write_bytes_atomic
    calls = {"n": 0}

    def failing_write(path: Path, data: bytes) -> None:
        calls["n"] += 1
        if calls["n"] > 14:  # a few images in, the disk fills up
            raise OSError(errno.ENOSPC, "No space left on device")
        real_write(path, data)

    monkeypatch.setattr(layout, "write_bytes_atomic", failing_write)
    with pytest.raises(OutputError, match="disk full.*resume"):
        generate_dataset(out, small_config(), workers=1, progress=False)
    done = layout.finished_images(out)
    assert 0 < len(done) < NUM
    monkeypatch.setattr(layout, "write_bytes_atomic", real_write)
    files = dataset_files(reference)
    for index in done:  # finished images are whole and unchanged
        rel = f"gt/{index:06d}.json"
        assert (out / rel).read_bytes() == files[rel]
    generate_dataset(out, small_config(), workers=1, progress=False)
    assert dataset_files(out) == files


def test_alone_pixels_equal_each_instance_rendered_by_itself() -> None:
    from twin.data.render import ALONE_GROUP, VISUAL_GROUP, DatasetRenderer

    renderer = DatasetRenderer(DatasetConfig(num=40, seed=1))
    try:
        for scene in range(10):
            layout_ = renderer.layout_scene(scene)
            if layout_["pile"] and len(layout_["classes"]) >= 4:
                break
        else:
            pytest.fail("no pile scene among the first 10")
        image = renderer._render_view(layout_, 0, 0)
        m = renderer.model
        occluded = 0
        for inst in image.gt["instances"]:
            if inst["visible_pixels"] == 0:
                continue
            geoms = renderer.part_bodies[layout_["pool_instances"][inst["instance"]]].visual_geoms
            m.geom_group[geoms] = ALONE_GROUP
            alone = renderer.camera.render_segmentation(renderer._alone_option)
            m.geom_group[geoms] = VISUAL_GROUP
            assert inst["alone_pixels"] == int((alone > 0).sum())
            assert inst["visible_pixels"] <= inst["alone_pixels"]
            occluded += inst["visible_fraction"] < 0.999
        assert occluded >= 1  # a pile hides something
    finally:
        renderer.close()


def test_a_part_mostly_outside_the_image_counts_as_hidden() -> None:
    """A flange coupling alone on the table, its centre moved from the image's middle onto its top border
    (the far edge of the table; the bins stand at the side borders) and then past it: the share of its
    silhouette in the frame falls from 1 to about a half to under the rule's 0.15, and the last is left
    unlabelled although it shows more than min_pixels (the border hides it as an occluder would)."""
    from twin.data.render import DatasetRenderer
    from twin.scene.randomize import RandomizationConfig

    config = DatasetConfig(num=40, seed=1, randomization=RandomizationConfig(camera=False, distractors=False))
    renderer = DatasetRenderer(config)
    try:
        for scene in range(10):
            layout_ = renderer.layout_scene(scene)
            if "flange_coupling" in layout_["classes"]:
                break
        else:
            pytest.fail("no flange coupling among the first 10 scenes")
        k = layout_["classes"].index("flange_coupling")
        pool_index = layout_["pool_instances"][k]
        T_part = renderer.sim.part_pose(pool_index)  # as it came to rest
        renderer._park_all()  # everything out of view and hidden, but this part
        renderer._activate(renderer.part_bodies[pool_index], True)
        K, T_base_camera = renderer.intrinsics.K, renderer.camera.T_base_camera
        diameter_px = K[1, 1] * max(part_info("flange_coupling").size) / T_base_camera[2, 3]

        def placed_at(v: float) -> dict:
            ray = T_base_camera[:3, :3] @ np.linalg.solve(K, [K[0, 2], v, 1.0])
            origin = T_base_camera[:3, 3]
            T = T_part.copy()
            T[:3, 3] = origin + ray * (T[2, 3] - origin[2]) / ray[2]
            renderer.sim.set_part_pose(pool_index, T)
            return renderer._render_view(layout_, 0, 0).gt["instances"][k]

        middle, border, beyond = placed_at(K[1, 2]), placed_at(0.0), placed_at(-0.4 * diameter_px)
    finally:
        renderer.close()
    assert middle["in_frame_fraction"] == 1.0 and middle["visible_fraction"] == pytest.approx(1.0)
    assert middle["labelled"] and not middle["truncated"]
    assert border["truncated"] and 0.35 < border["in_frame_fraction"] < 0.65
    assert border["visible_fraction"] == pytest.approx(border["in_frame_fraction"], abs=1e-6)  # nothing in front
    assert border["labelled"]
    assert beyond["visible_pixels"] >= config.min_pixels and beyond["in_frame_fraction"] < config.min_visible_fraction
    assert not beyond["labelled"] and beyond["reason"] == "less than 0.15 visible, the rest outside the image"


def test_label_helpers() -> None:
    seg = np.zeros((10, 20), np.uint16)
    seg[2:5, 3:9] = 1
    seg[7, 19] = 3
    boxes = mask_boxes(seg, 3)
    assert boxes[0].bbox_xywh == (3, 2, 6, 3) and boxes[0].pixels == 18
    assert boxes[1].bbox_xywh is None and boxes[1].pixels == 0
    assert boxes[2].bbox_xywh == (19, 7, 1, 1)
    line = yolo_line(4, (3, 2, 6, 3), 20, 10)
    assert line == "4 0.300000 0.350000 0.300000 0.300000"
    assert parse_yolo_line(line, 20, 10) == (4, pytest.approx((3, 2, 6, 3)))
    rule = {"min_pixels": 20, "min_visible_fraction": 0.15, "min_box_side": 3}
    assert labelling_decision(100, 200, (0, 0, 10, 10), **rule)[:2] == (True, None)
    assert labelling_decision(100, 1000, (0, 0, 10, 10), **rule)[0] is False
    assert labelling_decision(10, 11, (0, 0, 5, 2), **rule)[0] is False
    assert labelling_decision(0, 50, None, **rule) == (False, "not visible", 0.0)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--classes", "hammer"], "unknown part class 'hammer'; valid classes: screwdriver"),
        (["--split", "0:0:0"], "positive sum"),
        (["--split", "4:1"], "three ratios"),
        (["--num", "0"], "whole number >= 1, got 0"),
        (["--no-randomize", "fog"], "invalid choice"),
        (["--shard", "3/2"], "shard '3/2'"),
        (["--workers", "0"], "workers must be a whole number >= 1"),
    ],
)
def test_bad_arguments_give_clear_errors(args: list[str], message: str, tmp_path: Path, capsys) -> None:
    argv = ["dataset", "--out", str(tmp_path / "d"), "--num", "4", *args]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse rejects choices itself (exit 2)
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d" / "images").exists()


def test_folder_with_another_dataset_is_refused_and_untouched(reference: Path, tmp_path: Path) -> None:
    before = dataset_files(reference)
    with pytest.raises(ConfigError, match=r"different dataset.*seed: 3 -> 4"):
        generate_dataset(reference, small_config(seed=4), workers=1, progress=False)
    with pytest.raises(ConfigError, match="num: 12 -> 13"):
        generate_dataset(reference, small_config(num=13), workers=1, progress=False)
    with pytest.raises(ConfigError, match="shard"):
        generate_dataset(reference, small_config(), workers=1, progress=False, shard=(0, 2))
    assert dataset_files(reference) == before
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not empty"):
        generate_dataset(stranger, small_config(), workers=1, progress=False)
    assert sorted(p.name for p in stranger.iterdir()) == ["notes.txt"]
    with pytest.raises(SceneError, match="unknown part class"):
        DatasetConfig(num=3, classes=("screwdriver", "wrench"))


def test_camera_jitter_stays_within_the_configured_bounds(reference: Path) -> None:
    from twin.geometry import rotation_angle

    poses = [np.array(json.loads(f.read_text())["T_base_camera"]) for f in sorted((reference / "gt").glob("*.json"))]
    moves = [np.linalg.norm(T[:3, 3] - poses[0][:3, 3]) for T in poses[1:]]
    turns = [rotation_angle(T[:3, :3].T @ poses[0][:3, :3]) for T in poses[1:]]
    assert min(moves) > 0 and max(moves) <= 2 * 0.005 * np.sqrt(3)  # two jitters of <= 5 mm per axis
    assert max(turns) <= np.deg2rad(2 * 2.0)  # two jitters of <= 2 degrees


def test_coco_segmentations_are_the_visible_masks(reference: Path) -> None:
    from pycocotools import mask as mask_api

    coco = json.loads((reference / "coco_train.json").read_text())
    assert coco["annotations"]
    files = {im["id"]: im["file_name"] for im in coco["images"]}
    for ann in coco["annotations"]:
        rle = {"size": ann["segmentation"]["size"], "counts": ann["segmentation"]["counts"].encode()}
        assert int(mask_api.area(rle)) == ann["area"]  # COCO's area: that of the annotation's mask
        np.testing.assert_allclose(mask_api.toBbox(rle), ann["bbox"])
        stem = Path(files[ann["image_id"]]).stem
        masks = cv2.imread(str(reference / "masks" / "train" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        decoded = mask_api.decode(rle).astype(bool)
        values = np.unique(masks[decoded])
        assert len(values) == 1 and values[0] > 0  # one instance, all of it
        assert decoded.sum() == (masks == values[0]).sum()


def test_a_copied_dataset_reads_its_own_images(reference: Path, tmp_path: Path) -> None:
    import shutil

    from twin.detect.data import load_data_yaml

    copy = tmp_path / "copy"
    shutil.copytree(reference, copy)
    spec = load_data_yaml(copy / "data.yaml")
    assert spec.root == copy
    assert all(Path(p).is_relative_to(copy) for s in spec.splits for p in spec.images(s))


def test_saved_predictions_load_against_the_datasets_own_coco_file(reference: Path) -> None:
    # the ids of eval's predictions are those of coco_{split}.json, so COCO tools take them unchanged
    from faster_coco_eval import COCO

    from twin.detect.config import ModelConfig
    from twin.detect.data import DetectionDataset, load_data_yaml
    from twin.detect.evaluate import dataset_image_ids, evaluate
    from twin.detect.model import YOLOv5

    spec = load_data_yaml(reference / "data.yaml")
    split = next(s for s in ("test", "val", "train") if s in spec.splits and spec.images(s))
    dataset = DetectionDataset(spec, split, 96)
    truth = json.loads((reference / f"coco_{split}.json").read_text())
    ids = dataset_image_ids(dataset.paths)
    by_name = {im["file_name"]: im["id"] for im in truth["images"]}
    assert ids == [by_name[f"images/{split}/{p.name}"] for p in dataset.paths]
    torch.manual_seed(0)
    model = YOLOv5(ModelConfig(names=spec.names, scale="n", width_override=0.125, imgsz=96))
    result = evaluate(model, dataset, spec.names, conf_threshold=0.0, max_det=20)
    assert result.predictions and {p["image_id"] for p in result.predictions} <= set(by_name.values())
    coco = COCO(str(reference / f"coco_{split}.json"))
    loaded = coco.loadRes(result.predictions)  # raises on an id the file does not hold
    assert len(loaded.getAnnIds()) == len(result.predictions)


def test_twin_eval_gives_pycocotools_numbers_on_the_datasets_coco_file(reference: Path) -> None:
    # twin's COCO numbers are COCOeval's on the dataset's own file: same ids, same areas, same size buckets
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    from twin.detect.data import DetectionDataset, load_data_yaml
    from twin.detect.evaluate import evaluate, open_for_eval

    spec = load_data_yaml(reference / "data.yaml")
    model = open_for_eval(imgsz=320)  # the shipped detector: real detections, some right, some wrong
    dataset = DetectionDataset(spec, "train", model.imgsz)
    result = evaluate(model.forward, dataset, spec.names)
    assert result.predictions and result.coco["map50"] > 0.1
    truth = COCO(str(reference / "coco_train.json"))
    ev = COCOeval(truth, truth.loadRes(result.predictions), "bbox")
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
    ours = [result.coco[k] for k in ("map", "map50", "map75", "ap_small", "ap_medium", "ap_large")]
    np.testing.assert_allclose(ours, ev.stats[:6], atol=1e-9)
