"""The dense benchmark table: more parts than lie side by side, piled, built without exhausting MuJoCo's arena."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from twin.cell.simulated import random_classes
from twin.errors import SceneError
from twin.sim.cell import SimCell

CROWDED_SEED = 30000  # 20 parts whose footprints exceed what the work area holds side by side
DENSE_SEED = 30001  # 20 parts: its first steps overflowed MuJoCo's default arena


def test_a_dense_table_is_refused_spread_and_settles_piled() -> None:
    with pytest.raises(SceneError, match="piled table"):
        SimCell.build(random_classes(CROWDED_SEED, 15, 20), seed=CROWDED_SEED)
    classes = random_classes(DENSE_SEED, 15, 20)
    assert len(classes) == 20
    sim = SimCell.build(classes, seed=DENSE_SEED, piled=True)  # settles at rest, or raises
    body_part = {}
    for part in sim.parts:
        for g in part.geom_ids:
            body_part[g] = part.index
    touching = set()
    for c in sim.data.contact[: sim.data.ncon]:
        a, b = body_part.get(int(c.geom1)), body_part.get(int(c.geom2))
        if a is not None and b is not None and a != b:
            touching.add(frozenset((a, b)))
    assert len(touching) >= 3  # parts lie on each other: piles, not a spread table
    heights = np.array([sim.part_pose(p.index)[2, 3] for p in sim.parts])
    assert heights.min() > -0.01  # none fell off the table
    assert sim.model.narena > 64 << 20  # the arena grew with the parts
    mujoco.mj_step(sim.model, sim.data)
