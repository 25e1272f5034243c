"""The simulated backend: the Controller interface on a MuJoCo :class:`twin.sim.cell.SimCell`.

The arm moves only through its position servos, in physics (qpos is never written to move it). At
every physics step the trajectory is sampled at the simulated time and commanded through the servo
model twin.sim.servo.ArmServos (the virtual cabinet's too): velocity and acceleration feed-forward,

    ctrl = q_des + (kv / kp) * qd_des + (M(q) qdd_des + b * qd_des + Coriolis) / kp

without which the 0.2 s lag of the kp 2000 / kv 400 servos would put the TCP centimetres behind the
plan. Gravity of the arm and gripper is compensated in the model; a held part is not, so the backend
adds the integral term of a cabinet's PID servo (time ``INTEGRAL_TIME``, clamped to ``INTEGRAL_LIMIT``)
on top of the command, which removes the payload sag. A trajectory's samples at the step times and their
velocity terms are computed once for all its steps; only the state-dependent terms are computed per step
(the same numbers as step by step, in about half the Python time).

The gripper is a force-limited position servo on the sum of both finger slides: the squeeze force is
set per command through ``model.actuator_forcerange``, contacts with parts are physical.

Two clocks: by default the simulation is synchronous - simulated time advances only inside
``wait_until_reached`` and ``advance``, as fast as the CPU allows. With ``realtime=True`` a background
thread steps the physics paced to the wall clock (times ``pace``), like a real cabinet.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.control.controller import Controller, SimCellDrive
from twin.control.safety import MotionLimits
from twin.control.trajectory import JointTrajectory, stop_profile
from twin.errors import ConfigError, MotionError, NotConnectedError
from twin.sim.cell import SimCell
from twin.sim.servo import ArmServos, index_or_slice

#: Integral time [s] of the servo's I term (PID with Ki = kp / INTEGRAL_TIME; stable for
#: INTEGRAL_TIME > M / kv, a few milliseconds here) and its anti-windup clamp [rad].
INTEGRAL_TIME = 0.2
INTEGRAL_LIMIT = 0.01
#: Lag [s] behind the wall clock after which the real-time loop re-anchors instead of catching up.
MAX_REALTIME_LAG = 0.02
#: Physics steps between integral updates while the arm holds still.
HOLD_CHUNK = 5
#: Physics time between the checks of wait_until_reached when no trajectory runs [s].
CHECK_PERIOD = 0.01


@dataclass
class _Setpoints:
    """A running trajectory sampled at the simulated times ``t`` (M,) [s since its start] before each of the
    physics steps to its end: positions (M, 6) [rad], servo lead and damping terms
    (twin.sim.servo.ArmServos.velocity_terms), accelerations (M, 6) [rad/s^2]; ``next``: the next step's row."""

    t: np.ndarray
    q: np.ndarray
    lead_qd: np.ndarray
    damping_qd: np.ndarray
    qdd: np.ndarray
    next: int = 0


@dataclass(frozen=True)
class ExecutionLog:
    """What the simulated arm was told and did, one row per physics step.

    Attributes:
        times: Simulated time (N,) [s].
        q_desired: Trajectory sample (N, 6) [rad] (the target, not the feed-forward servo command).
        q_measured: Joint angles (N, 6) [rad] after the step.
    """

    times: np.ndarray
    q_desired: np.ndarray
    q_measured: np.ndarray


class SimController(Controller):
    """The simulated arm + gripper.

    Args:
        sim: The cell to drive; when None, one is built on connect with ``parts`` and ``seed``.
        parts: Part classes of the cell built on connect.
        seed: Seed of the part drop poses of that cell (twin.sim.cell.SimCell.build; needed with ``parts``).
        realtime: Step the physics in a background thread paced to the wall clock.
        pace: Simulated seconds per wall second in real-time mode (1 = real time).
        feedforward: Feed velocity and acceleration forward through the servos (off only to show why).
        record: Keep an :class:`ExecutionLog` of every physics step while a trajectory runs.
        sleep: Let bodies at rest sleep (MuJoCo's island sleeping, mjENBL_SLEEP) while connected: parts
            lying untouched cost nothing until the gripper or another body wakes them; about ten times
            less CPU per step with 12 resting parts. Restored on disconnect.
        limits: Safety limits (UR5e defaults; the home pose is taken from the cell's keyframe).
    """

    name = "sim"
    connects_by_port = False  # the simulated arm only
    command_defaults = {"record": True}  # `twin move` reports the tracking error from the execution log

    @classmethod
    def on_sim_cell(
        cls,
        sim: SimCell,
        stack: contextlib.ExitStack,
        *,
        seed: np.random.SeedSequence | int | None = None,
        time_scale: float = 1.0,
        faults: Sequence = (),
    ) -> SimCellDrive:
        """The simulated arm of ``sim`` itself, stepped in the caller's thread (no lock), bodies at rest
        asleep. ``time_scale`` does not apply (the physics runs as fast as the loop asks); ``faults`` are
        link faults, which this backend has none of: refused."""
        if faults:
            raise ConfigError(f"link faults need a backend with a link (serial); the {cls.name} backend has none")
        return SimCellDrive(cls(sim=sim, sleep=True), None)

    def __init__(
        self,
        sim: SimCell | None = None,
        *,
        parts: Sequence[str] = (),
        seed: int | None = None,
        realtime: bool = False,
        pace: float = 1.0,
        feedforward: bool = True,
        record: bool = False,
        sleep: bool = False,
        limits: MotionLimits | None = None,
    ):
        super().__init__(limits)
        if sim is not None and not isinstance(sim, SimCell):
            raise ConfigError(f"sim must be a SimCell, got {type(sim).__name__}")
        if not (np.isfinite(pace) and pace > 0):
            raise ConfigError(f"pace must be a positive number of simulated seconds per wall second, got {pace!r}")
        self.sim = sim
        self._parts = tuple(parts)
        self._seed = seed
        self.realtime = bool(realtime)
        self.pace = float(pace)
        self.feedforward = bool(feedforward)
        self.record = bool(record)
        self.sleep = bool(sleep)
        self._saved_enableflags: int | None = None
        self._traj: JointTrajectory | None = None
        self._setpoints: _Setpoints | None = None
        self._t0 = 0.0
        self._hold = np.zeros(6)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._log: list[tuple[float, np.ndarray, np.ndarray]] = []

    @property
    def _sim(self) -> SimCell:
        """The cell driven (given, or built on connect)."""
        if self.sim is None:
            raise NotConnectedError(f"the {self.name} controller has no cell before connect(); call connect() first")
        return self.sim

    # ---- connection ---------------------------------------------------------------------------

    def _connect(self) -> None:
        if self.sim is None:
            self.sim = SimCell.build(list(self._parts), seed=self._seed)
        sim = self.sim
        m = sim.model
        if sim.grip_actuator_id < 0:
            raise MotionError("the cell has no gripper actuator; build it with the gripper attached")
        self._servos = ArmServos(sim)
        self._joints = index_or_slice(sim.arm_qpos_adr)
        self._actuators = index_or_slice(sim.arm_actuator_ids)
        # Hold where the arm is.
        self._hold = sim.arm_qpos
        self._integral = np.zeros(6)
        sim.data.ctrl[sim.arm_actuator_ids] = self._hold
        self._traj = self._setpoints = None
        self._log.clear()
        if self.sleep:
            self._saved_enableflags = int(m.opt.enableflags)
            m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        if self.realtime:
            self._running.set()
            self._thread = threading.Thread(target=self._realtime_loop, name="sim-controller", daemon=True)
            self._thread.start()

    def _disconnect(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            self._traj = None
            if self._saved_enableflags is not None:
                self._sim.model.opt.enableflags = self._saved_enableflags
                self._saved_enableflags = None

    # ---- state --------------------------------------------------------------------------------

    def _read_joints(self) -> np.ndarray:
        with self._lock:
            return self._sim.arm_qpos

    def _read_gripper(self) -> float:
        with self._lock:
            return self._servos.gripper_opening()

    def _clock(self) -> float:
        return float(self._sim.data.time)

    def _is_moving(self) -> bool:
        return self._traj is not None

    def execution_log(self) -> ExecutionLog:
        """The recorded steps since connect (``record=True``)."""
        with self._lock:
            if not self._log:
                return ExecutionLog(np.zeros(0), np.zeros((0, 6)), np.zeros((0, 6)))
            t, qd, qm = zip(*self._log, strict=True)
            return ExecutionLog(np.array(t), np.array(qd), np.array(qm))

    # ---- commands -----------------------------------------------------------------------------

    def _execute(self, trajectory: JointTrajectory) -> None:
        with self._lock:
            self._traj, self._setpoints = trajectory, None
            self._t0 = float(self._sim.data.time)

    def _stop(self) -> None:
        with self._lock:
            if self._traj is None:
                return
            q, qd, _ = self._traj.sample(self._sim.data.time - self._t0)
            self._traj = stop_profile(q, qd, self.limits.qdd_max, dt=self.limits.command_period)
            self._setpoints = None
            self._t0 = float(self._sim.data.time)

    def _set_gripper(self, opening: float, force: float) -> None:
        with self._lock:
            self._servos.command_gripper(opening, force)

    # ---- physics ------------------------------------------------------------------------------

    def _integrate(self, q_desired: np.ndarray, duration: float) -> None:
        """Advance the servo's integral term over ``duration`` [s] of error ``q_desired - q``."""
        error = q_desired - self._sim.data.qpos[self._sim.arm_qpos_adr]
        self._integral = np.clip(self._integral + error * (duration / INTEGRAL_TIME), -INTEGRAL_LIMIT, INTEGRAL_LIMIT)

    def _step(self, n: int) -> None:
        """Advance ``n`` physics steps, updating the servo commands while a trajectory runs."""
        sim = self._sim
        dt = sim.model.opt.timestep
        while n > 0 and self._traj is None:  # holding: integral updates in chunks
            k = min(n, HOLD_CHUNK)
            self._integrate(self._hold, k * dt)
            sim.data.ctrl[sim.arm_actuator_ids] = self._hold + self._integral
            self._servos.advance_gripper(k * dt)
            sim.step(k)
            n -= k
        while n > 0:
            if self._traj is not None:
                n -= self._follow(n)
                continue
            self._servos.advance_gripper(dt)
            self._integrate(self._hold, dt)
            sim.data.ctrl[sim.arm_actuator_ids] = self._hold + self._integral
            sim.step(1)
            n -= 1

    def _follow(self, n: int) -> int:
        """Up to ``n`` physics steps along the running trajectory, each one commanded with the trajectory's
        sample at the simulated time before it; returns the steps taken. The step on which the trajectory
        has ended commands its end pose, and the arm holds from then on.

        The samples of every step to the trajectory's end and their velocity terms are computed once
        (:meth:`_plan_setpoints`); only what depends on the state (the integral term, the mass matrix and the
        bias forces) is computed step by step.
        """
        sim, traj = self._sim, self._traj
        assert traj is not None
        d, dt, servos = sim.data, sim.model.opt.timestep, self._servos
        now = float(d.time) - self._t0
        plan = self._setpoints
        if plan is None or plan.next >= len(plan.t) or plan.t[plan.next] != now:
            plan = self._setpoints = self._plan_setpoints(traj)  # new, or the physics was stepped elsewhere
        k0 = plan.next
        running = min(n, len(plan.t) - k0)  # steps before the end (t < duration)
        qpos, ctrl = d.qpos, d.ctrl
        joints, actuators = self._joints, self._actuators
        if running == 0:  # the trajectory has ended: hold its end
            self._hold = traj.end.copy()
            self._traj = self._setpoints = None
            servos.advance_gripper(dt)
            ctrl[actuators] = self._hold + self._integral
            sim.step(1)
            self._log_step(traj)
            return 1
        q, lead_qd, damping_qd, qdd = plan.q, plan.lead_qd, plan.damping_qd, plan.qdd
        gain = dt / INTEGRAL_TIME
        integral = self._integral
        for k in range(k0, k0 + running):
            servos.advance_gripper(dt)
            integral = np.minimum(np.maximum(integral + (q[k] - qpos[joints]) * gain, -INTEGRAL_LIMIT), INTEGRAL_LIMIT)
            command = q[k] + integral
            if self.feedforward:
                command = servos.command_from_terms(command, lead_qd[k], damping_qd[k], qdd[k])
            ctrl[actuators] = command
            sim.step(1)
            self._log_step(traj)
        self._integral = integral
        plan.next = k0 + running
        return running

    def _plan_setpoints(self, traj: JointTrajectory) -> _Setpoints:
        """The samples of ``traj`` at the simulated time before each physics step from now to its end."""
        d, dt = self._sim.data, self._sim.model.opt.timestep
        steps = int(np.ceil((traj.duration - (float(d.time) - self._t0)) / dt)) + 1
        # the simulated times, accumulated as mj_step does it (the same floats as stepping gives)
        t = np.add.accumulate(np.concatenate([[float(d.time)], np.full(max(steps, 1) - 1, dt)])) - self._t0
        t = t[: int(np.searchsorted(t, traj.duration))]
        q, qd, qdd = traj.sample_many(t)
        lead_qd, damping_qd = self._servos.velocity_terms(qd)
        return _Setpoints(t, q, lead_qd, damping_qd, qdd)

    def _log_step(self, traj: JointTrajectory) -> None:
        """Record the step just taken (``record``): the plan at the time the measurement is taken, after the step."""
        if self.record:
            t = float(self._sim.data.time)
            self._log.append((t, traj.sample(t - self._t0)[0], self._sim.arm_qpos))

    def _steps(self, seconds: float) -> int:
        return max(1, round(seconds / self._sim.model.opt.timestep))

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` [s] of simulated time pass (synchronous mode), or wait that long (real-time mode)."""
        self._require_connected("advance")
        if self.realtime:
            time.sleep(seconds / self.pace)
            return
        with self._lock:
            self._step(self._steps(seconds))

    @property
    def clock_stands_while_idle(self) -> bool:
        return not self.realtime

    def _wait_until_clock(self, t: float) -> None:
        if self.realtime:
            super()._wait_until_clock(t)
            return
        with self._lock:
            left = t - float(self._sim.data.time)
            if left > 0:  # whole physics steps, the clock at or just past t
                self._step(int(np.ceil(left / self._sim.model.opt.timestep - 1e-9)))

    def _reached(self, tolerance: float, settled: bool) -> bool:
        return (
            self._traj is None
            and np.abs(self._sim.arm_qpos - self._hold).max() < tolerance
            and (not settled or self._servos.at_rest())
        )

    def _wait_until_reached(self, timeout: float, tolerance: float, settled: bool) -> bool:
        if self.realtime:
            deadline = time.monotonic() + timeout / self.pace
            while time.monotonic() < deadline:
                with self._lock:
                    if self._reached(tolerance, settled):
                        return True
                time.sleep(0.005)
            with self._lock:
                return self._reached(tolerance, settled)
        with self._lock:
            t_end = self._sim.data.time + timeout
            chunk = self._steps(CHECK_PERIOD)
            while self._sim.data.time < t_end:
                if self._reached(tolerance, settled):
                    return True
                self._step(chunk)
            return self._reached(tolerance, settled)

    def _realtime_loop(self) -> None:
        chunk = self._steps(CHECK_PERIOD / 2)
        wall0, sim0 = time.monotonic(), float(self._sim.data.time)
        while self._running.is_set():
            with self._lock:
                self._step(chunk)
                ahead = (self._sim.data.time - sim0) / self.pace - (time.monotonic() - wall0)
            if ahead > 0:
                time.sleep(ahead)
            elif ahead < -MAX_REALTIME_LAG:  # fell behind (a busy CPU): carry on from now, never race to catch up
                wall0, sim0 = time.monotonic(), float(self._sim.data.time)
