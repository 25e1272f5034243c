"""Hand-eye solvers and the nine-point fit on exact synthetic data, and their refusal of degenerate input."""

from __future__ import annotations

import numpy as np
import pytest

from twin.calib.handeye import ALL_METHODS, pose_error, solve_eye_to_hand
from twin.calib.plane import PLANE_MODELS, apply_homogeneous, fit_plane
from twin.errors import CalibrationError
from twin.geometry import invert, make_transform, random_rotation


def synthetic_poses(rng: np.random.Generator, n: int = 12):
    T_base_camera = make_transform(random_rotation(rng), [0.52, 0.1, 0.8])
    T_flange_marker = make_transform(random_rotation(rng), [0.085, 0.0, 0.006])
    T_base_flange = [
        make_transform(random_rotation(rng), rng.uniform([0.3, -0.2, 0.2], [0.7, 0.2, 0.5])) for _ in range(n)
    ]
    T_camera_marker = [invert(T_base_camera) @ T @ T_flange_marker for T in T_base_flange]
    return T_base_camera, T_flange_marker, T_base_flange, T_camera_marker


@pytest.mark.parametrize("method", ALL_METHODS)
def test_noise_free_poses_recover_the_camera(method: str, rng: np.random.Generator) -> None:
    T_bc, T_fm, T_bf, T_cm = synthetic_poses(rng)
    result = solve_eye_to_hand(T_bf, T_cm, method)
    dt, dr = pose_error(result.T_base_camera, T_bc)
    assert dt < 5e-4 and np.degrees(dr) < 0.05
    dt, dr = pose_error(result.T_flange_marker, T_fm)
    assert dt < 5e-4 and np.degrees(dr) < 0.05
    assert result.rms_translation < 1e-6


def test_degenerate_pose_sets_are_refused(rng: np.random.Generator) -> None:
    _, _, T_bf, T_cm = synthetic_poses(rng)
    with pytest.raises(CalibrationError, match="at least 3 robot poses"):
        solve_eye_to_hand(T_bf[:2], T_cm[:2])
    with pytest.raises(CalibrationError, match="repeat each other"):
        solve_eye_to_hand([T_bf[0], T_bf[1], T_bf[0].copy()], [T_cm[0], T_cm[1], T_cm[0]])
    translated = [make_transform(T_bf[0][:3, :3], T_bf[0][:3, 3] + d) for d in np.eye(3) * 0.1]
    with pytest.raises(CalibrationError, match="pure translations"):
        solve_eye_to_hand(translated, T_cm[:3])
    with pytest.raises(CalibrationError, match="unknown hand-eye method 'FOO'"):
        solve_eye_to_hand(T_bf, T_cm, "foo")


def test_rotations_about_one_axis_are_refused() -> None:
    def rz(a: float) -> np.ndarray:
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    T_bf = [make_transform(rz(a), [0.4 + 0.05 * i, 0.0, 0.3]) for i, a in enumerate([0.0, 0.5, 1.0, 1.5])]
    with pytest.raises(CalibrationError, match="about one axis"):
        solve_eye_to_hand(T_bf, T_bf)


@pytest.mark.parametrize("model", PLANE_MODELS)
def test_nine_point_fit_recovers_a_known_mapping(model: str, rng: np.random.Generator) -> None:
    # A mirrored, scaled, rotated, shifted pixel -> plane map, as an overhead camera produces.
    H_true = np.array([[0.0, -0.0012, 0.62], [-0.0013, 0.0, 0.41], [0.0, 0.0, 1.0]])
    if model == "homography":
        H_true[2, :2] = [2e-5, -1e-5]
    elif model == "similarity":
        H_true[1, 0] = -0.0012
    pixels = np.array([[u, v] for v in (120.0, 240.0, 360.0) for u in (160.0, 320.0, 480.0)])
    plane = apply_homogeneous(H_true, pixels)
    fit = fit_plane(pixels, plane, model)
    assert fit.residuals.max() < 1e-4
    probe = rng.uniform([0, 0], [640, 480], size=(50, 2))
    np.testing.assert_allclose(fit.apply(probe), apply_homogeneous(H_true, probe), atol=1e-4)


def test_nine_point_fit_refuses_collinear_and_bad_points() -> None:
    line = np.array([[u, 2.0 * u] for u in range(9)], float)
    with pytest.raises(CalibrationError, match="collinear"):
        fit_plane(line, line * 0.001, "affine")
    with pytest.raises(CalibrationError, match="at least 4 points"):
        fit_plane(np.eye(3, 2), np.eye(3, 2), "homography")
    with pytest.raises(CalibrationError, match="NaN"):
        fit_plane(np.full((4, 2), np.nan), np.ones((4, 2)), "affine")
    with pytest.raises(CalibrationError, match="unknown plane model"):
        fit_plane(np.eye(3, 2), np.eye(3, 2), "spline")
