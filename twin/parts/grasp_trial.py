"""The grasp-and-hold trial: the gripper closes on a resting part, the arm lifts it and holds it.

It checks the grasp physics (pads, friction cones, force limit) for a part class at its catalog grasp
(``T_part_grasp``): tests/test_grasp.py runs it for the shipped six, ``twin parts check`` for a user part.
The arm is driven only through its position servos; joint waypoints along straight vertical TCP lines come
from the mink IK. Units: metres, seconds, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from twin.control.ik import ArmIK
from twin.errors import SceneError
from twin.geometry import invert, make_transform, quat_to_mat, rotation_about_z, rotation_angle
from twin.scene.catalog import part_info
from twin.sim.cell import SimCell
from twin.sim.robot_spec import READY_QPOS

#: Time [s] for the arm servos (time constant kv/kp = 0.2 s) to close in on a target.
SERVO_SETTLE = 1.0


@dataclass(frozen=True)
class GraspTrialResult:
    """Outcome of :func:`grasp_and_hold`.

    Attributes:
        cls: Part class.
        lifted: Height the part rose [m] between grasp and the end of the hold.
        slip: Displacement of the part in the TCP frame from the closed grasp to the end of the hold [m].
        slip_rotation: Rotation of the part in the TCP frame over the same interval [rad].
        grip_width: Finger opening at the end [m].
    """

    cls: str
    lifted: float
    slip: float
    slip_rotation: float
    grip_width: float


def _smooth_track(sim: SimCell, q_from: np.ndarray, q_to: np.ndarray, duration: float) -> None:
    """Drive the arm servos from q_from to q_to with a cosine (zero end velocity) profile."""
    dt = sim.model.opt.timestep
    n = max(1, round(duration / dt))
    for k in range(1, n + 1):
        s = 0.5 - 0.5 * np.cos(np.pi * k / n)
        sim.data.ctrl[sim.arm_actuator_ids] = q_from + s * (q_to - q_from)
        sim.step()


def _vertical_path(ik: ArmIK, T_start: np.ndarray, dz: float, q_seed: np.ndarray, n: int = 10) -> list[np.ndarray]:
    qs, q = [], q_seed
    for k in range(1, n + 1):
        T = T_start.copy()
        T[2, 3] += dz * k / n
        result = ik.solve(T, q)
        if not result.converged:
            raise SceneError(
                f"IK did not reach the waypoint at z={T[2, 3]:.3f} m (error {result.position_error * 1000:.2f} mm)"
            )
        q = result.q
        qs.append(q)
    return qs


def _follow(sim: SimCell, path: list[np.ndarray], duration: float) -> None:
    q = sim.data.ctrl[sim.arm_actuator_ids].copy()
    for q_next in path:
        _smooth_track(sim, q, q_next, duration / len(path))
        q = q_next


def grasp_and_hold(
    cls: str,
    *,
    position: npt.ArrayLike = (0.5, 0.0),
    yaw: float = 0.0,
    lift: float = 0.20,
    hold: float = 2.0,
    grip_force: float | None = None,
    ik: ArmIK | None = None,
) -> GraspTrialResult:
    """Place one part of class ``cls`` at rest, grasp it top-down, lift it ``lift`` [m], hold ``hold`` [s].

    Args:
        position: x, y of the part on the table [m].
        yaw: Rotation of the part about the vertical [rad].
        grip_force: Per-finger squeeze force limit [N]; the gripper model's default when None.
        ik: A reusable IK solver.
    """
    info = part_info(cls)
    ik = ik or ArmIK()
    x, y = (float(v) for v in np.asarray(position, dtype=float)[:2])
    T_part = make_transform(rotation_about_z(yaw) @ quat_to_mat(info.rest_quat), [x, y, info.rest_height + 0.001])
    sim = SimCell.build([cls], poses=[T_part], settle=True)
    if grip_force is not None:
        sim.model.actuator_forcerange[sim.grip_actuator_id] = [-grip_force, grip_force]
    T_grasp = sim.part_pose(0) @ info.T_part_grasp
    T_pre = T_grasp.copy()
    T_pre[2, 3] += 0.10
    pre = ik.solve(T_pre, READY_QPOS)
    if not pre.converged:
        raise SceneError(f"pre-grasp pose of {cls} is unreachable (error {pre.position_error * 1000:.1f} mm)")
    # Start at the pre-grasp configuration with the servos holding it, gripper open.
    sim.data.qpos[sim.arm_qpos_adr] = pre.q
    sim.data.ctrl[sim.arm_actuator_ids] = pre.q
    sim.data.qvel[:] = 0.0
    sim.step(round(0.2 / sim.model.opt.timestep))
    _follow(sim, _vertical_path(ik, T_pre, -0.10, pre.q), duration=1.0)
    # The arm servos lag by kv/kp = 0.2 s: let the TCP arrive before closing.
    sim.step(round(SERVO_SETTLE / sim.model.opt.timestep))
    sim.data.ctrl[sim.grip_actuator_id] = sim.model.actuator_ctrlrange[sim.grip_actuator_id, 1]  # closed
    sim.step(round(0.8 / sim.model.opt.timestep))
    T_tcp_part_0 = invert(sim.tcp_pose()) @ sim.part_pose(0)
    z0 = sim.part_pose(0)[2, 3]
    q_grasp = sim.data.ctrl[sim.arm_actuator_ids].copy()
    _follow(sim, _vertical_path(ik, T_grasp, lift, q_grasp), duration=1.5)
    sim.step(round(hold / sim.model.opt.timestep))
    T_tcp_part_1 = invert(sim.tcp_pose()) @ sim.part_pose(0)
    finger = sim.model.joint("gripper/left_finger_joint")
    q_finger = sim.data.qpos[finger.qposadr[0]]
    return GraspTrialResult(
        cls=cls,
        lifted=float(sim.part_pose(0)[2, 3] - z0),
        slip=float(np.linalg.norm(T_tcp_part_1[:3, 3] - T_tcp_part_0[:3, 3])),
        slip_rotation=rotation_angle(T_tcp_part_0[:3, :3].T @ T_tcp_part_1[:3, :3]),
        grip_width=float(2 * (finger.range[1] - q_finger)),
    )
