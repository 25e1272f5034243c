"""Inverse kinematics of the arm with mink: a TCP pose target -> six joint angles.

The IK works on the arm + gripper model without parts (twin.scene.compose.compile_cell([])), so
free-floating parts never enter the optimisation. Each solve iterates differential IK steps
(FrameTask on the TCP site, a light PostureTask towards the seed, ConfigurationLimit) from the
seed configuration, which keeps the solution on the seed's IK branch.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import numpy as np
import numpy.typing as npt

from twin.geometry import rotation_angle
from twin.scene.compose import ARM_JOINTS, TCP_SITE, compile_cell


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK solve.

    Attributes:
        q: Arm joint angles [rad] (6,), the best configuration found.
        converged: Whether both tolerances were met.
        position_error: Remaining TCP position error [m].
        rotation_error: Remaining TCP rotation error [rad].
        iterations: Differential IK steps taken.
    """

    q: np.ndarray
    converged: bool
    position_error: float
    rotation_error: float
    iterations: int


class ArmIK:
    """Differential IK solver for the TCP site.

    Args:
        dt: Integration step of the differential IK [s].
        max_iterations: Step budget per solve.
        position_tolerance: Convergence threshold on TCP position [m].
        rotation_tolerance: Convergence threshold on TCP rotation [rad].
    """

    def __init__(
        self,
        *,
        dt: float = 0.05,
        max_iterations: int = 300,
        position_tolerance: float = 1e-4,
        rotation_tolerance: float = 1e-3,
    ):
        self.model = compile_cell([]).model
        self.configuration = mink.Configuration(self.model)
        m = self.model
        self._arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.tcp_task = mink.FrameTask(TCP_SITE, "site", position_cost=1.0, orientation_cost=1.0, lm_damping=1e-3)
        self.posture_task = mink.PostureTask(m, cost=1e-3)
        self.limits = [mink.ConfigurationLimit(m)]
        self.dt = dt
        self.max_iterations = max_iterations
        self.position_tolerance = position_tolerance
        self.rotation_tolerance = rotation_tolerance

    def solve(self, T_base_tcp: npt.ArrayLike, q_seed: npt.ArrayLike) -> IKResult:
        """Joint angles that put the TCP at ``T_base_tcp`` (4x4), starting from ``q_seed`` (6,) [rad]."""
        T = np.asarray(T_base_tcp, dtype=float)
        q = self.model.qpos0.copy()
        q[self._arm_qpos] = np.asarray(q_seed, dtype=float)
        self.configuration.update(q)
        self.posture_task.set_target(q)
        self.tcp_task.set_target(mink.SE3.from_matrix(T))
        sid = self.model.site(TCP_SITE).id
        data = self.configuration.data
        pos_err = rot_err = np.inf
        iterations = 0
        while iterations < self.max_iterations:
            iterations += 1
            vel = mink.solve_ik(
                self.configuration, [self.tcp_task, self.posture_task], self.dt, "daqp", limits=self.limits
            )
            self.configuration.integrate_inplace(vel, self.dt)
            pos_err = float(np.linalg.norm(data.site_xpos[sid] - T[:3, 3]))
            rot_err = rotation_angle(data.site_xmat[sid].reshape(3, 3).T @ T[:3, :3])
            if pos_err < self.position_tolerance and rot_err < self.rotation_tolerance:
                break
        converged = pos_err < self.position_tolerance and rot_err < self.rotation_tolerance
        return IKResult(self.configuration.q[self._arm_qpos].copy(), converged, pos_err, rot_err, iterations)
