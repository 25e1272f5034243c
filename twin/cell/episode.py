"""The sorting loop: capture -> detect -> localise -> choose a part -> grasp -> pick -> verify -> place.

:class:`SortingCell` runs one episode on any Controller and any Camera: the simulated cell, the serial
cabinet emulator or a real cell. It sees the world only through them (colour, depth, joints, gripper
opening); ground truth never reaches a decision. Observers (:class:`EpisodeObserver`) watch every
frame, plan and outcome: the rerun logger, the progress line, and in simulation the truth that scores
the episode.

One pick:

1. From a pose where the arm is out of the camera's view of the table (the observe pose, or over a bin
   row after a place) take a frame, detect, and localise every detection with depth and the hand-eye
   calibration. Detections of classes the cell has no bin for, outside the pick region (in a bin, off
   the table) or with no foreground are ignored.
2. Choose a part: detections at or above their class's pick threshold (below it the class is too
   uncertain to sort) in this order: parts that may lie under another last, then least covered by
   other boxes, then the highest (a part lying on another comes off before it), then the most
   confident. The first whose height map holds a free, valid grasp and whose pick motion is reachable
   is taken; the others are reported and looked at again in the next frame. When no confident part can
   be picked, an unsure one is set aside instead: put down alone on a free spot, turned a quarter turn.
3. Approach and descend (one motion), close with the grip force, and check the fingers stopped on
   something (opening >= ``min_held_opening``). A miss or a blocked descent opens, backs off and counts
   a failed attempt for that spot.
4. Lift straight up until the part's underside clears every bin's walls by CARRY_CLEARANCE (a pile can
   top them; only the ends of the joint-space carry are placed, not its whole path) and carry over the bin
   of its class (one motion); check the part is still held; take a frame
   there (the arm is out of view) to check the detected part is the one that left the table, and if
   not re-route the held part or set it aside.
5. Straight down into the bin, release, straight up; the next frame is taken there. Detections whose
   top is higher above the table than any pile of parts (the arm in view) are ignored.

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
from dataclasses import dataclass, field

import numpy as np
import torch

from twin.camera import Camera, Frame
from twin.cell.grasp import Grasp, GraspPlanner
from twin.cell.layout import CellLayout
from twin.cell.perception import PartView, Perception
from twin.control.controller import Controller
from twin.control.ik import ArmIK, top_down_pose
from twin.control.motions import plan_pick, solve_or_raise
from twin.control.trajectory import JointTrajectory, plan_cartesian_line, plan_joint_move
from twin.detect.boxes import box_iou_matrix
from twin.errors import CameraError, MotionError, SafetyLimitError, TwinError, UnreachableError
from twin.geometry import rotation_about_z
from twin.sim.grasp_trial import READY_QPOS

#: Pick thresholds above the floor for the classes the shipped detector confuses, measured by
#: benchmarks/bench_class_confidence.py on 300 development tables (seeds 200..499, one frame each,
#: detections matched to the true parts at IoU 0.5); each is the lowest score at which at most 0.5 % of
#: that class's detections are another part: predicted tee valves 4 of 389 wrong at >= 0.6, none of 348
#: at >= 0.7; flange couplings (elbows) 2 of 398 at >= 0.7, 1 of 388 at >= 0.75; valves 1 of 327 at
#: >= 0.7. Screwdrivers 1 of 307 at >= 0.6; elbows and six-port valves: none at >= 0.6.
CLASS_PICK_CONFIDENCE = {"tee_valve": 0.7, "flange_coupling": 0.75, "valve": 0.7}
#: Height [m] the empty gripper rises straight up after releasing a part, before it moves on.
RETREAT_HEIGHT = 0.06
#: Time [s] past its planned end after which a motion that may meet resistance counts as blocked (short:
#: the servos press hard against whatever stops them).
BLOCKED_AFTER = 0.6
#: Joint tolerances [rad] at which a motion counts as arrived: descents, and moves through free space.
ARRIVE_TOLERANCE = 5e-3
FREE_TOLERANCE = 2e-2
#: Longest a held part is assumed to hang below the TCP [m] when choosing the release height.
MAX_HANG = 0.09
#: Height [m] above a part's tallest resting height from which its pixels may be another part's.
UNDER_TOLERANCE = 0.01
#: A detection in the next frame with this IoU and the same class is the same part, not moved.
SAME_PART_IOU = 0.6
#: Radius [m] around the target within which a vanished detection may be what the fingers took.
NEIGHBOUR_RADIUS = 0.1
#: TCP height [m] of the point above a bin that the arm carries a part to, before it goes straight down:
#: high enough that a hanging part clears the walls and the piles of the bins it passes.
TRANSFER_HEIGHT = 0.20
#: Height [m] above the table beyond which a detection's top cannot be a part on the table or on a pile
#: of parts (the tallest part lying down is under 0.1 m): it is the arm, or something else in view.
MAX_PILE_HEIGHT = 0.25
#: Height [m] of a carried part's underside above every bin's walls (or its estimated pile) at the top of
#: the lift and over the bin: a pile can stand above the walls, and a carry that brushes one knocks parts
#: into the next bin. The joint-space carry between those two points is not checked.
CARRY_CLEARANCE = 0.05
#: Shoulder-lift range [rad] of the cell's IK: the upper arm at or above the horizontal (elbow up over the
#: table). Outside it the solver can find poses with the arm folded back over the shoulder, which a joint
#: move reaches only by sweeping the arm through the bins.
SHOULDER_LIFT_RANGE = (-np.pi, 0.0)
#: Outcomes of one pick attempt.
PLACED, SET_ASIDE, MISSED, DROPPED = "placed", "set_aside", "missed", "dropped"


def cell_ik() -> ArmIK:
    """The arm's IK as the cell uses it: the shoulder lift kept in SHOULDER_LIFT_RANGE."""
    lo, hi = SHOULDER_LIFT_RANGE
    inf = np.inf
    return ArmIK(q_min=[-inf, lo, -inf, -inf, -inf, -inf], q_max=[inf, hi, inf, inf, inf, inf])


@dataclass(frozen=True)
class CellConfig:
    """Settings of the sorting loop.

    Attributes:
        pick_confidence: Lowest detection score whose class is trusted for sorting (the floor for all
            classes).
        class_confidence: Higher thresholds for classes the detector confuses (see CLASS_PICK_CONFIDENCE).
        grip_force: Squeeze force per finger [N].
        min_held_opening: Finger opening [m] below which the gripper holds nothing.
        approach_clearance: Height [m] of the approach / lift point above the grasp.
        speed: Fraction (0, 1] of the arm's joint limits used for motions.
        holding_speed: The fraction used while a part is held (gentler on the grip).
        tcp_speed: TCP speed [m/s] on the straight descents and lifts.
        max_picks: Pick attempts after which the episode stops.
        max_failures: Failed picks in a row after which the episode stops.
        max_attempts_per_part: Failed picks at one spot after which that part is left.
        max_set_asides: Times an unsure part is set aside on its own before it is left on the table.
        same_spot: Distance [m] within which two observations are the same part.
        settle_time: Time [s] the gripper is given to open or close.
    """

    pick_confidence: float = 0.6
    class_confidence: dict[str, float] = field(default_factory=lambda: dict(CLASS_PICK_CONFIDENCE))
    grip_force: float = 40.0
    min_held_opening: float = 0.004
    approach_clearance: float = 0.08
    speed: float = 1.0
    holding_speed: float = 1.0
    tcp_speed: float = 0.5
    max_picks: int = 60
    max_failures: int = 5
    max_attempts_per_part: int = 3
    same_spot: float = 0.03
    settle_time: float = 0.4
    max_set_asides: int = 2

    def confidence_for(self, cls: str) -> float:
        """Pick threshold of class ``cls``: the floor, or the class's own if higher."""
        return max(self.pick_confidence, self.class_confidence.get(cls, 0.0))

    def __post_init__(self):
        checks = {
            "pick_confidence": 0.0 <= self.pick_confidence <= 1.0,
            "grip_force": self.grip_force > 0,
            "speed": 0.0 < self.speed <= 1.0,
            "holding_speed": 0.0 < self.holding_speed <= 1.0,
            "max_picks": self.max_picks >= 1,
            "max_failures": self.max_failures >= 1,
            "max_attempts_per_part": self.max_attempts_per_part >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            from twin.errors import ConfigError

            raise ConfigError(
                f"cell setting {bad[0]} = {getattr(self, bad[0])!r} is out of range "
                "(pick_confidence in [0, 1], grip_force > 0, speed in (0, 1], counts >= 1)"
            )


@dataclass
class PickRecord:
    """One pick attempt.

    Attributes:
        index: Attempt number in the episode (0-based).
        frame: Index of the frame the part was chosen in.
        cls: Detected class (the bin it was meant for).
        score: Detection score.
        position: Localised part position [m] (base frame).
        grasp: The grasp used.
        outcome: "placed", "set_aside" (an unsure part put down alone on the table), "missed" or "dropped".
        stage: Where a failure showed ("descend (blocked)", "close", "transfer", "transfer (blocked)"),
            None when placed or set aside.
        held_opening: Finger opening [m] measured after closing.
        sim_time: Backend clock time [s] the attempt took (arm moves and gripper).
        wall_time: Wall-clock time [s] of the attempt, perception of its frame included.
        set_aside_to: Where an unsure part is put down [m] (None when it goes to a bin).
        held_class: When the check over the bin found another part in the gripper than planned: its class
            (None: unknown, so it was set aside). None as well when the check agreed.
        note: What the check over the bin found.
    """

    index: int
    frame: int
    cls: str
    score: float
    position: np.ndarray
    grasp: Grasp
    outcome: str = PLACED
    stage: str | None = None
    held_opening: float = 0.0
    sim_time: float = 0.0
    wall_time: float = 0.0
    set_aside_to: np.ndarray | None = None
    held_class: str | None = None
    note: str = ""

    def to_dict(self) -> dict:
        return {
            "index": self.index,
            "frame": self.frame,
            "class": self.cls,
            "score": round(self.score, 3),
            "position_mm": [round(float(v) * 1000, 1) for v in self.position],
            "grasp": self.grasp.to_dict(),
            "outcome": self.outcome,
            "stage": self.stage,
            "held_opening_mm": round(self.held_opening * 1000, 1),
            "sim_time_s": round(self.sim_time, 3),
            "wall_time_s": round(self.wall_time, 3),
            "held_class": self.held_class,
            "note": self.note,
            "set_aside_to_mm": None
            if self.set_aside_to is None
            else [round(float(v) * 1000, 1) for v in self.set_aside_to],
        }


@dataclass
class EpisodeRecord:
    """What happened in one episode (decisions and measurements only, no ground truth).

    Attributes:
        picks: Every pick attempt in order.
        stop_reason: Why the episode ended.
        left: Parts seen but not sorted at the end, with the reason (class, position_mm, why).
        frames: Frames captured.
        ignored: Detections ignored, counted by reason (unknown class, outside the pick region, ...).
        sim_time: Backend clock time [s] of the whole episode.
        wall_time: Wall-clock time [s] of the whole episode.
        error: The error that ended it, if one did.
    """

    picks: list[PickRecord] = field(default_factory=list)
    stop_reason: str = ""
    left: list[dict] = field(default_factory=list)
    frames: int = 0
    ignored: dict[str, int] = field(default_factory=dict)
    sim_time: float = 0.0
    wall_time: float = 0.0
    error: str | None = None

    @property
    def placed(self) -> int:
        return sum(p.outcome == PLACED for p in self.picks)

    def to_dict(self) -> dict:
        return {
            "picks": [p.to_dict() for p in self.picks],
            "placed": self.placed,
            "attempts": len(self.picks),
            "stop_reason": self.stop_reason,
            "left": self.left,
            "frames": self.frames,
            "ignored": dict(self.ignored),
            "sim_time_s": round(self.sim_time, 3),
            "wall_time_s": round(self.wall_time, 3),
            "error": self.error,
        }


class EpisodeObserver:
    """Hooks called by :class:`SortingCell`; every method is optional (no-op by default)."""

    def on_frame(self, index: int, frame: Frame, views: list[PartView]) -> None:
        """A frame was captured and its detections localised (``views``: those considered for picking)."""

    def on_plan(self, record: PickRecord) -> None:
        """A part was chosen and its pick is about to run."""

    def on_motion(self, name: str, controller: Controller) -> None:
        """A motion segment (``approach``, ``descend``, ``close``, ``lift``, ``transfer``, ``release``,
        ``retreat``, ``observe``) has just finished."""

    def on_pick(self, record: PickRecord) -> None:
        """A pick attempt ended (``record.outcome``)."""

    def on_end(self, record: EpisodeRecord) -> None:
        """The episode ended (also after an error)."""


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
        ik: A reusable IK solver (default: the arm with the shoulder lift kept in SHOULDER_LIFT_RANGE).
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
        self.ik = ik or cell_ik()
        self.planner = GraspPlanner()
        self._stop = threading.Event()
        self._q_observe: np.ndarray | None = None
        self._placed_per_bin: dict[str, int] = {}
        self._bin_fill: dict[str, float] = {}  # estimated pile height per bin [m] above its floor
        self._last_frame: Frame | None = None
        self._rec: EpisodeRecord | None = None
        self._views: list[PartView] = []
        self._pick_plan = None

    def stop(self) -> None:
        """Ask the loop to end after the current pick (thread and signal safe)."""
        self._stop.set()

    # ---- the episode --------------------------------------------------------------------------

    def run(self) -> EpisodeRecord:
        """Sort until the table is clear or another stop condition holds; returns the episode record."""
        cfg = self.config
        rec = EpisodeRecord()
        t_wall0, t_sim0 = time.perf_counter(), self._clock()
        failed = SpotCounter(cfg.same_spot)  # failed picks per spot
        set_aside = SpotCounter(cfg.same_spot)  # set-asides of unsure parts per spot they were put down
        failures = 0
        looked_again = False  # whether the last frame was the second look from the observe pose
        try:
            self.controller.open_gripper()
            self._move_to_observe()
            while True:
                if self._stop.is_set():
                    rec.stop_reason = "stopped on request"
                    break
                if len(rec.picks) >= cfg.max_picks:
                    rec.stop_reason = f"reached {cfg.max_picks} pick attempts"
                    break
                t_frame = time.perf_counter()
                self._last_frame, views = self._perceive(rec)
                self._rec, self._views = rec, views
                chosen, left = self._choose(views, failed, set_aside)
                if chosen is None and not looked_again and not self._at_observe():
                    # over a bin row the arm may still hide a corner of the table: look once more from
                    # the observe pose before ending
                    self._move_to_observe()
                    looked_again = True
                    continue
                looked_again = False
                if chosen is None:
                    rec.left = left
                    rec.stop_reason = "table clear" if not left else f"{len(left)} part(s) left that cannot be sorted"
                    break
                view, grasp, plan, spot = chosen
                pick = PickRecord(
                    len(rec.picks),
                    rec.frames - 1,
                    view.detection.class_name,
                    view.detection.score,
                    view.position,
                    grasp,
                    set_aside_to=spot,
                )
                for o in self.observers:
                    o.on_plan(pick)
                t_sim = self._clock()
                self._pick_and_place(pick, plan, view)
                pick.sim_time = self._clock() - t_sim
                pick.wall_time = time.perf_counter() - t_frame
                rec.picks.append(pick)
                for o in self.observers:
                    o.on_pick(pick)
                if pick.outcome in (PLACED, SET_ASIDE):
                    failures = 0
                    if pick.outcome == SET_ASIDE:
                        set_aside.add(pick.set_aside_to, set_aside.count(view.position) + 1)
                else:
                    failures += 1
                    failed.add(view.position)
                    if failures >= cfg.max_failures:
                        rec.stop_reason = f"{failures} failed picks in a row"
                        break
        except (MotionError, CameraError) as exc:
            rec.error = f"{type(exc).__name__}: {exc}"
            rec.stop_reason = "error"
            self._halt()
            raise
        finally:
            rec.sim_time = self._clock() - t_sim0
            rec.wall_time = time.perf_counter() - t_wall0
            for o in self.observers:
                o.on_end(rec)
        return rec

    # ---- perception and choice ----------------------------------------------------------------

    def _perceive(self, rec: EpisodeRecord) -> tuple[Frame, list[PartView]]:
        frame = self.camera.capture()
        _check_frame(frame, self.camera)
        index = rec.frames
        rec.frames += 1
        # decisions see what a real camera delivers: no segmentation
        seen = dataclasses.replace(frame, segmentation=None)
        detections = self.detector.detect(seen.rgb)
        known = []
        for d in detections:
            if d.class_name in self.layout.bins:
                known.append(d)
            else:
                _bump(rec.ignored, f"class without a bin ({d.class_name})")
        views = []
        for v in self.perception.localise(seen, known):
            if v.height_map is None:
                _bump(rec.ignored, "no part under the box (no depth above the table)")
            elif v.position[2] - self.layout.table_height > MAX_PILE_HEIGHT:
                _bump(rec.ignored, "higher than any pile of parts (the arm in view?)")
            elif not self.layout.in_pick_region(v.position):
                _bump(rec.ignored, "outside the pick region")
            else:
                views.append(v)
        for o in self.observers:
            o.on_frame(index, frame, views)
        return seen, views

    def _choose(self, views: list[PartView], failed: SpotCounter, set_aside: SpotCounter):
        """The part to handle next as (view, grasp, pick plan, set-aside spot or None), or None, and the
        reasons the parts not chosen cannot be handled now.

        Confident parts go to their bins. Only when none of them can be picked are unsure ones set
        aside: picked and put down alone on a free spot of the table, where the next frame sees them
        without neighbours (the detector is surest about a part on its own).
        """
        cfg = self.config
        left, sure, unsure = [], [], []
        for v in views:
            tried = failed.count(v.position)
            if tried >= cfg.max_attempts_per_part:
                left.append(_left(v, f"{tried} failed attempts"))
            elif v.detection.score >= cfg.confidence_for(v.detection.class_name):
                sure.append(v)
            elif set_aside.count(v.position) >= cfg.max_set_asides:
                need = cfg.confidence_for(v.detection.class_name)
                left.append(_left(v, f"class uncertain (score {v.detection.score:.2f} < {need})"))
            else:
                unsure.append(v)

        def priority(v: PartView):
            # parts that may lie under another last, then least covered, then highest (a part on a
            # pile comes off first), then surest
            return (
                self._maybe_under(v, views),
                round(v.overlap / 0.25),
                -round(v.position[2] / 0.01),
                -v.detection.score,
            )

        q = self.controller.read_joints()
        for group, setting_aside in ((sorted(sure, key=priority), False), (sorted(unsure, key=priority), True)):
            for v in group:
                grasp = self.planner.plan(v.height_map, v.detection.class_name, self.layout.table_height)
                if grasp is None:
                    left.append(_left(v, "no free grasp"))
                    continue
                spot = None
                if setting_aside:
                    spot = self.perception.free_spot(self._last_frame, self.layout, exclude=v.position)
                    if spot is None:
                        left.append(_left(v, "class uncertain and no free spot to set it aside"))
                        continue
                try:
                    plan = plan_pick(
                        self.ik,
                        q,
                        self._nearest_yaw(grasp.T_base_tcp, q),
                        self.controller.limits,
                        clearance=cfg.approach_clearance,
                        speed=cfg.speed,
                        tcp_speed=cfg.tcp_speed,
                    )
                except UnreachableError as exc:
                    left.append(_left(v, f"unreachable: {exc}"))
                    continue
                return (v, grasp, plan, spot), left
        return None, left

    def _maybe_under(self, view: PartView, views: list[PartView]) -> bool:
        """Whether the part may lie under another one: its pixels rise higher than the part can stand on
        its own (its middle extent: a resting part lies on its largest faces) while another detection
        covers its box. Then the highest pixels are likely the other part's, and the grasp would take that.
        """
        own = max_resting_height(view.detection.class_name)
        if view.height_map is None or view.height_map.part_top <= own + UNDER_TOLERANCE:
            return False
        return any(_covers(w, view) for w in views if w is not view)

    def _nearest_yaw(self, T: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``T`` or ``T`` turned half a turn about the tool axis (same grasp), whichever the wrist reaches
        with less rotation from the current tool yaw."""
        T_now = self.ik.forward(q)
        flipped = T.copy()
        flipped[:3, :3] = T[:3, :3] @ rotation_about_z(np.pi)

        def turn(Ta):
            R = T_now[:3, :3].T @ Ta[:3, :3]
            return abs(np.arctan2(R[1, 0], R[0, 0]))

        return T if turn(T) <= turn(flipped) else flipped

    # ---- motion -------------------------------------------------------------------------------

    def _pick_and_place(self, pick: PickRecord, plan, view: PartView) -> None:
        """Pick, verify, place (or set aside); whatever happened, end with open fingers where the camera
        sees the table: over a bin row already, or at the observe pose."""
        self._pick_and_place_steps(pick, plan, view)
        if self.controller.read_gripper() < self.config.min_held_opening:
            self.controller.open_gripper()
        if not self.layout.camera_clear(self.controller.read_tcp_pose()[:3, 3]):
            self._move_to_observe()

    def _pick_and_place_steps(self, pick: PickRecord, plan, view: PartView) -> None:
        cfg, ctrl = self.config, self.controller
        self._pick_plan = plan
        ctrl.open_gripper(pick.grasp.opening)
        # approach and descent as one motion: no stop above the part
        if not self._run("descend", plan.approach.then(plan.descend), may_block=True):
            # the arm or fingers met something the frame did not show: stop, back off, count a failed attempt
            pick.outcome, pick.stage = MISSED, "descend (blocked)"
            self._back_off(plan.descend.start)
            return
        ctrl.close_gripper(cfg.grip_force)
        # the fingers may keep creeping on a part that rolls between them: read the opening anyway
        self._wait("close", timeout=cfg.settle_time + 1.0, may_block=True)
        pick.held_opening = ctrl.read_gripper()
        if pick.held_opening < cfg.min_held_opening:
            pick.outcome, pick.stage = MISSED, "close"
            ctrl.open_gripper(pick.grasp.opening)
            self._run("lift", plan.lift)
            return
        # lift and carry as one motion (a part lost on the way shows when the arm arrives)
        if pick.set_aside_to is not None:
            self._place(pick, self._set_aside_poses(pick, plan), lead_in=plan.lift)
        else:
            poses = self._bin_poses(pick.cls, pick, plan)  # counts the part into its bin's pile first
            top = self._carry_height(pick)
            self._place(pick, poses, verify=view, lead_in=self._lift_over_bins(plan, top), carry_top=top)

    def _carry_height(self, pick: PickRecord) -> float:
        """Lowest TCP height [m] at which the held part clears every bin by CARRY_CLEARANCE."""
        tops = [b.centre[2] + max(b.wall_height, self._bin_fill.get(c, 0.0)) for c, b in self.layout.bins.items()]
        return max(tops, default=self.layout.table_height) + CARRY_CLEARANCE + min(pick.grasp.height, MAX_HANG)

    def _lift_over_bins(self, plan, top: float) -> JointTrajectory:
        """The lift off the table, straight up to TCP height ``top`` [m] (:meth:`_carry_height`) when that is
        above the planned lift point (the carry that follows may pass over other bins); the planned lift
        where it cannot reach."""
        if top <= plan.T_above[2, 3]:
            return plan.lift
        T_high = plan.T_grasp.copy()
        T_high[2, 3] = top
        lim = self.controller.limits
        try:
            return plan_cartesian_line(
                self.ik,
                plan.T_grasp,
                T_high,
                plan.descend.end,
                lim.qd_max,
                lim.qdd_max,
                speed=self.config.speed,
                tcp_speed=self.config.tcp_speed,
                dt=lim.command_period,
            )
        except UnreachableError:
            return plan.lift

    def _back_off(self, q_clear: np.ndarray) -> None:
        """After a blocked motion: stop, open, and go back slowly to ``q_clear`` (above the part), or
        straight to the observe pose if even that is blocked."""
        ctrl = self.controller
        ctrl.stop()
        self._wait("stop", timeout=2.0, may_block=True)
        ctrl.open_gripper()
        if not self._run("lift", plan_joint_move_to(ctrl, q_clear, 0.3), may_block=True):
            ctrl.stop()
            self._wait("stop", timeout=2.0, may_block=True)
            self._run("observe", plan_joint_move_to(ctrl, self._observe_q(ctrl.read_joints()), 0.3))

    def _set_aside_poses(self, pick: PickRecord, plan) -> list[np.ndarray]:
        """Where an unsure part is put down, best first: on the free spot, turned a quarter turn about the
        vertical (the detector then sees it in another orientation, not only without neighbours) one way
        or the other, or unturned where the wrist cannot turn further."""
        poses = []
        for turn in (np.pi / 2, -np.pi / 2, 0.0):
            T = plan.T_grasp.copy()
            T[:3, :3] = rotation_about_z(turn) @ T[:3, :3]
            T[:2, 3] = pick.set_aside_to[:2]
            T[2, 3] += 0.004  # the part was held this high above what it lay on: put it down just above
            poses.append(T)
        return poses

    def _bin_poses(self, cls: str, pick: PickRecord, plan) -> list[np.ndarray]:
        """Release poses over the bin of ``cls``: low (the held part's underside just clears the walls or
        the pile in the bin, a short fall, no bounce out), spread over the floor as the bin fills."""
        from twin.scene.catalog import part_info

        bin_ = self.layout.bin_for(cls)
        filled = self._placed_per_bin.get(cls, 0)
        self._placed_per_bin[cls] = filled + 1
        fill = self._bin_fill.get(cls, 0.0)
        size = sorted(part_info(cls).size)
        # a rough pile height: parts lie on their largest faces, about one layer per bin floor covered
        self._bin_fill[cls] = fill + size[0] * (size[1] * size[2]) / (4 * bin_.half_size[0] * bin_.half_size[1])
        position = bin_.release_position(min(pick.grasp.height, MAX_HANG), fill) + bin_.release_offset(filled, size[2])
        return self._release_poses(position, plan.T_above)

    def _held_class(self, target: PartView, views: list[PartView]) -> tuple[str | None, str]:
        """What vision says the gripper holds, from the frame taken with the part over its bin.

        The target left the table: the class it was detected as. The target is still there (the grasp
        took a neighbour): the class of the one confident detection near the grasp that vanished, or
        None (unknown) if there is not exactly one. Returns (class or None, a note).
        """
        before = [v for v in self._views if v is not target]
        gone = [
            v
            for v in before
            if np.linalg.norm(v.position[:2] - target.position[:2]) <= NEIGHBOUR_RADIUS
            and not any(_same_part(v, w) for w in views)
        ]
        if not any(_same_part(target, w) for w in views):
            other = [v for v in gone if v.detection.class_name != target.detection.class_name]
            if other:  # a neighbour of another class vanished with it: both may hang in the fingers
                return None, f"target and the {other[0].detection.class_name} beside it left the table together"
            return target.detection.class_name, "target left the table"
        sure = [v for v in gone if v.detection.score >= self.config.confidence_for(v.detection.class_name)]
        if len(gone) == 1 and len(sure) == 1:
            return sure[
                0
            ].detection.class_name, f"target still on the table; took the {sure[0].detection.class_name} beside it"
        return None, "target still on the table; what was taken is unclear"

    def _place(
        self,
        pick: PickRecord,
        T_options: list[np.ndarray],
        verify: PartView | None = None,
        lead_in: JointTrajectory | None = None,
        carry_top: float | None = None,
    ) -> None:
        """Carry the held part over the first reachable of ``T_options``, go straight down to it (a held
        part stops swinging on the way), release, and rise straight up again (the part falls clear
        instead of being swept along).

        With ``verify`` (the detection the part was picked as), a frame is taken while the arm is over
        the bin and out of the camera's view: if the part left the table the placing goes on; if it is
        still there, the held part goes to the bin of the part that left instead, or is set aside.
        ``lead_in`` (the lift off the table) runs first, joined to the carrying motion without a stop.
        With ``carry_top`` (TCP height [m] at which the part clears every bin) the arm arrives over the
        place pose at least that high, or at TRANSFER_HEIGHT if higher, where it can reach.
        """
        cfg, ctrl = self.config, self.controller
        q_start = ctrl.read_joints() if lead_in is None else lead_in.end
        speed = cfg.holding_speed
        place, why = None, ""
        heights = [RETREAT_HEIGHT]
        if carry_top is not None:  # high above the bin first (over the other bins' piles), lower where it can't
            heights.insert(0, max(RETREAT_HEIGHT, max(TRANSFER_HEIGHT, carry_top) - T_options[0][2, 3]))
        for clearance in heights:
            for T in T_options:
                try:
                    place = plan_pick(
                        self.ik,
                        q_start,
                        T,
                        ctrl.limits,
                        clearance=clearance,
                        speed=speed,
                        tcp_speed=cfg.tcp_speed,
                    )
                    break
                except UnreachableError as exc:
                    why = str(exc)
            if place is not None:
                break
        if place is None:
            spot = (
                None
                if pick.set_aside_to is not None or self._last_frame is None
                else self.perception.free_spot(self._last_frame, self.layout)
            )
            if spot is None:
                raise MotionError(f"cannot reach the place pose for the {pick.cls} part: {why}")
            # the wrist cannot turn there from here: put the part down on the table and start again
            pick.set_aside_to, pick.note = spot, f"place pose unreachable ({why}); set aside"
            self._place(pick, self._set_aside_poses(pick, self._pick_plan), lead_in=lead_in)
            return
        carry = place.approach if lead_in is None else lead_in.then(place.approach)
        if not self._run("transfer", carry, speed=speed, may_block=True):
            # the arm or the part met something on the way: go back the way it came (that was free), put
            # the part down over the table there, and start again from a frame
            pick.outcome, pick.stage = DROPPED, "transfer (blocked)"
            ctrl.stop()
            self._wait("stop", timeout=2.0, may_block=True)
            if self._run(
                "lift", plan_joint_move_to(ctrl, carry.start if lead_in is None else lead_in.end, 0.3), may_block=True
            ):
                ctrl.open_gripper()
                self._wait("release", may_block=True)
            return
        if ctrl.read_gripper() < cfg.min_held_opening:
            pick.outcome, pick.stage = DROPPED, "transfer"
            return
        if verify is not None and self.layout.camera_clear(ctrl.read_tcp_pose()[:3, 3]):
            frame, views = self._perceive(self._rec)
            held, pick.note = self._held_class(verify, views)
            if held != pick.cls:
                pick.held_class = held
                if held is None:
                    pick.set_aside_to = self.perception.free_spot(frame, self.layout)
                    if pick.set_aside_to is not None:
                        self._place(pick, self._set_aside_poses(pick, self._pick_plan))
                        return
                    held = pick.cls  # nowhere to put it down: the detected class's bin is the best guess
                self._place(pick, self._bin_poses(held, pick, place))
                return
        arrived = self._run("descend", place.descend, may_block=True, speed=speed)
        if not arrived:
            ctrl.stop()  # something higher than expected under the part: release where the arm stopped
            self._wait("stop", timeout=2.0, may_block=True)
        pick.outcome = SET_ASIDE if pick.set_aside_to is not None else PLACED
        ctrl.open_gripper(pick.grasp.opening if pick.set_aside_to is not None else None)
        self._wait("release", may_block=True)
        retreat = place.lift if arrived else plan_joint_move_to(ctrl, place.descend.start, 0.5)
        if not self.layout.camera_clear(self.ik.forward(retreat.end)[:3, 3]):
            retreat = retreat.then(self._observe_move(retreat.end))  # on to where the camera sees the table
        self._run("retreat", retreat)

    def _release_poses(self, position: np.ndarray, T_held: np.ndarray) -> list[np.ndarray]:
        """Tool poses over a bin, best first: the fingers' closing axis at 45 degrees to the bin's sides, so
        the part's long axis (across the closing axis) lies along a diagonal, the longest line in the bin;
        the four such yaws ordered by how far the wrist turns from the present yaw."""
        closing = T_held[:2, 1]
        now = np.arctan2(closing[1], closing[0])
        diff = np.angle(np.exp(1j * (np.pi / 4 + np.arange(4) * np.pi / 2 - now)))
        poses = []
        for d in diff[np.argsort(np.abs(diff))]:
            T = top_down_pose(position, 0.0)
            # turn the tool about its axis from the held pose's yaw by d (keeps the wrist's sense)
            T[:3, :3] = rotation_about_z(d) @ T_held[:3, :3]
            poses.append(T)
        return poses

    def _observe_q(self, q_from: np.ndarray) -> np.ndarray:
        """Joints [rad] of the observe pose (where the arm is out of the camera's view) nearest ``q_from``."""
        if self._q_observe is None:
            T = top_down_pose(self.layout.observe_position)
            self._q_observe = solve_or_raise(self.ik, T, READY_QPOS, "observe").q
        # the same pose with each joint a whole turn nearer to where it is: without this a pan angle a
        # turn away swings the arm round the far side of the cell, through the other row of bins
        return self.ik.nearest_equivalent(self._q_observe, q_from)

    def _observe_move(self, q_from: np.ndarray) -> JointTrajectory:
        """Joint move from ``q_from`` to the observe pose."""
        lim = self.controller.limits
        return plan_joint_move(
            q_from, self._observe_q(q_from), lim.qd_max, lim.qdd_max, speed=self.config.speed, dt=lim.command_period
        )

    def _at_observe(self) -> bool:
        """Whether the arm is at the observe pose (within FREE_TOLERANCE per joint)."""
        q = self.controller.read_joints()
        return bool(np.max(np.abs(q - self._observe_q(q))) < FREE_TOLERANCE)

    def _move_to_observe(self) -> None:
        q = self.controller.read_joints()
        if np.max(np.abs(q - self._observe_q(q))) >= 1e-3:
            self._run("observe", self._observe_move(q))

    def _run(self, name: str, trajectory, *, may_block: bool = False, speed: float | None = None) -> bool:
        """Execute ``trajectory`` and wait for it; False if it ``may_block`` and did not arrive.

        Moves through free space (approach, transfer, retreat, observe) count as arrived within
        FREE_TOLERANCE, so the next segment starts while the servos close the last millimetres; the
        descents, where the fingers meet the part, wait for ARRIVE_TOLERANCE."""
        try:
            sent = self.controller.move_joints(trajectory, speed=self.config.speed if speed is None else speed)
        except SafetyLimitError as exc:
            raise MotionError(f"the {name} motion was refused by the safety layer: {exc}") from exc
        timeout = sent.duration + (BLOCKED_AFTER if may_block else 10.0)
        tolerance = ARRIVE_TOLERANCE if name == "descend" else FREE_TOLERANCE
        return self._wait(name, timeout=timeout, may_block=may_block, tolerance=tolerance)

    def _wait(
        self, name: str, timeout: float | None = None, *, may_block: bool = False, tolerance: float = 5e-3
    ) -> bool:
        ctrl = self.controller
        timeout = timeout if timeout is not None else self.config.settle_time + 5.0
        if not ctrl.wait_until_reached(timeout, tolerance=tolerance):
            if may_block:
                return False
            raise MotionError(f"the arm did not finish the {name} motion in time; check the cabinet status")
        for o in self.observers:
            o.on_motion(name, ctrl)
        return True

    def _halt(self) -> None:
        """Stop the arm where it is after an error (best effort: the link may be gone)."""
        try:
            if self.controller.is_connected:
                self.controller.stop()
        except TwinError:
            pass

    def _clock(self) -> float:
        try:
            return float(self.controller.status().time)
        except TwinError:
            return 0.0


def _check_frame(frame: Frame | None, camera: Camera) -> None:
    if frame is None or frame.rgb is None or frame.depth is None or frame.rgb.size == 0:
        raise CameraError("the camera returned no frame; check its cable and that no other program holds it")
    intr = camera.intrinsics
    if frame.rgb.shape[:2] != (intr.height, intr.width) or frame.depth.shape != (intr.height, intr.width):
        raise CameraError(
            f"the camera returned a {frame.rgb.shape[1]}x{frame.rgb.shape[0]} frame, "
            f"announced {intr.width}x{intr.height}"
        )
    if not np.any(frame.depth > 0):
        raise CameraError("the camera's depth image is empty (no depth reading at all): check the depth stream")


class SpotCounter:
    """Counts per spot on the table [m]: observations within ``radius`` of a spot are the same part."""

    def __init__(self, radius: float):
        self.radius = radius
        self._spots: list[tuple[np.ndarray, int]] = []

    def count(self, position: np.ndarray) -> int:
        near = [n for spot, n in self._spots if np.linalg.norm(spot[:2] - position[:2]) <= self.radius]
        return max(near, default=0)

    def add(self, position: np.ndarray, count: int | None = None) -> None:
        """Count one more at ``position`` (or set the count there to ``count``)."""
        new = self.count(position) + 1 if count is None else count
        self._spots = [(s, n) for s, n in self._spots if np.linalg.norm(s[:2] - position[:2]) > self.radius]
        self._spots.append((np.asarray(position, dtype=float), new))


def plan_joint_move_to(controller: Controller, q_goal: np.ndarray, speed: float):
    """A joint-space move from the measured joints to ``q_goal`` within the controller's limits."""
    lim = controller.limits
    return plan_joint_move(
        controller.read_joints(), q_goal, lim.qd_max, lim.qdd_max, speed=speed, dt=lim.command_period
    )


def max_resting_height(cls: str) -> float:
    """Tallest a part of class ``cls`` stands when it rests on the table [m]: its middle extent."""
    from twin.scene.catalog import part_info

    return float(sorted(part_info(cls).size)[1])


def _covers(other: PartView, view: PartView) -> bool:
    """Whether ``other``'s box covers at least a fifth of ``view``'s box."""
    a, b = np.asarray(view.detection.box), np.asarray(other.detection.box)
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    return ix * iy >= 0.2 * (a[2] - a[0]) * (a[3] - a[1])


def _same_part(a: PartView, b: PartView) -> bool:
    """Whether two detections from different frames are the same part lying where it was."""
    if a.detection.class_name != b.detection.class_name:
        return False
    boxes = torch.tensor([a.detection.box, b.detection.box], dtype=torch.float64)
    return float(box_iou_matrix(boxes[:1], boxes[1:])[0, 0]) >= SAME_PART_IOU


def _left(view: PartView, why: str) -> dict:
    return {
        "class": view.detection.class_name,
        "score": round(view.detection.score, 3),
        "position_mm": [round(float(v) * 1000, 1) for v in view.position],
        "why": why,
    }


def _bump(counts: dict[str, int], key: str) -> None:
    counts[key] = counts.get(key, 0) + 1


__all__ = [
    "CellConfig",
    "EpisodeObserver",
    "EpisodeRecord",
    "PickRecord",
    "SortingCell",
]
