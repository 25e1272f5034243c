"""Calibration in the simulated cell: planned poses, rendered marker images, the Controller, every method."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from twin.calib.board import circle_centres, compile_cell_with_board
from twin.calib.handeye import HAND_EYE_METHODS, pose_error
from twin.calib.planner import CalibrationPlanner
from twin.calib.procedure import CalibrationNoise, collect_handeye_samples, nine_point, run_handeye
from twin.control.sim_backend import SimController
from twin.errors import CalibrationError
from twin.scene.compose import compile_cell
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell


@pytest.fixture(scope="module")
def cell():
    sim = SimCell(compile_cell([]))
    cam = SimCamera(sim)
    yield sim, cam
    cam.close()


@pytest.fixture(scope="module")
def noise_free_results(cell):
    sim, cam = cell
    poses = CalibrationPlanner(sim, cam.intrinsics, cam.T_base_camera).plan(12, seed=0)
    length = float(sim.model.numeric("gripper/marker_length").data[0])
    with SimController(sim=sim) as controller:
        samples = collect_handeye_samples(controller, cam, poses, marker_id=0, marker_length=length)
    return samples, run_handeye(samples)


def test_planned_poses_are_diverse_and_reachable(cell) -> None:
    sim, cam = cell
    poses = CalibrationPlanner(sim, cam.intrinsics, cam.T_base_camera).plan(8, seed=3)
    assert len(poses) == 8
    q = np.array([p.q for p in poses])
    assert np.all(np.abs(q) <= sim.model.jnt_range[:6, 1] + 1e-9)
    axes = []
    for p in poses[1:]:
        R = poses[0].T_base_flange[:3, :3].T @ p.T_base_flange[:3, :3]
        axes.append(np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]))
    assert np.linalg.svd(np.array(axes), compute_uv=False)[1] > 0.2  # rotations about several axes


@pytest.mark.parametrize("method", HAND_EYE_METHODS)
def test_noise_free_simulation_recovers_the_camera(noise_free_results, cell, method: str) -> None:
    _, cam = cell
    samples, results = noise_free_results
    assert len(samples.T_base_flange) >= 10
    dt, dr = pose_error(results[method].T_base_camera, cam.T_base_camera)
    # Andreff's linear solution is the least exact of the closed forms on ideal data: its error comes from the
    # marker corners' pixel quantisation, which moves with the exact pose the arm stops at (0.48 mm with the
    # trapezoidal moves, 0.52 mm with the jerk-limited ones of 2026-12-15); the others stay under 0.35 mm
    assert dt < (6e-4 if method == "ANDREFF" else 5e-4), f"{method}: {dt * 1000:.3f} mm"
    assert np.degrees(dr) < 0.05, f"{method}: {np.degrees(dr):.4f} deg"


def test_a_marker_never_seen_is_a_clear_error(cell) -> None:
    sim, cam = cell
    poses = CalibrationPlanner(sim, cam.intrinsics, cam.T_base_camera).plan(4, seed=1)
    with SimController(sim=sim) as controller, pytest.raises(CalibrationError, match="marker 7 not seen"):
        collect_handeye_samples(controller, cam, poses, marker_id=7, marker_length=0.06)


def test_nine_point_board_in_simulation() -> None:
    sim = SimCell(compile_cell_with_board(0.50, 0.02, 0.25))
    with SimCamera(sim) as cam:
        rgb = cam.capture().rgb
        truth = circle_centres(sim.model, sim.data)
        uv_truth = cam.intrinsics.project((np.c_[truth, np.ones(9)] @ np.linalg.inv(cam.T_base_camera).T)[:, :3])

    def touch(pixels: np.ndarray) -> np.ndarray:  # the TCP touches the circle nearest each detection
        return truth[np.linalg.norm(pixels[:, None] - uv_truth[None], axis=2).argmin(axis=1)]

    fit, data = nine_point(rgb, touch, "homography")
    assert fit.residuals.max() < 1e-4
    assert np.abs(fit.apply(data.pixels) - data.touched[:, :2]).max() < 1e-4


def test_board_with_missing_circles_is_refused() -> None:
    sim = SimCell(compile_cell_with_board(0.50, 0.02, 0.0))
    d = sim.data
    # Lift the arm's gripper over the board centre to hide circles.
    from twin.control.ik import ArmIK
    from twin.geometry import make_transform
    from twin.sim.robot_spec import READY_QPOS

    result = ArmIK().solve(make_transform(np.diag([1.0, -1.0, -1.0]), [0.50, 0.02, 0.06]), READY_QPOS)
    d.qpos[sim.arm_qpos_adr] = result.q
    mujoco.mj_forward(sim.model, d)
    with SimCamera(sim) as cam:
        rgb = cam.capture().rgb
    with pytest.raises(CalibrationError, match="circle board was not found"):
        nine_point(rgb, lambda px: np.zeros((len(px), 3)))


def test_realistic_noise_degrades_gracefully(cell) -> None:
    sim, cam = cell
    poses = CalibrationPlanner(sim, cam.intrinsics, cam.T_base_camera).plan(12, seed=0)
    with SimController(sim=sim) as controller:
        samples = collect_handeye_samples(
            controller,
            cam,
            poses,
            marker_id=0,
            marker_length=0.06,
            noise=CalibrationNoise.realistic(),
            rng=np.random.default_rng(5),
        )
    dt, dr = pose_error(run_handeye(samples, ["TSAI"])["TSAI"].T_base_camera, cam.T_base_camera)
    assert dt < 0.01 and np.degrees(dr) < 1.0  # OpenCV's own test asks for 5 cm and 1.15 deg


def test_reprojection_refinement_beats_the_opencv_methods_at_realistic_noise(cell) -> None:
    sim, cam = cell
    poses = CalibrationPlanner(sim, cam.intrinsics, cam.T_base_camera).plan(12, seed=2)
    errors = {}
    with SimController(sim=sim) as controller:
        samples = collect_handeye_samples(
            controller,
            cam,
            poses,
            marker_id=0,
            marker_length=0.06,
            noise=CalibrationNoise.realistic(),
            rng=np.random.default_rng(2),
        )
    for name, result in run_handeye(samples).items():
        errors[name] = pose_error(result.T_base_camera, cam.T_base_camera)
    best_opencv = min(v[0] for k, v in errors.items() if k != "REFINED")
    assert errors["REFINED"][0] < best_opencv
    assert errors["REFINED"][0] < 0.003 and np.degrees(errors["REFINED"][1]) < 0.3
