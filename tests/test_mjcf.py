"""Every MJCF file compiles and survives 1 s of random actuator commands without MuJoCo warnings."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from twin.assets import mjcf_dir
from twin.scene.catalog import PART_CLASSES
from twin.scene.compose import compile_cell

MJCF_FILES = ["ur5e.xml", "gripper.xml", "scene.xml", "calib_board.xml"] + [f"parts/{c}.xml" for c in PART_CLASSES]


def _random_commands(model: mujoco.MjModel, seconds: float, seed: int) -> mujoco.MjData:
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    steps_per_command = max(1, round(0.1 / model.opt.timestep))
    while data.time < seconds:
        if model.nu:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data, nstep=steps_per_command)
    return data


def _warnings(data: mujoco.MjData) -> dict[str, int]:
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}


@pytest.mark.parametrize("name", MJCF_FILES)
def test_mjcf_file_compiles_and_runs_without_warnings(name: str) -> None:
    model = mujoco.MjModel.from_xml_path(str(mjcf_dir() / name))
    data = _random_commands(model, 1.0, seed=len(name))
    assert _warnings(data) == {}
    assert np.all(np.isfinite(data.qpos))


def test_composed_cell_with_every_part_runs_without_warnings() -> None:
    cell = compile_cell(list(PART_CLASSES) * 2)
    data = _random_commands(cell.model, 1.0, seed=1)
    assert _warnings(data) == {}
    assert np.all(np.isfinite(data.qpos))


def test_menagerie_conventions() -> None:
    """Visual geoms (group 2) never collide; the arm has a home keyframe; collision geoms are group 3."""
    for name in ["ur5e.xml", "gripper.xml"] + [f"parts/{c}.xml" for c in PART_CLASSES]:
        model = mujoco.MjModel.from_xml_path(str(mjcf_dir() / name))
        visual = model.geom_group == 2
        assert np.all(model.geom_contype[visual] == 0) and np.all(model.geom_conaffinity[visual] == 0), name
        colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
        assert np.all(model.geom_group[colliding] == 3), name
    arm = mujoco.MjModel.from_xml_path(str(mjcf_dir() / "ur5e.xml"))
    assert arm.key("home").id == 0
