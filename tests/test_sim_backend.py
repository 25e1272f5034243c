"""The simulated backend: servo tracking of a pick in physics, force-limited grasp, bounded stop, pacing."""

from __future__ import annotations

import time

import numpy as np
import pytest

from twin.control.ik import ArmIK, top_down_pose
from twin.control.kinematics import tcp_pose, tcp_positions
from twin.control.motions import plan_pick, plan_transfer
from twin.control.sim_backend import SimController
from twin.geometry import make_transform, quat_to_mat, rotation_about_z
from twin.scene.catalog import part_info
from twin.sim.cell import SimCell

PART = "valve"
GRIP_FORCE = 30.0  # [N] per finger


@pytest.fixture(scope="module")
def ik() -> ArmIK:
    return ArmIK()


def _tcp_tracking_error(c: SimController, since: int) -> np.ndarray:
    log = c.execution_log()
    return np.linalg.norm(tcp_positions(log.q_measured[since:]) - tcp_positions(log.q_desired[since:]), axis=1)


def _run(c: SimController, traj) -> tuple[float, float]:
    """Execute ``traj``; returns (largest TCP tracking error, final TCP error vs the plan's end) [m]."""
    since = len(c.execution_log().times)
    c.move_joints(traj)
    assert c.wait_until_reached(10.0)
    error = _tcp_tracking_error(c, since).max()
    final = np.linalg.norm(c.sim.tcp_pose()[:3, 3] - tcp_pose(traj.end)[:3, 3])
    return float(error), float(final)


@pytest.mark.parametrize("sleep", [False, True], ids=["awake", "resting-bodies-asleep"])
def test_pick_motion_tracks_within_2_mm_settles_within_1_mm_and_lifts_the_part(ik: ArmIK, sleep: bool) -> None:
    info = part_info(PART)
    T_part = make_transform(rotation_about_z(0.4) @ quat_to_mat(info.rest_quat), [0.52, 0.06, info.rest_height + 0.001])
    sim = SimCell.build([PART], poses=[T_part])
    with SimController(sim=sim, record=True, sleep=sleep) as c:
        q_start = c.read_joints()
        np.testing.assert_array_equal(q_start, sim.data.qpos[sim.arm_qpos_adr])  # read from the simulation
        T_grasp = sim.part_pose(0) @ info.T_part_grasp
        plan = plan_pick(ik, q_start, T_grasp, c.limits)
        results = {}
        results["approach"] = _run(c, plan.approach)
        results["descend"] = _run(c, plan.descend)
        c.close_gripper(GRIP_FORCE)
        assert c.wait_until_reached(2.0)
        # the fingers stopped on the part, squeezing with the force asked and no more
        assert c.read_gripper() == pytest.approx(info.grasp_width, abs=0.004)
        assert abs(sim.data.actuator_force[sim.grip_actuator_id]) <= GRIP_FORCE + 1e-6
        z_before = sim.part_pose(0)[2, 3]
        results["lift"] = _run(c, plan.lift)
        to_bin = plan_transfer(ik, c.read_joints(), top_down_pose([0.42, -0.47, 0.20]), c.limits)
        results["transfer"] = _run(c, to_bin)
        assert sim.part_pose(0)[2, 3] - z_before > 0.09  # carried up with the gripper: contact is physical
        for segment, (tracking, final) in results.items():
            assert tracking < 0.002, (segment, tracking)
            assert final < 0.001, (segment, final)
        c.open_gripper()
        assert c.wait_until_reached(3.0)
        assert not sim.warnings()


def test_without_feedforward_the_servo_lag_is_centimetres() -> None:
    """The position servos really are what moves the arm: their 0.2 s lag shows without feed-forward."""
    with SimController(record=True, feedforward=False) as c:
        q0 = c.read_joints()
        c.move_joints(q0 + np.array([-0.8, 0.0, 0.0, 0.0, 0.0, 0.0]))
        assert c.wait_until_reached(10.0)
        assert _tcp_tracking_error(c, 0).max() > 0.05


def test_stop_halts_within_the_braking_time_bound() -> None:
    with SimController(record=True) as c:
        q0 = c.read_joints()
        c.move_joints(q0 + np.array([-2.5, 0.0, 0.0, 0.0, 0.0, 2.5]))
        c.advance(0.5)  # mid-acceleration, well under way
        speed_at_stop = np.abs(c.sim.data.qvel[c.sim.arm_dof_adr]).max()
        assert speed_at_stop > 1.0
        q_at_stop = c.read_joints()
        t_stop = c.sim.data.time
        c.stop()
        bound = c.limits.stop_time + 0.5  # commanded braking plus the servos settling
        assert c.wait_until_reached(bound)
        halted_after = c.sim.data.time - t_stop
        assert halted_after <= bound
        # it stopped along the path, short of the goal, within the braking distance
        travelled = np.abs(c.read_joints() - q_at_stop).max()
        assert travelled < speed_at_stop**2 / (2 * c.limits.qdd_max.min()) + 0.05
        assert np.abs(c.read_joints() - q0).max() < 2.4
        assert np.abs(c.sim.data.qvel[c.sim.arm_dof_adr]).max() < 2e-3
        c.stop()  # stopping at rest is harmless


def test_backend_and_cabinet_share_one_servo_model() -> None:
    """twin.sim.servo.ArmServos: feed-forward, rest test and finger opening for the backend and the cabinet."""
    from twin.control.cabinet import VirtualCabinet
    from twin.sim.servo import GRIPPER_SPEED, ArmServos

    sim = SimCell.build([])
    servos = ArmServos(sim)
    m, d = sim.model, sim.data
    q = sim.arm_qpos
    # at rest the feed-forward only carries the bias force the model's gravity compensation leaves
    dofs = sim.arm_dof_adr
    expected = q + (d.qfrc_bias[dofs] - d.qfrc_gravcomp[dofs]) / servos.kp
    np.testing.assert_allclose(servos.command(q, np.zeros(6), np.zeros(6)), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(servos.lead, 0.2)  # kv / kp of every servo
    assert servos.at_rest() and servos.gripper_opening() == pytest.approx(servos.max_opening, abs=1e-4)
    servos.command_gripper(0.03, 20.0)
    assert m.actuator_forcerange[servos.grip_id, 1] == 20.0 and servos.grip_force == 20.0
    assert not servos.at_rest()  # a fresh gripper command counts as moving
    # the setpoint moves at the gripper's speed: 60 mm of closing take 0.4 s, not one step
    dt = m.opt.timestep
    for _ in range(round(0.2 / dt)):
        servos.advance_gripper(dt)
        sim.step(1)
    assert servos.gripper_opening() == pytest.approx(servos.max_opening - 0.2 * GRIPPER_SPEED, abs=3e-3)
    for _ in range(round(0.4 / dt)):
        servos.advance_gripper(dt)
        sim.step(1)
    assert servos.gripper_opening() == pytest.approx(0.03, abs=1e-3)
    # fingers held apart while the setpoint closed on past them (as on a part): opening starts from the
    # fingers, not from the setpoint
    d.ctrl[servos.grip_id] = servos.max_opening
    servos.command_gripper(servos.max_opening)
    assert d.ctrl[servos.grip_id] == pytest.approx(servos.max_opening - servos.gripper_opening(), abs=1e-9)
    with SimController(sim=sim) as c:
        assert c.read_gripper() == servos.gripper_opening()
    assert isinstance(VirtualCabinet(sim).servos, ArmServos)


def _follow_step_by_step(sim: SimCell, traj, t0: float, steps: int, integral: np.ndarray) -> np.ndarray:
    """The backend's servo law written out one physics step at a time (the reference its batched loop
    must equal): the trajectory's sample at the time before the step, integral term, feed-forward."""
    from twin.control.sim_backend import INTEGRAL_LIMIT, INTEGRAL_TIME
    from twin.sim.servo import ArmServos

    servos, dt = ArmServos(sim), sim.model.opt.timestep
    for _ in range(steps):
        q, qd, qdd = traj.sample(sim.data.time - t0)
        error = q - sim.data.qpos[sim.arm_qpos_adr]
        integral = np.clip(integral + error * (dt / INTEGRAL_TIME), -INTEGRAL_LIMIT, INTEGRAL_LIMIT)
        sim.data.ctrl[sim.arm_actuator_ids] = servos.command(q + integral, qd, qdd)
        sim.step(1)
    return integral


def test_the_batched_servo_loop_steps_exactly_like_the_servo_law_step_by_step() -> None:
    """The backend samples a trajectory for all its steps at once: the arm must move exactly (bit for bit)
    as with the law applied step by step, also when something else steps the physics in between."""
    move = np.array([-0.8, 0.3, -0.4, 0.2, 0.5, 0.6])
    with SimController(sim=SimCell.build(["valve"], seed=3)) as c:
        t0 = float(c.sim.data.time)
        traj = c.move_joints(c.read_joints() + move).trajectory
        for seconds in (0.013, 0.15, 0.002, 0.2):  # uneven chunks, as the cell's waits ask for
            c.advance(seconds)
        c.sim.step(3)  # stepped outside the controller: the backend samples from the time it finds
        c.advance(0.1)
        batched_qpos, steps = c.sim.data.qpos.copy(), round((c.sim.data.time - t0) / c.sim.model.opt.timestep)
    assert 0.4 < c.sim.data.time - t0 < traj.duration  # still under way: every step followed the trajectory
    reference = SimCell.build(["valve"], seed=3)
    r_t0 = float(reference.data.time)
    assert r_t0 == t0
    integral = _follow_step_by_step(reference, traj, r_t0, steps - 53, np.zeros(6))
    # the 3 outside steps hold the last command, then the law goes on
    reference.step(3)
    _follow_step_by_step(reference, traj, r_t0, 50, integral)
    np.testing.assert_array_equal(batched_qpos, reference.data.qpos)


def test_real_time_mode_never_runs_ahead_of_the_wall_clock() -> None:
    with SimController(realtime=True) as c:
        q0 = c.read_joints()
        sim_start, wall_start = c.sim.data.time, time.monotonic()
        sent = c.move_joints(q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.3]))
        assert c.wait_until_reached(5.0)
        sim_elapsed, wall_elapsed = c.sim.data.time - sim_start, time.monotonic() - wall_start
        assert sim_elapsed >= sent.duration
        assert sim_elapsed <= wall_elapsed * 1.05 + 0.05  # at most one re-anchored lag ahead
        np.testing.assert_allclose(c.read_joints(), sent.target, atol=1e-3)
    assert c._thread is None  # the stepping thread ended with disconnect


def test_motion_is_logged_to_rerun(tmp_path) -> None:
    from twin.viz import start_recording
    from twin.viz.motion import MotionLogger

    path = tmp_path / "motion.rrd"
    rec = start_recording("motion-test", path=path)
    logger = MotionLogger(rec)
    with SimController(record=True) as c:
        sent = c.move_joints(c.read_joints() + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]))
        c.wait_until_reached(5.0)
        log = c.execution_log()
    logger.log_target("goal", tcp_pose(sent.target))
    logger.log_planned(sent.trajectory, start_time=float(log.times[0]))
    logger.log_executed(log.times, log.q_measured, log.q_desired)
    rec.flush()
    assert path.stat().st_size > 10_000
