"""User parts: ``twin parts add`` turns a mesh into a catalog class, and the catalog drives the cell.

Meshes are made here with trimesh (a box and a cylinder of known size), so every figure has an analytic value.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from twin.cli import main
from twin.errors import ConfigError, SceneError
from twin.parts.add import AddOptions, add_part, remove_part
from twin.scene.catalog import SHIPPED_CLASSES, active_catalog, part_classes, part_info

BOX_MM = (60.0, 30.0, 20.0)  # a block: long along x, rests on its 60 x 30 face


def write_mesh(path: Path, mesh: trimesh.Trimesh) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path))
    return path


def box_mesh(extents_m: tuple[float, float, float]) -> trimesh.Trimesh:
    # turned and moved: add must find the rest pose and the frame itself
    box = trimesh.creation.box(extents=extents_m)
    T = trimesh.transformations.rotation_matrix(0.7, [0.3, 0.5, 0.8])
    T[:3, 3] = [0.4, -0.2, 1.0]
    return box.apply_transform(T)


@pytest.fixture
def parts_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "parts"
    monkeypatch.setenv("TWIN_PARTS_DIR", str(folder))
    return folder


@pytest.fixture
def block(tmp_path: Path, parts_dir: Path) -> str:
    """A 60 x 30 x 20 mm aluminium block added as ``block``, given in millimetres."""
    mesh = write_mesh(tmp_path / "block.stl", box_mesh(tuple(v for v in BOX_MM)))
    add_part(mesh, "block", AddOptions(material="aluminium"), parts_dir)
    return "block"


def test_a_block_in_millimetres_gets_its_units_mass_and_inertia(tmp_path: Path, parts_dir: Path) -> None:
    mesh = write_mesh(tmp_path / "block.stl", box_mesh(BOX_MM))  # numbers in mm: 60 units across
    report = add_part(mesh, "block", AddOptions(density=2000.0), parts_dir)
    assert report.units == "mm" and report.units_guessed
    info = part_info("block")
    a, b, c = (v / 1000 for v in BOX_MM)
    assert info.size == pytest.approx((a, b, c), abs=1e-6)  # longest along x, resting on its largest face
    assert info.rest_height == pytest.approx(c / 2, abs=1e-6)
    mass = 2000.0 * a * b * c
    assert info.mass == pytest.approx(mass, rel=1e-6)
    expected = sorted(mass / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b]))
    assert report.entry["inertia_diag"] == pytest.approx(expected, rel=1e-5)
    assert info.class_id == len(SHIPPED_CLASSES) and part_classes()[-1] == "block"
    assert info.grasp_width == pytest.approx(b, abs=1e-3) and info.graspable  # across the 30 mm side
    # the part compiles into the cell, and its MJCF carries the same mass
    from twin.scene.compose import compile_cell

    model = compile_cell(["block"]).model
    assert model.body_mass[model.body("part00/block").id] == pytest.approx(mass, rel=1e-5)


def test_a_cylinder_in_metres_is_taken_as_metres(tmp_path: Path, parts_dir: Path) -> None:
    cyl = trimesh.creation.cylinder(radius=0.02, height=0.05, sections=64)
    report = add_part(write_mesh(tmp_path / "c.ply", cyl), "pin", AddOptions(density=1000.0), parts_dir)
    assert report.units == "m"
    expected_volume = cyl.volume  # the 64-gon prism's exact volume
    assert report.entry["volume"] == pytest.approx(expected_volume, rel=1e-6)
    assert report.entry["mass"] == pytest.approx(1000.0 * expected_volume, rel=1e-4)


def test_a_small_hole_is_repaired_and_an_open_surface_refused(tmp_path: Path, parts_dir: Path) -> None:
    box = box_mesh((0.06, 0.03, 0.02))
    holed = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)  # one triangle missing
    assert not holed.is_watertight
    report = add_part(write_mesh(tmp_path / "holed.stl", holed), "holed", None, parts_dir)
    assert any("filled holes" in r for r in report.repairs)
    assert report.entry["volume"] == pytest.approx(0.06 * 0.03 * 0.02, rel=1e-6)

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    cup = trimesh.Trimesh(sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] < 0.01], process=False)
    with pytest.raises(ConfigError, match="not a closed solid"):
        add_part(write_mesh(tmp_path / "cup.stl", cup), "cup", None, parts_dir)
    assert "cup" not in json.loads((parts_dir / "catalog.json").read_text())
    assert not (parts_dir / "cup").exists() and not list(parts_dir.glob(".cup*"))  # nothing half-written


def test_a_part_too_wide_for_the_gripper_is_entered_as_ungraspable(tmp_path: Path, parts_dir: Path) -> None:
    plate = write_mesh(tmp_path / "plate.stl", box_mesh((0.14, 0.10, 0.03)))
    report = add_part(plate, "plate", None, parts_dir)
    assert not report.entry["graspable"]
    assert "narrowest width across the fingers is 100 mm" in report.entry["grasp_note"]
    summary = tmp_path / "check.json"
    assert main(["parts", "check", "plate", "--drops", "1", "--json", str(summary)]) == 0
    result = json.loads(summary.read_text())
    assert result["grasp"]["graspable"] is False and result["grasp"]["trials"] == 0 and not result["passed"]


def test_bad_meshes_and_names_are_refused_with_the_choices(tmp_path: Path, parts_dir: Path) -> None:
    mesh = write_mesh(tmp_path / "b.stl", box_mesh((0.06, 0.03, 0.02)))
    with pytest.raises(ConfigError, match="shipped class"):
        add_part(mesh, "valve", None, parts_dir)
    with pytest.raises(ConfigError, match="must start with a letter"):
        add_part(mesh, "Big Part", None, parts_dir)
    with pytest.raises(ConfigError, match="valid: steel, stainless"):
        AddOptions(material="unobtainium")
    with pytest.raises(ConfigError, match="does not exist"):
        add_part(tmp_path / "nothing.stl", "x", None, parts_dir)
    (tmp_path / "empty.stl").write_bytes(b"solid empty\nendsolid empty\n")
    with pytest.raises(ConfigError, match="holds no triangles|cannot be read"):
        add_part(tmp_path / "empty.stl", "x", None, parts_dir)
    huge = write_mesh(tmp_path / "huge.stl", box_mesh((3.0, 2.0, 1.0)))  # 3 m, or 3 mm: neither is a part
    with pytest.raises(ConfigError, match="give --units"):
        add_part(huge, "huge", None, parts_dir)
    with pytest.raises(ConfigError, match="in m the part would be 3[0-9]{3} mm across"):
        add_part(huge, "huge", AddOptions(units="m"), parts_dir)
    add_part(mesh, "b", None, parts_dir)
    with pytest.raises(ConfigError, match="--force"):
        add_part(mesh, "b", None, parts_dir)
    add_part(mesh, "b", AddOptions(force=True, material="brass"), parts_dir)
    assert part_info("b").mass == pytest.approx(8500.0 * 0.06 * 0.03 * 0.02, rel=1e-6)
    remove_part("b", parts_dir)
    assert "b" not in active_catalog() and not (parts_dir / "b").exists()


def test_the_catalog_drives_dataset_names_and_the_cells_bins(tmp_path: Path, block: str) -> None:
    from twin.cell.layout import sim_layout
    from twin.data.generate import generate_dataset
    from twin.scene.compose import EXTRA_BIN_SLOTS, compile_cell

    names = (*SHIPPED_CLASSES, block)
    assert part_classes() == names
    # a bin per class: the six of scene.xml, the block's added behind the robot
    layout = sim_layout()
    assert tuple(layout.bins) == names
    assert layout.bins[block].centre[:2] == pytest.approx(EXTRA_BIN_SLOTS[0])
    assert layout.bin_at(np.array(EXTRA_BIN_SLOTS[0])) == block
    # the bin behind the robot is out of the camera's view; the pick region beside it still is in view
    assert layout.camera_clear(np.array([*EXTRA_BIN_SLOTS[0], 0.3]))
    assert not layout.camera_clear(np.array([0.5, 0.25, 0.3]))
    assert layout.camera_clear(np.array([0.42, -0.47, 0.3])) == sim_layout(SHIPPED_CLASSES).camera_clear(
        np.array([0.42, -0.47, 0.3])
    )
    # fewer than six: only the bins asked for
    two = compile_cell([], bin_classes=["valve", block]).model
    assert sorted(two.body(i).name for i in range(two.nbody) if two.body(i).name.startswith("bin_")) == [
        "bin_block",
        "bin_valve",
    ]
    from twin.data.config import DatasetConfig

    out = tmp_path / "ds"
    summary = generate_dataset(out, DatasetConfig(num=2, seed=1, classes=(block, "valve")), workers=1, progress=False)
    assert summary["complete"]
    data = yaml.safe_load((out / "data.yaml").read_text())
    assert data["nc"] == 7 and data["names"][6] == block
    coco = json.loads((out / "coco_train.json").read_text())
    assert [c["name"] for c in coco["categories"]] == list(names)
    labels = [line.split()[0] for f in (out / "labels").rglob("*.txt") for line in f.read_text().splitlines()]
    assert "6" in labels  # the block is labelled with its class id
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["identity"]["names"] == list(names)


def test_a_dataset_made_with_user_parts_needs_them(tmp_path: Path, block: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from twin.data.config import DatasetConfig

    identity = DatasetConfig(num=1, classes=(block,)).identity()
    monkeypatch.setenv("TWIN_PARTS_DIR", str(tmp_path / "elsewhere"))
    with pytest.raises(ConfigError, match="--parts-dir"):
        DatasetConfig.from_identity(identity)
    with pytest.raises(SceneError, match="unknown part class 'block'"):
        part_info(block)


def test_parts_cli_adds_lists_and_checks(tmp_path: Path, parts_dir: Path) -> None:
    mesh = write_mesh(tmp_path / "peg.stl", box_mesh((0.05, 0.025, 0.025)))
    out = tmp_path / "add.json"
    argv = ["parts", "add", str(mesh), "--name", "peg", "--material", "pom", "--color", "#2060c0"]
    assert main([*argv, "--parts-dir", str(tmp_path / "other"), "--json", str(out)]) == 0
    added = json.loads(out.read_text())
    assert added["entry"]["material"] == "pom" and Path(added["folder"]).parent == (tmp_path / "other").resolve()
    xml = (tmp_path / "other" / "peg" / "peg.xml").read_text()
    assert 'rgba="0.125 0.376 0.753 1"' in xml
    assert main(["parts", "list", "--parts-dir", str(tmp_path / "other"), "--json", str(out)]) == 0
    listed = json.loads(out.read_text())
    assert [p["name"] for p in listed["parts"]][-1] == "peg" and listed["parts"][-1]["class_id"] == 6
    report = tmp_path / "report"
    rc = main(["parts", "check", "peg", "--drops", "2", "--out", str(report), "--json", str(out)])
    assert rc == 0
    checked = json.loads(out.read_text())
    assert checked["passed"], checked
    assert checked["grasp"]["held"] == checked["grasp"]["trials"] == 4
    assert checked["drops"]["at_rest"] == 2 and checked["drops"]["penetration_mm_max"] < 2.0
    assert (report / "picture.png").stat().st_size > 10_000 and "PASSED" in (report / "report.md").read_text()


def test_fine_tuning_keeps_the_known_classes_outputs() -> None:
    import torch

    from twin.detect.checkpoint import save_checkpoint
    from twin.detect.config import ModelConfig
    from twin.detect.model import YOLOv5
    from twin.detect.train import _init_from

    torch.manual_seed(0)
    six = YOLOv5(ModelConfig(names=SHIPPED_CLASSES, scale="n", imgsz=64))
    seven = YOLOv5(ModelConfig(names=(*SHIPPED_CLASSES, "block"), scale="n", imgsz=64))
    fresh = seven.detect.m[0].bias.detach().clone().view(3, 12)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "six.pt"
        save_checkpoint(path, {"model_config": six.config.to_dict(), "model": six.state_dict()})
        _init_from(seven, str(path))
        old = six.detect.m[0].bias.detach().view(3, 11)
        new = seven.detect.m[0].bias.detach().view(3, 12)
        assert torch.equal(new[:, :11], old)  # box, objectness and the six classes of every anchor
        assert torch.equal(new[:, 11], fresh[:, 11])  # the new class keeps its prior
        w_old = six.detect.m[2].weight.detach().view(3, 11, -1)
        assert torch.equal(seven.detect.m[2].weight.detach().view(3, 12, -1)[:, :11], w_old)
        assert torch.equal(seven.h23.m[0].cv2.conv.weight, six.h23.m[0].cv2.conv.weight)
        other = YOLOv5(ModelConfig(names=("block", *SHIPPED_CLASSES), scale="n", imgsz=64))
        with pytest.raises(ConfigError, match="must be the first of the run's"):
            _init_from(other, str(path))
