"""The safety layer checks what a backend receives: finite, on the command grid, rounded like the wire,
within joint, speed and acceleration limits from rest to rest, for planned, random and hostile input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from twin.control.controller import Controller
from twin.control.safety import MotionLimits, motion_excess
from twin.control.sim_backend import SimController
from twin.control.trajectory import JointTrajectory
from twin.errors import SafetyLimitError

LIMITS = MotionLimits()
#: A reachable pose in the workspace box (the simulated arm's home).
Q0 = LIMITS.home.copy()


class RecordingController(Controller):
    """A backend that records what it is sent; ``wire`` rounds like the twin protocol (ms, urad)."""

    name = "recording"

    def __init__(self, wire: bool = True):
        super().__init__(LIMITS)
        self.q = Q0.copy()
        self.wire = wire
        self.sent: list[JointTrajectory] = []

    def _connect(self) -> None: ...
    def _disconnect(self) -> None: ...
    def _read_joints(self) -> np.ndarray:
        return self.q.copy()

    def _is_moving(self) -> bool:
        return False

    def _wait_until_reached(self, timeout: float, tolerance: float, settled: bool) -> bool:
        return True

    def _stop(self) -> None: ...
    def _set_gripper(self, opening: float, force: float) -> None: ...
    def _read_gripper(self) -> float:
        return 0.0

    def _clock(self) -> float:
        return 0.0

    def _quantize(self, times, positions):
        if not self.wire:
            return times, positions
        return np.round(times * 1000) / 1000, np.round(positions * 1e6) / 1e6

    def _execute(self, trajectory: JointTrajectory) -> None:
        self.sent.append(trajectory)


def assert_within_limits(traj: JointTrajectory, q_start: np.ndarray, speed: float = 1.0) -> None:
    """What a backend got: on the 8 ms grid, ms/urad exact, limits held from rest to rest."""
    t, q = traj.times, traj.positions
    assert np.isfinite(t).all() and np.isfinite(q).all()
    assert np.isfinite(traj.velocities).all() and np.isfinite(traj.accelerations).all()
    np.testing.assert_allclose(t, np.arange(len(t)) * LIMITS.command_period, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.round(q * 1e6) / 1e6, q)
    assert ((q >= LIMITS.q_min) & (q <= LIMITS.q_max)).all()
    assert np.abs(q[0] - q_start).max() <= LIMITS.max_step
    assert np.abs(np.diff(q, axis=0)).max(initial=0.0) <= LIMITS.max_step
    # the arm's limits on the rounded samples it receives; the asked speed fraction on the declared values
    assert motion_excess(t, q, traj.velocities, traj.accelerations, LIMITS.qd_max, LIMITS.qdd_max) <= 1 + 1e-9
    vmax, amax = LIMITS.qd_max * speed, LIMITS.qdd_max * speed**2
    assert np.all(np.abs(traj.velocities) <= vmax * (1 + 1e-9))
    assert np.all(np.abs(traj.accelerations) <= amax * (1 + 1e-9))
    # the same on the millisecond times the wire carries
    ms = np.round(t * 1000).astype(int)
    assert (np.diff(ms) == 8).all()


def _traj(times, positions, velocities=None, accelerations=None) -> JointTrajectory:
    positions = np.asarray(positions, float)
    zeros = np.zeros_like(positions)
    return JointTrajectory(
        np.asarray(times, float),
        positions,
        zeros if velocities is None else np.asarray(velocities, float),
        zeros if accelerations is None else np.asarray(accelerations, float),
    )


@pytest.mark.parametrize("what", ["velocities", "accelerations"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_declared_values_are_refused_before_anything_is_sent(what: str, bad: float) -> None:
    c = RecordingController()
    c.connect()
    t = np.arange(50) * 0.008
    q = Q0 + np.outer(np.linspace(0, 0.1, 50), np.ones(6))
    values = {"velocities": np.zeros((50, 6)), "accelerations": np.zeros((50, 6))}
    values[what][10, 3] = bad
    with pytest.raises(SafetyLimitError, match=f"trajectory {what}.*must be finite"):
        c.move_joints(_traj(t, q, **values))
    assert c.sent == []


def test_nan_times_and_numeric_strings_are_safety_errors() -> None:
    c = RecordingController()
    c.connect()
    t = np.array([0.0, np.nan, 0.016])
    # JointTrajectory accepts NaN times (NaN compares False); the safety layer must not
    traj = JointTrajectory(t, np.tile(Q0, (3, 1)), np.zeros((3, 6)), np.zeros((3, 6)))
    with pytest.raises(SafetyLimitError, match="times"):
        c.move_joints(traj)
    with pytest.raises(SafetyLimitError, match="expected numbers"):
        c.move_joints([str(v) for v in Q0])
    with pytest.raises(SafetyLimitError, match="expected a number"):
        c.move_joints(Q0, speed="0.5")
    with pytest.raises(SafetyLimitError, match="reach tolerance"):
        c.wait_until_reached(1.0, tolerance=float("nan"))
    with pytest.raises(SafetyLimitError, match="reach tolerance"):
        c.wait_until_reached(1.0, tolerance=5.0)
    assert c.sent == []


def test_nan_never_reaches_mujoco_controls() -> None:
    with SimController() as sim:
        q0 = sim.read_joints()
        ctrl = sim.sim.data.ctrl.copy()
        t = np.arange(20) * 0.008
        q = np.tile(q0, (20, 1))
        qd = np.zeros((20, 6))
        qd[5, 1] = np.nan
        with pytest.raises(SafetyLimitError, match="finite"):
            sim.move_joints(_traj(t, q, qd))
        sim.advance(0.05)
        assert np.isfinite(sim.sim.data.ctrl).all()
        np.testing.assert_allclose(sim.sim.data.ctrl, ctrl, atol=1e-6)


def test_zig_zag_and_step_from_rest_are_slowed_to_the_acceleration_limit() -> None:
    c = RecordingController()
    c.connect()
    n = 200
    t = np.arange(n) * 0.008
    zig = Q0 + np.outer((np.arange(n) % 2) * 0.04, [0, 0, 0, 0, 0, 1])  # 0.04 rad back and forth every 8 ms
    sent = c.move_joints(_traj(t, zig))
    assert any("slowed" in note for note in sent.clamped)
    assert_within_limits(c.sent[-1], Q0)
    # full speed from the first sample: 0.02 rad per 8 ms (2.5 rad/s) with no ramp = 312 rad/s^2 at the start
    ramp = Q0 + np.outer(np.arange(60) * 0.02, [0, 0, 0, 0, 0, 1])
    c.move_joints(_traj(np.arange(60) * 0.008, ramp, np.tile([0, 0, 0, 0, 0, 2.5], (60, 1))))
    assert_within_limits(c.sent[-1], Q0)


def test_slow_down_keeps_the_acceleration_limit() -> None:
    # speed over the limit and a sharp corner: after slowing for the speed, the corner still needs more
    c = RecordingController()
    c.connect()
    t = np.arange(40) * 0.008
    step = np.where(np.arange(40) < 20, np.arange(40), 40 - np.arange(40)) * 0.03
    c.move_joints(_traj(t, Q0 + np.outer(step, [0, 0, 0, 1, 0, 0])))
    assert_within_limits(c.sent[-1], Q0)


def test_an_ordinary_move_is_sent_on_exact_millisecond_steps() -> None:
    # a 7.98 ms grid rounded to whole ms alternates 7 and 8 ms steps: 8/7 = 1.14x the speed limit
    c = RecordingController()
    c.connect()
    for goal in (Q0 + [1.3, -0.4, 0.3, 0.9, -1.1, 2.0], Q0 + [0.011, 0, 0, 0, 0, 0]):
        c.move_joints(goal)
        assert_within_limits(c.sent[-1], Q0)
        np.testing.assert_allclose(c.sent[-1].positions[-1], goal, atol=1e-6)


def test_a_slow_move_is_not_stretched_by_the_wire_rounding() -> None:
    # at 4 % speed the acceleration limit is 0.0064-0.013 rad/s^2, below the 0.03 rad/s^2 that 1 urad
    # rounding makes over 8 ms steps: the speed fraction is met on the plan, the arm's limits on the wire
    c = RecordingController()
    c.connect()
    goal = Q0 + [0.5, -0.2, 0.1, 0.3, -0.3, 0.6]
    sent = c.move_joints(goal, speed=0.04)
    assert sent.clamped == ()
    assert_within_limits(c.sent[-1], Q0, 0.04)
    planned = RecordingController(wire=False)
    planned.connect()
    planned.move_joints(goal, speed=0.04)
    assert c.sent[-1].duration == planned.sent[-1].duration


def test_huge_requests_are_bounded() -> None:
    c = RecordingController()
    c.connect()
    t = np.array([0.0, 1e9])
    with pytest.raises(SafetyLimitError, match="duration"):
        c.move_joints(_traj(t, np.tile(Q0, (2, 1))))
    with pytest.raises(SafetyLimitError):
        c.move_joints(_traj([0.0, 0.008], [Q0, Q0 + 1e12]))
    assert c.sent == []


_JOINT_STEP = st.floats(-0.06, 0.06, allow_nan=False)
_HOSTILE = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e12])


@st.composite
def trajectories(draw):
    """Random and adversarial trajectories starting at Q0: uneven time steps, zig-zags, declared values
    that lie, and now and then a NaN, inf or huge number in any channel."""
    n = draw(st.integers(1, 40))
    dts = draw(st.lists(st.floats(1e-4, 0.05, allow_nan=False), min_size=n - 1, max_size=n - 1))
    times = np.concatenate([[0.0], np.cumsum(dts)]) if n > 1 else np.zeros(1)
    steps = np.array(draw(st.lists(st.lists(_JOINT_STEP, min_size=6, max_size=6), min_size=n, max_size=n)))
    if draw(st.booleans()):  # zig-zag: every other step reversed
        steps[1::2] *= -1
    steps[0] = np.clip(steps[0], -0.04, 0.04)
    q = Q0 + np.cumsum(steps, axis=0)
    qd = np.array(draw(st.lists(st.lists(st.floats(-20, 20), min_size=6, max_size=6), min_size=n, max_size=n)))
    qdd = np.array(draw(st.lists(st.lists(st.floats(-500, 500), min_size=6, max_size=6), min_size=n, max_size=n)))
    if draw(st.integers(0, 3)) == 0:
        arrays = [times, q, qd, qdd]
        k = draw(st.integers(0, 3))
        flat = arrays[k].reshape(-1)
        flat[draw(st.integers(0, flat.size - 1))] = draw(_HOSTILE)
    return times, q, qd, qdd


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(trajectories(), st.sampled_from([1.0, 0.5, 0.1]), st.booleans())
def test_nothing_sent_exceeds_the_limits(trajectory, speed: float, wire: bool) -> None:
    times, q, qd, qdd = trajectory
    c = RecordingController(wire=wire)
    c.connect()
    try:
        traj = JointTrajectory(times, q, qd, qdd)
    except Exception:  # times not increasing: the trajectory type itself refuses it
        return
    try:
        c.move_joints(traj, speed=speed)
    except SafetyLimitError:
        assert c.sent == []
        return
    sent = c.sent[-1]
    if wire:
        assert_within_limits(sent, Q0, speed)
    else:
        vmax, amax = LIMITS.qd_max * speed, LIMITS.qdd_max * speed**2
        assert motion_excess(sent.times, sent.positions, sent.velocities, sent.accelerations, vmax, amax) <= 1 + 1e-9
