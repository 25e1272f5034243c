"""The safety layer every controller backend shares: limits and the checks that enforce them.

Every command is checked here before any backend sees it; a check that fails raises
:class:`twin.errors.SafetyLimitError` naming the quantity, the offending value and the allowed range,
and the arm does not move. Two things are clamped instead of refused, and the clamp is reported:
a speed fraction above 1, and a trajectory faster than the velocity/acceleration limits (it is
slowed down uniformly in time).

The limits are checked on what a backend actually receives (:func:`checked_trajectory`): every
number finite, the trajectory resampled onto exact multiples of the command period, rounded the way
the backend's wire rounds it, and its finite-difference velocities and accelerations, including the
step from rest at the start and back to rest after the end, within the limits, together with the
declared ones a backend feeds forward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from twin.control.kinematics import tcp_positions
from twin.errors import ConfigError, SafetyLimitError
from twin.sim.robot_spec import robot_spec

N_JOINTS = 6
# Joint ranges, the home pose and the gripper's opening and rated force are the arm's and gripper's MJCF
# values (twin.sim.robot_spec, parsed once without MuJoCo); the MJCF holds no speed or acceleration limits.
#: UR5e datasheet: 180 deg/s on every joint.
UR5E_QD_MAX = np.full(N_JOINTS, np.pi)
#: Joint accelerations [rad/s^2]. UR publishes no limit (its controller takes movej accelerations up to
#: 40 rad/s^2, ur_rtde's bound; its MoveIt config uses 5 rad/s^2 "chosen conservatively"); these keep a part
#: held in 40 N fingers and let the servos track within a millimetre or two (measured at the end of a carry),
#: the light wrists 1.5 times the big joints'.
UR5E_QDD_MAX = np.array([8.0, 8.0, 8.0, 12.0, 12.0, 12.0])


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

    The defaults are the UR5e's: joint ranges, home pose, gripper opening and rated force from the MJCF
    (``ur5e.xml``, ``gripper.xml``), speed and acceleration limits from UR5E_QD_MAX and UR5E_QDD_MAX.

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
        home: Home joint angles (6,) [rad] (the arm file's ``home`` keyframe).
        max_duration: Longest trajectory a backend is sent [s] (bounds what one command can ask of it).
    """

    q_min: np.ndarray = field(default_factory=lambda: robot_spec().q_min.copy())
    q_max: np.ndarray = field(default_factory=lambda: robot_spec().q_max.copy())
    qd_max: np.ndarray = field(default_factory=lambda: UR5E_QD_MAX.copy())
    qdd_max: np.ndarray = field(default_factory=lambda: UR5E_QDD_MAX.copy())
    max_step: float = 0.05
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    gripper_max_opening: float = field(default_factory=lambda: robot_spec().gripper_max_opening)
    gripper_rated_force: float = field(default_factory=lambda: robot_spec().gripper_rated_force)
    command_period: float = 0.008
    home: np.ndarray = field(default_factory=lambda: robot_spec().keyframe("home"))
    max_duration: float = 600.0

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
        for name in ("max_step", "gripper_max_opening", "gripper_rated_force", "command_period", "max_duration"):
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


def as_numbers(values: object, what: str) -> np.ndarray:
    """``values`` as a float array, refused unless every element is a real number (no strings, no bools)."""
    try:
        raw = np.asarray(values)
    except (TypeError, ValueError) as exc:
        raise SafetyLimitError(what, repr(values), (N_JOINTS, N_JOINTS), "expected numbers") from exc
    if raw.dtype.kind not in "iuf":  # "0.1" strings, objects and booleans are not angles
        shown = repr(values) if len(repr(values)) < 80 else repr(values)[:77] + "..."
        raise SafetyLimitError(what, shown, (N_JOINTS, N_JOINTS), f"expected numbers, got {raw.dtype.name} values")
    return raw.astype(float)


def check_joint_vector(q: npt.ArrayLike, limits: MotionLimits, what: str = "joint target") -> np.ndarray:
    """A joint vector (6,) [rad] as float array, refused unless it is 6 finite values inside the joint limits."""
    arr = as_numbers(q, what)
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
            i, j = (int(k) for k in np.unravel_index(int(steps.argmax()), steps.shape))
            raise SafetyLimitError(
                f"step between samples {i} and {i + 1}, joint {j} [rad]",
                round(float(qs[i + 1, j] - qs[i, j]), 5),
                (-limits.max_step, limits.max_step),
            )


def check_finite(values: np.ndarray, what: str) -> None:
    """Refuse an array holding NaN or inf (a NaN compares False with every limit and would pass them)."""
    finite = np.isfinite(values)
    if not finite.all():
        index = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise SafetyLimitError(f"{what} {list(index)}", float(values[index]), (-np.inf, np.inf), "must be finite")


def motion_excess(
    times: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    accelerations: np.ndarray,
    qd_max: np.ndarray,
    qdd_max: np.ndarray,
) -> float:
    """Largest ratio of |velocity| / qd_max and sqrt(|acceleration| / qdd_max) (<= 1: within the limits).

    Both the declared values and the finite differences of the positions count; the arm is at rest
    before the first sample and after the last (a command starts from rest and the backend holds the
    end), so the step from rest and the stop at the end are checked as well.
    """
    v = float((np.abs(velocities) / qd_max).max())
    a = float((np.abs(accelerations) / qdd_max).max())
    if len(times) > 1:
        dt = np.diff(times)
        edge = np.array([dt[0]]), np.array([dt[-1]])
        t = np.concatenate([times[:1] - edge[0], times, times[-1:] + edge[1]])
        q = np.vstack([positions[:1], positions, positions[-1:]])  # held before and after
        h = np.diff(t)[:, None]
        v_fd = np.diff(q, axis=0) / h
        a_fd = np.diff(v_fd, axis=0) / (0.5 * (h[1:] + h[:-1]))
        v = max(v, float((np.abs(v_fd) / qd_max).max()))
        a = max(a, float((np.abs(a_fd) / qdd_max).max()))
    return max(v, float(np.sqrt(a)))


#: Largest joint error [rad] ``wait_until_reached`` may call "reached" (a NaN or huge one would make
#: every wait succeed at once).
MAX_REACH_TOLERANCE = 0.1
#: Relative excess over a limit that counts as floating-point noise (a trapezoid at exactly its limit).
EXCESS_TOLERANCE = 1e-9
#: How many times :func:`checked_trajectory` slows a trajectory before it refuses it.
MAX_SLOWDOWNS = 10


def checked_trajectory(
    times: npt.ArrayLike,
    positions: npt.ArrayLike,
    velocities: npt.ArrayLike,
    accelerations: npt.ArrayLike,
    q_now: np.ndarray,
    limits: MotionLimits,
    speed: float = 1.0,
    quantize: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], float]:
    """The samples a backend may be sent for a trajectory, and the factor it was slowed by (1 = not).

    Refuses anything non-finite; resamples onto exact multiples of ``command_period`` (so a wire that
    counts milliseconds carries the times unchanged); applies the backend's wire rounding ``quantize``
    (times [s], positions [rad]) -> (times, positions); slows the whole trajectory uniformly while its
    samples exceed ``speed`` x the velocity limits or ``speed**2`` x the acceleration limits, or the rounded
    samples the backend receives exceed the limits themselves; then checks joint limits, steps and the
    workspace on the final samples.

    Args:
        times, positions, velocities, accelerations: The trajectory: (N,) [s], (N, 6) [rad], [rad/s],
            [rad/s^2]; times increasing from 0.
        q_now: Measured joints (6,) [rad] (the arm is at rest there).

    Returns:
        ((times, positions, velocities, accelerations) as sent, slow-down factor).

    Raises:
        SafetyLimitError: a non-finite or non-numeric value, a duration above ``max_duration``, joint or
            workspace limits, a jump above ``max_step``, or limits still exceeded after the slow-downs.
    """
    arrays = []
    for name, value in (
        ("times [s]", times),
        ("positions [rad]", positions),
        ("velocities [rad/s]", velocities),
        ("accelerations [rad/s^2]", accelerations),
    ):
        arr = as_numbers(value, f"trajectory {name}")
        check_finite(arr, f"trajectory {name}")
        arrays.append(arr)
    t, q, qd, qdd = arrays
    if t.ndim != 1 or q.shape != (len(t), N_JOINTS) or qd.shape != q.shape or qdd.shape != q.shape or not len(t):
        raise SafetyLimitError(
            "trajectory shape",
            str((t.shape, q.shape, qd.shape, qdd.shape)),
            (1, np.inf),
            f"expected (N,) times and (N, {N_JOINTS}) positions, velocities, accelerations",
        )
    if len(t) > 1 and (np.diff(t) <= 0).any():
        i = int(np.argmax(np.diff(t) <= 0))
        raise SafetyLimitError(
            f"trajectory time step {i} [s]", float(t[i + 1] - t[i]), (0.0, np.inf), "times must increase"
        )
    check_joint_samples(q, limits)
    vmax, amax = limits.qd_max * speed, limits.qdd_max * speed**2
    factor = 1.0
    for _ in range(MAX_SLOWDOWNS + 1):
        duration = float(t[-1] - t[0]) * factor
        if duration > limits.max_duration:
            raise SafetyLimitError(
                "trajectory duration [s]",
                round(duration, 3),
                (0.0, limits.max_duration),
                "at the speed and acceleration limits",
            )
        sent = _on_grid(t, q, qd / factor, qdd / factor**2, factor, limits.command_period)
        # the asked speed fraction holds on the plan; the arm's own limits hold on what the wire carries
        # (its rounding is real motion: 1 urad over 8 ms steps is 0.03 rad/s^2, far above a slow move's limit)
        excess = motion_excess(*sent, vmax, amax)
        if quantize is not None:
            st, sq = quantize(sent[0], sent[1])
            sent = (st, sq, sent[2], sent[3])
            excess = max(excess, motion_excess(*sent, limits.qd_max, limits.qdd_max))
        if excess <= 1.0 + EXCESS_TOLERANCE:
            break
        # smooth trajectories scale exactly (accelerations ~ 1/factor^2); corners left by resampling scale
        # as 1/factor, so after a first miss the square converges where the plain ratio would crawl
        factor *= excess * 1.0001 if factor == 1.0 else excess**2 * 1.0001
    else:
        raise SafetyLimitError(
            "velocity/acceleration excess after slowing down",
            round(excess, 4),
            (0.0, 1.0),
            f"{MAX_SLOWDOWNS} uniform slow-downs did not bring it within the limits",
        )
    check_joint_samples(sent[1], limits)
    check_steps(q_now, sent[1], limits)
    check_workspace(sent[1], limits)
    return sent, factor


def _on_grid(
    t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, factor: float, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Samples at exact multiples of ``dt`` of the trajectory stretched ``factor`` times (linear in between)."""
    tt = (t - t[0]) * factor
    n = max(0, int(np.ceil(tt[-1] / dt - 1e-9)))
    grid = np.arange(n + 1) * dt
    if len(tt) == 1:
        rows = lambda a: np.repeat(a[:1], len(grid), axis=0)  # noqa: E731
        return grid, rows(q), rows(qd), rows(qdd)
    interp = lambda a: np.column_stack([np.interp(grid, tt, a[:, j]) for j in range(N_JOINTS)])  # noqa: E731
    return grid, interp(q), interp(qd), interp(qdd)


def check_workspace(qs: np.ndarray, limits: MotionLimits) -> None:
    """Refuse joint samples (N, 6) [rad] that put the TCP outside the workspace box."""
    limits.workspace.check(tcp_positions(qs))


def check_speed(speed: float) -> tuple[float, bool]:
    """A speed fraction in (0, 1]; above 1 it is clamped to 1 (returns (speed, clamped))."""
    if isinstance(speed, (str, bytes, bool, np.bool_)):
        raise SafetyLimitError("speed fraction", repr(speed), (0.0, 1.0), "expected a number")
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
    if isinstance(value, (str, bytes, bool, np.bool_)):  # float("0.1") would accept a string
        raise SafetyLimitError(quantity, repr(value), allowed, "expected a number")
    try:
        v = float(value)  # type: ignore[arg-type]  # any object: what float() refuses is caught below
    except (TypeError, ValueError) as exc:
        raise SafetyLimitError(quantity, repr(value), allowed) from exc
    if not np.isfinite(v):
        raise SafetyLimitError(quantity, v, allowed)
    return v
