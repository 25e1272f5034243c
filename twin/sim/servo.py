"""The arm's position servos and the gripper servo of a :class:`twin.sim.cell.SimCell`, as one model.

Both things that drive the simulated arm use it: the simulated Controller backend
(twin.control.sim_backend) and the virtual cabinet behind the serial link (twin.control.cabinet).

Arm: MuJoCo position servos (kp, kv from the arm file) that the model's gravity compensation relieves of
the arm's and the gripper's weight. A setpoint ``q`` [rad] moving at ``qd`` [rad/s] and ``qdd`` [rad/s^2]
is commanded as

    ctrl = q + (kv / kp) qd + (M(q) qdd + b qd + c(q, qd)) / kp

so that the servo force ``kp (ctrl - q_meas) - kv qd_meas`` becomes ``kp (q - q_meas) + kv (qd - qd_meas)``
plus the torque that moves the arm along the setpoint: mass matrix M (armature included), joint damping b
and the bias force c less the compensated gravity (Coriolis and centrifugal terms, and a tool weight the
model does not compensate), all from the last forward pass. Without it the 0.2 s lag of the kp 2000 /
kv 400 servos puts the TCP centimetres behind a plan.

Gripper: a force-limited position servo on a fixed tendon, the sum of both finger slides: command
``max_opening - opening`` [m], squeeze force per finger saturating at the actuator's forcerange [N], which
a command may change at run time. Like a Robotiq 2F-85's controller, the servo moves its setpoint to a new
opening at GRIPPER_SPEED (the stepping loop calls :meth:`ArmServos.advance_gripper`), not in one jump.
Contacts with the parts are physical.
"""

from __future__ import annotations

import mujoco
import numpy as np

from twin.errors import MotionError
from twin.sim.cell import SimCell

#: Joint [rad/s] and finger [m/s] speeds below which the arm and the gripper count as at rest.
REST_JOINT_SPEED = 2e-3
REST_FINGER_SPEED = 2e-3
#: Time [s] after a gripper command before the fingers may count as at rest (they start from rest).
GRIPPER_MIN_TRAVEL_TIME = 0.05
#: Speed [m/s] at which the gripper servo's setpoint (the opening between the pads) moves to a commanded
#: opening: a Robotiq 2F-85's fastest, 150 mm/s (it closes at 20..150 mm/s).
GRIPPER_SPEED = 0.15
#: Finger slide joints of the gripper attached to the cell.
FINGER_JOINTS: tuple[str, ...] = ("gripper/left_finger_joint", "gripper/right_finger_joint")


def index_or_slice(index: np.ndarray) -> np.ndarray | slice:
    """``index`` as the slice it is when its entries are consecutive and increasing, else unchanged: the
    same elements, read as a view instead of a copy (the servo loop indexes a few arrays every 2 ms step)."""
    index = np.asarray(index, dtype=int)
    if len(index) and (np.diff(index) == 1).all():
        return slice(int(index[0]), int(index[-1]) + 1)
    return index


class ArmServos:
    """The servo model of a cell's arm and gripper: feed-forward commands, rest test, finger opening.

    Reads the gains, damping and gripper ranges from the compiled model once; commands go straight
    into ``sim.data.ctrl`` and ``sim.model.actuator_forcerange``. A cell built without the gripper has
    ``has_gripper`` False, an opening of 0 and only the arm counts for :meth:`at_rest`.

    Args:
        sim: The simulated cell.
    """

    def __init__(self, sim: SimCell):
        self.sim = sim
        m = sim.model
        ids = sim.arm_actuator_ids
        #: Position gain (6,) [N m/rad] and velocity gain (6,) [N m s/rad] of each arm servo.
        self.kp = m.actuator_gainprm[ids, 0].copy()
        self.kv = -m.actuator_biasprm[ids, 2].copy()
        #: Servo lag kv / kp (6,) [s]: the velocity feed-forward gain.
        self.lead = self.kv / self.kp
        #: Joint damping (6,) [N m s/rad] as compiled (a seized-joint fault changes the model, not this).
        self.damping = m.dof_damping[sim.arm_dof_adr].copy()
        self.grip_id = int(sim.grip_actuator_id)
        self.has_gripper = self.grip_id >= 0
        #: Finger slide DOF addresses (empty without the gripper).
        self.finger_dofs = [int(m.joint(j).dofadr[0]) for j in FINGER_JOINTS] if self.has_gripper else []
        self.grip_tendon = int(m.actuator_trnid[self.grip_id, 0]) if self.has_gripper else -1
        #: Widest opening [m]: the grip servo's full travel (its ctrlrange upper end).
        self.max_opening = float(m.actuator_ctrlrange[self.grip_id, 1]) if self.has_gripper else 0.0
        #: Squeeze force limit per finger [N] now in force (the model's forcerange until a command sets one).
        self.grip_force = float(m.actuator_forcerange[self.grip_id, 1]) if self.has_gripper else 0.0
        #: Simulated time [s] before which the fingers do not count as at rest (after a gripper command).
        self.gripper_busy_until = 0.0
        #: Where the grip servo's setpoint is going [m of tendon] (None: it is there).
        self._grip_goal: float | None = None
        #: The arm's DOF addresses, as a slice where they are consecutive (a view, cheaper per step).
        self._dofs = index_or_slice(sim.arm_dof_adr)
        self._mulM_in = np.zeros(m.nv)
        self._mulM_out = np.zeros(m.nv)

    def command(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Servo command (6,) [rad] that makes the arm follow setpoint ``q`` [rad] at ``qd`` [rad/s], ``qdd`` [rad/s^2].

        ``q + (kv/kp) qd + (M qdd + b qd + bias - gravcomp) / kp``, with M and the bias forces of the last
        forward pass (the state before the coming step).
        """
        lead_qd, damping_qd = self.velocity_terms(qd)
        return self.command_from_terms(q, lead_qd, damping_qd, qdd)

    def velocity_terms(self, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state-independent parts of :meth:`command` for velocities ``qd`` (6,) or (N, 6) [rad/s]:
        the servo lead ``(kv/kp) qd`` [rad] and the damping torque ``b qd`` [N m] (a trajectory's whole
        run of setpoints at once)."""
        return self.lead * qd, self.damping * qd

    def command_from_terms(
        self, q: np.ndarray, lead_qd: np.ndarray, damping_qd: np.ndarray, qdd: np.ndarray
    ) -> np.ndarray:
        """:meth:`command` from its :meth:`velocity_terms`, computed beforehand (the same numbers)."""
        sim = self.sim
        d, dofs = sim.data, self._dofs
        self._mulM_in[dofs] = qdd
        mujoco.mj_mulM(sim.model, d, self._mulM_out, self._mulM_in)
        bias = d.qfrc_bias[dofs] - d.qfrc_gravcomp[dofs]
        tau = self._mulM_out[dofs] + damping_qd + bias
        return q + lead_qd + tau / self.kp

    def at_rest(self) -> bool:
        """Every arm joint slower than REST_JOINT_SPEED and every finger slower than REST_FINGER_SPEED, and
        GRIPPER_MIN_TRAVEL_TIME passed since the last gripper command."""
        d = self.sim.data
        arm = np.abs(d.qvel[self.sim.arm_dof_adr]).max() < REST_JOINT_SPEED
        fingers = not self.finger_dofs or np.abs(d.qvel[self.finger_dofs]).max() < REST_FINGER_SPEED
        return bool(arm and fingers) and float(d.time) >= self.gripper_busy_until

    def gripper_opening(self) -> float:
        """Measured finger opening [m] (0 without a gripper)."""
        if not self.has_gripper:
            return 0.0
        return float(self.max_opening - self.sim.data.ten_length[self.grip_tendon])

    def command_gripper(self, opening: float, force: float | None = None) -> None:
        """Drive the fingers to ``opening`` [m] (clipped to the servo's range), squeezing with at most
        ``force`` [N] per finger (None: the force limit in force stays)."""
        if not self.has_gripper:
            raise MotionError("the cell has no gripper actuator; build it with the gripper attached")
        m, a = self.sim.model, self.grip_id
        if force is not None:
            self.grip_force = float(force)
            m.actuator_forcerange[a] = (-force, force)
        lo, hi = m.actuator_ctrlrange[a]
        self._grip_goal = goal = float(np.clip(self.max_opening - opening, lo, hi))
        setpoint, measured = float(self.sim.data.ctrl[a]), float(self.sim.data.ten_length[self.grip_tendon])
        if (goal - setpoint) * (measured - setpoint) > 0:
            # the fingers stand between the setpoint and the new goal (stopped on a part, the setpoint closed
            # on past them): they move off at once, from where they are, not once the setpoint is back
            self.sim.data.ctrl[a] = measured
        self.gripper_busy_until = float(self.sim.data.time) + GRIPPER_MIN_TRAVEL_TIME

    def advance_gripper(self, dt: float) -> None:
        """Move the grip servo's setpoint ``dt`` [s] further towards the commanded opening, at GRIPPER_SPEED
        (before the physics steps that ``dt`` stands for; a no-op once it is there)."""
        if self._grip_goal is None:
            return
        ctrl = self.sim.data.ctrl
        now, step = float(ctrl[self.grip_id]), GRIPPER_SPEED * dt
        if abs(self._grip_goal - now) <= step:
            ctrl[self.grip_id], self._grip_goal = self._grip_goal, None
        else:
            ctrl[self.grip_id] = now + np.copysign(step, self._grip_goal - now)
