"""The safety layer every controller backend shares: limits and the checks that enforce them.

Every command is checked here before any backend sees it; a check that fails raises
:class:`twin.errors.SafetyLimitError` naming the quantity, the offending value and the allowed range,
and the arm does not move. Two things are clamped instead of refused, and the clamp is reported:
a speed fraction above 1, and a trajectory faster than the velocity/acceleration limits (it is
slowed down uniformly in time).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from twin.control.kinematics import tcp_positions
from twin.errors import ConfigError, SafetyLimitError

N_JOINTS = 6
#: Joint ranges [rad] of the arm model (ur5e.xml: +-2 pi, the elbow +-pi).
UR5E_Q_MIN = np.array([-6.28319, -6.28319, -3.1415, -6.28319, -6.28319, -6.28319])
UR5E_Q_MAX = -UR5E_Q_MIN
#: UR5e datasheet: 180 deg/s on every joint.
UR5E_QD_MAX = np.full(N_JOINTS, np.pi)
#: Joint accelerations [rad/s^2]. UR publishes none; these are chosen so that the servos track within
#: millimetres (UR's own movej default is 1.4 rad/s^2); the light wrists get twice the big joints'.
UR5E_QDD_MAX = np.array([4.0, 4.0, 4.0, 8.0, 8.0, 8.0])
#: Home joint angles [rad] (the arm file's ``home`` keyframe).
UR5E_HOME = np.array([-np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box [m] in the base frame that the TCP must stay inside."""

    low: tuple[float, float, float] = (-0.45, -0.75, 0.0)
    high: tuple[float, float, float] = (0.95, 0.75, 1.1)

    def check(self, positions: npt.ArrayLike, what: str = "TCP") -> None:
        """Raise SafetyLimitError if any of ``positions`` (N, 3) [m] lies outside the box."""
        p = np.asarray(positions, dtype=float).reshape(-1, 3)
        low, high = np.asarray(self.low), np.asarray(self.high)
        bad = (p < low) | (p > high)
        if bad.any():
            i, axis = np.argwhere(bad)[0]
            raise SafetyLimitError(
                f"{what} {'xyz'[axis]} [m] (sample {i} of {len(p)})",
                round(float(p[i, axis]), 4),
                (float(low[axis]), float(high[axis])),
                "the workspace box",
            )


@dataclass(frozen=True)
class MotionLimits:
    """The limits the safety layer enforces.

    Attributes:
        q_min: Lower joint limits (6,) [rad].
        q_max: Upper joint limits (6,) [rad].
        qd_max: Joint speed limits (6,) [rad/s].
        qdd_max: Joint acceleration limits (6,) [rad/s^2].
        max_step: Largest change of any joint between two consecutive commanded samples, and between
            the current position and a trajectory's first sample [rad].
        workspace: Box the TCP must stay inside.
        gripper_max_opening: Widest finger opening [m].
        gripper_rated_force: Largest squeeze force per finger [N].
        command_period: Time between the samples sent to a backend [s].
        home: Home joint angles (6,) [rad].
    """

    q_min: np.ndarray = field(default_factory=lambda: UR5E_Q_MIN.copy())
    q_max: np.ndarray = field(default_factory=lambda: UR5E_Q_MAX.copy())
    qd_max: np.ndarray = field(default_factory=lambda: UR5E_QD_MAX.copy())
    qdd_max: np.ndarray = field(default_factory=lambda: UR5E_QDD_MAX.copy())
    max_step: float = 0.05
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    gripper_max_opening: float = 0.09
    gripper_rated_force: float = 60.0
    command_period: float = 0.008
    home: np.ndarray = field(default_factory=lambda: UR5E_HOME.copy())

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "qd_max", "qdd_max", "home"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (N_JOINTS,) or not np.isfinite(value).all():
                raise ConfigError(f"MotionLimits.{name} must be {N_JOINTS} finite numbers, got {value!r}")
            object.__setattr__(self, name, value)
        if (self.q_min >= self.q_max).any():
            raise ConfigError(f"MotionLimits.q_min {self.q_min} must be below q_max {self.q_max}")
        if (self.qd_max <= 0).any() or (self.qdd_max <= 0).any():
            raise ConfigError("MotionLimits.qd_max and qdd_max must be positive")
        for name in ("max_step", "gripper_max_opening", "gripper_rated_force", "command_period"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"MotionLimits.{name} must be a positive number, got {getattr(self, name)!r}")
        if self.command_period * self.qd_max.max() > self.max_step:
            raise ConfigError(
                f"command_period {self.command_period} s at qd_max {self.qd_max.max():.3f} rad/s exceeds "
                f"max_step {self.max_step} rad"
            )

    @property
    def stop_time(self) -> float:
        """Longest time [s] a stop from full speed takes to bring the commanded motion to rest."""
        return float((self.qd_max / self.qdd_max).max())


def check_joint_vector(q: npt.ArrayLike, limits: MotionLimits, what: str = "joint target") -> np.ndarray:
    """A joint vector (6,) [rad] as float array, refused unless it is 6 finite values inside the joint limits."""
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SafetyLimitError(f"{what}", repr(q), (N_JOINTS, N_JOINTS), "expected 6 joint angles [rad]") from exc
    if arr.ndim != 1 or arr.shape[0] != N_JOINTS:
        raise SafetyLimitError(f"{what} length", arr.size if arr.ndim == 1 else arr.shape, (N_JOINTS, N_JOINTS))
    check_joint_samples(arr[None, :], limits, what)
    return arr


def check_joint_samples(qs: np.ndarray, limits: MotionLimits, what: str = "trajectory") -> None:
    """Refuse (N, 6) joint samples [rad] with a non-finite value or a value outside the joint limits."""
    finite = np.isfinite(qs)
    if not finite.all():
        i, j = np.argwhere(~finite)[0]
        raise SafetyLimitError(
            f"{what} joint {j} [rad] (sample {i})", float(qs[i, j]), (float(limits.q_min[j]), float(limits.q_max[j]))
        )
    bad = (qs < limits.q_min) | (qs > limits.q_max)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise SafetyLimitError(
            f"{what} joint {j} [rad] (sample {i})",
            round(float(qs[i, j]), 5),
            (float(limits.q_min[j]), float(limits.q_max[j])),
        )


def check_steps(q_now: np.ndarray, qs: np.ndarray, limits: MotionLimits) -> None:
    """Refuse samples (N, 6) whose first sample is far from ``q_now`` or that jump between samples."""
    start = np.abs(qs[0] - q_now)
    if start.max() > limits.max_step:
        j = int(start.argmax())
        raise SafetyLimitError(
            f"step from the current position to the first sample, joint {j} [rad]",
            round(float(qs[0, j] - q_now[j]), 5),
            (-limits.max_step, limits.max_step),
            "start trajectories at the current joint angles",
        )
    if len(qs) > 1:
        steps = np.abs(np.diff(qs, axis=0))
        if steps.max() > limits.max_step:
            i, j = np.unravel_index(int(steps.argmax()), steps.shape)
            raise SafetyLimitError(
                f"step between samples {i} and {i + 1}, joint {j} [rad]",
                round(float(qs[i + 1, j] - qs[i, j]), 5),
                (-limits.max_step, limits.max_step),
            )


def check_workspace(qs: np.ndarray, limits: MotionLimits) -> None:
    """Refuse joint samples (N, 6) [rad] that put the TCP outside the workspace box."""
    limits.workspace.check(tcp_positions(qs))


def check_speed(speed: float) -> tuple[float, bool]:
    """A speed fraction in (0, 1]; above 1 it is clamped to 1 (returns (speed, clamped))."""
    try:
        s = float(speed)
    except (TypeError, ValueError) as exc:
        raise SafetyLimitError("speed fraction", repr(speed), (0.0, 1.0)) from exc
    if not np.isfinite(s) or s <= 0:
        raise SafetyLimitError("speed fraction", s, (0.0, 1.0), "must be above 0")
    return (1.0, True) if s > 1.0 else (s, False)


def check_gripper_opening(opening: float, limits: MotionLimits) -> float:
    """A finger opening [m] in [0, gripper_max_opening], refused otherwise."""
    w = _as_float(opening, "gripper opening [m]", (0.0, limits.gripper_max_opening))
    if not 0.0 <= w <= limits.gripper_max_opening:
        raise SafetyLimitError("gripper opening [m]", w, (0.0, limits.gripper_max_opening))
    return w


def check_gripper_force(force: float, limits: MotionLimits) -> float:
    """A per-finger squeeze force [N] in (0, gripper_rated_force], refused otherwise."""
    f = _as_float(force, "gripper force [N]", (0.0, limits.gripper_rated_force))
    if not 0.0 < f <= limits.gripper_rated_force:
        raise SafetyLimitError("gripper force [N]", f, (0.0, limits.gripper_rated_force), "the rated force")
    return f


def _as_float(value: object, quantity: str, allowed: tuple[float, float]) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise SafetyLimitError(quantity, repr(value), allowed) from exc
    if not np.isfinite(v):
        raise SafetyLimitError(quantity, v, allowed)
    return v
