"""The Controller interface: one arm + gripper API for every backend, with the safety layer built in.

Shaped like LeRobot's ``Robot``: ``connect`` / ``disconnect`` (or a ``with`` block), ``read_joints``,
``move_joints`` that returns what was actually sent after clamping, ``wait_until_reached``, gripper
``open_gripper`` / ``close_gripper``, ``stop``, ``home``, ``status``. Everything above this interface is
the same for the simulated and the real cell; the backend is picked by name from :data:`BACKENDS`
(``make_controller("sim")``, ``--backend serial``), and what differs between backends for the commands that
build them is declared by the backend class (:attr:`Controller.connects_by_port`,
:attr:`Controller.command_defaults`, :meth:`Controller.on_sim_cell`), never decided by its name.

A backend subclasses :class:`Controller` and implements the protected ``_`` methods only. The public
methods validate every command first (:mod:`twin.control.safety`) so no backend ever receives an
invalid one: joint vectors must be 6 finite values inside the joint limits, trajectories must stay
inside the joint limits and the TCP workspace box and may not jump more than ``max_step`` between
samples, speeds and gripper forces must be in range. A refused command raises
:class:`~twin.errors.SafetyLimitError` (quantity, value, allowed range) and the arm does not move.

Units: joint angles [rad] as numpy arrays (6,), gripper opening [m] between the fingers, force [N]
per finger, times [s], poses 4x4 ``T_base_tcp``. No MuJoCo types cross this interface.
"""

from __future__ import annotations

import contextlib
import inspect
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import numpy.typing as npt

from twin.control import safety
from twin.control.backends import BACKENDS, load_target  # the registry lives in a light module (cheap CLI start)
from twin.control.kinematics import tcp_pose
from twin.control.safety import MotionLimits
from twin.control.trajectory import JointTrajectory, plan_joint_move
from twin.errors import ConfigError, MotionError, NotConnectedError, SafetyLimitError

#: How often the default :meth:`Controller.wait_until_clock` reads the clock [s of wall time].
CLOCK_POLL_PERIOD = 0.005

if TYPE_CHECKING:
    from twin.sim.cell import SimCell


@dataclass(frozen=True)
class SentMotion:
    """What :meth:`Controller.move_joints` actually sent to the backend.

    Attributes:
        trajectory: The joint trajectory after validation and clamping (its samples are what the
            backend executes, one per ``command_period``).
        speed: The speed fraction used, after clamping to (0, 1].
        clamped: Human-readable notes of every clamp applied (empty when the command was sent as given).
    """

    trajectory: JointTrajectory
    speed: float
    clamped: tuple[str, ...] = ()

    @property
    def target(self) -> np.ndarray:
        """Final joint angles (6,) [rad]."""
        return self.trajectory.end

    @property
    def duration(self) -> float:
        """Planned duration [s]."""
        return self.trajectory.duration


@dataclass(frozen=True)
class SimCellDrive:
    """A backend driving the simulated cell, as :meth:`Controller.on_sim_cell` sets it up.

    Attributes:
        controller: The controller (not yet connected).
        lock: Held by whoever reads the simulation while another thread steps it (e.g. an emulated
            cabinet's physics thread): give it to the SimCamera. None when the caller's thread steps it.
    """

    controller: Controller
    lock: threading.RLock | threading.Lock | None = None


@dataclass(frozen=True)
class ControllerStatus:
    """A snapshot of the controller.

    Attributes:
        backend: The backend name.
        connected: Whether the controller is connected.
        moving: Whether a trajectory is being executed.
        joints: Measured joint angles (6,) [rad], None when not connected.
        gripper_opening: Measured finger opening [m], None when not connected.
        time: The backend's clock [s] (simulated time for the simulation).
        errors: Refused commands and backend faults since connect, oldest first.
    """

    backend: str
    connected: bool
    moving: bool
    joints: np.ndarray | None
    gripper_opening: float | None
    time: float
    errors: tuple[str, ...] = field(default_factory=tuple)


class Controller(ABC):
    """An arm + gripper behind the safety layer. Subclasses implement the ``_`` methods.

    Args:
        limits: The limits the safety layer enforces (UR5e defaults).
    """

    #: Registry name of the backend (set by each subclass).
    name: str = "abstract"
    #: How many error messages :meth:`status` keeps.
    MAX_ERRORS = 50
    #: The backend drives a real arm through a port it is given as the ``port`` setting (a serial device or
    #: URL): `twin run --camera realsense --port DEV` builds it so. False: it cannot drive a real cell.
    connects_by_port: ClassVar[bool] = False
    #: Settings a one-off command (`twin move`) gives this backend unless ``--set`` says otherwise (e.g. the
    #: simulated arm's execution log, from which the command reports the tracking error).
    command_defaults: ClassVar[Mapping[str, object]] = {}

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
        """This backend set up to drive the simulated cell ``sim`` (a sorting episode, `twin run --camera sim`).

        Args:
            sim: The simulated cell whose arm the controller moves.
            stack: Takes whatever must live as long as the episode (an emulated cabinet, its thread).
            seed: Seed of anything random in the set-up (the faults of an emulated link).
            time_scale: Simulated seconds per wall second of a cabinet that runs on its own clock.
            faults: Link faults to inject (twin.control.protocol.faults.Fault), for backends with a link.

        Raises:
            ConfigError: This backend cannot drive the simulated cell, or not with these options.
        """
        raise ConfigError(f"the {cls.name} backend cannot drive the simulated cell")

    def __init__(self, limits: MotionLimits | None = None):
        if limits is not None and not isinstance(limits, MotionLimits):
            raise ConfigError(f"limits must be a MotionLimits, got {type(limits).__name__}")
        self.limits = limits or MotionLimits()
        self._connected = False
        self._errors: list[str] = []

    # ---- the backend's part -------------------------------------------------------------------

    @abstractmethod
    def _connect(self) -> None:
        """Open the connection to the arm (port, simulation) and make it ready to move.

        Called once by :meth:`connect`; the arm must hold its current position afterwards.

        Raises:
            MotionError: (or a subclass) the arm cannot be reached or is in a fault state.
        """

    @abstractmethod
    def _disconnect(self) -> None:
        """Bring the arm to rest and release the connection. Must not raise if already half closed."""

    @abstractmethod
    def _read_joints(self) -> np.ndarray:
        """Measured joint angles (6,) [rad], float64, in the model's joint order (shoulder pan first)."""

    def _quantize(self, times: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Times [s] and positions [rad] as the backend's wire will carry them (default: unchanged).

        The safety layer checks the limits on this rounded version, so what arrives is what was checked.
        """
        return times, positions

    @abstractmethod
    def _execute(self, trajectory: JointTrajectory) -> None:
        """Start executing a validated trajectory; may return before the motion ends.

        Args:
            trajectory: Samples every ``limits.command_period`` [s], starting within ``max_step`` of the
                current joints, with positions [rad], velocities [rad/s] and accelerations [rad/s^2]
                all inside the limits. Sample times are relative to the start of execution.
        """

    @abstractmethod
    def _is_moving(self) -> bool:
        """Whether a trajectory is still being executed (commanded motion not finished)."""

    @abstractmethod
    def _wait_until_reached(self, timeout: float, tolerance: float, settled: bool) -> bool:
        """Block until the trajectory has ended and the measured joints are within ``tolerance`` [rad]
        of its last sample (and, if ``settled``, the arm and the gripper have come to rest), or ``timeout``
        [s] of the backend's clock passed.

        Returns:
            True when reached, False on timeout.
        """

    @abstractmethod
    def _stop(self) -> None:
        """Abandon the current trajectory and brake to rest along the path, within ``limits.stop_time`` [s]
        of commanded deceleration (at most ``qdd_max``). Returns once braking has been commanded.
        Must work while moving and at rest (no-op then)."""

    @abstractmethod
    def _set_gripper(self, opening: float, force: float) -> None:
        """Command the fingers towards ``opening`` [m] (0 = closed) with at most ``force`` [N] per finger.

        Validated: 0 <= opening <= gripper_max_opening, 0 < force <= gripper_rated_force. Non-blocking.
        """

    @abstractmethod
    def _read_gripper(self) -> float:
        """Measured finger opening [m]."""

    @abstractmethod
    def _clock(self) -> float:
        """The backend's clock [s] (simulated time in simulation, monotonic wall time on hardware)."""

    def _faults(self) -> tuple[str, ...]:
        """Faults the backend reports right now (empty when healthy). Override on hardware."""
        return ()

    def _wait_until_clock(self, t: float) -> None:
        """Return once the backend's clock reads ``t`` [s] (default: poll it; the arm goes on meanwhile)."""
        while (left := t - self._clock()) > 0:
            time.sleep(min(left, CLOCK_POLL_PERIOD))

    @property
    def clock_stands_while_idle(self) -> bool:
        """Whether the backend's clock stands still between calls (the synchronous simulation: simulated time
        passes only inside the waits), so that time the host spends computing does not show on it by
        itself. False for every backend with a clock of its own (hardware, emulated cabinets, real time)."""
        return False

    # ---- connection ---------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        """Whether :meth:`connect` succeeded and :meth:`disconnect` has not been called since."""
        return self._connected

    def connect(self) -> None:
        """Connect to the arm. Raises MotionError if it is already connected."""
        if self._connected:
            raise MotionError(f"the {self.name} controller is already connected")
        self._connect()
        self._connected = True
        self._errors.clear()

    def disconnect(self) -> None:
        """Stop any motion and disconnect (no-op when not connected)."""
        if not self._connected:
            return
        try:
            if self._is_moving():
                self._stop()
        finally:
            self._disconnect()
            self._connected = False

    def __enter__(self) -> Controller:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def _require_connected(self, command: str) -> None:
        if not self._connected:
            raise NotConnectedError(f"{command}: the {self.name} controller is not connected; call connect() first")

    def _refuse(self, error: SafetyLimitError) -> SafetyLimitError:
        self._errors.append(str(error))
        del self._errors[: -self.MAX_ERRORS]
        return error

    # ---- reading ------------------------------------------------------------------------------

    def read_joints(self) -> np.ndarray:
        """Measured joint angles (6,) [rad]. Raises NotConnectedError when not connected."""
        self._require_connected("read_joints")
        return np.asarray(self._read_joints(), dtype=float).copy()

    def read_tcp_pose(self) -> np.ndarray:
        """TCP pose T_base_tcp (4x4) from the measured joints (UR5e forward kinematics)."""
        return tcp_pose(self.read_joints())

    def read_gripper(self) -> float:
        """Measured finger opening [m]."""
        self._require_connected("read_gripper")
        return float(self._read_gripper())

    def status(self) -> ControllerStatus:
        """Connection, motion, measured state and the errors since connect (never raises)."""
        if not self._connected:
            return ControllerStatus(self.name, False, False, None, None, 0.0, tuple(self._errors))
        return ControllerStatus(
            self.name,
            True,
            bool(self._is_moving()),
            self.read_joints(),
            self.read_gripper(),
            float(self._clock()),
            tuple(self._errors) + tuple(self._faults()),
        )

    # ---- motion -------------------------------------------------------------------------------

    def move_joints(self, target: JointTrajectory | npt.ArrayLike, *, speed: float = 1.0) -> SentMotion:
        """Move to joint angles or along a joint trajectory, after the safety checks. Non-blocking.

        Args:
            target: Either joint angles (6,) [rad] - a straight joint-space move with a trapezoidal
                profile is planned from the measured joints - or a :class:`JointTrajectory`, which must
                start at the measured joints (within ``max_step``); it is resampled onto the command
                period and, if it is faster than the limits allow at ``speed``, slowed down uniformly.
            speed: Fraction (0, 1] of the velocity limits (accelerations scale with its square);
                values above 1 are clamped to 1.

        Returns:
            What was sent, after clamping, with a note for every clamp.

        Raises:
            NotConnectedError: Not connected.
            SafetyLimitError: Wrong length, NaN/inf, a joint outside its limits, a TCP outside the
                workspace box, a jump above ``max_step``, a speed <= 0. Nothing is sent then.
            MotionError: A previous motion is still running (call wait_until_reached or stop first).
        """
        self._require_connected("move_joints")
        if self._is_moving():
            raise MotionError("the arm is still moving; call wait_until_reached() or stop() before a new move")
        lim = self.limits
        try:
            speed, speed_clamped = safety.check_speed(speed)
            clamped = [f"speed clamped to 1.0 (asked {speed})"] if speed_clamped else []
            q_now = self.read_joints()
            if isinstance(target, JointTrajectory):
                plan = target
            else:
                q_goal = safety.check_joint_vector(target, lim)
                plan = plan_joint_move(q_now, q_goal, lim.qd_max, lim.qdd_max, speed=speed, dt=lim.command_period)
            # checked on what the backend receives: on the command grid, rounded as its wire rounds
            sent, factor = safety.checked_trajectory(
                plan.times, plan.positions, plan.velocities, plan.accelerations, q_now, lim, speed, self._quantize
            )
            if factor > 1.0:
                clamped.append(f"trajectory slowed {factor:.3f}x to respect the velocity/acceleration limits")
        except SafetyLimitError as exc:
            raise self._refuse(exc) from None
        traj = JointTrajectory(*sent)
        self._execute(traj)
        return SentMotion(traj, speed, tuple(clamped))

    def wait_until_reached(self, timeout: float = 10.0, *, tolerance: float = 1e-3, settled: bool = True) -> bool:
        """Block until the last motion has ended and the arm is within ``tolerance`` [rad] of its target.

        Args:
            timeout: Longest wait [s] on the backend's clock (simulated time for the simulation).
            tolerance: Largest remaining joint error [rad] that counts as reached.
            settled: Also wait for the arm and the fingers to come to rest. False: within ``tolerance``
                once the trajectory has ended is enough (the servos may still be taking up the last of it;
                where nothing needs the arm still, such as letting a part go over a bin).

        Returns:
            True when reached, False when the timeout passed first.
        """
        self._require_connected("wait_until_reached")
        try:
            timeout = safety._as_float(timeout, "timeout [s]", (0.0, np.inf))
            if timeout < 0:
                raise SafetyLimitError("timeout [s]", timeout, (0.0, float("inf")))
            tolerance = safety._as_float(tolerance, "reach tolerance [rad]", (0.0, safety.MAX_REACH_TOLERANCE))
            if not 0.0 < tolerance <= safety.MAX_REACH_TOLERANCE:
                raise SafetyLimitError("reach tolerance [rad]", tolerance, (0.0, safety.MAX_REACH_TOLERANCE))
        except SafetyLimitError as exc:
            raise self._refuse(exc) from None
        return bool(self._wait_until_reached(timeout, tolerance, bool(settled)))

    def wait_until_clock(self, t: float) -> None:
        """Let the backend's clock reach ``t`` [s] while the current motion (if any) goes on; returns at once
        when it already has. How a loop waits for a point of a running trajectory (take a frame as the arm
        leaves the camera's view) or for a result computed meanwhile."""
        self._require_connected("wait_until_clock")
        try:
            t = safety._as_float(t, "clock time [s]", (0.0, np.inf))
        except SafetyLimitError as exc:
            raise self._refuse(exc) from None
        self._wait_until_clock(t)

    def stop(self) -> None:
        """Abandon the current motion and brake to rest (within ``limits.stop_time`` of deceleration)."""
        self._require_connected("stop")
        self._stop()

    def home(self, *, speed: float = 1.0) -> SentMotion:
        """Joint-space move to ``limits.home`` (non-blocking; see move_joints)."""
        return self.move_joints(self.limits.home, speed=speed)

    # ---- gripper ------------------------------------------------------------------------------

    def open_gripper(self, opening: float | None = None, *, force: float | None = None) -> float:
        """Open the fingers to ``opening`` [m] (fully when None) with at most ``force`` [N] (rated when None).

        Returns:
            The commanded opening [m]. Raises SafetyLimitError outside [0, gripper_max_opening].
        """
        self._require_connected("open_gripper")
        lim = self.limits
        try:
            w = lim.gripper_max_opening if opening is None else safety.check_gripper_opening(opening, lim)
            f = lim.gripper_rated_force if force is None else safety.check_gripper_force(force, lim)
        except SafetyLimitError as exc:
            raise self._refuse(exc) from None
        self._set_gripper(w, f)
        return w

    def close_gripper(self, force: float) -> float:
        """Close the fingers with a squeeze force of ``force`` [N] per finger (they stop on the part).

        Returns:
            The commanded force [N]. Raises SafetyLimitError outside (0, gripper_rated_force].
        """
        self._require_connected("close_gripper")
        try:
            f = safety.check_gripper_force(force, self.limits)
        except SafetyLimitError as exc:
            raise self._refuse(exc) from None
        self._set_gripper(0.0, f)
        return f


# ---- the backend registry ---------------------------------------------------------------------


def register_backend(name: str, target: str | type[Controller]) -> None:
    """Add a backend: ``target`` is ``"package.module:ClassName"`` (imported when first made) or the class.

    Every command that takes ``--backend`` builds it from here; what it needs (a simulated cell, a port) is
    what its class declares.
    """
    if isinstance(target, type):
        if not issubclass(target, Controller):
            raise ConfigError(f"backend {name!r} must be a Controller subclass, got {target!r}")
    elif not isinstance(target, str) or target.count(":") != 1:
        raise ConfigError(f"backend target must look like 'package.module:ClassName', got {target!r}")
    BACKENDS[name] = target


def backend_class(name: str) -> type[Controller]:
    """The Controller subclass registered as ``name``.

    Raises:
        ConfigError: Unknown name (the message lists the registered ones) or a target that does not load.
    """
    if name not in BACKENDS:
        raise ConfigError(f"unknown controller backend {name!r}; choose one of: {', '.join(sorted(BACKENDS))}")
    try:
        cls = load_target(BACKENDS[name], "backend")
    except (ImportError, AttributeError, ValueError) as exc:
        raise ConfigError(f"controller backend {name!r} ({BACKENDS[name]}) cannot be loaded: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ConfigError(f"controller backend {name!r} ({BACKENDS[name]}) is not a Controller subclass")
    return cls


def make_controller(name: str, **config: object) -> Controller:
    """Construct the backend ``name`` with keyword settings ``config`` (not yet connected).

    Raises:
        ConfigError: Unknown backend (lists the names) or an unknown setting (lists the accepted ones).
    """
    cls = backend_class(name)
    params = inspect.signature(cls.__init__).parameters
    accepted = [p for p in params if p != "self" and params[p].kind is not inspect.Parameter.VAR_KEYWORD]
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(config) - set(accepted))
        if unknown:
            raise ConfigError(
                f"unknown setting(s) {', '.join(unknown)} for the {name!r} backend; accepted: {', '.join(accepted)}"
            )
    return cls(**config)  # type: ignore[arg-type]  # the settings were checked against cls.__init__ above
