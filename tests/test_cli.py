"""`twin scene`: outputs, and bad input giving one clear message with exit status 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from twin.assets import mjcf_dir
from twin.cli import main


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_scene_writes_every_output(tmp_path: Path) -> None:
    out = tmp_path / "scene"
    assert main(["scene", "--parts", "3", "--seed", "5", "--out", str(out), "--json", str(tmp_path / "s.json")]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "camera.json",
        "depth.png",
        "parts.json",
        "rgb.png",
        "segmentation.png",
    ]
    rgb = cv2.imread(str(out / "rgb.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED)
    seg = cv2.imread(str(out / "segmentation.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (480, 640, 3) and depth.dtype == np.uint16 and seg.dtype == np.uint16
    assert 700 < np.median(depth) < 900  # mm: the table 0.8 m below the camera
    camera = json.loads((out / "camera.json").read_text())
    assert np.array(camera["K"]).shape == (3, 3) and np.array(camera["T_base_camera"]).shape == (4, 4)
    parts = json.loads((out / "parts.json").read_text())
    assert [p["instance"] for p in parts] == [0, 1, 2]
    for p in parts:
        assert np.array(p["T_base_part"]).shape == (4, 4)
        assert p["visible_pixels"] == int((seg == p["instance"] + 1).sum())
        ys, xs = np.nonzero(seg == p["instance"] + 1)
        if xs.size:  # pixel edges, as the dataset's boxes
            assert p["bbox_xywh"] == [xs.min(), ys.min(), xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["max_penetration_mm"] < 1.0
    assert not list(tmp_path.glob(".*staging"))


def test_same_seed_gives_the_same_scene(tmp_path: Path) -> None:
    for name in ("a", "b"):
        assert main(["scene", "--parts", "2", "--seed", "9", "--out", str(tmp_path / name)]) == 0
    for f in ("parts.json", "segmentation.png", "depth.png"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--classes", "hammer"], "unknown part class 'hammer'; valid classes: screwdriver"),
        (["--seed", "1.5"], "the seed must be an integer"),
        (["--parts", "-3"], "expected a number >= 0"),
        (["--parts", "400"], "at most about"),
    ],
)
def test_bad_arguments_exit_2_with_a_clear_message(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "scene"
    result = run_cli("scene", "--out", str(out), *args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists()


def test_unknown_class_message_lists_the_valid_classes() -> None:
    result = run_cli("scene", "--classes", "hammer")
    assert "screwdriver" in result.stderr and "flange_coupling" in result.stderr


def test_unwritable_output_folder(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = run_cli("scene", "--parts", "1", "--out", str(blocker / "scene"))
    assert result.returncode == 2
    assert "cannot write output folder" in result.stderr and "Traceback" not in result.stderr
    result = run_cli("scene", "--parts", "1", "--out", str(blocker))
    assert result.returncode == 2 and "not a folder" in result.stderr
    assert blocker.read_text() == "not a folder"


@pytest.mark.parametrize("damage", ["missing", "corrupt"])
def test_missing_or_corrupt_asset(tmp_path: Path, damage: str) -> None:
    assets = tmp_path / "assets"
    shutil.copytree(mjcf_dir(), assets / "mjcf")
    target = assets / "mjcf" / "parts" / "valve.xml"
    if damage == "missing":
        target.unlink()
    else:
        target.write_text("<mujoco><worldbody><body name='valve'>")
    env = {**__import__("os").environ, "TWIN_ASSETS": str(assets)}
    out = tmp_path / "scene"
    result = run_cli("scene", "--classes", "valve", "--parts", "1", "--out", str(out), env=env)
    assert result.returncode == 2
    assert "valve.xml" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()


def test_existing_output_is_kept_when_a_run_fails(tmp_path: Path) -> None:
    out = tmp_path / "scene"
    assert main(["scene", "--parts", "1", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert run_cli("scene", "--parts", "400", "--out", str(out)).returncode == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_every_command_has_help() -> None:
    for args in (["--help"], ["scene", "--help"]):
        result = run_cli(*args)
        assert result.returncode == 0 and "usage: twin" in result.stdout
