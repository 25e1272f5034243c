"""Settings of the sorting loop: every threshold, height, speed, tolerance and count it decides with.

A real cell's operator tunes these without touching code: :meth:`CellConfig.to_json` writes them all,
:meth:`CellConfig.from_json` / :meth:`CellConfig.load` read a JSON object (a file) that may set any of
them and leaves the rest at their defaults. Units: metres, seconds, radians, newtons; speeds are
fractions of the arm's joint limits; scores and fractions lie in [0, 1].
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twin.cell.jsonfields import check_keys, finite_numbers, is_number, json_kind, read_json_file
from twin.errors import ConfigError
from twin.scene.catalog import part_classes

#: Pick thresholds above the floor for the classes the shipped detector confuses, measured by
#: benchmarks/bench_class_confidence.py on 300 development tables (seeds 200..499, one frame each,
#: detections matched to the true parts at IoU 0.5); each is the lowest score at which at most 0.5 % of that
#: class's detections are another part. For the YOLOv5s-I shipped on 2026-12-25 after epoch 8 of its full-frame
#: phase none is needed: at >= 0.6 predicted screwdrivers are another part in 1 of 393, flange couplings 1 of
#: 422, tee valves 1 of 423, valves 1 of 440, six-port valves 0 of 440, elbows 0 of 386. The weights before it
#: needed 0.7 for the screwdriver (2 of 392 wrong at >= 0.6, 1 of 370 at >= 0.7).
CLASS_PICK_CONFIDENCE: dict[str, float] = {}

#: What the cell runs its detector on unless told otherwise (twin.detect.config.RUNTIMES): ONNX Runtime,
#: as a cell deployed on a CPU would (the same detections as torch, faster: 0.20 s against 0.23 s a 640x480
#: frame on one core of an AMD EPYC, 0.12 s against 0.31 s on two).
CELL_RUNTIME = "onnxruntime"


@dataclass(frozen=True)
class CellConfig:
    """Settings of the sorting loop (units in brackets).

    Attributes:
        pick_confidence: Lowest detection score [0..1] whose class is trusted for sorting (the floor for all
            classes); below its class's threshold a part is set aside, not sorted.
        class_confidence: Higher thresholds [0..1] per class, for the classes the detector confuses
            (default: CLASS_PICK_CONFIDENCE).
        max_pile_height: Height [m] above the table beyond which a detection's top cannot be a part on the
            table or on a pile of parts (the tallest part lying down is under 0.1 m): it is the arm, or
            something else in view, and is ignored.
        overlap_step: Step [fraction of the box] in which the choice compares how much of a part's box the
            other boxes cover: parts within one step count as equally covered.
        height_step: Step [m] in which the choice compares the parts' tops (a part lying on another is
            higher and comes off first).
        under_tolerance: Height [m] above a part's tallest resting height from which its pixels may be
            another part's (it may lie under that one).
        cover_fraction: Share [0..1] of a part's box that another box must cover for the part to count as
            perhaps under it.
        same_part_iou: IoU [0..1] at which a detection of the same class in a later frame is the same part,
            not moved (the check over the bin).
        neighbour_radius: Radius [m] around the target within which a vanished detection may be what the
            fingers took instead.
        same_spot: Distance [m] within which two observations are the same part (failed attempts and
            set-asides are counted per spot).
        max_picks: Pick attempts [count] after which the episode stops.
        max_failures: Failed picks in a row [count] after which the episode stops.
        max_attempts_per_part: Failed picks at one spot [count] after which that part is left.
        max_set_asides: Times [count] an unsure part is set aside on its own before it is left on the table.
        grip_force: Squeeze force per finger [N].
        min_held_opening: Finger opening [m] below which the gripper holds nothing.
        settle_time: Time [s] the gripper is given to open or close.
        close_margin: Time [s] beyond ``settle_time`` the fingers may take to close (they may creep on a
            part that rolls between them; the opening is read anyway).
        open_margin: Time [s] beyond ``settle_time`` the fingers may take to open.
        approach_clearance: Least height [m] of the approach / lift point above the grasp (higher where a
            neighbour stands taller: twin.cell.grasp.approach_clearance).
        speed: Fraction (0, 1] of the arm's joint limits used for motions.
        holding_speed: The fraction (0, 1] used while a part is held (gentler on the grip).
        back_off_speed: The fraction (0, 1] used to go back the way it came after a blocked motion.
        blocked_retreat_speed: The fraction (0, 1] of the joint move back up after a place descent that
            stopped on something (there is no straight line from where it stopped).
        tcp_speed: TCP speed [m/s] on the straight descents and lifts.
        tcp_accel: TCP acceleration [m/s^2] on the straight descents and lifts.
        descent_entry_speed: TCP speed [m/s] at which the approach hands over to the straight descent onto
            a part, without stopping above it (0: stop there).
        lift_exit_speed: TCP speed [m/s] at which the straight lift off the table hands over to the carry,
            without stopping at its top (0: stop there).
        carry_clearance: Height [m] of a carried part's underside above every bin's walls (or its
            estimated pile) at the top of the lift and over the bin: a pile can stand above the walls,
            and a carry that brushes one knocks parts into the next bin. The joint-space carry between
            those two points is not checked.
        transfer_height: TCP height [m] of the point above a bin that the arm carries a part to, before it
            goes straight down: high enough that a hanging part clears the walls and the piles of the bins
            it passes.
        max_hang: Longest [m] a held part is assumed to hang below the TCP (release and carry heights).
        release_clearance: Height [m] of a released part's underside above the bin's walls or pile.
        retreat_height: Height [m] the empty gripper rises straight up after releasing a part, before it
            moves on (also the lowest point over a place pose the carry arrives at).
        set_aside_lift: Height [m] above where it was picked at which a set-aside part is let go (it was
            held that high above what it lay on).
        spot_clearance: Least distance [m] from anything on the table for a set-aside spot to count as free.
        spot_leave: Distance [m] beyond ``spot_clearance`` a set-aside part is moved at least from where it
            lay, so it leaves its neighbours behind.
        spot_edge: Distance [m] a set-aside spot keeps from the pick region's edge.
        spot_cell: Cell size [m] of the free-spot search.
        max_unhook_attempts: Times [count] the cell tries to put down a part caught on the gripper (seen from
            the check pose) before it stops and asks for it to be removed.
        unhook_height: TCP height [m] above the table to which the gripper goes down to put a caught part
            down (the finger tips 1 cm above it: a part between or under the fingers rests on the table).
        unhook_slide: Distance [m] the open fingers then slide along the closing axis, away from the part.
        topple_standing: Whether [true/false] to push over a part that stands on end and has no free grasp
            (:func:`twin.cell.choice.stands_up`) instead of leaving it on the table.
        topple_start: Distance [m] from a standing part's centre at which the closed fingers go down to
            push it over (:func:`twin.cell.placing.push_direction`).
        topple_height: Height of the push as a fraction (0, 1] of the standing part's top above the table (above
            its centre of mass, so it tips instead of sliding).
        topple_push: Distance [m] the fingers travel past the part's centre.
        nudge_hemmed: Whether [true/false] to slide a lying part that has no free grasp clear of its
            neighbours (:func:`twin.cell.placing.nudge_direction`) when nothing else can be picked, instead
            of leaving it on the table.
        nudge_max: Longest slide [m] of such a part across the table.
        perception_time: Time [s] from a frame's capture until its detections are ready on the cell's computer,
            allowed on the clock of a backend that stands still while the host computes (the synchronous
            simulation; other clocks run on by themselves), and the time the loop plans with when it takes
            the check frame while the arm carries a part. Default: what one frame at 640 x 480 takes on
            one core of the 2-core development machine (benchmarks/bench_sort.py reports the measured
            median and maximum beside it).
        blocked_after: Time [s] past its planned end after which a motion that may meet resistance counts
            as blocked (short: the servos press hard against whatever stops them).
        motion_timeout: Time [s] past its planned end after which a motion through free space has failed
            (the episode stops with an error: check the cabinet).
        stop_timeout: Time [s] the arm is given to come to rest after a stop.
        check_period: Shortest wait [s] for a motion that is already past its time (one check of the arm).
        arrive_tolerance: Joint tolerance [rad] at which a descent (or a wait in place) counts as arrived.
        free_tolerance: Joint tolerance [rad] at which a move through free space counts as arrived (the
            next segment starts while the servos close the last millimetres).
        shoulder_lift_range: (min, max) shoulder lift [rad] of the cell's IK: the upper arm at or above the
            horizontal (elbow up over the table). Outside it the solver can find poses with the arm folded
            back over the shoulder, which a joint move reaches only by sweeping the arm through the bins.
    """

    # what is picked, and in which order
    pick_confidence: float = 0.6
    class_confidence: dict[str, float] = field(default_factory=lambda: dict(CLASS_PICK_CONFIDENCE))
    max_pile_height: float = 0.25
    overlap_step: float = 0.25
    height_step: float = 0.01
    under_tolerance: float = 0.01
    cover_fraction: float = 0.2
    same_part_iou: float = 0.6
    neighbour_radius: float = 0.1
    same_spot: float = 0.03
    # when to give up
    max_picks: int = 60
    max_failures: int = 5
    max_attempts_per_part: int = 3
    max_set_asides: int = 2
    # the gripper
    grip_force: float = 40.0
    min_held_opening: float = 0.004
    settle_time: float = 0.4
    close_margin: float = 1.0
    open_margin: float = 5.0
    # motions
    approach_clearance: float = 0.08
    speed: float = 1.0
    holding_speed: float = 1.0
    back_off_speed: float = 0.3
    blocked_retreat_speed: float = 0.5
    tcp_speed: float = 0.5
    tcp_accel: float = 1.0
    descent_entry_speed: float = 0.3
    lift_exit_speed: float = 0.3
    carry_clearance: float = 0.05
    transfer_height: float = 0.20
    max_hang: float = 0.09
    release_clearance: float = 0.02
    retreat_height: float = 0.06
    set_aside_lift: float = 0.004
    spot_clearance: float = 0.07
    spot_leave: float = 0.03
    spot_edge: float = 0.08
    spot_cell: float = 0.005
    max_unhook_attempts: int = 2
    unhook_height: float = 0.02
    unhook_slide: float = 0.03
    topple_standing: bool = True
    topple_start: float = 0.05
    topple_height: float = 0.6
    topple_push: float = 0.06
    nudge_hemmed: bool = True
    nudge_max: float = 0.12
    perception_time: float = 0.25
    # when a motion has arrived, is blocked, or failed
    blocked_after: float = 0.6
    motion_timeout: float = 10.0
    stop_timeout: float = 2.0
    check_period: float = 0.01
    arrive_tolerance: float = 5e-3
    free_tolerance: float = 2e-2
    shoulder_lift_range: tuple[float, float] = (-math.pi, 0.0)

    def confidence_for(self, cls: str) -> float:
        """Pick threshold of class ``cls``: the floor, or the class's own if higher."""
        return max(self.pick_confidence, self.class_confidence.get(cls, 0.0))

    def __post_init__(self):
        for name, (ok, rule) in _RULES.items():
            if not ok(getattr(self, name)):
                raise ConfigError(f"cell setting {name} = {getattr(self, name)!r} is out of range: must be {rule}")

    def to_json(self) -> dict:
        """JSON-ready dict of every setting (the format :meth:`from_json` reads)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = dict(value) if isinstance(value, dict) else list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_json(cls, data: object, *, source: str = "cell settings") -> CellConfig:
        """Settings from a JSON object that sets any of the fields (the others keep their defaults);
        ConfigError naming an unknown key, a value of the wrong type or out of range.

        Numbers must be JSON numbers (not strings or booleans) and finite, counts whole numbers,
        ``class_confidence`` an object keyed by part class (it replaces the default table as a whole: a
        class it leaves out has only the ``pick_confidence`` floor), ``shoulder_lift_range`` [min, max].
        ``source`` names the data in messages (the file it came from).
        """
        names = tuple(f.name for f in dataclasses.fields(cls))
        if not isinstance(data, dict):
            raise ConfigError(
                f"{source} must be a JSON object with any of the keys {', '.join(names)}, got {json_kind(data)}"
            )
        check_keys(data, names, (), source)
        defaults = cls()
        values: dict[str, Any] = {}
        for name, value in data.items():
            default, what = getattr(defaults, name), f"{source}: {name}"
            if isinstance(default, dict):
                values[name] = _class_thresholds(value, what)
            elif isinstance(default, tuple):
                values[name] = finite_numbers(value, len(default), f"{what} [min, max]")
            elif isinstance(default, bool):
                if not isinstance(value, bool):
                    raise ConfigError(f"{what} must be true or false, got {json_kind(value)}")
                values[name] = value
            elif isinstance(default, int):
                if not (is_number(value) and isinstance(value, int)):
                    raise ConfigError(f"{what} must be a whole number, got {json_kind(value)}")
                values[name] = value
            else:
                values[name] = finite_numbers([value], 1, what)[0]
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: Path) -> CellConfig:
        """Settings from a JSON file; ConfigError naming the file and the problem."""
        doc = read_json_file(
            path, "cell settings file", "write CellConfig().to_json() there and change the values to tune"
        )
        return cls.from_json(doc, source=f"cell settings file {path}")


def _class_thresholds(value: object, what: str) -> dict[str, float]:
    """A ``class_confidence`` object: part class -> finite number."""
    if not isinstance(value, dict):
        raise ConfigError(
            f"{what} must be an object keyed by part class ({', '.join(part_classes())}), got {json_kind(value)}"
        )
    unknown = sorted(str(k) for k in value if k not in part_classes())
    if unknown:
        raise ConfigError(f"{what}: {', '.join(unknown)} is not a part class; valid: {', '.join(part_classes())}")
    return {k: finite_numbers([v], 1, f"{what}: {k}")[0] for k, v in value.items()}


_FRACTION = (lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
_POSITIVE = (lambda v: v > 0, "> 0")
_NOT_NEGATIVE = (lambda v: v >= 0, ">= 0")
_SPEED = (lambda v: 0.0 < v <= 1.0, "in (0, 1] (a fraction of the joint limits)")
_COUNT = (lambda v: v >= 1, ">= 1")
#: The range of every setting: (check, what it must be).
_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "pick_confidence": _FRACTION,
    "class_confidence": (lambda d: all(0.0 <= v <= 1.0 for v in d.values()), "scores in [0, 1]"),
    "max_pile_height": _POSITIVE,
    "overlap_step": _POSITIVE,
    "height_step": _POSITIVE,
    "under_tolerance": _NOT_NEGATIVE,
    "cover_fraction": _FRACTION,
    "same_part_iou": (lambda v: 0.0 < v <= 1.0, "in (0, 1]"),
    "neighbour_radius": _NOT_NEGATIVE,
    "same_spot": _NOT_NEGATIVE,
    "max_picks": _COUNT,
    "max_failures": _COUNT,
    "max_attempts_per_part": _COUNT,
    "max_set_asides": _NOT_NEGATIVE,
    "grip_force": _POSITIVE,
    "min_held_opening": _NOT_NEGATIVE,
    "settle_time": _NOT_NEGATIVE,
    "close_margin": _NOT_NEGATIVE,
    "open_margin": _NOT_NEGATIVE,
    "approach_clearance": _POSITIVE,
    "speed": _SPEED,
    "holding_speed": _SPEED,
    "back_off_speed": _SPEED,
    "blocked_retreat_speed": _SPEED,
    "tcp_speed": _POSITIVE,
    "tcp_accel": _POSITIVE,
    "descent_entry_speed": _NOT_NEGATIVE,
    "lift_exit_speed": _NOT_NEGATIVE,
    "carry_clearance": _NOT_NEGATIVE,
    "transfer_height": _NOT_NEGATIVE,
    "max_hang": _NOT_NEGATIVE,
    "release_clearance": _NOT_NEGATIVE,
    "retreat_height": _POSITIVE,
    "set_aside_lift": _NOT_NEGATIVE,
    "spot_clearance": _POSITIVE,
    "spot_leave": _NOT_NEGATIVE,
    "spot_edge": _NOT_NEGATIVE,
    "spot_cell": _POSITIVE,
    "max_unhook_attempts": _NOT_NEGATIVE,
    "unhook_height": _POSITIVE,
    "unhook_slide": _NOT_NEGATIVE,
    "topple_standing": (lambda v: isinstance(v, bool), "true or false"),
    "topple_start": _POSITIVE,
    "topple_height": (lambda v: 0 < v <= 1, "a fraction in (0, 1]"),
    "topple_push": _NOT_NEGATIVE,
    "nudge_hemmed": (lambda v: isinstance(v, bool), "true or false"),
    "nudge_max": _POSITIVE,
    "perception_time": _NOT_NEGATIVE,
    "blocked_after": _POSITIVE,
    "motion_timeout": _POSITIVE,
    "stop_timeout": _POSITIVE,
    "check_period": _POSITIVE,
    "arrive_tolerance": _POSITIVE,
    "free_tolerance": _POSITIVE,
    "shoulder_lift_range": (lambda r: r[0] < r[1], "[min, max] with min < max"),
}
