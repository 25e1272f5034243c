"""Trajectories: velocity and acceleration limits at every sample, exact ends, straight Cartesian lines."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.control.ik import ArmIK, top_down_pose
from twin.control.kinematics import tcp_positions
from twin.control.safety import MotionLimits
from twin.control.trajectory import (
    JERK_PER_ACCEL,
    JointTrajectory,
    Trapezoid,
    concatenate,
    plan_cartesian_line,
    plan_joint_move,
    ruckig_profile,
    stop_profile,
)
from twin.errors import ConfigError, UnreachableError
from twin.sim.robot_spec import READY_QPOS

LIMITS = MotionLimits()
#: Relative slack for finite-difference checks (the analytic samples are checked exactly).
FD_SLACK = 1.02


@pytest.fixture(scope="module")
def ik() -> ArmIK:
    return ArmIK()


def _assert_within_limits(traj: JointTrajectory, qd_max: np.ndarray, qdd_max: np.ndarray) -> None:
    """Analytic samples within the limits, and finite differences of the positions too."""
    assert (np.abs(traj.velocities) <= qd_max * (1 + 1e-9)).all()
    assert (np.abs(traj.accelerations) <= qdd_max * (1 + 1e-9)).all()
    if len(traj.times) > 2:
        dt = np.diff(traj.times)[:, None]
        v = np.diff(traj.positions, axis=0) / dt
        assert (np.abs(v) <= qd_max * FD_SLACK).all()
        a = np.diff(v, axis=0) / dt[1:]
        assert (np.abs(a) <= qdd_max * FD_SLACK).all()


joint_vectors = st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6).map(np.array)


@settings(max_examples=60, deadline=None)
@given(q0=joint_vectors, q1=joint_vectors, speed=st.floats(0.1, 1.0))
def test_joint_moves_respect_the_limits_at_every_sample_and_end_exactly(q0, q1, speed) -> None:
    traj = plan_joint_move(q0, q1, LIMITS.qd_max, LIMITS.qdd_max, speed=speed, dt=0.008)
    _assert_within_limits(traj, LIMITS.qd_max * speed, LIMITS.qdd_max * speed**2)
    np.testing.assert_allclose(traj.start, q0, atol=1e-12)
    np.testing.assert_allclose(traj.end, q1, atol=1e-12)
    np.testing.assert_allclose(traj.velocities[[0, -1]], 0.0, atol=1e-12)
    # the step per sample can never exceed the safety layer's limit
    assert np.abs(np.diff(traj.positions, axis=0)).max(initial=0.0) <= LIMITS.max_step


def test_joint_move_is_as_fast_as_the_bottleneck_joint_allows() -> None:
    q0 = np.zeros(6)
    q1 = np.array([2.0, 0.5, -0.3, 0.0, 1.0, 0.2])
    traj = plan_joint_move(q0, q1, LIMITS.qd_max, LIMITS.qdd_max)
    # joint 0 alone: the jerk-limited profile over 2 rad at its speed, acceleration and jerk limits
    v0, a0 = LIMITS.qd_max[0], LIMITS.qdd_max[0]
    t_alone, *_ = ruckig_profile([0.0], [2.0], v0, a0, a0 * JERK_PER_ACCEL)
    alone = t_alone[-1]
    assert alone - 0.008 < traj.duration <= alone + 1e-12
    # the jerk ramps cost little over the acceleration-limited trapezoid (which is a lower bound)
    trapezoid = Trapezoid.plan(2.0, v0, a0).duration
    assert trapezoid < traj.duration < trapezoid + 2 / JERK_PER_ACCEL
    assert np.allclose(np.diff(traj.times), 0.008, rtol=0, atol=1e-12)
    # at the peak one joint is at its speed limit or at its acceleration limit for the whole ramp
    assert np.abs(traj.velocities[:, 0]).max() == pytest.approx(np.pi, rel=1e-6) or np.allclose(
        np.abs(traj.accelerations[1:-1, 0]).max(), 4.0
    )
    slow = plan_joint_move(q0, q1, LIMITS.qd_max, LIMITS.qdd_max, speed=0.5)
    assert slow.duration == pytest.approx(2 * traj.duration, rel=0.01)


def test_a_move_that_hands_over_arrives_moving_and_joins_the_next_without_a_stop(ik: ArmIK) -> None:
    """Approach -> descent as the cell blends them: the line starts at 0.3 m/s, the joint move ends at the
    line's first velocity; the joined motion is continuous in velocity and quicker than stopping between."""
    T_above = top_down_pose([0.50, 0.10, 0.12], yaw=0.4)
    T_grasp = top_down_pose([0.50, 0.10, 0.04], yaw=0.4)
    q_above = ik.solve(T_above, READY_QPOS).q
    lim = (LIMITS.qd_max, LIMITS.qdd_max)
    line = plan_cartesian_line(ik, T_above, T_grasp, q_above, *lim, tcp_speed=0.5, tcp_accel=1.0, v_start=0.3)
    p = tcp_positions(line.positions[:2])
    assert np.linalg.norm(p[1] - p[0]) / line.times[1] == pytest.approx(0.3, rel=0.05)  # leaves at 0.3 m/s
    approach = plan_joint_move(READY_QPOS, q_above, *lim, v_goal=line.velocities[0])
    np.testing.assert_allclose(approach.end, q_above, atol=1e-9)
    np.testing.assert_allclose(approach.velocities[-1], line.velocities[0], atol=1e-9)
    joined = approach.then(line)
    _assert_within_limits(joined, LIMITS.qd_max, LIMITS.qdd_max)
    # no stop at the join: the joints pass it at the line's starting speed (the finite differences too,
    # which _assert_within_limits bounds, so there is no jump in speed either)
    k = len(approach.times) - 1
    v_fd = (joined.positions[k + 1] - joined.positions[k - 1]) / (joined.times[k + 1] - joined.times[k - 1])
    assert np.linalg.norm(line.velocities[0]) > 0.2
    np.testing.assert_allclose(v_fd, line.velocities[0], atol=0.05)
    stopping = plan_joint_move(READY_QPOS, q_above, *lim).then(
        plan_cartesian_line(ik, T_above, T_grasp, q_above, *lim, tcp_speed=0.5, tcp_accel=1.0)
    )
    assert joined.duration < stopping.duration - 0.1
    # and the lift hands over to a carry the same way
    lift = plan_cartesian_line(ik, T_grasp, T_above, line.end, *lim, tcp_speed=0.5, tcp_accel=1.0, v_end=0.3)
    carry = plan_joint_move(lift.end, READY_QPOS, *lim, v_start=lift.velocities[-1])
    np.testing.assert_allclose(carry.velocities[0], lift.velocities[-1], atol=1e-12)
    np.testing.assert_allclose(carry.end, READY_QPOS, atol=1e-9)
    np.testing.assert_allclose(carry.velocities[-1], 0.0, atol=1e-12)
    _assert_within_limits(lift.then(carry), LIMITS.qd_max, LIMITS.qdd_max)


def test_a_boundary_speed_beyond_the_limits_is_refused() -> None:
    with pytest.raises(UnreachableError, match="no time-optimal profile"):
        plan_joint_move(np.zeros(6), np.full(6, 0.3), LIMITS.qd_max, LIMITS.qdd_max, v_goal=np.full(6, 5.0))


def test_trapezoid_profile_reaches_the_distance_at_rest() -> None:
    for distance, v, a in [(1.0, 0.5, 2.0), (0.01, 3.0, 4.0)]:  # with and without a cruise phase
        profile = Trapezoid.plan(distance, v, a)
        s, sd, sdd = profile.evaluate(np.linspace(0.0, profile.duration, 2001))
        assert s[-1] == pytest.approx(distance) and sd[-1] == pytest.approx(0.0, abs=1e-12)
        assert sd.max() <= v + 1e-12 and np.abs(sdd).max() <= a
        assert (np.diff(s) >= -1e-15).all()


def test_stop_profile_brakes_to_rest_within_the_acceleration_limits() -> None:
    q = np.zeros(6)
    qd = np.array([3.0, -2.0, 1.0, 0.0, 0.5, -3.1])
    brake = stop_profile(q, qd, LIMITS.qdd_max)
    T = np.max(np.abs(qd) / LIMITS.qdd_max)
    assert T <= brake.duration < T + 0.008  # on the 8 ms grid, at rest from T on
    np.testing.assert_allclose(brake.velocities[0], qd)
    np.testing.assert_allclose(brake.velocities[-1], 0.0, atol=1e-12)
    assert (np.abs(brake.accelerations) <= LIMITS.qdd_max + 1e-9).all()
    # the braking distance is v^2 / (2 a) along the direction of motion
    np.testing.assert_allclose(brake.end, qd * T / 2, atol=1e-9)


def test_cartesian_descent_is_a_straight_line_within_the_limits(ik: ArmIK) -> None:
    T0 = top_down_pose([0.50, 0.10, 0.15], yaw=0.4)
    T1 = top_down_pose([0.50, 0.10, 0.02], yaw=0.4)
    q0 = ik.solve(T0, READY_QPOS).q
    traj = plan_cartesian_line(ik, T0, T1, q0, LIMITS.qd_max, LIMITS.qdd_max, tcp_speed=0.25, tcp_accel=1.0)
    _assert_within_limits(traj, LIMITS.qd_max, LIMITS.qdd_max)
    p = tcp_positions(traj.positions)
    # every sample on the line x = 0.5, y = 0.1 (within the IK tolerance) and z monotone
    off_line = np.linalg.norm(p[:, :2] - [0.50, 0.10], axis=1)
    assert off_line.max() < 0.3e-3
    assert (np.diff(p[:, 2]) <= 1e-5).all()
    np.testing.assert_allclose(p[-1], T1[:3, 3], atol=2e-4)
    tcp_speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(traj.times)
    assert tcp_speed.max() <= 0.25 * FD_SLACK
    assert traj.duration < 1.5  # 13 cm at 0.25 m/s and 1 m/s^2: about 0.77 s, not crawling


def test_cartesian_line_out_of_reach_raises(ik: ArmIK) -> None:
    T0 = top_down_pose([0.60, 0.0, 0.10])
    q0 = ik.solve(T0, READY_QPOS).q
    with pytest.raises(UnreachableError, match="unreachable at s="):
        plan_cartesian_line(ik, T0, top_down_pose([1.60, 0.0, 0.10]), q0, LIMITS.qd_max, LIMITS.qdd_max)


def test_sampling_many_times_at_once_gives_the_samples_one_by_one_exactly() -> None:
    traj = plan_joint_move(
        READY_QPOS, READY_QPOS + np.array([0.9, -0.4, 0.6, 0.0, -0.3, 1.2]), LIMITS.qd_max, LIMITS.qdd_max
    )
    rng = np.random.default_rng(0)
    ts = np.concatenate([[-0.5, 0.0], rng.uniform(0, traj.duration, 200), traj.times[::7], [traj.duration, 99.0]])
    q, qd, qdd = traj.sample_many(ts)
    for i, t in enumerate(ts):
        for many, one in zip((q[i], qd[i], qdd[i]), traj.sample(t), strict=True):
            np.testing.assert_array_equal(many, one)
    assert q.shape == qd.shape == qdd.shape == (len(ts), 6)
    held = JointTrajectory(np.zeros(1), READY_QPOS[None], np.ones((1, 6)), np.ones((1, 6)))
    for t, row in zip([-1.0, 0.0, 2.0], zip(*held.sample_many([-1.0, 0.0, 2.0]), strict=True), strict=True):
        for many, one in zip(row, held.sample(t), strict=True):
            np.testing.assert_array_equal(many, one)


def test_segments_concatenate_only_where_they_join() -> None:
    a = plan_joint_move(np.zeros(6), np.full(6, 0.3), LIMITS.qd_max, LIMITS.qdd_max)
    b = plan_joint_move(np.full(6, 0.3), np.zeros(6), LIMITS.qd_max, LIMITS.qdd_max)
    both = concatenate([a, b])
    assert both.duration == pytest.approx(a.duration + b.duration)
    assert (np.diff(both.times) > 0).all()
    with pytest.raises(ConfigError, match="do not join"):
        concatenate([a, a])


def test_trajectory_shapes_are_validated() -> None:
    with pytest.raises(ConfigError, match="shape"):
        JointTrajectory(np.zeros(2), np.zeros((2, 5)), np.zeros((2, 6)), np.zeros((2, 6)))
    with pytest.raises(ConfigError, match="increasing"):
        JointTrajectory(np.zeros(2), np.zeros((2, 6)), np.zeros((2, 6)), np.zeros((2, 6)))
