"""Random drop poses above the table, and the check that parts fit on the work area.

One drop routine (:func:`drop_poses`) for the cell and the dataset: objects are spawned at uniformly
random orientations and positions over an area (or, for a pile, over a small patch of it), each one
high enough that its bounding sphere clears the table and every object spawned before it; physics then
lets them fall and settle (twin.sim.settle: SimCell.settle, the dataset renderer).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.errors import SceneError
from twin.geometry import make_transform, random_rotation
from twin.scene.catalog import PartInfo

#: Fraction of the work area that the parts' footprints may cover together when they lie side by side.
MAX_AREA_FILL = 0.8
#: The same for a piled table (footprints overlap, parts rest on each other): beyond it a drop is a tower.
MAX_PILE_FILL = 2.5
#: Vertical clearance between spawned bounding spheres [m].
SPAWN_CLEARANCE = 0.005


@dataclass(frozen=True)
class WorkArea:
    """Axis-aligned rectangle on the table top (z = top) in the base frame, sizes in [m]: the cell's work
    area, or the part of the table a dataset drops objects on."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    top: float = 0.0

    @property
    def area(self) -> float:
        """Area in [m^2]."""
        return (self.x_max - self.x_min) * (self.y_max - self.y_min)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, site: str = "work_area") -> WorkArea:
        """The work area marked by a box site in the model (site centre and half sizes)."""
        s = model.site(site)
        (cx, cy, cz), (hx, hy, hz) = s.pos, s.size
        return cls(float(cx - hx), float(cx + hx), float(cy - hy), float(cy + hy), float(cz - hz))


def check_fits(infos: Sequence[PartInfo], area: WorkArea, *, piled: bool = False) -> None:
    """Raise SceneError if the parts' footprints exceed MAX_AREA_FILL of the work area (MAX_PILE_FILL when
    ``piled``)."""
    need = sum(i.footprint_area for i in infos)
    fill = MAX_PILE_FILL if piled else MAX_AREA_FILL
    have = fill * area.area
    if need > have:
        per_part = need / max(len(infos), 1)
        hint = "" if piled else "; a piled table (parts on each other) holds more"
        raise SceneError(
            f"{len(infos)} parts need {need:.3f} m^2 of table but the work area holds {have:.3f} m^2 "
            f"({area.area:.3f} m^2 x {fill}); at most about {int(have / per_part)} parts of these classes fit{hint}"
        )


def clear_spawn_height(
    xy: np.ndarray, radius: float, placed: Sequence[tuple[np.ndarray, float]], floor: float
) -> float:
    """Lowest centre height [m] at ``xy`` for a sphere of ``radius`` that clears the table top ``floor`` and
    every earlier (centre, radius) sphere in ``placed`` by SPAWN_CLEARANCE."""
    z = floor + radius + SPAWN_CLEARANCE
    for centre, r_other in placed:
        reach = radius + r_other + SPAWN_CLEARANCE
        d_xy = np.linalg.norm(xy - centre[:2])
        if d_xy < reach:
            z = max(z, centre[2] + np.sqrt(reach**2 - d_xy**2))
    return float(z)


def random_drop_poses(
    infos: Sequence[PartInfo], area: WorkArea, rng: np.random.Generator, *, piled: bool = False
) -> list[np.ndarray]:
    """The cell's drop: spawn poses T_base_part (4x4) for the parts, in order, their footprints inside the
    work area (SceneError if they do not fit on it; see :func:`drop_poses`).

    Args:
        piled: Allow more parts than lie side by side (up to MAX_PILE_FILL): the same uniform drop, so
            that parts spawned over earlier ones land on them and the table holds piles.
    """
    check_fits(infos, area, piled=piled)
    return drop_poses(infos, area, rng, inside=True)


def drop_poses(
    objects: Sequence[PartInfo | float],
    area: WorkArea,
    rng: np.random.Generator,
    pile: bool = False,
    *,
    inside: bool = False,
) -> list[np.ndarray]:
    """Random spawn poses T_base_part (4x4), in order, for parts (PartInfo) or objects of these bounding radii [m].

    Each object gets a uniformly random orientation (so it lands in any stable pose) and an x, y drawn
    uniformly over ``area``; its height is the lowest at which its bounding sphere clears the table
    (``area.top``) and the spheres of all earlier objects by SPAWN_CLEARANCE.

    Args:
        pile: Drop onto a square patch inside ``area`` instead, 6 to 10 cm times the square root of the
            object count on a side (12 to 40 cm, at most the area), so the objects pile two or three
            layers deep and hide each other.
        inside: Keep each part's footprint inside the area: x, y are drawn 0.9 x half its largest size
            (at most half the area) from the edges. Needs PartInfos.
    """
    if pile:
        # The patch grows with the number of objects, so that a pile is two or three layers deep rather
        # than a tower that takes seconds to fall.
        side = float(np.clip(np.sqrt(len(objects)) * rng.uniform(0.06, 0.1), 0.12, 0.4))
        side = min(side, area.x_max - area.x_min, area.y_max - area.y_min)
        cx = rng.uniform(area.x_min + side / 2, area.x_max - side / 2)
        cy = rng.uniform(area.y_min + side / 2, area.y_max - side / 2)
        area = WorkArea(cx - side / 2, cx + side / 2, cy - side / 2, cy + side / 2, area.top)
    placed: list[tuple[np.ndarray, float]] = []
    poses = []
    for obj in objects:
        r = obj.bounding_radius if isinstance(obj, PartInfo) else float(obj)
        margin = 0.0
        if inside:
            if not isinstance(obj, PartInfo):
                raise SceneError("drop_poses(inside=True) needs the parts' PartInfo for their footprints")
            margin = min(0.5 * max(obj.size), 0.5 * (area.x_max - area.x_min), 0.5 * (area.y_max - area.y_min)) * 0.9
        xy = np.array(
            [
                rng.uniform(area.x_min + margin, area.x_max - margin),
                rng.uniform(area.y_min + margin, area.y_max - margin),
            ]
        )
        centre = np.array([xy[0], xy[1], clear_spawn_height(xy, r, placed, area.top)])
        placed.append((centre, r))
        poses.append(make_transform(random_rotation(rng), centre))
    return poses
