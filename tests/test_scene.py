"""Scene composition, ground truth, settling, segmentation against projected meshes, rerun logging."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from twin.errors import SceneError
from twin.geometry import make_transform, quat_to_mat, rotation_about_z, transform_points
from twin.scene.catalog import PART_CLASSES, part_info
from twin.scene.compose import compile_cell
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell


def part_vertices(sim: SimCell, index: int) -> np.ndarray:
    """Visual mesh vertices of part ``index`` in its part frame (N, 3) [m]."""
    m = sim.model
    verts = []
    for g in sim.parts[index].geom_ids:
        if m.geom_group[g] != 2 or m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mesh = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
        verts.append(v @ quat_to_mat(m.geom_quat[g]).T + m.geom_pos[g])
    return np.concatenate(verts)


@pytest.fixture(scope="module")
def spread_cell():
    """One part of each class at rest, spread over the work area so that none occludes another."""
    xy = [(0.40, -0.14), (0.40, 0.0), (0.40, 0.14), (0.62, -0.14), (0.62, 0.0), (0.62, 0.14)]
    poses = []
    for cls, (x, y) in zip(PART_CLASSES, xy, strict=True):
        info = part_info(cls)
        poses.append(
            make_transform(rotation_about_z(0.4) @ quat_to_mat(info.rest_quat), [x, y, info.rest_height + 0.002])
        )
    sim = SimCell.build(list(PART_CLASSES), poses=poses)
    cam = SimCamera(sim)
    yield sim, cam, cam.capture()
    cam.close()


def test_instances_have_class_and_ground_truth_pose(spread_cell) -> None:
    sim, _, _ = spread_cell
    assert [p.cls for p in sim.parts] == list(PART_CLASSES)
    for p in sim.parts:
        assert sim.model.body(p.body_id).name == f"part{p.index:02d}/{p.cls}"
        T = sim.part_pose(p.index)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert abs(T[2, 3] - part_info(p.cls).rest_height) < 0.005  # still resting where it was put


def test_projected_meshes_match_segmentation_boxes(spread_cell) -> None:
    sim, cam, frame = spread_cell
    T_camera_base = np.linalg.inv(cam.T_base_camera)
    for p in sim.parts:
        mask = frame.segmentation == p.index + 1
        assert mask.sum() > 100, p.cls
        ys, xs = np.nonzero(mask)
        seg_box = np.array([xs.min(), ys.min(), xs.max(), ys.max()], float)
        points = transform_points(T_camera_base @ sim.part_pose(p.index), part_vertices(sim, p.index))
        uv = cam.intrinsics.project(points)
        proj_box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        # pixel i covers [i - 0.5, i + 0.5]
        np.testing.assert_allclose(seg_box, proj_box, atol=2.0, err_msg=p.cls)


def test_depth_of_part_pixels_matches_the_mesh(spread_cell) -> None:
    sim, cam, frame = spread_cell
    T_base_camera = cam.T_base_camera
    for p in sim.parts:
        mask = frame.segmentation == p.index + 1
        points = cam.intrinsics.deproject(frame.depth)[mask]
        in_part = transform_points(np.linalg.inv(sim.part_pose(p.index)) @ T_base_camera, points)
        verts = part_vertices(sim, p.index)
        lo, hi = verts.min(axis=0) - 1e-3, verts.max(axis=0) + 1e-3
        assert np.all((in_part >= lo) & (in_part <= hi)), p.cls


def test_twelve_random_parts_settle_without_deep_penetration() -> None:
    for seed in (0, 1):
        sim = SimCell.build(list(PART_CLASSES) * 2, seed=seed)
        assert sim.max_part_penetration() < 1e-3
        assert sim.part_speeds()[:, 0].max() < 0.005
        assert sim.warnings() == {}
        z = np.array([T[2, 3] for T in sim.part_poses()])
        assert np.all(z > 0) and np.all(z < 0.3)  # on the table, not flung away


def test_random_drop_is_seeded() -> None:
    a = SimCell.build(["valve", "elbow", "screwdriver"], seed=4)
    b = SimCell.build(["valve", "elbow", "screwdriver"], seed=4)
    for Ta, Tb in zip(a.part_poses(), b.part_poses(), strict=True):
        np.testing.assert_array_equal(Ta, Tb)


def test_settling_leaves_the_model_damping_as_compiled() -> None:
    """The settle routine damps the free joints only while it runs (twin.sim.settle)."""
    sim = SimCell.build(["valve", "tee_valve"], seed=2, settle=False)
    compiled = sim.model.dof_damping.copy()
    report = sim.settle()
    assert report.at_rest and report.max_speed < 0.005
    np.testing.assert_array_equal(sim.model.dof_damping, compiled)


def test_drop_poses_pile_and_footprint_rules() -> None:
    """One drop routine: cell drops keep footprints inside the work area, dataset piles stay on their patch."""
    from twin.scene.placement import WorkArea, drop_poses, random_drop_poses

    area = WorkArea(0.33, 0.71, -0.23, 0.23)
    infos = [part_info(c) for c in PART_CLASSES]
    for T, info in zip(random_drop_poses(infos, area, np.random.default_rng(0)), infos, strict=True):
        margin = 0.45 * max(info.size)
        assert area.x_min + margin <= T[0, 3] <= area.x_max - margin
        assert T[2, 3] >= info.bounding_radius  # clears the table top
    piled = drop_poses([0.03] * 9, area, np.random.default_rng(1), pile=True)
    xy = np.array([T[:2, 3] for T in piled])
    assert np.ptp(xy, axis=0).max() <= 0.4  # one patch, at most 40 cm on a side
    with pytest.raises(SceneError, match="PartInfo"):
        drop_poses([0.03], area, np.random.default_rng(0), inside=True)


def test_unknown_class_and_too_many_parts_are_refused() -> None:
    with pytest.raises(SceneError, match="valid classes: screwdriver, valve"):
        compile_cell(["hammer"])
    with pytest.raises(SceneError, match="work area holds"):
        SimCell.build(["six_port_valve"] * 60)


def test_rerun_recording_holds_the_cell_and_the_frame(spread_cell, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from twin.viz import CellLogger, start_recording

    sim, cam, frame = spread_cell
    path = tmp_path / "cell.rrd"
    rec = start_recording("twin_test", path=path)
    logger = CellLogger(sim, rec)
    logger.log_state()
    logger.log_frame(frame, cam.T_base_camera)
    rec.flush()
    rec.disconnect()
    paths = {chunk.entity_path for chunk in RrdReader(path).stream()}
    assert {"/cell/camera", "/cell/camera/rgb", "/cell/camera/depth", "/cell/camera/segmentation"} <= paths
    assert any(p.startswith("/cell/part00_screwdriver") for p in paths)
    assert any(p.startswith("/cell/base/shoulder_link/") and p.endswith("/gripper_left_finger") for p in paths)
