"""The arm's forward kinematics match the UR5e DH table (computed independently here)."""

from __future__ import annotations

import mujoco
import numpy as np

from twin.assets import mjcf_dir

# Universal Robots UR5e DH parameters [m, rad].
DH_D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
DH_A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
DH_ALPHA = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]


def dh_forward(q: np.ndarray) -> np.ndarray:
    """Pose of DH frame 6 (the flange) in the DH base frame, standard DH convention."""
    T = np.eye(4)
    for theta, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        T = T @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return T


def test_flange_matches_dh_table_over_200_random_configurations(rng: np.random.Generator) -> None:
    model = mujoco.MjModel.from_xml_path(str(mjcf_dir() / "ur5e.xml"))
    data = mujoco.MjData(model)
    site = model.site("attachment_site").id
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    worst_pos, worst_rot = 0.0, 0.0
    for _ in range(200):
        q = rng.uniform(lo, hi)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        T = dh_forward(q)
        worst_pos = max(worst_pos, np.linalg.norm(data.site_xpos[site] - T[:3, 3]))
        R_err = data.site_xmat[site].reshape(3, 3).T @ T[:3, :3]
        worst_rot = max(worst_rot, np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))))
    assert worst_pos < 1e-4  # 0.1 mm
    assert worst_rot < 0.01  # degrees


def test_tcp_positions_of_many_configurations_are_each_ones_tcp_pose(rng: np.random.Generator) -> None:
    from twin.control.kinematics import tcp_pose, tcp_positions

    qs = rng.uniform(-np.pi, np.pi, (300, 6))
    np.testing.assert_array_equal(tcp_positions(qs), np.array([tcp_pose(q)[:3, 3] for q in qs]))
    assert tcp_positions(qs[0]).shape == (1, 3) and tcp_positions(np.zeros((0, 6))).shape == (0, 3)


def test_joint_limits_and_actuators() -> None:
    model = mujoco.MjModel.from_xml_path(str(mjcf_dir() / "ur5e.xml"))
    assert model.nu == 6
    np.testing.assert_allclose(model.actuator_forcerange[:3], [[-150, 150]] * 3)
    np.testing.assert_allclose(model.actuator_forcerange[3:], [[-28, 28]] * 3)
    assert np.all(model.jnt_limited)
    np.testing.assert_allclose(model.jnt_range[2], [-3.1415, 3.1415])
