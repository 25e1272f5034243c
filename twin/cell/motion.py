"""The arm as the sorting loop moves it: run a trajectory and wait for it (a motion that may meet
resistance counts as blocked when it is late), stop, back off after a blocked motion, the observe pose,
and the lift high enough to carry a part over the bins.

:class:`CellArm` wraps a connected Controller with the cell's IK (:func:`cell_ik`), layout and settings
(:class:`~twin.cell.config.CellConfig`: speeds, timeouts, tolerances); the loop
(:class:`~twin.cell.episode.SortingCell`) decides what to move where. Joints in rad, poses 4x4 [m].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from twin.cell.config import CellConfig
from twin.cell.grasp import TIP_BELOW_TCP, half_turned
from twin.cell.layout import CellLayout
from twin.cell.placing import NUDGE_TIP_ABOVE_TABLE, Nudge
from twin.cell.records import EpisodeObserver
from twin.control.controller import Controller, SentMotion
from twin.control.ik import ArmIK, top_down_pose
from twin.control.kinematics import tcp_positions
from twin.control.motions import PickPlan, plan_pick, solve_or_raise
from twin.control.safety import check_workspace
from twin.control.trajectory import JointTrajectory, plan_cartesian_line, plan_joint_move
from twin.errors import MotionError, SafetyLimitError, TwinError, UnreachableError

#: Joint distance [rad] to the observe pose below which the arm is already there (no move is sent).
AT_OBSERVE = 1e-3


@dataclass(frozen=True)
class Running:
    """A motion sent by :meth:`CellArm.start`: its name, what the controller took, the clock [s] once sent
    (its trajectory's time 0, at most one reading late)."""

    name: str
    sent: SentMotion
    started: float

    def passed(self, q: np.ndarray) -> int:
        """Index of the sample of the sent trajectory nearest joints ``q`` [rad] (how far the arm got)."""
        return int(np.argmin(np.abs(self.sent.trajectory.positions - q).max(axis=1)))


#: Finger speed [m/s] below which the fingers count as stopped (the simulated servo's rest speed).
FINGER_REST_SPEED = 2e-3
#: Travel [m] and time [s] after a gripper command from which still fingers count as stopped, not as yet to
#: start (a cabinet may take a moment to pass the command on).
FINGER_START = 1e-3
FINGER_START_TIME = 0.05


def cell_ik(shoulder_lift_range: tuple[float, float] | None = None) -> ArmIK:
    """The arm's IK as the cell uses it: the shoulder lift kept in ``shoulder_lift_range`` [rad]
    (default: :attr:`CellConfig.shoulder_lift_range`, the upper arm at or above the horizontal)."""
    lo, hi = shoulder_lift_range or CellConfig().shoulder_lift_range
    inf = np.inf
    return ArmIK(q_min=[-inf, lo, -inf, -inf, -inf, -inf], q_max=[inf, hi, inf, inf, inf, inf])


class CellArm:
    """Motions of the sorting loop on ``controller``; every finished one is reported to ``observers``
    (``on_motion``). ``observe_seed`` (joints [rad], the arm's ready pose) is where the IK of the observe
    pose starts from."""

    def __init__(
        self,
        controller: Controller,
        ik: ArmIK,
        layout: CellLayout,
        config: CellConfig,
        observers: Sequence[EpisodeObserver],
        observe_seed: np.ndarray,
    ):
        self.controller = controller
        self.ik = ik
        self.layout = layout
        self.config = config
        self.observers = observers
        self.observe_seed = np.asarray(observe_seed, dtype=float)
        self._q_observe: np.ndarray | None = None  # solved once, on first use
        #: Set when a motion ended at its goal without coming to rest (see :meth:`finish`); the loop clears it.
        self.unsettled = False

    def run(
        self,
        name: str,
        trajectory: JointTrajectory,
        *,
        may_block: bool = False,
        speed: float | None = None,
        settled: bool = True,
    ) -> bool:
        """Execute ``trajectory`` and wait for it; False if it ``may_block`` and did not arrive.

        Moves through free space (approach, transfer, retreat, observe) count as arrived within
        ``free_tolerance``, so the next segment starts while the servos close the last millimetres; the
        descents, where the fingers meet the part, wait for ``arrive_tolerance``. Unless not ``settled``,
        the arm must also have come to rest (:meth:`finish`)."""
        return self.finish(self.start(name, trajectory, speed=speed), may_block=may_block, settled=settled)

    def start(self, name: str, trajectory: JointTrajectory, *, speed: float | None = None) -> Running:
        """Send ``trajectory`` (the ``name`` motion) and return at once; :meth:`finish` waits for it."""
        cfg = self.config
        try:
            sent = self.controller.move_joints(trajectory, speed=cfg.speed if speed is None else speed)
        except SafetyLimitError as exc:
            raise MotionError(f"the {name} motion was refused by the safety layer: {exc}") from exc
        # read once it is sent: on a clock of its own (a cabinet) the checks and the send take time, and a
        # reading from before would put the trajectory's points early (a frame taken "out of view" while
        # the arm is still in it, a descent blocked that had not yet had its time)
        return Running(name, sent, self.clock())

    def finish(
        self, running: Running, *, may_block: bool = False, tolerance: float | None = None, settled: bool = True
    ) -> bool:
        """Wait for a motion from :meth:`start` to arrive (within ``tolerance`` [rad]; default as :meth:`run`
        says; come to rest unless not ``settled``); the waiting ends ``blocked_after`` (may block) or
        ``motion_timeout`` past its planned end.

        A motion through free space whose trajectory has ended with the joints at its goal but that does
        not come to rest counts as arrived, and :attr:`unsettled` is set: something hanging from the
        gripper keeps the arm swinging (the loop then checks the gripper for a caught part)."""
        cfg = self.config
        end = running.started + running.sent.duration + (cfg.blocked_after if may_block else cfg.motion_timeout)
        if tolerance is None:
            tolerance = cfg.arrive_tolerance if running.name == "descend" else cfg.free_tolerance
        timeout = max(end - self.clock(), cfg.check_period)
        if self.wait(running.name, timeout=timeout, may_block=True, tolerance=tolerance, settled=settled):
            return True
        if may_block:
            return False
        status = self.controller.status()
        q = status.joints
        if not status.moving and q is not None and np.abs(q - running.sent.target).max() <= tolerance:
            self.unsettled = True
            for o in self.observers:
                o.on_motion(running.name, self.controller)
            return True
        raise MotionError(f"the arm did not finish the {running.name} motion in time; check the cabinet status")

    def wait(
        self,
        name: str,
        timeout: float | None = None,
        *,
        may_block: bool = False,
        tolerance: float | None = None,
        settled: bool = True,
    ) -> bool:
        """Wait up to ``timeout`` [s] (default: a gripper action's, ``settle_time + open_margin``) for the
        arm to arrive within ``tolerance`` [rad] (default ``arrive_tolerance``) and, if ``settled``, come to
        rest (:meth:`Controller.wait_until_reached`); False if it ``may_block`` and did not, MotionError if
        it may not."""
        ctrl, cfg = self.controller, self.config
        timeout = timeout if timeout is not None else cfg.settle_time + cfg.open_margin
        tolerance = tolerance if tolerance is not None else cfg.arrive_tolerance
        if not ctrl.wait_until_reached(timeout, tolerance=tolerance, settled=settled):
            if may_block:
                return False
            raise MotionError(f"the arm did not finish the {name} motion in time; check the cabinet status")
        for o in self.observers:
            o.on_motion(name, ctrl)
        return True

    def wait_fingers(self, name: str, timeout: float, *, opening: float | None = None) -> bool:
        """Wait up to ``timeout`` [s] for the fingers alone, the arm settling meanwhile: until they are open at
        least ``opening`` [m] or, without it, until they have stopped (on a part, or shut: slower than
        FINGER_REST_SPEED between two readings ``check_period`` apart, once they have moved FINGER_START or
        had FINGER_START_TIME to start); False if they did not."""
        ctrl, cfg = self.controller, self.config
        t0 = self.clock()
        w0 = w = ctrl.read_gripper()
        while opening is None or w < opening:
            now = self.clock()
            if now >= t0 + timeout:
                return False
            ctrl.wait_until_clock(now + cfg.check_period)
            last, w = w, ctrl.read_gripper()
            started = abs(w - w0) > FINGER_START or now + cfg.check_period - t0 >= FINGER_START_TIME
            if opening is None and started and abs(w - last) < FINGER_REST_SPEED * cfg.check_period:
                break
        for o in self.observers:
            o.on_motion(name, ctrl)
        return True

    def stop(self) -> None:
        """Stop the arm and give it ``stop_timeout`` to come to rest."""
        self.controller.stop()
        self.wait("stop", timeout=self.config.stop_timeout, may_block=True)

    def move_to(self, q_goal: np.ndarray, speed: float) -> JointTrajectory:
        """A joint-space move from the measured joints to ``q_goal`` at ``speed`` (a fraction of the limits)."""
        return plan_joint_move_to(self.controller, q_goal, speed)

    def plan_over(
        self,
        q_start: np.ndarray,
        T_options: Sequence[np.ndarray],
        clearances: Sequence[float],
        speed: float,
        v_start: np.ndarray | None = None,
        entry_speed: float = 0.0,
    ) -> tuple[PickPlan | None, str]:
        """The motion from ``q_start`` (moving at joint velocities ``v_start`` [rad/s], default at rest) down
        to the first reachable of ``T_options`` (tool poses, best first), arriving over it at the first of
        ``clearances`` [m] that works, at ``speed``, handing over to the descent at TCP speed
        ``entry_speed`` [m/s] (0: at rest over the pose); (plan, "") or (None, why the last try failed)."""
        why = ""
        for clearance in clearances:
            for T in T_options:
                try:
                    plan = plan_pick(
                        self.ik,
                        q_start,
                        T,
                        self.controller.limits,
                        clearance=clearance,
                        speed=speed,
                        tcp_speed=self.config.tcp_speed,
                        tcp_accel=self.config.tcp_accel,
                        v_start=v_start,
                        entry_speed=entry_speed,
                    )
                    return plan, ""
                except UnreachableError as exc:
                    why = str(exc)
        return None, why

    def back_off(self, q_clear: np.ndarray) -> None:
        """After a blocked motion: stop, open, and go back slowly to ``q_clear`` (above the part), or
        straight to the observe pose if even that is blocked."""
        ctrl, speed = self.controller, self.config.back_off_speed
        self.stop()
        ctrl.open_gripper()
        if not self.run("lift", self.move_to(q_clear, speed), may_block=True):
            self.stop()
            self.run("observe", self.move_to(self.observe_q(ctrl.read_joints()), speed))

    def lift_off(self, plan: PickPlan, top: float) -> JointTrajectory:
        """The lift off the table with the part held, straight up to TCP height ``top`` [m] (for a carry to a
        bin :func:`placing.carry_height`: it may pass over other bins) or to the planned lift point if that
        is higher, leaving its top at ``lift_exit_speed`` so that the carry takes over without a stop; the
        planned lift (which stops at its top) where the line cannot be reached."""
        T_high = plan.T_grasp.copy()
        T_high[2, 3] = max(top, plan.T_above[2, 3])
        lim, cfg = self.controller.limits, self.config
        try:
            return plan_cartesian_line(
                self.ik,
                plan.T_grasp,
                T_high,
                plan.descend.end,
                lim.qd_max,
                lim.qdd_max,
                speed=cfg.holding_speed,
                tcp_speed=cfg.tcp_speed,
                tcp_accel=cfg.tcp_accel,
                dt=lim.command_period,
                v_end=cfg.lift_exit_speed,
            )
        except UnreachableError:
            return plan.lift

    def nearest_yaw(
        self, T: np.ndarray, q: np.ndarray, allowed: Callable[[np.ndarray], bool] | None = None
    ) -> np.ndarray:
        """``T`` or ``T`` turned half a turn about the tool axis (the same grasp for the symmetric fingers),
        whichever the wrist reaches with less rotation from the tool yaw at joints ``q``; only those that are
        ``allowed`` (e.g. the marker plate clear, :func:`twin.cell.grasp.marker_plate_clear`), UnreachableError
        if neither is."""
        T_now = self.ik.forward(q)

        def turn(Ta):
            R = T_now[:3, :3].T @ Ta[:3, :3]
            return abs(np.arctan2(R[1, 0], R[0, 0]))

        options = [Ta for Ta in (T, half_turned(T)) if allowed is None or allowed(Ta)]
        if not options:
            raise UnreachableError("neither way round is allowed (the marker plate would meet something)")
        return min(options, key=turn)

    def observe_q(self, q_from: np.ndarray) -> np.ndarray:
        """Joints [rad] of the observe pose (where the arm is out of the camera's view) nearest ``q_from``."""
        if self._q_observe is None:
            T = top_down_pose(self.layout.observe_position)
            self._q_observe = solve_or_raise(self.ik, T, self.observe_seed, "observe").q
        # the same pose with each joint a whole turn nearer to where it is: without this a pan angle a
        # turn away swings the arm round the far side of the cell, through the other row of bins
        return self.ik.nearest_equivalent(self._q_observe, q_from)

    def observe_move(self, q_from: np.ndarray) -> JointTrajectory:
        """Joint move from ``q_from`` to the observe pose; through the ready pose (``observe_seed``) when the
        straight joint path would take the tool out of the workspace box (from the boot pose the pan swings
        the tool round behind the base)."""
        lim = self.controller.limits
        speed, dt = self.config.speed, lim.command_period
        direct = plan_joint_move(q_from, self.observe_q(q_from), lim.qd_max, lim.qdd_max, speed=speed, dt=dt)
        try:
            check_workspace(direct.positions, lim)
        except SafetyLimitError:
            via = self.ik.nearest_equivalent(self.observe_seed, q_from)
            first = plan_joint_move(q_from, via, lim.qd_max, lim.qdd_max, speed=speed, dt=dt)
            return first.then(plan_joint_move(via, self.observe_q(via), lim.qd_max, lim.qdd_max, speed=speed, dt=dt))
        return direct

    def check_move(self, q_from: np.ndarray) -> JointTrajectory:
        """Joint move from ``q_from`` to the gripper-check pose over the table (``layout.check_position``
        and ``check_yaw``: where the camera sees the open fingers from the side)."""
        T = top_down_pose(self.layout.check_position, self.layout.check_yaw)
        q = self.ik.nearest_equivalent(solve_or_raise(self.ik, T, q_from, "gripper check").q, q_from)
        return plan_joint_move_to(self.controller, q, self.config.speed)

    def put_down(self, spot: np.ndarray, side: float) -> None:
        """Put a caught part down on the free ``spot`` [m] of the table: over it, straight down until the TCP
        is ``unhook_height`` above the table (or the fingers meet something: the part rests on the table),
        close and open the fingers (what is wedged between them is squeezed and let go), slide the open
        fingers ``unhook_slide`` along the closing axis towards ``side`` (the sign of the tool y on which the
        caught part lies: the finger it sticks to moves away from it while the table holds it), and rise
        straight up."""
        cfg, ctrl, lim = self.config, self.controller, self.controller.limits
        q = ctrl.read_joints()
        T_now = ctrl.read_tcp_pose()
        T_down = top_down_pose([spot[0], spot[1], self.layout.table_height + cfg.unhook_height], self.layout.check_yaw)
        clearance = max(T_now[2, 3] - T_down[2, 3], cfg.approach_clearance)
        plan = plan_pick(self.ik, q, T_down, lim, clearance=clearance, speed=cfg.speed, tcp_speed=cfg.tcp_speed)
        self.run("descend", plan.approach.then(plan.descend), may_block=True)
        ctrl.close_gripper(cfg.grip_force)
        self.wait("close", timeout=cfg.settle_time + cfg.close_margin, may_block=True)
        ctrl.open_gripper()
        self.wait("release", may_block=True)
        here = ctrl.read_tcp_pose()
        aside = here.copy()
        aside[:3, 3] += cfg.unhook_slide * np.sign(side or 1.0) * here[:3, 1]
        up = aside.copy()
        up[2, 3] = self.ik.forward(plan.lift.end)[2, 3]
        for T_from, T_to in ((here, aside), (aside, up)):
            self._slow_line(T_from, T_to, plan.lift.end)

    def _slow_line(self, T_from: np.ndarray, T_to: np.ndarray, q_fallback: np.ndarray) -> None:
        """A straight TCP line from ``T_from`` to ``T_to`` at ``back_off_speed`` (a joint move to
        ``q_fallback`` where the line cannot be reached) that may meet resistance: stopped where it does."""
        cfg, ctrl, lim = self.config, self.controller, self.controller.limits
        try:
            move = plan_cartesian_line(
                self.ik,
                T_from,
                T_to,
                ctrl.read_joints(),
                lim.qd_max,
                lim.qdd_max,
                speed=cfg.back_off_speed,
                tcp_speed=cfg.tcp_speed,
                dt=lim.command_period,
            )
        except UnreachableError:
            move = self.move_to(q_fallback, cfg.back_off_speed)
        if not self.run("lift", move, may_block=True):
            self.stop()

    def push_over(self, position: np.ndarray, direction: np.ndarray, top: float) -> bool:
        """Push over a part standing at ``position`` [m] whose top is at height ``top`` [m] (base frame) in
        the horizontal unit ``direction`` (:func:`twin.cell.placing.push_direction`): go down ``topple_start``
        before the part to ``topple_height`` of its height above the table and move straight through it to
        ``topple_push`` past its centre (:meth:`push`)."""
        cfg = self.config
        z = self.layout.table_height + cfg.topple_height * (top - self.layout.table_height)
        return self.push(position, direction, cfg.topple_start, cfg.topple_start + cfg.topple_push, z, top)

    def nudge(self, nudge: Nudge, top: float) -> bool:
        """Slide a lying part whose top is at height ``top`` [m] across the table
        (:func:`twin.cell.placing.nudge_direction`): the fingers push at half its height, their tips at least
        NUDGE_TIP_ABOVE_TABLE above the table (:meth:`push`)."""
        table = self.layout.table_height
        z = max(table + 0.5 * (top - table), table + TIP_BELOW_TCP + NUDGE_TIP_ABOVE_TABLE)
        return self.push(nudge.position, nudge.direction, nudge.start_back, nudge.travel, z, max(top, z))

    def push(
        self, position: np.ndarray, direction: np.ndarray, start_back: float, travel: float, z: float, top: float
    ) -> bool:
        """Push what stands or lies at ``position`` [m] (top at height ``top`` [m], base frame) along the
        horizontal unit ``direction``: close the fingers (a compact pusher), go down ``start_back`` [m] behind
        ``position`` to TCP height ``z`` [m], move straight ``travel`` [m] along ``direction``, rise straight
        up and open. False if the way down was blocked (the arm backed off; nothing was pushed);
        UnreachableError, before anything moves, where the push cannot be reached."""
        cfg, ctrl, lim = self.config, self.controller, self.controller.limits
        d = np.r_[np.asarray(direction, dtype=float)[:2], 0.0]
        p = np.r_[np.asarray(position, dtype=float)[:2], 0.0]
        q = ctrl.read_joints()
        # closed, the fingers are a square block: any yaw pushes alike, so the one nearest the wrist's
        yaw = float(np.arctan2(d[1], d[0]))
        T_start = self.nearest_yaw(top_down_pose(p - d * start_back + [0, 0, z], yaw), q)
        plan = plan_pick(
            self.ik,
            q,
            T_start,
            lim,
            clearance=top - z + cfg.approach_clearance,
            speed=cfg.speed,
            tcp_speed=cfg.tcp_speed,
        )
        T_end = T_start.copy()
        T_end[:3, 3] += d * travel
        line = {"speed": cfg.back_off_speed, "tcp_speed": cfg.tcp_speed, "dt": lim.command_period}
        # planned before anything moves: an UnreachableError leaves the arm where it is
        push = plan_cartesian_line(self.ik, T_start, T_end, plan.descend.end, lim.qd_max, lim.qdd_max, **line)
        ctrl.close_gripper(cfg.grip_force)
        self.wait("close", timeout=cfg.settle_time + cfg.close_margin, may_block=True)
        if not self.run("descend", plan.approach.then(plan.descend), may_block=True):
            self.back_off(plan.descend.start)
            return False
        if not self.run("push", push, may_block=True):
            self.stop()  # it met more than the part: leave it there
        here = ctrl.read_tcp_pose()
        up = here.copy()
        up[2, 3] = max(top, here[2, 3]) + cfg.approach_clearance
        self._slow_line(here, up, plan.descend.start)
        ctrl.open_gripper()
        self.wait("release", may_block=True)
        return True

    def at_observe(self) -> bool:
        """Whether the arm is at the observe pose (within ``free_tolerance`` per joint)."""
        q = self.controller.read_joints()
        return bool(np.max(np.abs(q - self.observe_q(q))) < self.config.free_tolerance)

    def move_to_observe(self) -> None:
        q = self.controller.read_joints()
        if np.max(np.abs(q - self.observe_q(q))) >= AT_OBSERVE:
            self.run("observe", self.observe_move(q))

    def halt(self) -> None:
        """Stop the arm where it is after an error (best effort: the link may be gone)."""
        try:
            if self.controller.is_connected:
                self.controller.stop()
        except TwinError:
            pass

    def clock(self) -> float:
        """The controller's clock [s] (0 when it cannot be read)."""
        try:
            return float(self.controller.status().time)
        except TwinError:
            return 0.0


def plan_joint_move_to(controller: Controller, q_goal: np.ndarray, speed: float) -> JointTrajectory:
    """A joint-space move from the measured joints to ``q_goal`` within the controller's limits."""
    lim = controller.limits
    return plan_joint_move(
        controller.read_joints(), q_goal, lim.qd_max, lim.qdd_max, speed=speed, dt=lim.command_period
    )


def clear_time(layout: CellLayout, trajectory: JointTrajectory) -> float | None:
    """Time [s into ``trajectory``] from which the TCP stays out of the camera's view of the table
    (:meth:`CellLayout.camera_clear`) to the end; None if it ends in view."""
    clear = np.array([layout.camera_clear(p) for p in tcp_positions(trajectory.positions)])
    if not clear[-1]:
        return None
    first = 0 if clear.all() else len(clear) - int(np.argmin(clear[::-1]))
    return float(trajectory.times[first])


def check_time(layout: CellLayout, carry: JointTrajectory, perception_time: float) -> float | None:
    """When [s into ``carry``] to take the frame that checks which part is held: as late as its detections
    are still ready (``perception_time`` [s] later) when ``carry`` (the carry and the descent into the bin:
    the release waits for them) ends, with the arm out of the camera's view (:func:`clear_time`) from then
    on; None if the arm leaves the view too late (it has to stop over the place for them). As late as that,
    the parts the pick disturbed have come to rest, and the frame serves the next pick too."""
    t = clear_time(layout, carry)
    latest = carry.duration - perception_time
    return latest if t is not None and t <= latest else None
