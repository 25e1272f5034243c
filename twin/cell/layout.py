"""Where things are in the sorting cell: the pick region on the table, a bin per class, the observe pose.

This is cell configuration, not ground truth: a real cell measures it once when the bins are bolted
down. The simulated cell's values are read from the scene model (``assets/mjcf/scene.xml``), so the
MJCF stays the single source; a real cell with another arrangement builds a :class:`CellLayout` by hand
or from JSON (:meth:`CellLayout.from_json`, a file: :meth:`CellLayout.load`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin.cell.jsonfields import check_keys, finite_numbers, json_kind, read_json_file
from twin.errors import ConfigError
from twin.scene.catalog import part_classes

#: Height [m] of a released part's underside above the bin's walls.
RELEASE_CLEARANCE = 0.02
#: Lowest TCP height [m] above the table at which an arm over a bin row leaves the camera's view clear.
CLEAR_HEIGHT = 0.15
#: How far [m] the pick region reaches beyond the work area the parts are laid out in (parts roll).
PICK_MARGIN = 0.10


@dataclass(frozen=True)
class Bin:
    """One sorting bin.

    Attributes:
        cls: The part class it collects.
        centre: (x, y, z) of the inside of its floor [m], base frame.
        half_size: Inside half extents (x, y) [m].
        wall_height: Height of the walls above the floor [m].
    """

    cls: str
    centre: tuple[float, float, float]
    half_size: tuple[float, float]
    wall_height: float = 0.08

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> bool:
        """Whether the base-frame point ``xy`` [m] lies over the bin (inside its walls grown by ``margin``)."""
        d = np.abs(np.asarray(xy, dtype=float)[:2] - np.asarray(self.centre[:2]))
        return bool(np.all(d <= np.asarray(self.half_size) + margin))

    def release_offset(self, count: int, part_size: float = 0.0) -> np.ndarray:
        """Offset [m] of the release point for the ``count``-th part put into the bin: the quadrants in
        turn, then the middle again, so parts spread over the floor instead of piling on one spot; no
        further out than keeps a part of largest extent ``part_size`` [m] inside the walls."""
        room = np.clip(np.asarray(self.half_size) - part_size / 2 - 0.01, 0.0, None)
        spread = np.minimum(0.4 * np.asarray(self.half_size), room)
        corners = [(0.0, 0.0), (1, 1), (-1, -1), (1, -1), (-1, 1)]
        cx, cy = corners[count % len(corners)]
        return np.array([cx * spread[0], cy * spread[1], 0.0])

    def release_position(self, hang: float, fill: float = 0.0, clearance: float = RELEASE_CLEARANCE) -> np.ndarray:
        """TCP position [m] over the bin's middle where the gripper opens, for a part reaching ``hang`` [m]
        below the TCP: its underside ``clearance`` [m] above the walls, or above the parts already in the
        bin when they pile higher (``fill`` [m] above the floor)."""
        x, y, z = self.centre
        return np.array([x, y, z + max(self.wall_height, fill) + clearance + hang])


#: The simulated cell's observe position [m]: between the robot base and the screwdriver bin, out of the
#: camera's view of the pick region and over no bin, so that a part caught between the fingers and dropped
#: while the arm waits there cannot fall into a bin it was not meant for (at (0.22, -0.40, 0.30), above the
#: screwdriver bin, half the held-out mis-sorts were such drops).
OBSERVE_POSITION = (0.05, -0.40, 0.30)
#: The simulated cell's gripper-check pose: TCP position [m] and tool yaw [rad] over the table where the
#: camera sees the open fingers from the side, so that a part caught between or on them shows in the depth
#: frame (twin.cell.caught). Chosen by rendering every part class wedged between the fingers, hanging
#: under them and hooked on either finger, upright and turned a quarter turn: 59 of 60 show with >= 40
#: points at this pose (tests/test_cell_caught.py re-renders them); the empty gripper shows none.
CHECK_POSITION = (0.60, -0.20, 0.25)
CHECK_YAW = 0.0


@dataclass(frozen=True)
class CellLayout:
    """Pick region, bins and the camera-clear observe position of a sorting cell.

    Attributes:
        pick_region: (x_min, x_max, y_min, y_max) [m] of the table area parts are picked from.
        table_height: z [m] of the table top in the base frame.
        bins: One bin per class, keyed by class name.
        observe_position: TCP position [m] (tool down) where the arm is out of the camera's view of the
            pick region; the cell captures its images there.
        check_position: TCP position [m] (tool down, over the table) where the camera sees the open fingers
            from the side: the cell looks there for a part caught on the gripper.
        check_yaw: Tool yaw [rad] at ``check_position``.
    """

    pick_region: tuple[float, float, float, float]
    table_height: float
    bins: dict[str, Bin] = field(default_factory=dict)
    observe_position: tuple[float, float, float] = OBSERVE_POSITION
    check_position: tuple[float, float, float] = CHECK_POSITION
    check_yaw: float = CHECK_YAW

    def in_pick_region(self, xy: np.ndarray) -> bool:
        """Whether ``xy`` [m] is on the table inside the pick region and not over any bin."""
        x, y = float(xy[0]), float(xy[1])
        x0, x1, y0, y1 = self.pick_region
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return False
        return not any(b.contains(np.array([x, y]), margin=0.02) for b in self.bins.values())

    def camera_clear(self, tcp_position: np.ndarray) -> bool:
        """Whether the arm with its TCP at ``tcp_position`` [m] is out of the camera's view of the pick
        region: at least CLEAR_HEIGHT above the table, and either over a bin row beside the pick region (beyond
        those bins' inner edge) or over a bin behind it (the bins a cell with more than six classes adds
        behind the robot). Checked for this cell by rendering (tests/test_cell.py); another cell re-checks it
        the same way."""
        tcp = np.asarray(tcp_position, dtype=float)
        if tcp[2] < self.table_height + CLEAR_HEIGHT:
            return False
        x0, _, y0, y1 = self.pick_region
        beside = [
            b for b in self.bins.values() if b.centre[1] - b.half_size[1] >= y1 or b.centre[1] + b.half_size[1] <= y0
        ]
        inner = min((abs(b.centre[1]) - b.half_size[1] for b in beside), default=np.inf)
        behind = [b for b in self.bins.values() if b.centre[0] + b.half_size[0] <= x0 and b not in beside]
        return bool(abs(tcp[1]) >= inner or any(b.contains(tcp, margin=0.02) for b in behind))

    def bin_for(self, cls: str) -> Bin:
        """The bin of class ``cls``; ConfigError naming the cell's bins otherwise."""
        if cls not in self.bins:
            raise ConfigError(f"the cell has no bin for {cls!r}; bins: {', '.join(self.bins)}")
        return self.bins[cls]

    def bin_at(self, xy: np.ndarray) -> str | None:
        """Class of the bin over which ``xy`` [m] lies, None if over none."""
        for cls, b in self.bins.items():
            if b.contains(xy):
                return cls
        return None

    def to_json(self) -> dict:
        """JSON-ready dict (the format :meth:`from_json` reads)."""
        return {
            "pick_region": list(self.pick_region),
            "table_height": self.table_height,
            "observe_position": list(self.observe_position),
            "check_position": list(self.check_position),
            "check_yaw": self.check_yaw,
            "bins": {
                c: {"centre": list(b.centre), "half_size": list(b.half_size), "wall_height": b.wall_height}
                for c, b in self.bins.items()
            },
        }

    @classmethod
    def from_json(cls, data: object, *, source: str = "cell layout") -> CellLayout:
        """A layout from the dict :meth:`to_json` writes; ConfigError naming a missing, unknown or bad field.

        Every number must be a JSON number (not a string or a boolean) and finite; ``pick_region`` is
        [x_min, x_max, y_min, y_max] with min < max, bins are keyed by part class with positive sizes.
        ``source`` names the data in messages (the file it came from).
        """
        if not isinstance(data, dict):
            raise ConfigError(
                f"{source} must be a JSON object with keys {', '.join(LAYOUT_KEYS)}, got {json_kind(data)}"
            )
        check_keys(data, LAYOUT_KEYS, ("pick_region", "table_height", "bins"), source)
        pick_region = finite_numbers(data["pick_region"], 4, f"{source}: pick_region [x_min, x_max, y_min, y_max]")
        x0, x1, y0, y1 = pick_region
        if not (x0 < x1 and y0 < y1):
            raise ConfigError(
                f"{source}: pick_region must be [x_min, x_max, y_min, y_max] with min < max, got {list(pick_region)}"
            )
        table_height = finite_numbers([data["table_height"]], 1, f"{source}: table_height")[0]
        observe = finite_numbers(
            data.get("observe_position", OBSERVE_POSITION), 3, f"{source}: observe_position [x, y, z]"
        )
        check = finite_numbers(data.get("check_position", CHECK_POSITION), 3, f"{source}: check_position [x, y, z]")
        check_yaw = finite_numbers([data.get("check_yaw", CHECK_YAW)], 1, f"{source}: check_yaw")[0]
        raw_bins = data["bins"]
        if not isinstance(raw_bins, dict) or not raw_bins:
            raise ConfigError(
                f"{source}: bins must be a non-empty object keyed by part class ({', '.join(part_classes())}), "
                f"got {json_kind(raw_bins)}"
            )
        bins = {}
        for c, b in raw_bins.items():
            where = f"{source}: bin {c!r}"
            if c not in part_classes():
                raise ConfigError(f"{where} is not a part class; valid: {', '.join(part_classes())}")
            if not isinstance(b, dict):
                raise ConfigError(f"{where} must be an object with {', '.join(BIN_KEYS)}, got {json_kind(b)}")
            check_keys(b, BIN_KEYS, ("centre", "half_size"), where)
            half = finite_numbers(b["half_size"], 2, f"{where}: half_size [x, y]")
            wall = finite_numbers([b.get("wall_height", 0.08)], 1, f"{where}: wall_height")[0]
            if min(half) <= 0 or wall <= 0:
                raise ConfigError(f"{where}: half_size and wall_height must be > 0 m, got {list(half)} and {wall}")
            bins[c] = Bin(c, finite_numbers(b["centre"], 3, f"{where}: centre [x, y, z]"), half, wall)
        return cls(
            pick_region=pick_region,
            table_height=table_height,
            bins=bins,
            observe_position=observe,
            check_position=check,
            check_yaw=check_yaw,
        )

    @classmethod
    def load(cls, path: Path) -> CellLayout:
        """A layout from a JSON file (``twin run --layout``); ConfigError naming the file and the problem."""
        doc = read_json_file(
            path,
            "cell layout file",
            f"write CellLayout.to_json() there (keys {', '.join(LAYOUT_KEYS)}) or leave out --layout for the "
            "simulated cell's layout",
        )
        return cls.from_json(doc, source=f"cell layout file {path}")


#: Keys of the layout JSON (:meth:`CellLayout.to_json`) and of each of its bins.
LAYOUT_KEYS = ("pick_region", "table_height", "observe_position", "check_position", "check_yaw", "bins")
BIN_KEYS = ("centre", "half_size", "wall_height")


def sim_layout(bin_classes: Sequence[str] | None = None) -> CellLayout:
    """The layout of the simulated cell, read from the scene model (bin bodies, work-area site): a bin for
    each of ``bin_classes`` (default: every class of the active catalog)."""
    return _sim_layout(tuple(part_classes() if bin_classes is None else bin_classes))


@functools.cache
def _sim_layout(bin_classes: tuple[str, ...]) -> CellLayout:
    from twin.scene.compose import compile_cell
    from twin.scene.placement import WorkArea

    model = compile_cell([], bin_classes=bin_classes).model
    area = WorkArea.from_model(model)
    bins = {}
    for cls in bin_classes:
        body = model.body(f"bin_{cls}")
        floor = model.site(f"bin_{cls}")
        # the inside: the box the bin's geoms span, less the wall thickness on each side (the first geom is
        # the floor, the second a wall; a bin may be longer than its first floor box)
        geoms = np.flatnonzero(model.geom_bodyid == body.id)
        wall = float(model.geom_size[geoms[1]][1])
        wall_top = float(model.geom_pos[geoms[1]][2] + model.geom_size[geoms[1]][2])
        pos, size = model.geom_pos[geoms][:, :2], model.geom_size[geoms][:, :2]
        lo, hi = (pos - size).min(axis=0), (pos + size).max(axis=0)
        hx, hy = ((hi - lo) / 2 - 2 * wall).tolist()
        cx, cy = ((hi + lo) / 2).tolist()
        x, y, z = (body.pos + floor.pos + [cx, cy, 0.0]).tolist()
        bins[cls] = Bin(cls, (x, y, z), (hx, hy), wall_top - z)
    m = PICK_MARGIN
    return CellLayout(
        pick_region=(area.x_min - m, area.x_max + m, area.y_min - m, area.y_max + m),
        table_height=area.top,
        bins=bins,
    )
