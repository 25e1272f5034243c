"""The sorting loop: capture -> detect -> localise -> choose a part -> grasp -> pick -> verify -> place.

:class:`SortingCell` runs one episode on any Controller and any Camera: the simulated cell, the serial
cabinet emulator or a real cell. It sees the world only through them (colour, depth, joints, gripper
opening); ground truth never reaches a decision. Observers (:class:`~twin.cell.records.EpisodeObserver`)
watch every frame, plan and outcome: the rerun logger, the progress line, and in simulation the truth
that scores the episode. This module holds the loop and its motions; the decisions are pure functions
elsewhere: which part next and what the fingers took (:mod:`twin.cell.choice`), where a part goes
(:mod:`twin.cell.placing`), every setting (:mod:`twin.cell.config`), the records (:mod:`twin.cell.records`).

One pick (docs/cell.md has the numbers): from a pose where the arm is out of the
camera's view of the table (the observe pose, or over a bin row after a place) take a frame, detect and
localise; choose a part (confident ones to their bins, unsure ones set aside alone on a free spot when no
confident one can be picked); approach and descend as one motion, close, check the fingers hold
something; lift clear of every bin and carry over the bin of its class; check from a frame there that
the chosen part is the one that left the table (else re-route or set aside the held part); straight
down, release, straight up. A miss or a blocked motion backs off and counts a failed attempt at that spot.

The episode ends when no detection is left on the table (seen again from the observe pose, where no part
of the arm can hide a corner of the table), when only parts the cell cannot sort are left
(unreachable, no free grasp, unsure class, too many failed attempts), after ``max_failures`` failed
picks in a row, after ``max_picks``, or when ``stop()`` is called (from another thread or a signal
handler). On an error of the controller or camera the arm is stopped and the error is re-raised after
the episode's record so far has been handed to the observers.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from twin.camera import Camera, Frame
from twin.cell import choice, placing
from twin.cell.caught import catch_volume_points, is_caught
from twin.cell.choice import SpotCounter
from twin.cell.config import CellConfig
from twin.cell.grasp import Grasp, GraspPlanner, approach_clearance, marker_plate_clear
from twin.cell.layout import CellLayout
from twin.cell.motion import CellArm, cell_ik, check_time, clear_time
from twin.cell.perception import PartView, Perception, check_frame
from twin.cell.placing import BinFill
from twin.cell.records import (
    DROPPED,
    MISSED,
    PLACED,
    SET_ASIDE,
    EpisodeObserver,
    EpisodeRecord,
    PhaseTimer,
    PickRecord,
    left_entry,
)
from twin.control.controller import Controller
from twin.control.ik import ArmIK
from twin.control.motions import PickPlan, plan_pick
from twin.control.trajectory import JointTrajectory
from twin.errors import CameraError, MotionError, UnreachableError
from twin.scene.catalog import part_info
from twin.sim.robot_spec import READY_QPOS


@dataclass(frozen=True)
class Look:
    """One frame as the loop decides on it.

    Attributes:
        index: Frame number in the episode (0-based).
        frame: The frame as a real camera delivers it (no segmentation).
        views: The localised detections that may be parts to pick.
        ready_at: Clock time [s] from which the detections may be acted on (the capture time, plus the
            ``perception_time`` allowed where the controller's clock stands while the host computes).
    """

    index: int
    frame: Frame
    views: list[PartView]
    ready_at: float = 0.0


@dataclass(frozen=True)
class Choice:
    """The part to handle next: its view, the grasp, the planned pick motion, and the free spot [m] to set
    it aside on (None: it goes to the bin of its class)."""

    view: PartView
    grasp: Grasp
    plan: PickPlan
    set_aside_to: np.ndarray | None


@dataclass(frozen=True)
class Attempt:
    """What the steps of one pick attempt work from: the episode's record (a frame over the bin is counted
    into it), the look the part was chosen in, and the choice."""

    record: EpisodeRecord
    look: Look
    chosen: Choice


class SortingCell:
    """The sorting loop on a controller (connected) and a camera.

    Args:
        controller: A connected Controller (any backend).
        camera: The RGB-D camera (depth aligned to colour).
        detector: Anything with ``detect(rgb) -> list[Detection]`` (Detector, OnnxDetector).
        perception: Localisation with the cell's calibration.
        layout: Pick region and bins.
        config: Loop settings.
        observers: Receivers of frames, plans and outcomes.
        ik: A reusable IK solver (default: :func:`cell_ik` with ``config.shoulder_lift_range``).

    ``bin_fill`` is what the cell has put into its bins; it is kept across :meth:`run` calls (the bins are
    not emptied between episodes).
    """

    def __init__(
        self,
        controller: Controller,
        camera: Camera,
        detector,
        perception: Perception,
        layout: CellLayout,
        config: CellConfig | None = None,
        *,
        observers: list[EpisodeObserver] | tuple[EpisodeObserver, ...] = (),
        ik: ArmIK | None = None,
    ):
        self.controller = controller
        self.camera = camera
        self.detector = detector
        self.perception = perception
        self.layout = layout
        self.config = config or CellConfig()
        self.observers = list(observers)
        self.ik = ik or cell_ik(self.config.shoulder_lift_range)
        self.planner = GraspPlanner()
        self._failed_grasps: list[Grasp] = []  # grasps that failed this episode: a retry tries the part another way
        self._points_of: Frame | None = None  # the frame whose foreground points _points holds
        self._points = np.empty((0, 3))
        self.arm = CellArm(controller, self.ik, layout, self.config, self.observers, READY_QPOS)
        self.bin_fill = BinFill()
        self._stop = threading.Event()
        self._next_look: Look | None = None  # a frame taken over the bins while the arm rose from a release
        self._timer = PhaseTimer(self.arm.clock)

    def stop(self) -> None:
        """Ask the loop to end after the current pick (thread and signal safe)."""
        self._stop.set()

    # ---- the episode --------------------------------------------------------------------------

    def run(self) -> EpisodeRecord:
        """Sort until the table is clear or another stop condition holds; returns the episode record."""
        cfg = self.config
        rec = EpisodeRecord()
        t_wall0 = time.perf_counter()
        failed = SpotCounter(cfg.same_spot)  # failed picks per spot
        set_aside = SpotCounter(cfg.same_spot)  # set-asides of unsure parts per spot they were put down
        failures = 0
        self._failed_grasps = []
        looked_again = False  # whether the last frame was the second look from the observe pose
        self._next_look = None
        self._timer = timer = PhaseTimer(self.arm.clock)
        # One clock reading opens the episode and its first phase, one closes both: the serial cabinet's clock
        # runs by itself, so two readings would leave the time between them in no phase.
        t_sim0 = timer.since
        try:
            timer.enter("observe", at=t_sim0)  # before anything takes time: all of the cell's clock in some phase
            self.controller.open_gripper()
            self.arm.move_to_observe()
            while True:
                if self._stop.is_set():
                    rec.stop_reason = "stopped on request"
                    break
                if len(rec.picks) >= cfg.max_picks:
                    rec.stop_reason = f"reached {cfg.max_picks} pick attempts"
                    break
                t_frame = time.perf_counter()
                timer.enter("perception")
                look, self._next_look = self._next_look or self._look(rec), None
                self.controller.wait_until_clock(look.ready_at)  # the detections are ready from here on
                chosen, left, standing, hemmed = self._choose(look, failed, set_aside)
                if chosen is None and not looked_again and not self.arm.at_observe():
                    # over a bin row the arm may still hide a corner of the table: look once more from
                    # the observe pose before ending
                    timer.enter("observe")
                    self.arm.move_to_observe()
                    looked_again = True
                    continue
                looked_again = False
                if chosen is None and self._push_over(standing, look, failed, rec):
                    continue
                if chosen is None and self._nudge(hemmed, look, failed, rec):
                    continue
                if chosen is None:
                    rec.left = left
                    rec.stop_reason = "table clear" if not left else f"{len(left)} part(s) left that cannot be sorted"
                    break
                view = chosen.view
                pick = PickRecord(
                    len(rec.picks),
                    look.index,
                    view.detection.class_name,
                    view.detection.score,
                    view.position,
                    chosen.grasp,
                    set_aside_to=chosen.set_aside_to,
                )
                for o in self.observers:
                    o.on_plan(pick)
                t_sim = self.arm.clock()
                gripper_clear = self._pick_and_place(Attempt(rec, look, chosen), pick)
                pick.sim_time = self.arm.clock() - t_sim
                pick.wall_time = time.perf_counter() - t_frame
                pick.phases = timer.take()
                _add(rec.phases, pick.phases)
                rec.picks.append(pick)
                for o in self.observers:
                    o.on_pick(pick)
                if not gripper_clear:
                    rec.stop_reason = "a part is caught on the gripper and did not come off: remove it"
                    break
                if pick.outcome in (PLACED, SET_ASIDE):
                    failures = 0
                    if pick.outcome == SET_ASIDE:
                        assert pick.set_aside_to is not None  # the outcome of a part put down on a spot
                        set_aside.add(pick.set_aside_to, set_aside.count(view.position) + 1)
                else:
                    failures += 1
                    failed.add(view.position)
                    self._failed_grasps.append(chosen.grasp)
                    if failures >= cfg.max_failures:
                        rec.stop_reason = f"{failures} failed picks in a row"
                        break
        except (MotionError, CameraError) as exc:
            rec.error = f"{type(exc).__name__}: {exc}"
            rec.stop_reason = "error"
            self.arm.halt()
            raise
        finally:
            t_sim1 = self.arm.clock()
            _add(rec.phases, timer.take(at=t_sim1))
            rec.perception_time = self._perception_allowance()
            rec.sim_time = t_sim1 - t_sim0
            rec.wall_time = time.perf_counter() - t_wall0
            for o in self.observers:
                o.on_end(rec)
        return rec

    # ---- perception and choice ----------------------------------------------------------------

    def _look(self, rec: EpisodeRecord) -> Look:
        """Take a frame and find the parts in it (:meth:`_perceive`)."""
        frame, t_capture = self._capture()
        return self._perceive(rec, frame, t_capture)

    def _capture(self) -> tuple[Frame, float]:
        """A frame from the camera, checked, and the clock time [s] it was taken at."""
        frame = self.camera.capture()
        check_frame(frame, self.camera.intrinsics)
        return frame, self.arm.clock()

    def _perceive(self, rec: EpisodeRecord, frame: Frame, t_capture: float) -> Look:
        """Detect and localise in ``frame`` (counted in ``rec.frames``, its wall time in
        ``rec.perception_wall``), and keep the detections that may be parts to pick; the others are counted
        by reason in ``rec.ignored``. The arm may be moving meanwhile; the look is ready at
        ``t_capture + perception_time`` on a clock that stands while the host computes."""
        t_wall = time.perf_counter()
        index = rec.frames
        rec.frames += 1
        # decisions see what a real camera delivers: no segmentation
        seen = dataclasses.replace(frame, segmentation=None)
        known, ignored = choice.known_classes(self.detector.detect(seen.rgb), self.layout)
        _count(rec.ignored, ignored)
        views, ignored = choice.screen_views(self.perception.localise(seen, known), self.layout, self.config)
        _count(rec.ignored, ignored)
        rec.perception_wall.append(time.perf_counter() - t_wall)
        for o in self.observers:
            o.on_frame(index, frame, views)
        return Look(index, seen, views, t_capture + self._perception_allowance())

    def _perception_allowance(self) -> float:
        """Cell time [s] a frame's detections take: ``perception_time`` where the controller's clock stands
        while the host computes, else 0 (that clock ran on by itself)."""
        return self.config.perception_time if self.controller.clock_stands_while_idle else 0.0

    def _choose(
        self, look: Look, failed: SpotCounter, set_aside: SpotCounter
    ) -> tuple[Choice | None, list[dict], list[PartView], list[PartView]]:
        """The part to handle next, or None; the reasons the parts not chosen cannot be handled now; the
        parts among them that stand on end with no free grasp (``topple_standing``: to push over); and those
        that lie with no free grasp (``nudge_hemmed``: to slide away from their neighbours).

        Confident parts go to their bins. Only when none of them can be picked are unsure ones set
        aside: picked and put down alone on a free spot of the table, where the next frame sees them
        without neighbours (the detector is surest about a part on its own).
        """
        cfg = self.config
        standing: list[PartView] = []
        hemmed: list[PartView] = []
        found = choice.candidates(look.views, failed, set_aside, cfg)
        left = list(found.left)
        q = self.controller.read_joints()
        # what the marker plate beside the gripper must clear: everything in the frame up to the highest a
        # pile of parts may stand (above it: the arm, which will have moved)
        scene = self._foreground(look.frame)
        scene = scene[scene[:, 2] - self.layout.table_height <= cfg.max_pile_height]
        for group, setting_aside in ((found.sure, False), (found.unsure, True)):
            for v in group:
                assert v.height_map is not None  # choice.screen_views keeps only views with a height map
                grasp = self.planner.plan(
                    v.height_map,
                    v.detection.class_name,
                    self.layout.table_height,
                    avoid=self._failed_grasps,
                    scene_points=scene,
                )
                if grasp is None:
                    top = float(v.position[2]) - self.layout.table_height
                    stands = cfg.topple_standing and choice.stands_up(v.detection.class_name, top)
                    left.append(left_entry(v, "standing on end, no free grasp" if stands else "no free grasp"))
                    if stands:
                        standing.append(v)
                    elif cfg.nudge_hemmed:
                        hemmed.append(v)
                    continue
                spot = None
                if setting_aside:
                    spot = self._free_spot(look.frame, exclude=v.position)
                    if spot is None:
                        left.append(left_entry(v, "class uncertain and no free spot to set it aside"))
                        continue
                try:
                    T_grasp = self.arm.nearest_yaw(grasp.T_base_tcp, q, lambda T: marker_plate_clear(T, scene))
                    plan = plan_pick(
                        self.ik,
                        q,
                        T_grasp,
                        self.controller.limits,
                        clearance=approach_clearance(v.height_map, grasp, cfg.approach_clearance),
                        speed=cfg.speed,
                        tcp_speed=cfg.tcp_speed,
                        tcp_accel=cfg.tcp_accel,
                        entry_speed=cfg.descent_entry_speed,
                    )
                except UnreachableError as exc:
                    left.append(left_entry(v, f"unreachable: {exc}"))
                    continue
                return Choice(v, grasp, plan, spot), left, standing, hemmed
        return None, left, standing, hemmed

    def _push_over(self, standing: list[PartView], look: Look, failed: SpotCounter, rec: EpisodeRecord) -> bool:
        """Push over the first of the ``standing`` parts of ``look`` (on end, no free grasp: :meth:`_choose`)
        that has a free direction to fall in (:meth:`_push_first`); whether one was pushed."""

        def plan(v: PartView, occupied: np.ndarray) -> np.ndarray | None:
            length = max(part_info(v.detection.class_name).size)
            return placing.push_direction(v.position, length, occupied, self.layout, self.config)

        pushed = self._push_first(
            standing, look, failed, plan, lambda v, d: self.arm.push_over(v.position, d, float(v.position[2]))
        )
        rec.toppled += pushed
        return pushed

    def _nudge(self, hemmed: list[PartView], look: Look, failed: SpotCounter, rec: EpisodeRecord) -> bool:
        """Slide the first of the ``hemmed`` parts of ``look`` (lying, no free grasp: :meth:`_choose`) that has
        a free way out from between its neighbours (:meth:`_push_first`); whether one was slid."""

        def plan(v: PartView, occupied: np.ndarray) -> placing.Nudge | None:
            assert v.height_map is not None  # choice.screen_views keeps only views with a height map
            footprint = v.height_map.to_base_xy(*np.nonzero(v.height_map.part))
            return placing.nudge_direction(v.position, footprint, occupied, self.layout, self.config)

        pushed = self._push_first(
            hemmed, look, failed, plan, lambda v, nudge: self.arm.nudge(nudge, float(v.position[2]))
        )
        rec.nudged += pushed
        return pushed

    def _push_first(
        self,
        views: list[PartView],
        look: Look,
        failed: SpotCounter,
        plan: Callable[[PartView, np.ndarray], Any],
        push: Callable[[PartView, Any], object],
    ) -> bool:
        """Push the first of ``views`` (parts of ``look``) for which ``plan(view, occupied (N, 2) [m])`` finds a
        push, with ``push(view, planned)``; whether one was pushed. A push counts as a failed attempt at the
        part's spot, so a part that it does not free is left after ``max_attempts_per_part``."""
        if not views:
            return False
        occupied = self._foreground(look.frame)[:, :2]
        for v in views:
            planned = plan(v, occupied)
            if planned is None:
                continue
            self._timer.enter("recovery")
            try:
                push(v, planned)
            except UnreachableError:
                continue
            failed.add(v.position)
            self._next_look = None
            if not self.layout.camera_clear(self.controller.read_tcp_pose()[:3, 3]):
                self._timer.enter("observe")
                self.arm.move_to_observe()
            return True
        return False

    def _free_spot(self, frame: Frame, exclude: np.ndarray | None = None) -> np.ndarray | None:
        """A free spot of the pick region in ``frame`` [m] (:func:`twin.cell.placing.free_spot`)."""
        return placing.free_spot(self._foreground(frame)[:, :2], self.layout, self.config, exclude)

    def _foreground(self, frame: Frame) -> np.ndarray:
        """Base-frame points [m] (N, 3) of everything above the table in ``frame``
        (:meth:`Perception.points`), deprojected once per frame: the choice, the free spots and the pushes
        of one frame all use them."""
        if self._points_of is not frame:
            self._points_of, self._points = frame, self.perception.points(frame)
        return self._points

    # ---- motion -------------------------------------------------------------------------------

    def _pick_and_place(self, attempt: Attempt, pick: PickRecord) -> bool:
        """Pick, verify, place (or set aside); whatever happened, end with open fingers where the camera
        sees the table: over a bin row already, or at the observe pose. Where the open fingers came down
        over the table (a failure, a set-aside), the gripper is checked for a caught part first
        (:meth:`_gripper_clear`), and so is it where a motion ended without the arm coming to rest (something
        hanging from the gripper swings it); False if a part stays caught (the arm then waits over the table)."""
        self._pick_and_place_steps(attempt, pick)
        if self.controller.read_gripper() < self.config.min_held_opening:
            self.controller.open_gripper()
        # the open fingers came down over the table (a failure, a set-aside, a carry put down), or the arm
        # swings after a motion (something hangs from it): nothing may ride along to the bins
        fingers_over_table = pick.outcome != PLACED and pick.stage != "transfer"
        if fingers_over_table or self.arm.unsettled:
            self.arm.unsettled = False
            self._timer.enter("check")
            if not self._gripper_clear(attempt.record):
                return False
            self._next_look = None  # taken before the check: the table may have changed since
        if not self.layout.camera_clear(self.controller.read_tcp_pose()[:3, 3]):
            self._timer.enter("observe")
            self.arm.move_to_observe()
        return True

    def _gripper_clear(self, rec: EpisodeRecord) -> bool:
        """Look for a part caught on the open gripper from the check pose over the table
        (:mod:`twin.cell.caught`); put one down on a free spot of the table (down, close, open, slide the
        fingers away from the side it sticks to, up) and look again, up to ``max_unhook_attempts`` times.
        False if something is still caught."""
        cfg, ctrl = self.config, self.controller
        for tries in range(cfg.max_unhook_attempts + 1):
            self.arm.run("check", self.arm.check_move(ctrl.read_joints()))
            frame, t_capture = self._capture()
            ctrl.wait_until_clock(t_capture + self._perception_allowance())
            rec.gripper_checks += 1
            frame = dataclasses.replace(frame, segmentation=None)
            points = self._foreground(frame)
            T_tcp, opening = ctrl.read_tcp_pose(), ctrl.read_gripper()
            if not is_caught(points, T_tcp, opening):
                return True
            rec.caught += 1
            spot = self._free_spot(frame)
            if tries == cfg.max_unhook_attempts or spot is None:
                return False
            side = float(np.median(catch_volume_points(points, T_tcp, opening)[:, 1]))
            self.arm.put_down(spot, side if tries % 2 == 0 else -side)  # away from it, then the other way
        return False

    def _pick_and_place_steps(self, attempt: Attempt, pick: PickRecord) -> None:
        cfg, ctrl, plan, timer = self.config, self.controller, attempt.chosen.plan, self._timer
        ctrl.open_gripper(pick.grasp.opening)
        # approach and descent as one motion: no stop above the part
        timer.enter("approach")
        # the fingers close as soon as the arm is within arrive_tolerance, while it settles
        if not self.arm.run("descend", plan.approach.then(plan.descend), may_block=True, settled=False):
            # the arm or fingers met something the frame did not show: stop, back off, count a failed attempt
            pick.outcome, pick.stage = MISSED, "descend (blocked)"
            timer.enter("recovery")
            self.arm.back_off(plan.descend.start)
            return
        timer.enter("grasp")
        ctrl.close_gripper(cfg.grip_force)
        # the fingers may keep creeping on a part that rolls between them: read the opening anyway; the arm
        # takes up its last fraction of a millimetre meanwhile
        self.arm.wait_fingers("close", cfg.settle_time + cfg.close_margin)
        pick.held_opening = ctrl.read_gripper()
        if pick.held_opening < cfg.min_held_opening:
            pick.outcome, pick.stage = MISSED, "close"
            timer.enter("recovery")
            ctrl.open_gripper(pick.grasp.opening)
            self.arm.run("lift", plan.lift)
            return
        # lift, carry and go down over the place as one motion (a part lost on the way shows at the check
        # frame or when the arm arrives)
        timer.enter("carry")
        if pick.set_aside_to is not None:
            poses = placing.set_aside_poses(plan.T_grasp, pick.set_aside_to, cfg)
            self._place(attempt, pick, poses, lead_in=self.arm.lift_off(plan, plan.T_above[2, 3]))
        else:
            fill = self.bin_fill
            poses = self._bin_poses(pick.cls, pick, plan.T_above)  # counts the part into its bin's pile first
            top = placing.carry_height(self.layout, self.bin_fill, pick.grasp.height, cfg)
            self._place(attempt, pick, poses, verify=True, lead_in=self.arm.lift_off(plan, top), carry_top=top)
            self.bin_fill = fill.after(pick, self.layout)

    def _bin_poses(self, cls: str, pick: PickRecord, T_held: np.ndarray) -> list[np.ndarray]:
        """Release poses over the bin of ``cls`` for the held part; counts it into that bin's fill."""
        poses = placing.bin_release_poses(self.layout, self.bin_fill, cls, pick.grasp.height, T_held, self.config)
        self.bin_fill = self.bin_fill.with_part(cls, self.layout)
        return poses

    def _place(
        self,
        attempt: Attempt,
        pick: PickRecord,
        T_options: list[np.ndarray],
        *,
        verify: bool = False,
        lead_in: JointTrajectory | None = None,
        carry_top: float | None = None,
    ) -> None:
        """Carry the held part over the first reachable of ``T_options`` and straight down to it in one
        motion (a held part stops swinging on the way down), release, and rise straight up again (the
        part falls clear instead of being swept along).

        With ``verify``, a frame is taken as soon as the arm has left the camera's view of the table, and
        its detections are found while the arm carries on: if the chosen part left the table the placing
        goes on; if it is still there, the arm stops and the held part goes to the bin of the part that
        left instead, or is set aside. Where the detections would not be ready before the arm goes down,
        it stops over the place for them. ``lead_in`` (the lift off the table) runs first, joined to the
        carry without a stop. With ``carry_top`` (TCP height [m] at which the part clears every bin) the
        arm arrives over the place pose at least that high, or at ``transfer_height`` if higher, where it
        can reach (:func:`placing.carry_clearances`).
        """
        cfg, ctrl, T_grasp, timer = self.config, self.controller, attempt.chosen.plan.T_grasp, self._timer
        q_start = ctrl.read_joints() if lead_in is None else lead_in.end
        speed = cfg.holding_speed
        clearances = placing.carry_clearances(carry_top, T_options[0][2, 3], cfg)
        v_start = None if lead_in is None else lead_in.velocities[-1]  # the carry takes over from the lift
        place, why = self.arm.plan_over(q_start, T_options, clearances, speed, v_start, cfg.descent_entry_speed)
        check_at = None
        if place is not None and verify:
            # the detections may come in while the arm goes down into the bin: all they decide is where the
            # part is released
            moving = place.approach.then(place.descend)
            check_at = check_time(self.layout, moving if lead_in is None else lead_in.then(moving), cfg.perception_time)
            if check_at is None:  # no time to check while moving: stop over the place for the frame
                place, why = self.arm.plan_over(q_start, T_options, clearances, speed, v_start)
        if place is None:
            spot = None if pick.set_aside_to is not None else self._free_spot(attempt.look.frame)
            if spot is None and lead_in is not None:
                # nowhere to take it, but the fingers still hold it where it lay (the lift has not started):
                # let go and lift; a failed attempt, and the next one grasps the part another way (the
                # planner avoids this grasp)
                pick.outcome, pick.stage = MISSED, "place (unreachable)"
                pick.note = f"place pose unreachable ({why}) and no free spot; let go where it lay"
                timer.enter("recovery")
                ctrl.open_gripper(pick.grasp.opening)
                self.arm.wait("release", may_block=True)
                self.arm.run("lift", attempt.chosen.plan.lift)
                return
            if spot is None:
                raise MotionError(f"cannot reach the place pose for the {pick.cls} part: {why}")
            # the wrist cannot turn there from here: put the part down on the table and start again
            pick.set_aside_to, pick.note = spot, f"place pose unreachable ({why}); set aside"
            self._place(attempt, pick, placing.set_aside_poses(T_grasp, spot, cfg), lead_in=lead_in)
            return
        carry = place.approach if lead_in is None else lead_in.then(place.approach)
        stops_over = verify and check_at is None
        running = self.arm.start("transfer", carry if stops_over else carry.then(place.descend), speed=speed)
        held: str | None = pick.cls
        check_look: Look | None = None  # the frame over the bin: the table as the next pick will find it
        if check_at is not None:
            ctrl.wait_until_clock(running.started + check_at)
            if ctrl.read_gripper() < cfg.min_held_opening:
                pick.outcome, pick.stage = DROPPED, "transfer"
                self.arm.stop()
                return
            held, over_bin = self._check_held(attempt, pick)
            ctrl.wait_until_clock(over_bin.ready_at)
            if held != pick.cls:
                # not over the bin it was meant for: stop, back up out of the bin if it had started down,
                # and go where the held part belongs
                self.arm.stop()
                if running.passed(ctrl.read_joints()) >= len(carry.times):
                    self.arm.run("lift", self.arm.move_to(place.descend.start, speed))
                self._reroute(attempt, pick, held, over_bin, place.T_above)
                return
            check_look = over_bin
        # over a bin the part is let go as soon as the arm is within free_tolerance of the release pose, still
        # settling: the fingers open while the servos take up the last millimetres
        arrived = self.arm.finish(
            running,
            may_block=True,
            tolerance=cfg.free_tolerance if verify else cfg.arrive_tolerance,
            settled=not verify,
        )
        descended = not stops_over and running.passed(ctrl.read_joints()) >= len(carry.times)
        timer.enter("place", at=running.started + carry.duration)
        if not arrived and not descended:
            # the arm or the part met something on the way: go back the way it came (that was free), put
            # the part down over the table there, and start again from a frame
            pick.outcome, pick.stage = DROPPED, "transfer (blocked)"
            timer.enter("recovery")
            self.arm.stop()
            back = carry.start if lead_in is None else lead_in.end
            if self.arm.run("lift", self.arm.move_to(back, cfg.back_off_speed), may_block=True):
                ctrl.open_gripper()
                self.arm.wait("release", may_block=True)
            return
        if ctrl.read_gripper() < cfg.min_held_opening:
            pick.outcome, pick.stage = DROPPED, "transfer"
            return
        if stops_over:
            if self.layout.camera_clear(ctrl.read_tcp_pose()[:3, 3]):
                held, over_bin = self._check_held(attempt, pick)
                ctrl.wait_until_clock(over_bin.ready_at)
                if held != pick.cls:
                    self._reroute(attempt, pick, held, over_bin, place.T_above)
                    return
                check_look = over_bin
            arrived = self.arm.run("descend", place.descend, may_block=True, speed=speed)
        if not arrived:
            self.arm.stop()  # something higher than expected under the part: release where the arm stopped
        pick.outcome = SET_ASIDE if pick.set_aside_to is not None else PLACED
        ctrl.open_gripper(pick.grasp.opening if pick.set_aside_to is not None else None)
        if verify:  # over a bin: up as soon as the fingers are as wide as they came down around the part
            self.arm.wait_fingers("release", cfg.settle_time + cfg.open_margin, opening=pick.grasp.opening)
        else:
            self.arm.wait("release", may_block=True)
        retreat = place.lift if arrived else self.arm.move_to(place.descend.start, cfg.blocked_retreat_speed)
        if pick.set_aside_to is None and not self.layout.camera_clear(self.ik.forward(retreat.end)[:3, 3]):
            retreat = retreat.then(self.arm.observe_move(retreat.end))  # on to where the camera sees the table
        # (after a set-aside the gripper is checked over the table first: _pick_and_place)
        if check_look is not None:
            # the frame that checked the hold, taken at most perception_time before the release, is the next
            # look: the table has not changed since (the part went into the bin)
            self._next_look = check_look
            self.arm.run("retreat", retreat)
            return
        # the next frame is taken as soon as the rising arm is out of the camera's view, and its detections
        # are found while it rises on
        clear_at = clear_time(self.layout, retreat)
        rising = self.arm.start("retreat", retreat)
        if clear_at is not None:
            ctrl.wait_until_clock(rising.started + clear_at)
            self._next_look = self._perceive(attempt.record, *self._capture())
        self.arm.finish(rising)

    def _check_held(self, attempt: Attempt, pick: PickRecord) -> tuple[str | None, Look]:
        """The frame over the bins: which part the fingers hold (:func:`choice.held_class`), and the look."""
        over_bin = self._look(attempt.record)
        occupied = self._foreground(over_bin.frame)[:, :2]
        held, pick.note = choice.held_class(
            attempt.chosen.view, attempt.look.views, over_bin.views, self.config, occupied
        )
        return held, over_bin

    def _reroute(
        self, attempt: Attempt, pick: PickRecord, held: str | None, over_bin: Look, T_held: np.ndarray
    ) -> None:
        """The check frame found that the fingers hold another part than planned (class ``held``, None if
        unknown): take it to that class's bin, or set it down on a free spot of the table."""
        pick.held_class = held
        if held is None:
            pick.set_aside_to = self._free_spot(over_bin.frame)
            if pick.set_aside_to is not None:
                self._place(
                    attempt, pick, placing.set_aside_poses(attempt.chosen.plan.T_grasp, pick.set_aside_to, self.config)
                )
                return
            held = pick.cls  # nowhere to put it down: the detected class's bin is the best guess
        self._place(attempt, pick, self._bin_poses(held, pick, T_held))


def _count(counts: dict[str, int], reasons: list[str]) -> None:
    for why in reasons:
        counts[why] = counts.get(why, 0) + 1


def _add(totals: dict[str, float], times: dict[str, float]) -> None:
    for phase, t in times.items():
        totals[phase] = totals.get(phase, 0.0) + t


# with the names that moved out of this module (cli.py, twin/viz/sort.py, docs/pictures.py import them from here)
__all__ = [
    "DROPPED",
    "MISSED",
    "PLACED",
    "SET_ASIDE",
    "CellConfig",
    "EpisodeObserver",
    "EpisodeRecord",
    "PickRecord",
    "SortingCell",
]
