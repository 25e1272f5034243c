"""The gripper holds each of the six parts through a 20 cm lift and a 2 s hold with < 2 mm slip.

The grasp-and-hold trial (twin.parts.grasp_trial, which ``twin parts check`` runs for a user's part) checks
the grasp physics (pads, friction cones, force limit) for every shipped class: the gripper closes on a
resting part, the arm lifts it and holds it.
"""

from __future__ import annotations

import pytest

from twin.control.ik import ArmIK
from twin.parts.grasp_trial import grasp_and_hold
from twin.scene.catalog import PART_CLASSES


@pytest.fixture(scope="module")
def ik() -> ArmIK:
    return ArmIK()


@pytest.mark.parametrize("cls", PART_CLASSES)
@pytest.mark.parametrize(("position", "yaw"), [((0.5, 0.0), 0.0), ((0.62, -0.12), 0.8)])
def test_part_is_held_through_lift_and_hold(cls: str, position: tuple[float, float], yaw: float, ik: ArmIK) -> None:
    result = grasp_and_hold(cls, position=position, yaw=yaw, lift=0.20, hold=2.0, ik=ik)
    assert result.lifted > 0.19  # rose with the gripper (servo lag under payload < 1 cm)
    assert result.slip < 0.002  # [m] in the TCP frame, from closed grasp to the end of the hold
    assert result.grip_width > 0.005  # the fingers stopped on the part, not on each other


def test_a_weak_grip_lets_the_heavy_flange_slip(ik: ArmIK) -> None:
    """The hold is physical: at 2 N per finger the 0.8 kg flange coupling does not stay put."""
    result = grasp_and_hold("flange_coupling", grip_force=2.0, ik=ik)
    assert result.slip > 0.002 or result.lifted < 0.19
