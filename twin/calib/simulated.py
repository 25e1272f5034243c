"""Calibrating the simulated cell: hand-eye through the Controller and Camera, nine-point on a circle board.

What ``twin calibrate`` and ``twin demo`` run; the records carry :data:`twin.calib.store.CELL_NAME`, so
``twin run`` accepts them for this cell. Only the error figures (``error_vs_truth``) look at the true
camera pose; the calibrations themselves never do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.calib.store import CELL_NAME, CalibrationRecord
from twin.seeds import rng_for

__all__ = ["CELL_NAME", "NinePointResult", "calibrate_handeye_sim", "calibrate_ninepoint_sim"]


def calibrate_handeye_sim(*, poses: int = 12, method: str = "REFINED", seed: int, noise=None, progress: bool = False):
    """Hand-eye calibration of the simulated cell (empty table) through the Controller and Camera.

    Args:
        poses: Robot poses to plan (at least 3).
        method: The method whose result the record keeps (one of twin.calib.handeye.ALL_METHODS or REFINED).
        seed: Seed of the pose planner and of the noise (twin.seeds: both draw from its root stream, as the
            calibrations made so far did).
        noise: A :class:`twin.calib.procedure.CalibrationNoise` (default: none).
        progress: A bar over the poses on stderr.

    Returns:
        (record, samples, results, T_truth): the CalibrationRecord of ``method``, the samples, every
        method's result and the true camera pose (for the error figures only).
    """
    from twin.calib.handeye import ALL_METHODS, REFINED, pose_error
    from twin.calib.planner import CalibrationPlanner
    from twin.calib.procedure import CalibrationNoise, collect_handeye_samples, run_handeye
    from twin.control.sim_backend import SimController
    from twin.errors import CalibrationError
    from twin.scene.compose import compile_cell
    from twin.sim.camera import SimCamera
    from twin.sim.cell import SimCell

    method = method.upper()
    if method not in ALL_METHODS + (REFINED,):
        raise CalibrationError(f"unknown hand-eye method {method!r}; valid: {', '.join(ALL_METHODS + (REFINED,))}")
    noise = noise if noise is not None else CalibrationNoise()
    sim = SimCell(compile_cell([]))
    with SimCamera(sim, segmentation=False) as cam, SimController(sim=sim) as controller:
        T_truth = cam.T_base_camera
        planned = CalibrationPlanner(sim, cam.intrinsics, T_truth).plan(poses, seed=seed)
        length = float(sim.model.numeric("gripper/marker_length").data[0])
        marker_id = int(sim.model.numeric("gripper/marker_id").data[0])
        samples = collect_handeye_samples(
            controller,
            cam,
            planned,
            marker_id=marker_id,
            marker_length=length,
            noise=noise,
            rng=rng_for(seed),  # the planner's root stream again: kept, the calibrations made so far used it
            progress=progress,
        )
        results = run_handeye(samples)
        controller.home()
        controller.wait_until_reached(15.0)
        K = cam.intrinsics.K
        width, height = cam.intrinsics.width, cam.intrinsics.height
    if method not in results:
        raise CalibrationError(f"method {method} failed on these samples; methods that worked: {', '.join(results)}")
    per_method = {}
    for name, r in results.items():
        dt, dr = pose_error(r.T_base_camera, T_truth)
        per_method[name] = {
            "T_base_camera": r.T_base_camera,
            "rms_translation_mm": r.rms_translation * 1000,
            "rms_rotation_deg": float(np.degrees(r.rms_rotation)),
            "error_vs_truth_mm": dt * 1000,
            "error_vs_truth_deg": float(np.degrees(dr)),
        }
    chosen = results[method]
    record = CalibrationRecord(
        kind="handeye",
        method=method,
        camera={"width": width, "height": height, "K": K},
        cell=CELL_NAME,
        result={"T_base_camera": chosen.T_base_camera, "T_flange_marker": chosen.T_flange_marker},
        residuals={"rms_translation_m": chosen.rms_translation, "rms_rotation_rad": chosen.rms_rotation},
        samples={
            "T_base_flange": samples.T_base_flange,
            "T_camera_marker": samples.T_camera_marker,
            "joints": samples.joints,
            "rejected": samples.rejected,
        },
        extra={"methods": per_method, "noise": vars(noise), "seed": seed},
    )
    return record, samples, results, T_truth


@dataclass
class NinePointResult:
    """A nine-point calibration of the simulated cell.

    Attributes:
        record: What to store (kind "ninepoint").
        rms_residual: RMS residual of the fit [m].
        error_vs_truth: Per circle, the distance of the fitted point from the true circle centre [m].
    """

    record: CalibrationRecord
    rms_residual: float
    error_vs_truth: np.ndarray


def calibrate_ninepoint_sim(
    *,
    model: str = "homography",
    board_x: float = 0.52,
    board_y: float = 0.0,
    board_yaw: float = 0.0,
    seed: int,
    noise=None,
) -> NinePointResult:
    """Nine-point plane calibration of the simulated cell with a 3x3 circle board on the table.

    The camera detects the nine circles; the robot touches the circle it is shown (the one nearest the
    detection, with the robot repeatability of ``noise``); ``model`` (twin.calib.plane.PLANE_MODELS) maps
    pixels to the plane.

    Args:
        board_x, board_y: Board centre [m] in the base frame.
        board_yaw: Board rotation [rad].
        seed: Seed of the noise (twin.seeds: its root stream).
        noise: A :class:`twin.calib.procedure.CalibrationNoise` (default: none).
        progress: A bar over the poses on stderr.
    """
    from twin.calib.board import circle_centres, compile_cell_with_board
    from twin.calib.procedure import CalibrationNoise, nine_point
    from twin.geometry import invert, transform_points
    from twin.sim.camera import SimCamera
    from twin.sim.cell import SimCell

    noise = noise if noise is not None else CalibrationNoise()
    rng = rng_for(seed)
    sim = SimCell(compile_cell_with_board(board_x, board_y, board_yaw))
    with SimCamera(sim, segmentation=False) as cam:
        rgb = cam.capture().rgb
        truth = circle_centres(sim.model, sim.data)
        uv_truth = cam.intrinsics.project(transform_points(invert(cam.T_base_camera), truth))
        K, width, height = cam.intrinsics.K, cam.intrinsics.width, cam.intrinsics.height

    def touch(pixels: np.ndarray) -> np.ndarray:
        # The robot touches the circle it is shown (nearest to the detection), with its repeatability.
        nearest = np.linalg.norm(pixels[:, None] - uv_truth[None], axis=2).argmin(axis=1)
        return truth[nearest] + rng.normal(0.0, noise.robot_translation, (len(pixels), 3))

    fit, data = nine_point(rgb, touch, model, noise=noise, rng=rng)
    nearest = np.linalg.norm(data.pixels[:, None] - uv_truth[None], axis=2).argmin(axis=1)
    error = np.linalg.norm(fit.apply(data.pixels) - truth[nearest, :2], axis=1)
    record = CalibrationRecord(
        kind="ninepoint",
        method=model,
        camera={"width": width, "height": height, "K": K},
        cell=CELL_NAME,
        result={"H": fit.H, "plane_height": float(np.mean(data.touched[:, 2]))},
        residuals={"rms_m": fit.rms, "per_point_m": fit.residuals},
        samples={"pixels": data.pixels, "touched": data.touched},
        extra={"error_vs_truth_mm": error * 1000, "noise": vars(noise), "seed": seed},
    )
    return NinePointResult(record, float(fit.rms), error)
