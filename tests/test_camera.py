"""The simulated camera: D435 intrinsics, metric depth, pose convention, depth noise."""

from __future__ import annotations

import numpy as np
import pytest

from twin.scene.compose import compile_cell
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell
from twin.sim.depth_noise import DepthNoise


@pytest.fixture(scope="module")
def empty_cell_camera():
    sim = SimCell(compile_cell([]))
    cam = SimCamera(sim)
    yield sim, cam
    cam.close()


def test_intrinsics_are_the_d435_colour_stream(empty_cell_camera) -> None:
    _, cam = empty_cell_camera
    np.testing.assert_allclose(cam.intrinsics.K, [[612, 0, 314], [0, 611, 238], [0, 0, 1]], atol=1e-6)
    assert (cam.intrinsics.width, cam.intrinsics.height) == (640, 480)


def test_camera_pose_is_opencv_and_looks_down_at_the_table(empty_cell_camera) -> None:
    _, cam = empty_cell_camera
    T = cam.T_base_camera
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    z_axis = T[:3, 2]
    assert z_axis[2] < -0.95  # optical axis points down
    assert 0.7 < T[2, 3] < 0.9  # mounted 0.8 m above the table top


def test_table_pixels_deproject_onto_the_table_plane(empty_cell_camera) -> None:
    sim, cam = empty_cell_camera
    frame = cam.capture()
    geom_ids = cam.render_geom_ids()
    table = geom_ids == sim.model.geom("table_top").id
    assert table.mean() > 0.5  # the table fills most of the view
    points = cam.intrinsics.deproject(frame.depth)[table]
    T = cam.T_base_camera
    z_base = points @ T[2, :3] + T[2, 3]
    assert np.abs(z_base).max() < 1e-3  # within 1 mm of the table plane z = 0


def test_rgb_and_depth_come_from_the_same_view(empty_cell_camera) -> None:
    _, cam = empty_cell_camera
    frame = cam.capture()
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float32
    np.testing.assert_array_equal(frame.rgb, cam.render_rgb())


def test_depth_noise_follows_the_d435_error_law() -> None:
    noise = DepthNoise(dropout=0.0, depth_unit=0.0)
    rng = np.random.default_rng(0)
    for z in (0.5, 1.0):
        clean = np.full((200, 200), z, np.float32)
        noisy = noise.apply(clean, rng)
        rms = np.sqrt(np.mean((noisy - clean) ** 2))
        assert rms == pytest.approx(z**2 * 0.08 / (384 * 0.05), rel=0.05)
    assert 0.0009 < noise.sigma(np.array(0.5)) < 0.0012 and 0.0035 < noise.sigma(np.array(1.0)) < 0.0045


def test_depth_noise_makes_holes_at_edges_and_is_seeded() -> None:
    clean = np.full((100, 100), 0.8, np.float32)
    clean[40:60, 40:60] = 0.7  # a box 10 cm proud of the table
    noise = DepthNoise()
    a = noise.apply(clean, np.random.default_rng(3))
    b = noise.apply(clean, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert np.all(a[39:41, 45:55] == 0.0)  # the step edge reads no depth
    interior = a[45:55, 45:55]
    assert (interior > 0).mean() > 0.95
    assert np.all(noise.apply(np.full((4, 4), 0.1, np.float32), np.random.default_rng(0)) == 0.0)  # below min range


def test_a_dropped_camera_does_not_break_the_next_one() -> None:
    """Freeing a camera's GL objects must not touch another camera's context."""
    first = SimCamera(SimCell(compile_cell(["valve", "elbow"])))
    first.capture()
    del first
    sim = SimCell(compile_cell([]))
    cam = SimCamera(sim)
    frame = cam.capture()
    assert frame.segmentation.max() == 0  # no parts in this cell
    assert (cam.render_geom_ids() == sim.model.geom("table_top").id).mean() > 0.5
    cam.close()
