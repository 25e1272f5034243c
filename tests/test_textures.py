"""Generated textures: regeneration reproduces the committed files; the board circles are where the model says."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from twin.assets import mjcf_dir
from twin.calib.board import circle_centres, compile_cell_with_board
from twin.calib.plane import detect_circle_grid
from twin.geometry import invert, transform_points
from twin.scene.texgen import write_textures
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell


def test_regenerated_textures_match_the_committed_files(tmp_path: Path) -> None:
    for path in write_textures(tmp_path):
        assert path.read_bytes() == (mjcf_dir() / "textures" / path.name).read_bytes(), path.name


def test_rendered_circle_centres_project_where_the_board_sites_are() -> None:
    """Checks the texture layout and the camera's OpenCV principal point convention to 0.1 px."""
    sim = SimCell(compile_cell_with_board(0.50, 0.03, 0.4))
    with SimCamera(sim) as cam:
        detected = detect_circle_grid(cam.capture().rgb)
        truth = transform_points(invert(cam.T_base_camera), circle_centres(sim.model, sim.data))
        projected = cam.intrinsics.project(truth)
    distance = np.linalg.norm(detected[:, None, :] - projected[None], axis=2)
    assert sorted(distance.argmin(axis=1)) == list(range(9))  # one detection per circle
    assert distance.min(axis=1).max() < 0.1
