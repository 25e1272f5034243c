"""Rerun logging of a hand-eye calibration: marker poses, each method's camera next to the truth."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import rerun as rr

from twin.viz.recording import start_recording


def _transform(T: np.ndarray) -> rr.Transform3D:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3]).reshape(9))
    return rr.Transform3D(translation=T[:3, 3], quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]]))


def log_handeye(path: Path, samples, results: dict, T_base_camera_truth: np.ndarray | None = None) -> None:
    """Write an .rrd with the flange and marker poses of every sample and the camera of every method.

    Args:
        path: Output .rrd file.
        samples: twin.calib.procedure.HandEyeSamples.
        results: Method name -> twin.calib.handeye.HandEyeResult.
        T_base_camera_truth: The true camera pose (simulation only).
    """
    rec = start_recording("twin_calibration", path=path)
    for i, T in enumerate(samples.T_base_flange):
        rec.log(f"cell/samples/{i:02d}/flange", _transform(T), rr.TransformAxes3D(axis_length=0.04), static=True)
    for name, r in results.items():
        rec.log(f"cell/cameras/{name}", _transform(r.T_base_camera), rr.TransformAxes3D(axis_length=0.08), static=True)
        for i, T in enumerate(samples.T_camera_marker):
            rec.log(
                f"cell/cameras/{name}/markers/{i:02d}", _transform(T), rr.TransformAxes3D(axis_length=0.03), static=True
            )
        rec.log(f"residuals/{name}/translation_mm", rr.BarChart(r.residual_translation * 1000), static=True)
    if T_base_camera_truth is not None:
        rec.log("cell/cameras/truth", _transform(T_base_camera_truth), rr.TransformAxes3D(axis_length=0.1), static=True)
    rec.flush()
    rec.disconnect()
