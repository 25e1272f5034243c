"""Which part the cell picks next, and what the check over the bin concludes (twin.cell.choice).

Pure functions over hand-made detections: no camera, no arm, no physics; each test runs in milliseconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from twin.cell.choice import (
    SpotCounter,
    candidates,
    covers,
    held_class,
    known_classes,
    max_resting_height,
    maybe_under,
    pushed_aside,
    same_part,
    screen_views,
    still_there,
)
from twin.cell.config import CellConfig
from twin.cell.layout import Bin, CellLayout
from twin.cell.perception import CELL, HeightMap, PartView, box_overlaps
from twin.detect.infer import Detection

# one class above the 0.6 floor, as bench_class_confidence sets them (the shipped table follows the weights)
CFG = CellConfig(class_confidence={"valve": 0.7})
LAYOUT = CellLayout(
    pick_region=(0.2, 0.8, -0.3, 0.3),
    table_height=0.0,
    bins={
        c: Bin(c, (0.2 + 0.2 * i, -0.5, 0.008), (0.1, 0.1), 0.08)
        for i, c in enumerate(["valve", "elbow", "screwdriver", "tee_valve"])
    },
)


def part(cls="valve", score=0.9, box=(100, 100, 140, 140), xy=(0.5, 0.0), top=0.03, overlap=0.0, seen=True):
    """A localised detection whose part's highest point is ``top`` [m] above the table."""
    hm = HeightMap((xy[0], xy[1]), CELL, np.full((5, 5), top, np.float32), np.ones((5, 5), bool)) if seen else None
    return PartView(Detection(0, cls, score, tuple(float(v) for v in box)), np.array([*xy, top]), 100, overlap, hm)


def frame_of(*views: PartView) -> list[PartView]:
    """The views with their coverage by the other boxes filled in, as Perception.localise does."""
    overlaps = box_overlaps(np.array([v.detection.box for v in views], dtype=float))
    return [
        PartView(v.detection, v.position, v.pixels, float(o), v.height_map)
        for v, o in zip(views, overlaps, strict=True)
    ]


def order(views, failed=None, set_aside=None, config=CFG):
    found = candidates(views, failed or SpotCounter(CFG.same_spot), set_aside or SpotCounter(CFG.same_spot), config)
    return found


# ---- order ----------------------------------------------------------------------------------------


def test_the_least_covered_detection_comes_first():
    alone = part("elbow", box=(400, 400, 440, 440), xy=(0.6, 0.1))
    half = part("valve", box=(100, 100, 140, 140), xy=(0.4, 0.0))
    under_half = part("screwdriver", box=(120, 100, 160, 140), xy=(0.42, 0.0))
    views = frame_of(half, under_half, alone)
    sure = order(views).sure
    assert sure[0].detection.class_name == "elbow"  # no other box on it
    assert [v.overlap for v in sure] == sorted(v.overlap for v in sure)


def test_equally_covered_parts_go_highest_first_then_surest():
    low = part("valve", score=0.99, xy=(0.4, 0.0), top=0.03, box=(0, 0, 10, 10))
    high = part("valve", score=0.8, xy=(0.5, 0.0), top=0.045, box=(50, 0, 60, 10))
    sure_low = part("elbow", score=0.95, xy=(0.6, 0.0), top=0.031, box=(100, 0, 110, 10))
    unsure_low = part("elbow", score=0.85, xy=(0.7, 0.0), top=0.032, box=(150, 0, 160, 10))
    got = order(frame_of(low, high, sure_low, unsure_low)).sure
    # the part on top comes off first; the three 3 cm parts (one height step) by score
    assert [v.detection.score for v in got] == [0.8, 0.99, 0.95, 0.85]


def test_a_part_that_rises_higher_than_it_can_stand_waits_while_another_box_covers_it():
    # an elbow stands at most 75 mm on its own: 110 mm of pixels in its box means something lies on it
    elbow = part("elbow", box=(100, 100, 160, 160), xy=(0.50, 0.0), top=0.11)
    valve = part("valve", box=(130, 100, 190, 160), xy=(0.53, 0.0), top=0.05)
    assert max_resting_height("elbow") == pytest.approx(0.075)
    views = frame_of(elbow, valve)
    assert maybe_under(views[0], views, CFG) and not maybe_under(views[1], views, CFG)
    assert [v.detection.class_name for v in order(views).sure] == ["valve", "elbow"]
    # the same elbow with the other box moved off it is just the highest part: it goes first
    apart = frame_of(elbow, part("valve", box=(300, 100, 360, 160), xy=(0.7, 0.0), top=0.05))
    assert not maybe_under(apart[0], apart, CFG)
    assert [v.detection.class_name for v in order(apart).sure] == ["elbow", "valve"]
    # no higher than it can stand on its own: not under, however covered
    flat = frame_of(part("elbow", box=(100, 100, 160, 160), top=0.07), valve)
    assert not maybe_under(flat[0], flat, CFG)


def test_covers_needs_a_fifth_of_the_box():
    view = part(box=(0, 0, 100, 100))
    assert covers(part(box=(80, 0, 200, 100)), view, 0.2)  # 20 % of the box
    assert not covers(part(box=(81, 0, 200, 100)), view, 0.2)
    assert not covers(part(box=(200, 200, 300, 300)), view, 0.2)


# ---- who is sure, who is left -----------------------------------------------------------------------


def test_class_thresholds_split_sure_from_unsure():
    views = [part("valve", score=0.65, xy=(0.4, 0.0)), part("screwdriver", score=0.65, xy=(0.6, 0.0))]
    found = order(views)
    assert [v.detection.class_name for v in found.sure] == ["screwdriver"]  # 0.6 floor
    assert [v.detection.class_name for v in found.unsure] == ["valve"]  # its own 0.7
    assert found.left == []
    assert CFG.confidence_for("valve") == 0.7 and CFG.confidence_for("elbow") == 0.6


def test_parts_failed_too_often_or_set_aside_too_often_are_left_with_the_reason():
    failed, set_aside = SpotCounter(CFG.same_spot), SpotCounter(CFG.same_spot)
    for _ in range(CFG.max_attempts_per_part):
        failed.add(np.array([0.4, 0.0, 0.0]))
    set_aside.add(np.array([0.6, 0.0, 0.0]), CFG.max_set_asides)
    views = [
        part("valve", xy=(0.41, 0.0)),  # within same_spot of the failures
        part("valve", score=0.5, xy=(0.6, 0.01)),  # unsure, set aside twice already
        part("elbow", xy=(0.7, 0.0)),
    ]
    found = order(views, failed, set_aside)
    assert [v.detection.class_name for v in found.sure] == ["elbow"] and found.unsure == []
    assert [e["why"] for e in found.left] == ["3 failed attempts", "class uncertain (score 0.50 < 0.7)"]
    assert found.left[0]["position_mm"] == [410.0, 0.0, 30.0]


def test_spot_counter_counts_per_spot():
    c = SpotCounter(0.02)
    c.add(np.array([0.5, 0.0, 0.0]))
    c.add(np.array([0.51, 0.0, 0.0]))
    assert c.count(np.array([0.505, 0.005, 0.0])) == 2
    assert c.count(np.array([0.6, 0.0, 0.0])) == 0
    c.add(np.array([0.5, 0.0, 0.0]), count=7)
    assert c.count(np.array([0.5, 0.0, 0.0])) == 7


# ---- what counts as a part on the table ---------------------------------------------------------------


def test_detections_without_a_bin_or_off_the_table_or_too_high_are_ignored():
    known, ignored = known_classes(
        [Detection(0, "valve", 0.9, (0, 0, 1, 1)), Detection(1, "bolt", 0.9, (0, 0, 1, 1))], LAYOUT
    )
    assert [d.class_name for d in known] == ["valve"] and ignored == ["class without a bin (bolt)"]
    views = [
        part(xy=(0.5, 0.0)),
        part(xy=(0.5, 0.0), seen=False),  # a box with no depth above the table
        part(xy=(0.5, 0.0), top=0.3),  # the forearm in view
        part(xy=(0.4, -0.5)),  # over a bin
        part(xy=(0.95, 0.0)),  # beyond the table
    ]
    kept, ignored = screen_views(views, LAYOUT, CFG)
    assert kept == views[:1]
    assert ignored == [
        "no part under the box (no depth above the table)",
        "higher than any pile of parts (the arm in view?)",
        "outside the pick region",
        "outside the pick region",
    ]


# ---- the check over the bin -------------------------------------------------------------------------------


def test_same_part_needs_the_class_and_the_box():
    a = part("valve", box=(100, 100, 140, 140))
    assert same_part(a, part("valve", box=(102, 101, 141, 140)), 0.6)
    assert not same_part(a, part("elbow", box=(100, 100, 140, 140)), 0.6)
    assert not same_part(a, part("valve", box=(120, 100, 160, 140)), 0.6)


def test_held_class_from_the_frame_over_the_bin():
    target = part("valve", box=(100, 100, 140, 140), xy=(0.50, 0.0))
    neighbour = part("elbow", box=(150, 100, 190, 140), xy=(0.55, 0.0))
    far = part("screwdriver", box=(400, 100, 440, 140), xy=(0.75, 0.0))
    before = [target, neighbour, far]
    # only the target vanished: the fingers hold it
    assert held_class(target, before, [neighbour, far], CFG) == ("valve", "target left the table")
    # the target and a neighbour of another class vanished: both may hang in the fingers
    assert held_class(target, before, [far], CFG)[0] is None
    # the target is still there and its confident neighbour vanished: that is what was taken
    assert held_class(target, before, [target, far], CFG) == (
        "elbow",
        "target still on the table; took the elbow beside it",
    )
    # a part that vanished beyond neighbour_radius is not what the fingers took
    assert held_class(target, before, [target, neighbour], CFG)[0] is None
    # the neighbour's detection vanished but the depth frame shows it still lies there: it stayed behind
    footprint = neighbour.height_map.to_base_xy(*np.nonzero(neighbour.height_map.part))
    assert still_there(neighbour, footprint + 0.001) and not still_there(neighbour, footprint + 0.02)
    assert held_class(target, before, [far], CFG, footprint) == ("valve", "target left the table")
    assert held_class(target, before, [far], CFG, np.zeros((0, 2)))[0] is None  # its footprint is empty now
    # the neighbour is seen again a few centimetres away: pushed aside, not taken along (but another class's
    # newcomer, or one beyond neighbour_radius, is not it)
    pushed = part("elbow", box=(180, 110, 220, 150), xy=(0.58, 0.03))
    assert pushed_aside(neighbour, [pushed], CFG.neighbour_radius)
    assert held_class(target, before, [pushed, far], CFG) == ("valve", "target left the table")
    assert (
        held_class(target, before, [part("tee_valve", box=(180, 110, 220, 150), xy=(0.58, 0.03)), far], CFG)[0] is None
    )
    assert held_class(target, before, [part("elbow", box=(300, 110, 340, 150), xy=(0.70, 0.03)), far], CFG)[0] is None
    # an unsure neighbour vanished: unclear, set aside
    unsure = part("elbow", score=0.4, box=(150, 100, 190, 140), xy=(0.55, 0.0))
    assert held_class(target, [target, unsure], [target], CFG) == (
        None,
        "target still on the table; what was taken is unclear",
    )
