"""The virtual cabinet's firmware: the controller cabinet of the simulated arm, independent of any wire protocol.

What a cabinet's firmware does, backed by the simulated cell (twin.sim.cell.SimCell): the state machine
(IDLE / MOVING / SETTLING / FAULT), the setpoint interpolator (waypoint queue, timed joint moves that
start from the running motion's setpoint and velocity, braking along the path on stop), the cabinet's
own joint, speed, duration and gripper limits, the following-error monitor (a stuck joint latches
JOINT_STUCK) and the physics stepping. The arm and the gripper move through their servos
(twin.sim.servo.ArmServos: the same servo model as the simulated backend's).

:class:`VirtualCabinet` takes decoded requests and returns replies; the link that carries them (socket
or pty, framing, retransmissions, watchdog, fault injection) is twin.control.emulator.CabinetEmulator,
and a recorded session is replayed straight into a cabinet by twin.control.session_log.replay_into.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from twin.control.protocol.messages import (
    DURATION_DETAIL_UNIT,
    Ack,
    CabinetState,
    CabinetStatus,
    ClearFault,
    ErrorCode,
    Gripper,
    GripperWidth,
    Heartbeat,
    HeartbeatAck,
    Joints,
    MoveAccepted,
    MoveJoints,
    Nak,
    Ping,
    QueueState,
    ReadGripper,
    ReadJoints,
    ReadStatus,
    Reply,
    Request,
    Stop,
    StreamWaypoints,
    TrajectoryError,
    VersionInfo,
)
from twin.control.protocol.twin_cabinet import VERSION
from twin.control.safety import UR5E_QD_MAX, UR5E_QDD_MAX
from twin.control.trajectory import Trapezoid
from twin.errors import ConfigError
from twin.sim.cell import SimCell
from twin.sim.robot_spec import robot_spec
from twin.sim.servo import ArmServos

__all__ = ["CabinetConfig", "VirtualCabinet"]

#: Waypoints the cabinet can queue (the protocol guarantees at least this many).
QUEUE_CAPACITY = 512
#: Largest gap [rad] between the current setpoint and the first waypoint of a new trajectory.
MAX_START_JUMP = 0.05
#: Longest MOVE_JOINTS [s] the cabinet plans (braking included). A move is sampled every physics step, so
#: this bounds its memory: 600 s at 2 ms is 300k setpoints (14 MB); 1 urad/s would otherwise ask for GiBs.
#: It covers the slowest myCobot speed (1.6 deg/s) over a joint's whole range. A multiple of the NAK unit.
MAX_MOVE_DURATION = 600.0
#: Longest heartbeat watchdog timeout [s]: PING reports it as a uint16 in ms.
MAX_WATCHDOG_TIMEOUT = 65.535
#: Viscous drag [N m s/rad] of a seized joint (stuck-joint fault): the servo's 150 N m then moves it < 0.1 rad/s.
SEIZED_JOINT_DAMPING = 2000.0


@dataclass
class CabinetConfig:
    """Settings of the virtual cabinet.

    Attributes:
        name: Model name reported by Ping.
        firmware: Firmware version (major, minor).
        watchdog_timeout: Host silence [s, wall clock] after which a moving arm is stopped (0 = off).
        qd_max: Joint speed limits (6,) [rad/s] the cabinet enforces.
        qdd_max: Joint acceleration limits (6,) [rad/s^2] of its own moves and of braking.
        following_error: Largest allowed |measured - setpoint| of a joint [rad] before JOINT_STUCK.
        gripper_max_force: Largest finger force [N] the gripper accepts (default: the gripper's rated
            force, from gripper.xml).
    """

    name: str = "twin-emulator"
    firmware: tuple[int, int] = (1, 0)
    watchdog_timeout: float = 0.5
    qd_max: np.ndarray = field(default_factory=lambda: UR5E_QD_MAX.copy())
    qdd_max: np.ndarray = field(default_factory=lambda: UR5E_QDD_MAX.copy())
    following_error: float = 0.1
    gripper_max_force: float = field(default_factory=lambda: robot_spec().gripper_rated_force)

    def __post_init__(self) -> None:
        w = self.watchdog_timeout
        # PING carries the timeout as uint16 ms: 0 (off) or 1 ms .. 65.535 s
        if not (w == 0 or 1e-3 <= w <= MAX_WATCHDOG_TIMEOUT):
            raise ConfigError(f"watchdog timeout must be 0 (off) or 0.001 .. {MAX_WATCHDOG_TIMEOUT} s, got {w}")


@dataclass(frozen=True)
class _BlendedMove:
    """A setpoint plan: brake from ``q0`` (6,) [rad] moving at ``v0`` (6,) [rad/s], decelerating at
    ``decel`` (6,) [rad/s^2] for ``t_brake`` [s] to ``q_stop`` [rad]; then the straight line
    ``q_stop + s(t) delta`` [rad] with the rest-to-rest trapezoid ``profile`` of s (None: no move).

    Positions are piecewise quadratic and C1, so the second differences of samples taken every dt
    stay within the largest |acceleration| of the pieces.
    """

    q0: np.ndarray
    v0: np.ndarray
    decel: np.ndarray
    t_brake: float
    q_stop: np.ndarray
    delta: np.ndarray
    profile: Trapezoid | None

    @property
    def duration(self) -> float:
        """Brake plus move [s]."""
        return self.t_brake + (self.profile.duration if self.profile is not None else 0.0)

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Times (n,) [s] at 0, dt, 2 dt, ... and the duration, and the setpoints (n, 6) [rad] there.

        On the cabinet's own step grid, so that stepping hits the samples and interpolation adds no
        acceleration of its own.
        """
        total = self.duration
        n = max(0, math.ceil(total / dt - 1e-9))
        t = np.arange(n + 1) * dt
        t[-1] = total
        q = np.empty((n + 1, 6))
        braking = t <= self.t_brake
        tb = t[braking][:, None]
        q[braking] = self.q0 + self.v0 * tb - 0.5 * self.decel * tb**2
        if self.profile is not None:
            s, _, _ = self.profile.evaluate(t[~braking] - self.t_brake)
            q[~braking] = self.q_stop + np.outer(s, self.delta)
        else:
            q[~braking] = self.q_stop
        return t, q


class VirtualCabinet:
    """Protocol-independent cabinet logic on top of a SimCell. Not thread safe (the emulator locks).

    Args:
        sim: The simulated cell; the cabinet owns its arm and gripper actuators.
        config: Cabinet settings.
    """

    def __init__(self, sim: SimCell, config: CabinetConfig | None = None):
        self.sim = sim
        self.config = config or CabinetConfig()
        m = sim.model
        self.dt = float(m.opt.timestep)
        self.q_min = m.jnt_range[[m.dof_jntid[d] for d in sim.arm_dof_adr], 0].copy()
        self.q_max = m.jnt_range[[m.dof_jntid[d] for d in sim.arm_dof_adr], 1].copy()
        #: The arm and gripper servos (feed-forward commands, rest test, finger opening).
        self.servos = ArmServos(sim)
        self.state = CabinetState.IDLE
        self.fault = ErrorCode.NONE
        self.fault_detail = 0
        self.q_sp = sim.data.ctrl[sim.arm_actuator_ids].copy()
        self.qd_sp = np.zeros(6)
        self.q_final = self.q_sp.copy()
        self._wp_t = np.zeros(0)
        self._wp_q = np.zeros((0, 6))
        self._t = 0.0
        self._ended = True
        self.motion_time = 0.0
        self.stuck_joint = -1
        self._free_damping = 0.0

    # ---- requests -----------------------------------------------------------------------------

    def handle(self, request: Request) -> Reply:
        """Execute one request and return the reply (a Nak when it is refused)."""
        if isinstance(request, Ping):
            return VersionInfo(VERSION, self.config.firmware, 6, self.config.watchdog_timeout, self.config.name)
        if isinstance(request, Heartbeat):
            return HeartbeatAck(int(self.state))
        if isinstance(request, ReadJoints):
            return Joints(tuple(float(v) for v in self.sim.arm_qpos))
        if isinstance(request, ReadStatus):
            return self.status()
        if isinstance(request, ReadGripper):
            return GripperWidth(self.gripper_width())
        if isinstance(request, Stop):
            self.brake()
            return Ack()
        if isinstance(request, ClearFault):
            self.fault, self.fault_detail = ErrorCode.NONE, 0
            self.state = CabinetState.MOVING if self.trajectory_active else CabinetState.IDLE
            return Ack()
        if self.fault != ErrorCode.NONE:
            return Nak(ErrorCode.FAULT_ACTIVE, int(self.fault))
        if isinstance(request, MoveJoints):
            return self._move(request)
        if isinstance(request, StreamWaypoints):
            return self._stream(request)
        if isinstance(request, Gripper):
            return self._gripper(request)
        return Nak(ErrorCode.UNKNOWN_COMMAND, 0)

    def _check_q(self, q: Sequence[float]) -> Nak | None:
        if len(q) != 6:
            return Nak(ErrorCode.BAD_PAYLOAD, len(q))
        arr = np.asarray(q, dtype=float)
        bad = ~np.isfinite(arr) | (arr < self.q_min) | (arr > self.q_max)
        return Nak(ErrorCode.JOINT_LIMIT, int(np.argmax(bad))) if bad.any() else None

    def _move(self, request: MoveJoints) -> Reply:
        nak = self._check_q(request.q)
        if nak:
            return nak
        top = float(self.config.qd_max.min())
        if not 0 < request.speed <= top * (1 + 1e-6):
            return Nak(ErrorCode.SPEED_LIMIT, 0)
        qd_max = np.minimum(self.config.qd_max, request.speed)
        plan = self._plan(np.asarray(request.q, dtype=float), qd_max)
        # refuse before sampling: the samples of a move at 1 urad/s would not fit in memory
        if plan.duration > MAX_MOVE_DURATION:
            return Nak(ErrorCode.DURATION_LIMIT, round(MAX_MOVE_DURATION / DURATION_DETAIL_UNIT))
        times, points = plan.sample(self.dt)
        self._start(times, points, ended=True)
        return MoveAccepted(plan.duration)

    def _stream(self, request: StreamWaypoints) -> Reply:
        times = np.asarray(request.times, dtype=float)
        for q in request.points:
            nak = self._check_q(q)
            if nak:
                return nak
        points = np.asarray(request.points, dtype=float)
        if not request.start and (self._ended or not len(self._wp_t)):
            return Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.NOT_STARTED)  # an append, no open trajectory
        queued = 0 if request.start else self.queued
        if queued + len(times) > QUEUE_CAPACITY:
            return Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.QUEUE_FULL)
        if request.start:
            t_all, q_all = times, points
            if np.abs(points[0] - self.q_sp).max() > MAX_START_JUMP:
                return Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.START_TOO_FAR)
        else:
            t_all = np.concatenate([[self._wp_t[-1]], times])
            q_all = np.vstack([self._wp_q[-1], points])
        if (np.diff(t_all) <= 0).any():
            return Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.TIMES_NOT_INCREASING)
        steps = np.abs(np.diff(q_all, axis=0))
        dts = np.diff(t_all)[:, None]
        # speed between waypoints, allowing for the 1 urad / 1 ms rounding of the wire fields
        allowed = self.config.qd_max * (1.01 * dts + 1e-3) + 4e-6
        if (steps > allowed).any():
            return Nak(ErrorCode.SPEED_LIMIT, int(np.argwhere(steps > allowed)[0][1]))
        if request.start:
            self._start(times, points, ended=request.end)
        else:
            # forget the waypoints already passed (all but the one the setpoint leaves from): a long
            # stream then costs the queue's memory, not its whole history
            keep = max(0, int(np.searchsorted(self._wp_t, self._t, side="right")) - 1)
            self._wp_t = np.concatenate([self._wp_t[keep:], times])
            self._wp_q = np.vstack([self._wp_q[keep:], points])
            self._ended = request.end
            self.state = CabinetState.MOVING
            self.q_final = self._wp_q[-1].copy()  # STATUS's target: the last waypoint queued
        return QueueState(self.queued, float(self._wp_t[-1]))

    def _gripper(self, request: Gripper) -> Reply:
        servos = self.servos
        if not servos.has_gripper:
            return Nak(ErrorCode.UNKNOWN_COMMAND, 0)
        force = request.force
        if not 0.0 <= request.width <= servos.max_opening or not (
            np.isnan(force) or 0 < force <= self.config.gripper_max_force
        ):
            return Nak(ErrorCode.GRIPPER_LIMIT, 0)
        servos.command_gripper(request.width, None if np.isnan(force) else force)
        return Ack()

    # ---- motion -------------------------------------------------------------------------------

    @property
    def trajectory_active(self) -> bool:
        """Whether the setpoint is still following queued waypoints (or waiting for more)."""
        return bool(len(self._wp_t)) and (not self._ended or self._t < self._wp_t[-1])

    @property
    def waiting_for_waypoints(self) -> bool:
        """Whether the trajectory has reached its last queued waypoint before the host sent its END (an
        underrun: the setpoint holds there until more come)."""
        return bool(len(self._wp_t)) and not self._ended and self._t >= self._wp_t[-1]

    @property
    def queued(self) -> int:
        """Waypoints not yet reached."""
        return int(np.count_nonzero(self._wp_t > self._t)) if len(self._wp_t) else 0

    def _start(self, times: np.ndarray, points: np.ndarray, *, ended: bool) -> None:
        self._wp_t = np.asarray(times, dtype=float) - float(times[0])
        self._wp_q = np.asarray(points, dtype=float)
        self._t = 0.0
        self._ended = ended
        self.q_final = self._wp_q[-1].copy()
        if self.fault == ErrorCode.NONE:
            self.state = CabinetState.MOVING

    def _plan(self, target: np.ndarray | None = None, qd_max: np.ndarray | None = None) -> _BlendedMove:
        """Brake the running motion along its path, then (with a ``target``) move straight to it.

        The plan starts from the current setpoint and setpoint velocity, so a new command never
        steps the velocity; the brake and the move stay within ``config.qdd_max`` [rad/s^2], the
        move within ``qd_max`` (6,) [rad/s].
        """
        a_max = self.config.qdd_max
        v0 = self.qd_sp.copy()
        t_brake = float((np.abs(v0) / a_max).max())
        decel = v0 / t_brake if t_brake > 1e-9 else np.zeros(6)
        t_brake = t_brake if t_brake > 1e-9 else 0.0
        q_stop = self.q_sp + 0.5 * v0 * t_brake
        delta = np.zeros(6) if target is None else target - q_stop
        moving = np.abs(delta) > 1e-12
        profile = None
        if moving.any():
            # s in [0, 1]: joint j moves delta_j * s (as twin.control.trajectory.plan_joint_move)
            span = np.abs(delta[moving])
            v_s = float(np.min(np.asarray(qd_max, dtype=float)[moving] / span))
            a_s = float(np.min(a_max[moving] / span))
            profile = Trapezoid.plan(1.0, v_s, a_s)
        return _BlendedMove(self.q_sp.copy(), v0, decel, t_brake, q_stop, delta, profile)

    def brake(self) -> None:
        """Stop along the path: decelerate from the current setpoint velocity within the acceleration limits."""
        times, points = self._plan().sample(self.dt)
        self._start(times, points, ended=True)

    def trip(self, code: ErrorCode, detail: int = 0, *, hold_measured: bool = False) -> None:
        """Latch a fault and stop the arm (braking along the path, or holding where it is)."""
        self.fault, self.fault_detail = code, detail
        self.state = CabinetState.FAULT
        if hold_measured:
            self.q_sp = self.sim.arm_qpos
            self.qd_sp[:] = 0.0
            self._start(np.zeros(1), self.q_sp[None, :].copy(), ended=True)
        else:
            self.brake()

    def step(self, n: int = 1) -> None:
        """Advance the setpoint and the physics ``n`` timesteps, watching the following error."""
        sim = self.sim
        for _ in range(n):
            qd_prev = self.qd_sp.copy()
            if len(self._wp_t):
                t_next = self._t + self.dt
                if not self._ended:
                    t_next = min(t_next, self._wp_t[-1])  # underrun: hold at the last waypoint
                q_next = self._setpoint_at(t_next)
                self.qd_sp = (q_next - self.q_sp) / self.dt
                self.q_sp = q_next
                self._t = t_next
                self.motion_time += self.dt
                if self._ended and self._t >= self._wp_t[-1]:
                    self.qd_sp[:] = 0.0
                    self._wp_t, self._wp_q = np.zeros(0), np.zeros((0, 6))
                    if self.state == CabinetState.MOVING:
                        self.state = CabinetState.IDLE
            sim.data.ctrl[sim.arm_actuator_ids] = self._servo_command(qd_prev)
            self.servos.advance_gripper(self.dt)
            sim.step()
            error = np.abs(sim.arm_qpos - self.q_sp)
            if error.max() > self.config.following_error and self.fault == ErrorCode.NONE:
                self.trip(ErrorCode.JOINT_STUCK, int(error.argmax()), hold_measured=True)

    def _setpoint_at(self, t: float) -> np.ndarray:
        """The waypoints interpolated linearly at ``t`` [s], held before the first and after the last.

        One binary search and one row blend: O(log n) for a long move, where np.interp per joint would
        copy every strided column on every step.
        """
        wp_t, wp_q = self._wp_t, self._wp_q
        i = int(np.searchsorted(wp_t, t, side="right"))
        if i <= 0:
            return wp_q[0].copy()
        if i >= len(wp_t):
            return wp_q[-1].copy()
        w = (t - wp_t[i - 1]) / (wp_t[i] - wp_t[i - 1])
        return wp_q[i - 1] + w * (wp_q[i] - wp_q[i - 1])

    def _servo_command(self, qd_prev: np.ndarray) -> np.ndarray:
        """The arm servo command (6,) [rad] for the new setpoint: plain while the setpoint rests, with the
        velocity and acceleration feed-forward (finite differences of the setpoints) while it moves."""
        if not self.qd_sp.any() and not qd_prev.any():
            return self.q_sp.copy()
        qdd = (self.qd_sp - qd_prev) / self.dt
        return self.servos.command(self.q_sp, self.qd_sp, qdd)

    def at_rest(self) -> bool:
        """Arm joints and fingers below the servo model's rest speeds (twin.sim.servo.ArmServos.at_rest)."""
        return self.servos.at_rest()

    def gripper_width(self) -> float:
        """Measured finger opening [m] (0 without a gripper)."""
        return self.servos.gripper_opening()

    def status(self) -> CabinetStatus:
        """The STATUS reply."""
        state = self.state
        if state == CabinetState.IDLE and not self.at_rest():
            state = CabinetState.SETTLING
        return CabinetStatus(
            int(state),
            int(self.fault),
            self.fault_detail,
            tuple(float(v) for v in self.sim.arm_qpos),
            tuple(float(v) for v in self.q_final),
            self.gripper_width(),
            self.servos.grip_force,
            float(self.sim.data.time),
        )

    def block_joint(self, joint: int) -> None:
        """Fault injection: ``joint`` seizes (a huge viscous drag), so it stops following its setpoint."""
        dof = self.sim.arm_dof_adr[joint]
        if self.stuck_joint < 0:
            self._free_damping = float(self.sim.model.dof_damping[dof])
        self.stuck_joint = joint
        self.sim.model.dof_damping[dof] = SEIZED_JOINT_DAMPING

    def unblock_joint(self) -> None:
        """Undo :meth:`block_joint` (the repair)."""
        if self.stuck_joint >= 0:
            self.sim.model.dof_damping[self.sim.arm_dof_adr[self.stuck_joint]] = self._free_damping
            self.stuck_joint = -1
