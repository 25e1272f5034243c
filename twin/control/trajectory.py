"""Joint trajectories with velocity, acceleration and jerk limits, timed by ruckig.

Two kinds of segment, both sampled into joint waypoints on a fixed time grid:

- joint-space moves: time-optimal, jerk-limited and synchronised over all joints (ruckig); from rest to
  rest a straight line in joint space (phase synchronisation), and between given boundary velocities
  (a move that hands over to the next segment without stopping) a time-synchronised curve;
- straight-line Cartesian moves (approach, descend, lift): the TCP follows a line (orientation
  slerped) solved by IK at dense points, splined in the path parameter s, and timed along s by a
  one-dimensional ruckig profile bounded by the joint limits along the whole path (the curvature term
  q''(s) s_dot^2 included) and by TCP speed and acceleration limits; it may start and end moving.

Segments whose boundary velocities match join into one motion (:meth:`JointTrajectory.then`): that is how
the cell blends approach -> descent and lift -> carry instead of stopping in between.

Every sample carries position, velocity and acceleration, so a backend can feed velocity forward.
:class:`Trapezoid` (rest-to-rest, acceleration-limited) remains as the profile the emulated cabinet's own
firmware moves with.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from ruckig import InputParameter, Result, Ruckig, RuckigError, Synchronization, Trajectory
from scipy.interpolate import CubicSpline

from twin.errors import ConfigError, UnreachableError
from twin.geometry import rotation_angle

#: Jerk limit per unit of acceleration limit [1/s]: each acceleration ramp of a full-speed move lasts
#: 1 / JERK_PER_ACCEL = 40 ms (UR publishes no jerk limit; the ramps cost about 3 % over an unlimited
#: jerk and spare the servos and a held part the step in force).
JERK_PER_ACCEL = 25.0


@dataclass(frozen=True)
class JointTrajectory:
    """Joint samples on a time grid.

    Attributes:
        times: Sample times (N,) [s] from the start, increasing, starting at 0.
        positions: Joint angles (N, 6) [rad].
        velocities: Joint velocities (N, 6) [rad/s].
        accelerations: Joint accelerations (N, 6) [rad/s^2].
    """

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.times)
        for name in ("positions", "velocities", "accelerations"):
            if np.shape(getattr(self, name)) != (n, 6):
                shape = np.shape(getattr(self, name))
                raise ConfigError(f"JointTrajectory.{name} must have shape ({n}, 6), got {shape}")
        if n == 0 or (n > 1 and (np.diff(self.times) <= 0).any()):
            raise ConfigError("JointTrajectory.times must be non-empty and strictly increasing")

    @property
    def duration(self) -> float:
        """Time [s] from the first to the last sample."""
        return float(self.times[-1] - self.times[0])

    @property
    def start(self) -> np.ndarray:
        return self.positions[0]

    @property
    def end(self) -> np.ndarray:
        return self.positions[-1]

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at time ``t`` [s] (linear between samples, held after the end)."""
        if t <= self.times[0]:
            return self.positions[0].copy(), self.velocities[0].copy(), self.accelerations[0].copy()
        if t >= self.times[-1]:
            return self.positions[-1].copy(), np.zeros(6), np.zeros(6)
        i = int(np.searchsorted(self.times, t)) - 1
        w = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
        lerp = lambda a: (1 - w) * a[i] + w * a[i + 1]  # noqa: E731
        return lerp(self.positions), lerp(self.velocities), lerp(self.accelerations)

    def sample_many(self, ts: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`sample` at each of the times ``ts`` (M,) [s] at once: positions, velocities and
        accelerations (M, 6), the same numbers :meth:`sample` gives one by one (bit for bit)."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        times = self.times
        if len(times) == 1:
            i, w = np.zeros(len(ts), dtype=int), np.zeros(len(ts))
            lerp = lambda a: a[i]  # noqa: E731
        else:
            i = np.clip(np.searchsorted(times, ts) - 1, 0, len(times) - 2)
            w = ((ts - times[i]) / (times[i + 1] - times[i]))[:, None]
            lerp = lambda a: (1 - w) * a[i] + w * a[i + 1]  # noqa: E731
        q, qd, qdd = lerp(self.positions), lerp(self.velocities), lerp(self.accelerations)
        after = ts >= times[-1]
        q[after], qd[after], qdd[after] = self.positions[-1], 0.0, 0.0
        before = ts <= times[0]  # checked first by sample: it wins at a single sample's time
        q[before], qd[before], qdd[before] = self.positions[0], self.velocities[0], self.accelerations[0]
        return q, qd, qdd

    def time_scaled(self, factor: float) -> JointTrajectory:
        """The same path ``factor`` (>= 1) times slower: velocities / factor, accelerations / factor^2."""
        return JointTrajectory(
            self.times * factor, self.positions.copy(), self.velocities / factor, self.accelerations / factor**2
        )

    def then(self, other: JointTrajectory) -> JointTrajectory:
        """This trajectory followed by ``other`` (which must start where this one ends)."""
        gap = np.abs(other.start - self.end).max()
        if gap > 1e-6:
            raise ConfigError(f"trajectories do not join: the second starts {gap:.2e} rad from the first's end")
        t = np.concatenate([self.times, self.times[-1] + other.times[1:] - other.times[0]])
        return JointTrajectory(
            t,
            np.vstack([self.positions, other.positions[1:]]),
            np.vstack([self.velocities, other.velocities[1:]]),
            np.vstack([self.accelerations, other.accelerations[1:]]),
        )


def concatenate(segments: Sequence[JointTrajectory]) -> JointTrajectory:
    """Segments joined end to start into one trajectory."""
    if not segments:
        raise ConfigError("concatenate needs at least one trajectory")
    out = segments[0]
    for seg in segments[1:]:
        out = out.then(seg)
    return out


def stationary(q: npt.ArrayLike) -> JointTrajectory:
    """A one-sample trajectory that holds ``q`` (6,) [rad]."""
    q = np.asarray(q, dtype=float).reshape(1, 6)
    return JointTrajectory(np.zeros(1), q.copy(), np.zeros((1, 6)), np.zeros((1, 6)))


# ---- the speed profile ------------------------------------------------------------------------


@dataclass(frozen=True)
class Trapezoid:
    """Rest-to-rest trapezoidal profile of a scalar from 0 to ``distance``.

    Attributes:
        distance: Total travel (> 0).
        v_peak: Reached peak speed.
        accel: Acceleration and deceleration.
        t_accel: Duration of the acceleration phase [s] (equal to the deceleration phase).
        t_cruise: Duration of the constant-speed phase [s].
    """

    distance: float
    v_peak: float
    accel: float
    t_accel: float
    t_cruise: float

    @classmethod
    def plan(cls, distance: float, v_max: float, a_max: float) -> Trapezoid:
        """Fastest profile over ``distance`` with speed <= v_max and |acceleration| <= a_max."""
        if distance * a_max <= v_max**2:  # triangle: v_max is never reached
            v_peak = float(np.sqrt(distance * a_max))
            return cls(distance, v_peak, a_max, v_peak / a_max, 0.0)
        t_accel = v_max / a_max
        return cls(distance, v_max, a_max, t_accel, (distance - v_max * t_accel) / v_max)

    @property
    def duration(self) -> float:
        return 2 * self.t_accel + self.t_cruise

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, speed and acceleration at times ``t`` (clipped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        ta, tc, a, v = self.t_accel, self.t_cruise, self.accel, self.v_peak
        s, sd, sdd = np.empty_like(t), np.empty_like(t), np.empty_like(t)
        up, mid, down = t < ta, (t >= ta) & (t <= ta + tc), t > ta + tc
        s[up], sd[up], sdd[up] = 0.5 * a * t[up] ** 2, a * t[up], a
        s[mid], sd[mid], sdd[mid] = 0.5 * a * ta**2 + v * (t[mid] - ta), v, 0.0
        r = self.duration - t[down]
        s[down], sd[down], sdd[down] = self.distance - 0.5 * a * r**2, a * r, -a
        sdd[t >= self.duration] = 0.0
        return s, sd, sdd


def _time_grid(duration: float, dt: float) -> np.ndarray:
    """Exact multiples of ``dt`` [s] covering ``duration`` (the last at or just after it, where the profile
    holds its end): a wire that counts milliseconds carries 8 ms steps unchanged, while a grid squeezed
    to end exactly at ``duration`` (7.98 ms steps) would be rounded to uneven 7/8 ms ones."""
    n = max(1, int(np.ceil(duration / dt - 1e-9)))
    return np.arange(n + 1) * dt


def ruckig_profile(
    p_start: npt.ArrayLike,
    p_goal: npt.ArrayLike,
    v_max: npt.ArrayLike,
    a_max: npt.ArrayLike,
    j_max: npt.ArrayLike,
    *,
    v_start: npt.ArrayLike | None = None,
    v_goal: npt.ArrayLike | None = None,
    dt: float = 0.008,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Time-optimal jerk-limited motion of n coordinates from ``p_start`` to ``p_goal`` (n,), sampled every ``dt``.

    All coordinates arrive together: in phase (a straight line) when they start and end at rest, time
    synchronised otherwise. Starts at velocity ``v_start`` and ends at ``v_goal`` (default 0), both with
    zero acceleration.

    Returns:
        (times (N,) [s], positions, velocities, accelerations (N, n)). Times are multiples of ``dt``; a
        profile that ends at rest holds its end on the grid point at or just after its duration, one that
        ends moving has its last sample exactly at the duration (where the next segment takes over).

    Raises:
        UnreachableError: ruckig finds no profile (a boundary velocity above ``v_max``).
    """
    p0, p1 = np.atleast_1d(np.asarray(p_start, dtype=float)), np.atleast_1d(np.asarray(p_goal, dtype=float))
    n = len(p0)
    v0 = np.zeros(n) if v_start is None else np.atleast_1d(np.asarray(v_start, dtype=float))
    v1 = np.zeros(n) if v_goal is None else np.atleast_1d(np.asarray(v_goal, dtype=float))
    inp = InputParameter(n)
    inp.current_position, inp.current_velocity = p0.tolist(), v0.tolist()
    inp.target_position, inp.target_velocity = p1.tolist(), v1.tolist()
    inp.max_velocity = np.broadcast_to(np.asarray(v_max, dtype=float), (n,)).tolist()
    inp.max_acceleration = np.broadcast_to(np.asarray(a_max, dtype=float), (n,)).tolist()
    inp.max_jerk = np.broadcast_to(np.asarray(j_max, dtype=float), (n,)).tolist()
    inp.synchronization = Synchronization.Phase  # ruckig falls back to time synchronisation where needed
    profile = Trajectory(n)
    try:
        result = Ruckig(n).calculate(inp, profile)
    except RuckigError as exc:  # input out of the limits (a boundary velocity above v_max)
        raise UnreachableError(f"no time-optimal profile between the boundary states: {exc}") from None
    if result not in (Result.Working, Result.Finished):
        raise UnreachableError(f"no time-optimal profile between the boundary states ({result.name})")
    duration = float(profile.duration)
    ends_moving = bool(np.any(v1 != 0.0))
    if ends_moving:
        t = np.arange(int(np.floor(duration / dt - 1e-9)) + 1) * dt
        t = np.append(t[t < duration - 1e-9], duration) if duration > 0 else np.zeros(1)
    else:
        t = _time_grid(duration, dt)
    samples = [profile.at_time(min(float(ti), duration)) for ti in t]
    pos, vel, acc = (np.array([smp[k] for smp in samples], dtype=float).reshape(len(t), n) for k in range(3))
    end = t >= duration - 1e-9  # exactly at the goal state from the duration on (at rest, or handing over)
    pos[end], vel[end], acc[end] = p1, v1, 0.0
    pos[0], vel[0] = p0, v0
    return t, pos, vel, acc


def plan_joint_move(
    q_start: npt.ArrayLike,
    q_goal: npt.ArrayLike,
    qd_max: npt.ArrayLike,
    qdd_max: npt.ArrayLike,
    *,
    speed: float = 1.0,
    dt: float = 0.008,
    qddd_max: npt.ArrayLike | None = None,
    v_start: npt.ArrayLike | None = None,
    v_goal: npt.ArrayLike | None = None,
) -> JointTrajectory:
    """Time-optimal joint-space move from ``q_start`` to ``q_goal`` (6,) [rad], all joints arriving together.

    From rest to rest the joints move along the straight line in joint space; with a boundary velocity
    (``v_start`` or ``v_goal``, (6,) [rad/s]) the move joins the segment before or after it without a
    stop, on a time-synchronised curve (ruckig, :func:`ruckig_profile`).

    Args:
        qd_max: Joint speed limits (6,) [rad/s].
        qdd_max: Joint acceleration limits (6,) [rad/s^2].
        speed: Fraction (0, 1] of the speed limits; accelerations scale with its square and jerks with
            its cube, so a slower rest-to-rest move is the same path stretched in time.
        dt: Sample period [s].
        qddd_max: Joint jerk limits (6,) [rad/s^3] (default ``JERK_PER_ACCEL * qdd_max``).
        v_start, v_goal: Joint velocities (6,) [rad/s] at the start and the end (default at rest).
    """
    q0, q1 = np.asarray(q_start, dtype=float), np.asarray(q_goal, dtype=float)
    at_rest = (v_start is None or not np.any(v_start)) and (v_goal is None or not np.any(v_goal))
    if at_rest and not (np.abs(q1 - q0) > 1e-12).any():
        return stationary(q0)
    qdd = np.asarray(qdd_max, dtype=float)
    jerk = JERK_PER_ACCEL * qdd if qddd_max is None else np.asarray(qddd_max, dtype=float)
    vmax = np.asarray(qd_max, dtype=float) * speed
    t, pos, vel, acc = ruckig_profile(
        q0, q1, vmax, qdd * speed**2, jerk * speed**3, v_start=v_start, v_goal=v_goal, dt=dt
    )
    return JointTrajectory(t, pos, vel, acc)


def stop_profile(q: npt.ArrayLike, qd: npt.ArrayLike, qdd_max: npt.ArrayLike, *, dt: float = 0.008) -> JointTrajectory:
    """Brake from position ``q`` and velocity ``qd`` (6,) to rest along the current direction of motion.

    Every joint decelerates so that all stop together, in the shortest time the acceleration limits
    allow: T = max_j |qd_j| / qdd_max_j.
    """
    q, qd, a = (np.asarray(x, dtype=float) for x in (q, qd, qdd_max))
    T = float((np.abs(qd) / a).max())
    if T < 1e-9:
        return stationary(q)
    t = _time_grid(T, dt)
    te = np.minimum(t, T)[:, None]  # the last grid point may lie past T: at rest there
    decel = qd / T
    positions = q + qd * te - 0.5 * decel * te**2
    accelerations = np.where(t[:, None] < T, -decel, 0.0)
    return JointTrajectory(t, positions, decel * (T - te), accelerations)


def limit_violation(traj: JointTrajectory, qd_max: npt.ArrayLike, qdd_max: npt.ArrayLike) -> float:
    """Largest ratio of |velocity| / qd_max and sqrt(|acceleration| / qdd_max) over every sample (<= 1: within).

    Both the declared velocities/accelerations and the finite differences of the positions count, so a
    trajectory whose positions jump cannot hide behind zero declared velocities.
    """
    qd_max, qdd_max = np.asarray(qd_max, dtype=float), np.asarray(qdd_max, dtype=float)
    v = float((np.abs(traj.velocities) / qd_max).max())
    a = float((np.abs(traj.accelerations) / qdd_max).max())
    if len(traj.times) > 1:
        dt = np.diff(traj.times)[:, None]
        v_fd = np.diff(traj.positions, axis=0) / dt
        v = max(v, float((np.abs(v_fd) / qd_max).max()))
        if len(traj.times) > 2:
            a_fd = np.diff(v_fd, axis=0) / (0.5 * (dt[1:] + dt[:-1]))
            a = max(a, float((np.abs(a_fd) / qdd_max).max()))
    return max(v, float(np.sqrt(a)))


def plan_cartesian_line(
    ik,
    T_start: npt.ArrayLike,
    T_goal: npt.ArrayLike,
    q_start: npt.ArrayLike,
    qd_max: npt.ArrayLike,
    qdd_max: npt.ArrayLike,
    *,
    tcp_speed: float = 0.25,
    tcp_accel: float = 1.0,
    speed: float = 1.0,
    spacing: float = 0.005,
    dt: float = 0.008,
    max_joint_jump: float = 0.15,
    v_start: float = 0.0,
    v_end: float = 0.0,
) -> JointTrajectory:
    """Straight TCP line from ``T_start`` to ``T_goal`` (4x4), starting at joints ``q_start``.

    From rest to rest unless ``v_start`` / ``v_end`` (TCP speeds along the line [m/s], capped at what the
    limits allow) hand over from or to a neighbouring segment: plan that segment from this one's first or
    last velocity sample (:func:`plan_joint_move` with ``v_goal`` / ``v_start``).

    Args:
        ik: An :class:`twin.control.ik.ArmIK` that solves the points along the line.
        q_start: Joint angles (6,) [rad] at T_start (the IK of the first point is seeded with it).
        qd_max: Joint speed limits (6,) [rad/s].
        qdd_max: Joint acceleration limits (6,) [rad/s^2].
        tcp_speed: TCP speed limit along the line [m/s].
        tcp_accel: TCP acceleration limit along the line [m/s^2].
        speed: Fraction (0, 1] of all limits.
        spacing: Distance between IK points [m] (an angle of ``spacing / 0.1`` rad for pure rotations).
        dt: Sample period [s].
        max_joint_jump: Largest joint change [rad] allowed between neighbouring IK points; more means a
            branch flip or a singularity on the way.
        v_start, v_end: TCP speed [m/s] along the line at its start and its end (0: at rest).

    Raises:
        UnreachableError: A point on the line has no IK solution near its neighbour.
    """
    T0, T1 = np.asarray(T_start, dtype=float), np.asarray(T_goal, dtype=float)
    q0 = np.asarray(q_start, dtype=float)
    length = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    turn = rotation_angle(T0[:3, :3].T @ T1[:3, :3])
    n = max(2, int(np.ceil(max(length, 0.1 * turn) / spacing)) + 1)
    s_knots = np.linspace(0.0, 1.0, n)
    qs = [q0]
    for s in s_knots[1:]:
        result = ik.solve(interpolate_pose(T0, T1, s), qs[-1])
        if not result.converged:
            raise UnreachableError(
                f"the straight line is unreachable at s={s:.3f} ({s * length * 1000:.0f} mm along): {result.reason}"
            )
        jump = np.abs(result.q - qs[-1]).max()
        if jump > max_joint_jump:
            raise UnreachableError(
                f"the straight line passes a singularity or a branch change at s={s:.3f}: a joint jumps {jump:.3f} rad "
                f"between IK points {spacing * 1000:.0f} mm apart (allowed {max_joint_jump} rad)"
            )
        qs.append(result.q)
    path = CubicSpline(s_knots, np.array(qs), axis=0)
    d1, d2 = path.derivative(1), path.derivative(2)
    s_fine = np.linspace(0.0, 1.0, 20 * n)
    qp, qpp = np.abs(d1(s_fine)), np.abs(d2(s_fine))
    vmax, amax = np.asarray(qd_max, dtype=float) * speed, np.asarray(qdd_max, dtype=float) * speed**2
    # Limits on s: joint speed |q'| s_dot <= v; joint accel |q'| s_ddot + |q''| s_dot^2 <= a, given half
    # of a to each term; TCP speed and acceleration along the line.
    scale = max(length, 0.1 * turn, 1e-9)
    v_s = min(float(np.min(vmax / np.maximum(qp.max(axis=0), 1e-12))), tcp_speed * speed / scale)
    v_s = min(v_s, float(np.sqrt(np.min(0.5 * amax / np.maximum(qpp.max(axis=0), 1e-12)))))
    a_s = min(float(np.min(0.5 * amax / np.maximum(qp.max(axis=0), 1e-12))), tcp_accel * speed**2 / scale)
    if min(v_start, v_end) < 0:
        raise ConfigError(f"line boundary speeds must be >= 0 [m/s], got {v_start} and {v_end}")
    s_rest = [min(v_start / scale, v_s), min(v_end / scale, v_s)]
    t, s2, sd2, sdd2 = ruckig_profile(
        [0.0], [1.0], v_s, a_s, JERK_PER_ACCEL * a_s, v_start=s_rest[:1], v_goal=s_rest[1:], dt=dt
    )
    s, sd, sdd = np.clip(s2[:, 0], 0.0, 1.0), sd2[:, 0], sdd2[:, 0]
    q1d, q2d = d1(s), d2(s)
    traj = JointTrajectory(t, path(s), q1d * sd[:, None], q2d * (sd**2)[:, None] + q1d * sdd[:, None])
    # The spline's exact derivatives are bounded by the fine grid's; scale time if the grid missed a peak.
    excess = limit_violation(traj, vmax, amax)
    return traj.time_scaled(excess * 1.001) if excess > 1.0 else traj


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction ``s`` of the way from T0 to T1: position linear, rotation along the geodesic."""
    R_rel = T0[:3, :3].T @ T1[:3, :3]
    angle = rotation_angle(R_rel)
    T = np.eye(4)
    T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
    if angle < 1e-12:
        T[:3, :3] = T0[:3, :3]
        return T
    axis = np.array([R_rel[2, 1] - R_rel[1, 2], R_rel[0, 2] - R_rel[2, 0], R_rel[1, 0] - R_rel[0, 1]])
    if np.linalg.norm(axis) < 1e-9:  # angle ~ pi: the axis from the symmetric part
        w, v = np.linalg.eigh(R_rel)
        axis = v[:, int(np.argmax(w))]
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = s * angle
    T[:3, :3] = T0[:3, :3] @ (np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K)
    return T
