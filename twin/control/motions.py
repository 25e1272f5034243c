"""Pick motions built from the trajectory segments: approach (joint space), descend and lift (straight lines).

A pick is: a joint-space move from wherever the arm is to a point ``clearance`` above the grasp, a
straight vertical-ish TCP line down to the grasp pose, and the same line back up after the gripper has
closed. Joint-space approach keeps it fast; the straight lines keep the fingers clear of neighbouring
parts near the table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from twin.control.ik import ArmIK, IKResult
from twin.control.safety import MotionLimits
from twin.control.trajectory import JointTrajectory, plan_cartesian_line, plan_joint_move
from twin.errors import UnreachableError

if TYPE_CHECKING:
    from twin.control.controller import Controller, SentMotion


@dataclass(frozen=True)
class PickPlan:
    """The three arm segments of a pick.

    Attributes:
        approach: Joint-space move from the start to ``T_above``, arriving at the descent's first velocity.
        descend: Straight TCP line from ``T_above`` down to ``T_grasp``.
        lift: Straight TCP line from ``T_grasp`` back up to ``T_above``.
        T_grasp: TCP pose at the grasp (4x4).
        T_above: TCP pose ``clearance`` above it (4x4).
    """

    approach: JointTrajectory
    descend: JointTrajectory
    lift: JointTrajectory
    T_grasp: np.ndarray
    T_above: np.ndarray

    @property
    def duration(self) -> float:
        """Arm motion time [s] of the three segments (gripper time not included)."""
        return self.approach.duration + self.descend.duration + self.lift.duration


def solve_or_raise(ik: ArmIK, T: np.ndarray, q_seed: np.ndarray, what: str) -> IKResult:
    """IK of ``T`` from ``q_seed``; UnreachableError naming ``what`` and the IK's reason if it fails."""
    result = ik.solve(T, q_seed)
    if not result.converged:
        raise UnreachableError(f"the {what} pose is not reachable ({result.status.value}): {result.reason}")
    return result


def plan_pick(
    ik: ArmIK,
    q_start: npt.ArrayLike,
    T_grasp: npt.ArrayLike,
    limits: MotionLimits,
    *,
    clearance: float = 0.10,
    speed: float = 1.0,
    tcp_speed: float = 0.25,
    tcp_accel: float = 1.0,
    entry_speed: float = 0.0,
    v_start: npt.ArrayLike | None = None,
) -> PickPlan:
    """Plan approach, descend and lift for a grasp at ``T_grasp`` (4x4), starting at joints ``q_start`` (6,) [rad].

    Args:
        ik: The IK solver.
        limits: Joint limits used for the timing (the controller's).
        clearance: Height [m] of the approach point above the grasp (along base z).
        speed: Fraction (0, 1] of the joint limits.
        tcp_speed: TCP speed limit on the straight segments [m/s].
        tcp_accel: TCP acceleration limit on the straight segments [m/s^2].
        entry_speed: TCP speed [m/s] at which the approach hands over to the descent (0: the arm stops
            above the grasp); ``approach.then(descend)`` is then one motion without a stop.
        v_start: Joint velocities (6,) [rad/s] the approach starts with (the end of a segment it follows
            without a stop; default at rest).

    Raises:
        UnreachableError: The grasp, the approach point or the line between them is unreachable.
    """
    q0 = np.asarray(q_start, dtype=float)
    T_grasp = np.asarray(T_grasp, dtype=float)
    T_above = T_grasp.copy()
    T_above[2, 3] += clearance
    above = solve_or_raise(ik, T_above, q0, "approach")
    line = {"speed": speed, "tcp_speed": tcp_speed, "tcp_accel": tcp_accel, "dt": limits.command_period}
    descend = plan_cartesian_line(
        ik, T_above, T_grasp, above.q, limits.qd_max, limits.qdd_max, v_start=entry_speed, **line
    )
    approach = plan_joint_move(
        q0,
        above.q,
        limits.qd_max,
        limits.qdd_max,
        speed=speed,
        dt=limits.command_period,
        v_start=v_start,
        v_goal=descend.velocities[0],
    )
    lift = plan_cartesian_line(ik, T_grasp, T_above, descend.end, limits.qd_max, limits.qdd_max, **line)
    return PickPlan(approach, descend, lift, T_grasp, T_above)


def plan_transfer(
    ik: ArmIK, q_start: npt.ArrayLike, T_goal: npt.ArrayLike, limits: MotionLimits, *, speed: float = 1.0
) -> JointTrajectory:
    """Joint-space move from ``q_start`` (6,) [rad] to the IK solution of ``T_goal`` (4x4) nearest to it."""
    q0 = np.asarray(q_start, dtype=float)
    goal = solve_or_raise(ik, np.asarray(T_goal, dtype=float), q0, "transfer goal")
    return plan_joint_move(q0, goal.q, limits.qd_max, limits.qdd_max, speed=speed, dt=limits.command_period)


def move_tool_to(
    controller: Controller,
    position: npt.ArrayLike,
    *,
    yaw: float | None = None,
    line: bool = False,
    speed: float = 1.0,
) -> tuple[SentMotion, np.ndarray]:
    """Send the tool (pointing down) to ``position`` (3,) [m] in the base frame; what ``twin move --to`` does.

    Args:
        controller: A connected controller.
        yaw: Tool yaw about the vertical [rad]; None leaves it free (IK picks the nearest).
        line: A straight TCP line instead of a joint-space move.
        speed: Fraction of the joint limits (see :meth:`Controller.move_joints`).

    Returns:
        (what was sent, the TCP target pose (4x4) the IK reached).

    Raises:
        UnreachableError: no IK solution for the pose.
    """
    from twin.control.ik import top_down_pose
    from twin.control.kinematics import tcp_pose

    q_now = controller.read_joints()
    ik = ArmIK(q_min=controller.limits.q_min, q_max=controller.limits.q_max)
    target = top_down_pose(np.asarray(position, dtype=float), 0.0 if yaw is None else yaw)
    if yaw is not None:
        goal = solve_or_raise(ik, target, q_now, "target")
    else:
        goal = ik.solve(target, q_now, free_yaw=True)
        if not goal.converged:
            raise UnreachableError(f"the target is not reachable ({goal.status.value}): {goal.reason}")
    if line:
        lim = controller.limits
        trajectory = plan_cartesian_line(
            ik, tcp_pose(q_now), goal.T_target, q_now, lim.qd_max, lim.qdd_max, speed=min(speed, 1.0)
        )
        return controller.move_joints(trajectory, speed=speed), goal.T_target
    return controller.move_joints(goal.q, speed=speed), goal.T_target
