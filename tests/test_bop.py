"""BOP export (`twin dataset --bop`, `twin dataset bop DIR`): the files of bop_toolkit's
docs/bop_datasets_format.md, in mm, and poses that put each model where the renderer drew the part.

The BOP toolkit (bop_toolkit_lib) is not on the package index, so the files are read here the way its
inout.load_ply / load_json read them, and checked against the format description and twin's own labels.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from twin.cli import main
from twin.data.bop import export_bop
from twin.data.config import DatasetConfig
from twin.data.generate import generate_dataset
from twin.data.silhouette import rasterize
from twin.errors import ConfigError, OutputError
from twin.scene.catalog import PART_CLASSES, part_info

# Seed 1, 2 views per scene: 4 images, 32 instances (piles with occlusion, some cut by the image border),
# and scene 0 is cut by the split (image 0 in train, image 1 in val).
NUM, SEED, VIEWS = 4, 1, 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bop") / "ds"
    config = DatasetConfig(num=NUM, seed=SEED, views_per_scene=VIEWS, depth=True, masks=True)
    assert generate_dataset(out, config, workers=1, progress=False)["complete"]
    return out


@pytest.fixture(scope="module")
def bop(dataset: Path) -> Path:
    summary = export_bop(dataset, dataset / "bop")
    assert summary["images"] == NUM
    return dataset / "bop"


def twin_gt(dataset: Path) -> list[dict]:
    return [json.loads((dataset / "gt" / f"{i:06d}.json").read_text()) for i in range(NUM)]


def load_ply(path: Path) -> dict[str, np.ndarray]:
    """The reading of bop_toolkit's inout.load_ply for an ascii file: header properties, then one line each."""
    lines = path.read_text().splitlines()
    assert lines[0] == "ply" and lines[1] == "format ascii 1.0"
    n_pts = n_faces = 0
    props: list[str] = []
    section = None
    for k, line in enumerate(lines):
        if line.startswith("element vertex"):
            n_pts, section = int(line.split()[-1]), "vertex"
        elif line.startswith("element face"):
            n_faces, section = int(line.split()[-1]), "face"
        elif line.startswith("property list"):
            assert section == "face" and line.split()[-1] == "vertex_indices"
        elif line.startswith("property") and section == "vertex":
            props.append(line.split()[-1])
        elif line == "end_header":
            body = lines[k + 1 :]
            break
    vertex = np.array([[float(v) for v in row.split()] for row in body[:n_pts]])
    faces = np.array([[int(v) for v in row.split()] for row in body[n_pts : n_pts + n_faces]])
    assert (faces[:, 0] == 3).all() and len(body) == n_pts + n_faces
    columns = {p: vertex[:, i] for i, p in enumerate(props)}
    return {
        "pts": np.stack([columns["x"], columns["y"], columns["z"]], axis=1),
        "normals": np.stack([columns["nx"], columns["ny"], columns["nz"]], axis=1),
        "faces": faces[:, 1:],
    }


def load_json_int_keys(path: Path) -> dict:
    return {int(k): v for k, v in json.loads(path.read_text()).items()}


def scene_dirs(bop: Path) -> list[Path]:
    return sorted(p for split in ("train", "val", "test") if (bop / split).is_dir() for p in (bop / split).iterdir())


def project(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """bop_toolkit misc.project_pts: (uv [px], z [mm]) of model points [mm]."""
    cam = pts @ R.T + t
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:], cam[:, 2]


def test_the_files_of_the_bop_layout(dataset: Path, bop: Path) -> None:
    models = sorted(p.name for p in (bop / "models").iterdir())
    assert models == ["models_info.json"] + [f"obj_{i:06d}.ply" for i in range(1, 7)]
    camera = json.loads((bop / "camera.json").read_text())
    assert set(camera) == {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"}
    assert (camera["width"], camera["height"], camera["depth_scale"]) == (640, 480, 1.0)
    manifest = json.loads((bop / "twin_bop.json").read_text())
    assert manifest["obj_ids"] == {str(i + 1): c for i, c in enumerate(PART_CLASSES)}
    seen = {}
    for gt in twin_gt(dataset):
        folder = bop / gt["split"] / f"{gt['scene']:06d}"
        index = gt["index"]
        rgb, depth = folder / "rgb" / f"{index:06d}.png", folder / "depth" / f"{index:06d}.png"
        assert rgb.read_bytes() == (dataset / gt["image"]).read_bytes()
        assert depth.read_bytes() == (dataset / "depth" / gt["split"] / f"{index:06d}.png").read_bytes()
        for k in range(len(gt["instances"])):
            for kind in ("mask", "mask_visib"):
                m = cv2.imread(str(folder / kind / f"{index:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert m.dtype == np.uint8 and m.shape == (480, 640) and set(np.unique(m)) <= {0, 255}
        seen.setdefault(folder, []).append(index)
    assert len({f.name for f in seen}) < len(seen)  # scene 0 lies in two splits, each with its own images
    assert sorted(seen) == scene_dirs(bop)
    for folder, images in seen.items():
        for name in ("scene_camera", "scene_gt", "scene_gt_info"):
            assert sorted(load_json_int_keys(folder / f"{name}.json")) == sorted(images)
        assert len(list((folder / "rgb").iterdir())) == len(images)
    assert not list(bop.rglob(".*.tmp")) and not list(dataset.glob(".bop.*"))


def test_models_are_in_mm_in_the_part_frame_with_bop_model_info(bop: Path) -> None:
    info = load_json_int_keys(bop / "models" / "models_info.json")
    assert sorted(info) == [1, 2, 3, 4, 5, 6]
    for class_id, cls in enumerate(PART_CLASSES):
        model = load_ply(bop / "models" / f"obj_{class_id + 1:06d}.ply")
        pts, normals = model["pts"], model["normals"]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        # the catalog's box extents of the part frame [m], here in mm: units and frame both right
        np.testing.assert_allclose(hi - lo, np.array(part_info(cls).size) * 1000, atol=0.05)
        entry = info[class_id + 1]
        np.testing.assert_allclose([entry[f"min_{a}"] for a in "xyz"], lo, atol=1e-6)
        np.testing.assert_allclose([entry[f"size_{a}"] for a in "xyz"], hi - lo, atol=1e-6)
        assert entry["diameter"] == pytest.approx(cdist(pts, pts).max(), abs=1e-6)  # calc_pts_diameter's value
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
        tri = pts[model["faces"]]
        face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        # outward: normals agree with the faces' winding, and the faces enclose a positive volume
        assert np.einsum("ij,ij->i", normals[model["faces"][:, 0]], face_n).mean() > 0
        assert np.einsum("ij,ij->i", tri[:, 0], face_n).sum() / 6 > 0


def test_poses_put_the_models_where_the_renderer_drew_the_parts(dataset: Path, bop: Path) -> None:
    models = {i + 1: load_ply(bop / "models" / f"obj_{i + 1:06d}.ply")["pts"] for i in range(len(PART_CLASSES))}
    free = depth_checked = 0
    errors_wrong_pose = []
    for gt in twin_gt(dataset):
        folder = bop / gt["split"] / f"{gt['scene']:06d}"
        im = gt["index"]
        cam = load_json_int_keys(folder / "scene_camera.json")[im]
        poses = load_json_int_keys(folder / "scene_gt.json")[im]
        infos = load_json_int_keys(folder / "scene_gt_info.json")[im]
        K = np.array(cam["cam_K"]).reshape(3, 3)
        np.testing.assert_allclose(K, gt["K"])
        depth = cv2.imread(str(folder / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED) * cam["depth_scale"]
        assert len(poses) == len(infos) == len(gt["instances"])
        for k, (pose, info, inst) in enumerate(zip(poses, infos, gt["instances"], strict=True)):
            assert pose["obj_id"] == inst["class_id"] + 1
            R, t = np.array(pose["cam_R_m2c"]).reshape(3, 3), np.array(pose["cam_t_m2c"])
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            # the world (base) frame composes: T_m2c = T_w2c @ T_base_part
            T_w2c = np.eye(4)
            T_w2c[:3, :3], T_w2c[:3, 3] = np.reshape(cam["cam_R_w2c"], (3, 3)), cam["cam_t_w2c"]
            T_part = np.array(inst["T_base_part"])
            np.testing.assert_allclose(T_w2c[:3, :3] @ T_part[:3, :3], R, atol=1e-9)
            np.testing.assert_allclose(T_w2c[:3, :3] @ (T_part[:3, 3] * 1000) + T_w2c[:3, 3], t, atol=1e-6)
            uv, z = project(models[pose["obj_id"]], K, R, t)
            box = [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]
            if info["px_count_visib"] > 0:  # bbox_obj = box of the silhouette pixels (centres in the projection)
                x, y, w, h = info["bbox_obj"]
                np.testing.assert_allclose([x, y, x + w, y + h], box, atol=2.0)
            if inst["visible_fraction"] > 0.999 and not inst["truncated"]:
                # twin's box of the visible pixels [x, y, w, h], its last pixel at x + w - 1
                x, y, w, h = inst["bbox_xywh"]
                np.testing.assert_allclose([x, y, x + w - 1, y + h - 1], box, atol=2.0)
                wrong, _ = project(models[pose["obj_id"]], K, R.T, t)  # a transposed rotation is caught
                errors_wrong_pose.append(np.abs(np.r_[wrong.min(axis=0), wrong.max(axis=0)] - np.array(box)).max())
                free += 1
            visible = cv2.imread(str(folder / "mask_visib" / f"{im:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            if visible.sum() >= 50:  # depth [mm] of the drawn pixels lies within the posed model's depth range [mm]
                d = np.median(depth[visible])
                assert z.min() - 2 <= d <= z.max() + 2, (d, z.min(), z.max())
                depth_checked += 1
    assert free >= 10 and depth_checked >= 15
    assert min(errors_wrong_pose) > 0 and max(errors_wrong_pose) > 10  # the box check can fail


def test_masks_and_gt_info_agree_with_the_renderer(dataset: Path, bop: Path) -> None:
    occluded = cut = 0
    for gt in twin_gt(dataset):
        folder = bop / gt["split"] / f"{gt['scene']:06d}"
        im = gt["index"]
        seg = cv2.imread(str(dataset / "masks" / gt["split"] / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(folder / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
        infos = load_json_int_keys(folder / "scene_gt_info.json")[im]
        for k, (info, inst) in enumerate(zip(infos, gt["instances"], strict=True)):
            full = cv2.imread(str(folder / "mask" / f"{im:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            visible = cv2.imread(str(folder / "mask_visib" / f"{im:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            assert (visible == (seg == inst["instance"] + 1)).all()
            assert not (visible & ~full).any()
            assert info["px_count_visib"] == inst["visible_pixels"] == visible.sum()
            assert info["px_count_valid"] == (full & (depth > 0)).sum()
            assert info["px_count_all"] >= full.sum()  # the silhouette beyond the image border counts too
            assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
            if inst["visible_pixels"] == 0:
                assert info["bbox_visib"] == info["bbox_obj"] == [-1, -1, -1, -1]
                continue
            x, y, w, h = inst["bbox_xywh"]
            assert info["bbox_visib"] == [x, y, w - 1, h - 1]  # BOP's calc_2d_bbox: w = x_max - x_min
            # twin's visible fraction is BOP's, the border hiding as much as an occluder
            assert info["visib_fract"] == pytest.approx(inst["visible_fraction"], abs=0.01)
            if not inst["truncated"]:
                # the rasterised model and the renderer's alone pass count the same silhouette
                assert info["px_count_all"] == full.sum()
                assert info["px_count_all"] == pytest.approx(inst["alone_pixels"], rel=0.01, abs=3)
                occluded += inst["visible_fraction"] < 0.95
            else:
                cut += inst["in_frame_fraction"] < 0.95
    assert occluded >= 2 and cut >= 1


def test_rasterize_covers_the_pixel_centres_inside_the_triangles() -> None:
    rng = np.random.default_rng(0)
    uv = rng.uniform(-5, 45, (30, 2))
    faces = rng.integers(0, 30, (12, 3))
    got = rasterize(uv, faces, 40, 30)
    ys, xs = np.mgrid[0:30, 0:40]
    want = np.zeros((30, 40), bool)
    for a, b, c in uv[faces]:
        d = [(q[0] - p[0]) * (ys - p[1]) - (q[1] - p[1]) * (xs - p[0]) for p, q in ((a, b), (b, c), (c, a))]
        want |= np.all([v >= 0 for v in d], axis=0) | np.all([v <= 0 for v in d], axis=0)
    assert want.sum() > 100
    assert (got == want).all()


def test_bad_inputs_are_refused_with_what_to_do(dataset: Path, bop: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a twin dataset folder"):
        export_bop(tmp_path, tmp_path / "out")
    plain = tmp_path / "plain"
    generate_dataset(plain, DatasetConfig(num=1, seed=0, masks=True), workers=1, progress=False)
    with pytest.raises(ConfigError, match=r"made without --depth.*--depth --masks \(or --bop"):
        export_bop(plain, tmp_path / "out")
    partial = tmp_path / "partial"
    shutil.copytree(dataset, partial, ignore=shutil.ignore_patterns("bop"))
    (partial / "gt" / "000002.json").unlink()
    with pytest.raises(ConfigError, match=r"not finished \(1 of 4 images missing.*re-run"):
        export_bop(partial, tmp_path / "out")
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not empty.*choose an empty or new folder"):
        export_bop(dataset, stranger)
    assert [p.name for p in stranger.iterdir()] == ["notes.txt"]
    with pytest.raises(OutputError, match="is the dataset folder"):
        export_bop(dataset, dataset)
    assert not (tmp_path / "out").exists()


def test_an_earlier_export_is_replaced_whole(dataset: Path, bop: Path, tmp_path: Path) -> None:
    out = tmp_path / "again"
    export_bop(dataset, out)
    (out / "train" / "stale.txt").write_text("left over")
    export_bop(dataset, out)
    assert not (out / "train" / "stale.txt").exists()
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == sorted(str(p.relative_to(bop)) for p in bop.rglob("*") if p.is_file())
    for name in files:
        if name != "twin_bop.json":
            assert (out / name).read_bytes() == (bop / name).read_bytes(), name


def test_cli_bop_flag_implies_depth_and_masks(tmp_path: Path, capsys) -> None:
    out = tmp_path / "ds"
    argv = ["dataset", "--out", str(out), "--num", "2", "--seed", "2", "--workers", "1", "--no-progress", "--bop"]
    assert main(argv) == 0
    identity = json.loads((out / "dataset.json").read_text())["identity"]
    assert identity["depth"] and identity["masks"]
    summary = json.loads(capsys.readouterr().out)
    assert summary["bop"]["out"] == str(out / "bop") and (out / "bop" / "models" / "models_info.json").is_file()
    assert main(argv) == 0  # re-running resumes the finished dataset and replaces its export
    assert main(["dataset", "bop", str(out), "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    assert (tmp_path / "b" / "camera.json").read_bytes() == (out / "bop" / "camera.json").read_bytes()
    capsys.readouterr()
    assert main(["dataset", "--out", str(tmp_path / "s"), "--num", "2", "--shard", "0/2", "--bop"]) == 2
    assert "merge the shards" in capsys.readouterr().err
