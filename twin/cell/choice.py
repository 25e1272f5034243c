"""Which part the sorting loop handles next, and what the frame over the bin says the fingers took.

Pure functions over localised detections (:class:`~twin.cell.perception.PartView`), the layout and the
settings (:class:`~twin.cell.config.CellConfig`): no camera, arm or physics. The loop
(:class:`~twin.cell.episode.SortingCell`) plans a grasp and a pick motion for the candidates in the order
given here and takes the first that works.

The order: parts that may lie under another last, then the least covered by other boxes, then the
highest (a part lying on another comes off before it), then the surest. Confident parts go to their
bins; unsure ones (below their class's pick threshold) are set aside only when no confident one can be
picked.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from twin.cell.config import CellConfig
from twin.cell.layout import CellLayout
from twin.cell.perception import PartView
from twin.cell.records import left_entry
from twin.detect.boxes import box_iou_matrix
from twin.detect.infer import Detection
from twin.scene.catalog import part_info


def known_classes(detections: Sequence[Detection], layout: CellLayout) -> tuple[list[Detection], list[str]]:
    """The detections of classes the cell has a bin for, and the reason each other one is ignored."""
    known, ignored = [], []
    for d in detections:
        if d.class_name in layout.bins:
            known.append(d)
        else:
            ignored.append(f"class without a bin ({d.class_name})")
    return known, ignored


def screen_views(views: Sequence[PartView], layout: CellLayout, config: CellConfig) -> tuple[list[PartView], list[str]]:
    """The localised detections that may be parts to pick, and the reason each other one is ignored: no
    foreground under its box (a false detection), a top higher above the table than any pile of parts
    (``config.max_pile_height``: the arm in view), or outside the pick region (in a bin, off the table)."""
    kept, ignored = [], []
    for v in views:
        if v.height_map is None:
            ignored.append("no part under the box (no depth above the table)")
        elif v.position[2] - layout.table_height > config.max_pile_height:
            ignored.append("higher than any pile of parts (the arm in view?)")
        elif not layout.in_pick_region(v.position):
            ignored.append("outside the pick region")
        else:
            kept.append(v)
    return kept, ignored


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


@dataclass(frozen=True)
class Candidates:
    """The parts of one frame the loop may handle, each list best first.

    Attributes:
        sure: Scores at or above their class's pick threshold: these go to the bins of their classes.
        unsure: Below it: set aside (put down alone on the table) when no sure part can be picked.
        left: Parts not to be tried again, with the reason (entries of ``EpisodeRecord.left``).
    """

    sure: list[PartView]
    unsure: list[PartView]
    left: list[dict]


def candidates(
    views: Sequence[PartView], failed: SpotCounter, set_aside: SpotCounter, config: CellConfig
) -> Candidates:
    """Sort the ``views`` of one frame into sure and unsure parts in pick order (:func:`pick_order`);
    a part at a spot with ``config.max_attempts_per_part`` failed picks (``failed``), or an unsure one
    already set aside ``config.max_set_asides`` times (``set_aside``), is left."""
    left, sure, unsure = [], [], []
    for v in views:
        tried = failed.count(v.position)
        need = config.confidence_for(v.detection.class_name)
        if tried >= config.max_attempts_per_part:
            left.append(left_entry(v, f"{tried} failed attempts"))
        elif v.detection.score >= need:
            sure.append(v)
        elif set_aside.count(v.position) >= config.max_set_asides:
            left.append(left_entry(v, f"class uncertain (score {v.detection.score:.2f} < {need})"))
        else:
            unsure.append(v)

    def order(v: PartView) -> tuple:
        return pick_order(v, views, config)

    return Candidates(sorted(sure, key=order), sorted(unsure, key=order), left)


def pick_order(view: PartView, views: Sequence[PartView], config: CellConfig) -> tuple:
    """Sort key of ``view`` among ``views`` (smaller first): may it lie under another (then last), how
    much other boxes cover it (in ``config.overlap_step``), how high its top is (higher first, in
    ``config.height_step`` [m]), and its score (surer first)."""
    return (
        maybe_under(view, views, config),
        round(view.overlap / config.overlap_step),
        -round(view.position[2] / config.height_step),
        -view.detection.score,
    )


def max_resting_height(cls: str) -> float:
    """Tallest a part of class ``cls`` stands when it rests on the table [m]: its middle extent."""
    return float(sorted(part_info(cls).size)[1])


def maybe_under(view: PartView, views: Sequence[PartView], config: CellConfig) -> bool:
    """Whether the part may lie under another one: its pixels rise more than ``config.under_tolerance``
    higher than the part can stand on its own (its middle extent: a resting part lies on its largest
    faces) while another detection covers its box. Then the highest pixels are likely the other part's,
    and the grasp would take that."""
    own = max_resting_height(view.detection.class_name)
    if view.height_map is None or view.height_map.part_top <= own + config.under_tolerance:
        return False
    return any(covers(w, view, config.cover_fraction) for w in views if w is not view)


def covers(other: PartView, view: PartView, fraction: float) -> bool:
    """Whether ``other``'s box covers at least ``fraction`` of ``view``'s box (image pixels)."""
    a, b = np.asarray(view.detection.box), np.asarray(other.detection.box)
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    return ix * iy >= fraction * (a[2] - a[0]) * (a[3] - a[1])


def same_part(a: PartView, b: PartView, min_iou: float) -> bool:
    """Whether two detections from different frames are the same part lying where it was: the same class
    and boxes overlapping by at least ``min_iou``."""
    if a.detection.class_name != b.detection.class_name:
        return False
    boxes = torch.tensor([a.detection.box, b.detection.box], dtype=torch.float64)
    return float(box_iou_matrix(boxes[:1], boxes[1:])[0, 0]) >= min_iou


def held_class(
    target: PartView,
    chosen_from: Sequence[PartView],
    seen_now: Sequence[PartView],
    config: CellConfig,
    occupied_now: np.ndarray | None = None,
) -> tuple[str | None, str]:
    """What vision says the gripper holds, from the frame taken with the part over its bin.

    ``target`` was picked from the views ``chosen_from``; ``seen_now`` are the views of the frame over
    the bin. A neighbour within ``config.neighbour_radius`` [m] has vanished when its detection is not
    seen again, when no new detection of its class lies within ``neighbour_radius`` of where it lay (the
    fingers pushed it aside: :func:`pushed_aside`) and, with ``occupied_now`` (base-frame (x, y) [m] of the
    new frame's points above the table, :meth:`Perception.occupied_xy`), when its footprint is no longer
    occupied either (a detection can change or drop out while the part lies where it lay:
    :func:`still_there`). The target left the
    table: the class it was detected as, unless a neighbour of another class vanished with it (both may
    hang in the fingers: None). The target is still there (the grasp took a neighbour): the class of the
    one confident neighbour that vanished, or None (unknown) if there is not exactly one. Returns (class
    or None, a note).
    """
    new = [w for w in seen_now if not any(same_part(v, w, config.same_part_iou) for v in chosen_from)]
    gone = [
        v
        for v in chosen_from
        if v is not target
        and np.linalg.norm(v.position[:2] - target.position[:2]) <= config.neighbour_radius
        and not any(same_part(v, w, config.same_part_iou) for w in seen_now)
        and not pushed_aside(v, new, config.neighbour_radius)
        and not (occupied_now is not None and still_there(v, occupied_now))
    ]
    if not any(same_part(target, w, config.same_part_iou) for w in seen_now):
        other = [v for v in gone if v.detection.class_name != target.detection.class_name]
        if other:
            return None, f"target and the {other[0].detection.class_name} beside it left the table together"
        return target.detection.class_name, "target left the table"
    sure = [v for v in gone if v.detection.score >= config.confidence_for(v.detection.class_name)]
    if len(gone) == 1 and len(sure) == 1:
        cls = sure[0].detection.class_name
        return cls, f"target still on the table; took the {cls} beside it"
    return None, "target still on the table; what was taken is unclear"


def pushed_aside(view: PartView, new: Sequence[PartView], radius: float) -> bool:
    """Whether the part of ``view``, no longer where it lay, lies elsewhere on the table: one of ``new``
    (detections of the later frame that match none of the earlier one) is of its class within ``radius``
    [m] of where it was (the fingers or the lifted part pushed it; it was not taken along)."""
    return any(
        w.detection.class_name == view.detection.class_name
        and np.linalg.norm(w.position[:2] - view.position[:2]) <= radius
        for w in new
    )


#: Share of a part's footprint that must still be occupied in a later frame for it to lie there still,
#: and how near [m] a point of that frame must be to a footprint cell to occupy it.
STILL_THERE_FRACTION = 0.6
STILL_THERE_RADIUS = 0.004


def still_there(view: PartView, occupied_now: np.ndarray) -> bool:
    """Whether the part of ``view`` still lies where it was seen: at least STILL_THERE_FRACTION of its
    footprint (its height map's part cells) has a point of ``occupied_now`` ((N, 2) base-frame (x, y) [m]
    above the table) within STILL_THERE_RADIUS. False without a height map."""
    hm = view.height_map
    if hm is None or not hm.part.any() or len(occupied_now) == 0:
        return False
    rows, cols = np.nonzero(hm.part)
    cells = hm.to_base_xy(rows, cols)
    dist, _ = cKDTree(np.asarray(occupied_now, dtype=float)).query(cells, distance_upper_bound=STILL_THERE_RADIUS)
    return float(np.isfinite(dist).mean()) >= STILL_THERE_FRACTION


def stands_up(cls: str, top: float) -> bool:
    """Whether a part of class ``cls`` whose highest point is ``top`` [m] above the table stands on end: an
    elongated part (longest extent at least twice its height lying down) whose top is above the middle of
    its lying height and its length (a screwdriver on its handle). Such a part is pushed over when no grasp
    is free (:meth:`twin.cell.motion.CellArm.push_over`): lying, it is graspable."""
    info = part_info(cls)
    longest, lying = max(info.size), 2.0 * info.rest_height
    return longest >= 2.0 * lying and top >= 0.5 * (longest + lying)
