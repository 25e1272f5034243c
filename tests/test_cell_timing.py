"""The cell's timing without whole episodes: when the check frame is taken on a running carry, what the
backend's clock does while the loop waits for it, and how the cell's time is split into phases."""

from __future__ import annotations

import numpy as np
import pytest

from twin.cell.config import CellConfig
from twin.cell.layout import sim_layout
from twin.cell.motion import CellArm, cell_ik, check_time, clear_time
from twin.cell.records import PHASES, PhaseTimer
from twin.control.controller import ControllerStatus, SentMotion
from twin.control.ik import top_down_pose
from twin.control.kinematics import tcp_positions
from twin.control.safety import MotionLimits
from twin.control.sim_backend import SimController
from twin.control.trajectory import plan_cartesian_line, plan_joint_move
from twin.errors import MotionError, SafetyLimitError
from twin.sim.cell import SimCell
from twin.sim.robot_spec import READY_QPOS
from twin.sim.servo import GRIPPER_SPEED

LIMITS = MotionLimits()


@pytest.fixture(scope="module")
def carry():
    """A carry as the loop plans it: straight up off the table, handing over at 0.3 m/s to a joint move
    that ends over the valve bin."""
    layout, ik = sim_layout(), cell_ik()
    T_grasp = top_down_pose([0.45, 0.05, 0.03])
    q_grasp = ik.solve(T_grasp, READY_QPOS).q
    T_top = top_down_pose([0.45, 0.05, 0.22])
    lift = plan_cartesian_line(ik, T_grasp, T_top, q_grasp, LIMITS.qd_max, LIMITS.qdd_max, tcp_speed=0.5, v_end=0.3)
    over_bin = np.array(layout.bins["valve"].centre) + [0.0, 0.0, 0.25]
    q_bin = ik.solve(top_down_pose(over_bin), lift.end).q
    return lift.then(plan_joint_move(lift.end, q_bin, LIMITS.qd_max, LIMITS.qdd_max, v_start=lift.velocities[-1]))


def test_the_check_frame_is_taken_out_of_the_cameras_view_as_late_as_its_detections_allow(carry) -> None:
    layout = sim_layout()
    t = clear_time(layout, carry)
    assert t is not None and 0.0 < t < carry.duration
    clear = [layout.camera_clear(p) for p in tcp_positions(carry.positions)]
    k = int(np.searchsorted(carry.times, t))
    assert all(clear[k:]) and not clear[k - 1]  # the first sample from which the view stays clear
    # the check frame is taken as late as its detections are ready when the carry ends, and only with the
    # arm out of the view
    half = 0.5 * (carry.duration - t)
    assert check_time(layout, carry, perception_time=half) == pytest.approx(carry.duration - half)
    assert check_time(layout, carry, perception_time=carry.duration - t) == pytest.approx(t)
    assert check_time(layout, carry, perception_time=carry.duration - t + 0.01) is None
    # a motion that ends over the table never gives a clear view
    back = plan_joint_move(carry.end, carry.start, LIMITS.qd_max, LIMITS.qdd_max)
    assert clear_time(layout, back) is None and check_time(layout, back, 0.0) is None


def test_waiting_for_the_clock_lets_a_running_motion_go_on_and_arrive(carry) -> None:
    sim = SimCell.build([])
    with SimController(sim=sim) as ctrl:
        assert ctrl.clock_stands_while_idle
        start = ctrl.read_joints()
        approach = plan_joint_move(start, carry.start, LIMITS.qd_max, LIMITS.qdd_max)
        ctrl.move_joints(approach)
        assert ctrl.wait_until_reached(approach.duration + 2.0, tolerance=2e-3)
        ctrl.move_joints(carry)
        t0 = ctrl.status().time
        ctrl.wait_until_clock(t0 + 0.5 * carry.duration)
        # the clock is where it was asked to be, and the arm is on the plan there (the servos lag a little)
        assert ctrl.status().time == pytest.approx(t0 + 0.5 * carry.duration, abs=0.003)
        q_plan, *_ = carry.sample(0.5 * carry.duration)
        assert ctrl.status().moving and np.abs(ctrl.read_joints() - q_plan).max() < 0.02
        before = ctrl.status().time
        ctrl.wait_until_clock(before - 1.0)  # a time already past: returns at once
        assert ctrl.status().time == before
        assert ctrl.wait_until_reached(carry.duration, tolerance=5e-3)
        with pytest.raises(SafetyLimitError, match="clock time"):
            ctrl.wait_until_clock(float("nan"))
    with SimController(sim=SimCell.build([]), realtime=True, pace=50.0) as ctrl:
        assert not ctrl.clock_stands_while_idle  # its clock runs by itself: host time shows on it
        t0 = ctrl.status().time
        ctrl.wait_until_clock(t0 + 0.5)
        assert ctrl.status().time >= t0 + 0.5


def test_phase_timer_splits_the_clock_into_phases() -> None:
    now = [10.0]
    timer = PhaseTimer(lambda: now[0])
    timer.enter("perception")
    now[0] = 10.25
    timer.enter("approach")
    now[0] = 11.5
    timer.enter("carry")
    now[0] = 13.0
    timer.enter("place", at=12.0)  # the carry handed over to the descent at 12.0 s
    now[0] = 14.0
    first = timer.take()
    assert first == pytest.approx({"perception": 0.25, "approach": 1.25, "carry": 0.5, "place": 2.0})
    assert sum(first.values()) == pytest.approx(14.0 - 10.0)  # every second counted once
    now[0] = 14.5
    timer.enter("perception", at=13.0)  # never before the running phase started
    now[0] = 15.0
    assert timer.take() == pytest.approx({"place": 0.0, "perception": 1.0})
    assert set(first) <= set(PHASES)


class SwingingArm:
    """A controller stand-in whose arm ends every trajectory ``offset`` [rad] from its goal and never comes
    to rest (a part hanging from the gripper swings it)."""

    limits = LIMITS

    def __init__(self, offset: float):
        self.offset, self.t, self.sent = offset, 0.0, None

    def move_joints(self, trajectory, *, speed=1.0):
        self.sent = SentMotion(trajectory, speed)
        return self.sent

    def wait_until_reached(self, timeout, *, tolerance=1e-3, settled=True):
        self.t += timeout
        return False

    def status(self):
        q = READY_QPOS if self.sent is None else self.sent.target + self.offset
        return ControllerStatus("swinging", True, False, q, 0.09, self.t)


def test_a_free_move_that_reaches_its_goal_but_keeps_swinging_counts_as_arrived_and_flags_it() -> None:
    move = plan_joint_move(READY_QPOS, READY_QPOS + 0.2, LIMITS.qd_max, LIMITS.qdd_max)
    config = CellConfig()
    swinging = CellArm(SwingingArm(0.5 * config.free_tolerance), cell_ik(), sim_layout(), config, [], READY_QPOS)
    assert swinging.run("retreat", move) and swinging.unsettled
    # a descent that may meet resistance is blocked, not swinging
    assert not CellArm(SwingingArm(0.0), cell_ik(), sim_layout(), config, [], READY_QPOS).run(
        "descend", move, may_block=True
    )
    # an arm that is not at its goal has not arrived: that is the cabinet's problem
    stuck = CellArm(SwingingArm(2 * config.free_tolerance), cell_ik(), sim_layout(), config, [], READY_QPOS)
    with pytest.raises(MotionError, match="did not finish the retreat motion"):
        stuck.run("retreat", move)
    assert not stuck.unsettled


class BusySender(SwingingArm):
    """A controller stand-in on a clock of its own (a cabinet) on which sending a trajectory takes ``cost``
    [s]: the host's checks and the first batch. It arrives exactly when the wait it is given ends, if
    that is at least the trajectory's duration after it started."""

    def __init__(self, cost: float):
        super().__init__(0.0)
        self.cost, self.started = cost, None

    def move_joints(self, trajectory, *, speed=1.0):
        self.t += self.cost
        self.started = self.t
        return super().move_joints(trajectory, speed=speed)

    def wait_until_reached(self, timeout, *, tolerance=1e-3, settled=True):
        self.t += timeout
        return self.t >= self.started + self.sent.duration


def test_a_motion_is_timed_from_when_it_was_sent_on_a_clock_that_runs_while_the_host_sends() -> None:
    move = plan_joint_move(READY_QPOS, READY_QPOS + 0.2, LIMITS.qd_max, LIMITS.qdd_max)
    config = CellConfig()
    ctrl = BusySender(cost=2 * config.blocked_after)  # longer than a descent is given past its end
    arm = CellArm(ctrl, cell_ik(), sim_layout(), config, [], READY_QPOS)
    running = arm.start("descend", move)
    assert running.started == ctrl.started  # trajectory time 0: once sent, not before the checks
    assert arm.finish(running, may_block=True)  # so the descent had its whole time, and is not blocked


def test_a_wait_that_need_not_settle_ends_once_the_arm_is_within_tolerance(carry) -> None:
    with SimController(sim=SimCell.build([])) as ctrl:
        ctrl.move_joints(plan_joint_move(ctrl.read_joints(), carry.start, LIMITS.qd_max, LIMITS.qdd_max))
        assert ctrl.wait_until_reached(10.0, tolerance=2e-3)
        ctrl.move_joints(carry)
        t0 = ctrl.status().time
        assert ctrl.wait_until_reached(carry.duration + 2.0, tolerance=2e-2, settled=False)
        t_within = ctrl.status().time
        assert t_within >= t0 + carry.duration - 0.01  # the trajectory has ended
        assert np.abs(ctrl.read_joints() - carry.end).max() < 2e-2
        # the servos were still taking up the last of it: coming to rest takes longer
        assert ctrl.wait_until_reached(2.0, tolerance=2e-2)
        assert ctrl.status().time > t_within + 0.05


def test_the_fingers_let_go_as_soon_as_they_are_open_wide_enough() -> None:
    config = CellConfig()
    with SimController(sim=SimCell.build([])) as ctrl:
        arm = CellArm(ctrl, cell_ik(), sim_layout(), config, [], READY_QPOS)
        ctrl.close_gripper(20.0)
        # closing on nothing: the fingers stop when shut, at the gripper's speed, and the wait ends then
        t0 = ctrl.status().time
        assert arm.wait_fingers("close", 1.0) and ctrl.read_gripper() < 1e-3
        travel = ctrl.limits.gripper_max_opening / GRIPPER_SPEED
        assert t0 + 0.9 * travel < ctrl.status().time < t0 + travel + 0.1
        ctrl.open_gripper()
        assert arm.wait_fingers("release", 1.0, opening=0.05) and ctrl.read_gripper() >= 0.05
        # wider than the fingers go: not open after a gripper action's time
        t0 = ctrl.status().time
        assert not arm.wait_fingers("release", 0.5, opening=ctrl.limits.gripper_max_opening + 0.01)
        assert ctrl.status().time == pytest.approx(t0 + 0.5, abs=0.02)
