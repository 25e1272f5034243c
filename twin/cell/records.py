"""What the sorting loop reports: the record of every pick attempt and of the episode, and the hooks
(:class:`EpisodeObserver`) through which the rerun logger, the progress line and, in simulation, the truth
watch it. Decisions and measurements only: no ground truth ever gets into a record."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from twin.camera import Frame
from twin.cell.grasp import Grasp
from twin.cell.perception import PartView
from twin.control.controller import Controller

#: Outcomes of one pick attempt.
PLACED, SET_ASIDE, MISSED, DROPPED = "placed", "set_aside", "missed", "dropped"
#: Phases of the cell's time (:class:`PhaseTimer`): waiting for a frame's detections, the approach and
#: descent onto the part, closing and checking the grip, lifting and carrying, going down over the place,
#: releasing and rising, checking the open gripper for a caught part (and putting one down), moving to the
#: observe pose, and backing off after a failure.
PHASES = ("perception", "approach", "grasp", "carry", "place", "check", "observe", "recovery")


class PhaseTimer:
    """Splits the cell's clock into phases (:data:`PHASES`): :meth:`enter` ends the running phase and starts
    the next; :meth:`take` hands over the time per phase [s] gathered since the last take.

    Args:
        clock: The controller's clock [s].
    """

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.phase: str | None = None
        self.since = clock()
        self.times: dict[str, float] = {}

    def enter(self, phase: str, at: float | None = None) -> None:
        """End the running phase at clock time ``at`` [s] (default now; never before its start) and start ``phase``."""
        now = self.clock() if at is None else max(at, self.since)
        if self.phase is not None:
            self.times[self.phase] = self.times.get(self.phase, 0.0) + now - self.since
        self.phase, self.since = phase, now

    def take(self, at: float | None = None) -> dict[str, float]:
        """Time per phase [s] since the last take (the running phase up to clock time ``at``, default now, and it
        goes on)."""
        if self.phase is not None:
            self.enter(self.phase, at)
        times, self.times = self.times, {}
        return times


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
        phases: Cell time [s] per phase (:data:`PHASES`) from the end of the previous attempt to the end of
            this one: the wait for the frame it was chosen in, and its motions.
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
    phases: dict[str, float] = field(default_factory=dict)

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
            "phases_s": _phase_dict(self.phases),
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
        phases: Cell time [s] per phase over the whole episode (the attempts' and what came after the last).
        perception_wall: Wall-clock time [s] of each frame's detection and localisation on this computer.
        gripper_checks: Frames taken at the check pose to look for a part caught on the gripper.
        caught: Checks that found one.
        toppled: Parts standing on end that were pushed over (they had no free grasp standing).
        nudged: Lying parts with no free grasp that were slid away from their neighbours.
        perception_time: The time [s] the loop allowed on the cell's clock for each frame's detections when
            that clock stands still while the host computes (the synchronous simulation), else 0.
    """

    picks: list[PickRecord] = field(default_factory=list)
    stop_reason: str = ""
    left: list[dict] = field(default_factory=list)
    frames: int = 0
    ignored: dict[str, int] = field(default_factory=dict)
    sim_time: float = 0.0
    wall_time: float = 0.0
    error: str | None = None
    phases: dict[str, float] = field(default_factory=dict)
    perception_wall: list[float] = field(default_factory=list)
    perception_time: float = 0.0
    gripper_checks: int = 0
    caught: int = 0
    toppled: int = 0
    nudged: int = 0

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
            "phases_s": _phase_dict(self.phases),
            "perception_wall_s": [round(w, 4) for w in self.perception_wall],
            "perception_time_s": self.perception_time,
            "gripper_checks": self.gripper_checks,
            "caught": self.caught,
            "toppled": self.toppled,
            "nudged": self.nudged,
        }


class EpisodeObserver:
    """Hooks called by :class:`~twin.cell.episode.SortingCell`; every method is optional (no-op by default)."""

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


def _phase_dict(times: dict[str, float]) -> dict[str, float]:
    """Phase times [s] in the order of :data:`PHASES`, rounded to the millisecond."""
    return {k: round(times[k], 3) for k in PHASES if k in times}


def left_entry(view: PartView, why: str) -> dict:
    """An entry of :attr:`EpisodeRecord.left`: a part seen but not sorted, and why."""
    return {
        "class": view.detection.class_name,
        "score": round(view.detection.score, 3),
        "position_mm": [round(float(v) * 1000, 1) for v in view.position],
        "why": why,
    }
