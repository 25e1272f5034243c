"""Is something caught on the gripper? The depth frame's points in the space around the open fingers.

After a blocked descent, a missed grasp, a carry that met something or a set-aside, a part can stay
wedged between the open fingers or hooked on one; carried over the bins it would fall into one of them.
With the open gripper high over the table, in the camera's view, the frame's points (base frame, from
the calibrated depth) that lie in the *catch volume* (around and between the fingers, from the palm's
underside to ``CATCH_BELOW_TIPS`` below the finger tips, ``CATCH_SIDE`` beyond each finger) but not in the
fingers themselves (with ``SELF_MARGIN`` for depth noise and mixed pixels at their edges) are something
caught. The volume sits in the tool frame of :func:`twin.control.ik.top_down_pose`: x along the jaw, y the
closing axis, z along the tool towards the finger tips. Units: metres.
"""

from __future__ import annotations

import numpy as np

from twin.cell.grasp import FINGER_THICKNESS, FINGER_WIDTH, PALM_ABOVE_TCP, PALM_HALF_JAW, TIP_BELOW_TCP

#: How far the catch volume reaches beyond the finger tips (a part hanging from them), beyond each
#: finger's outer face along the closing axis (hooked on the outside), and along the jaw [m].
CATCH_BELOW_TIPS = 0.03
CATCH_SIDE = 0.03
CATCH_HALF_JAW = PALM_HALF_JAW + 0.01
#: Margin [m] around the fingers and under the palm whose points count as the gripper itself.
SELF_MARGIN = 0.006
#: Points in the catch volume from which something is caught (a 2 cm part at 1 m covers ~250 pixels; the
#: empty gripper leaves a few mixed pixels at the finger edges).
MIN_CAUGHT_POINTS = 40


def catch_volume_points(points: np.ndarray, T_base_tcp: np.ndarray, opening: float) -> np.ndarray:
    """Those of ``points`` (N, 3) [m, base frame] that lie in the catch volume of the gripper at pose
    ``T_base_tcp`` (4x4) with its fingers ``opening`` [m] apart, outside the fingers and the palm."""
    local = (np.asarray(points, dtype=float) - T_base_tcp[:3, 3]) @ T_base_tcp[:3, :3]
    x, y, z = np.abs(local[:, 0]), np.abs(local[:, 1]), local[:, 2]
    inner = max(opening, 0.0) / 2
    outer = inner + FINGER_THICKNESS
    in_volume = (
        (x <= CATCH_HALF_JAW)
        & (y <= outer + CATCH_SIDE)
        & (z >= -PALM_ABOVE_TCP + SELF_MARGIN)
        & (z <= TIP_BELOW_TCP + CATCH_BELOW_TIPS)
    )
    finger = (x <= FINGER_WIDTH / 2 + SELF_MARGIN) & (y >= inner - SELF_MARGIN) & (y <= outer + SELF_MARGIN)
    finger &= z <= TIP_BELOW_TCP + SELF_MARGIN
    return local[in_volume & ~finger]


def is_caught(points: np.ndarray, T_base_tcp: np.ndarray, opening: float) -> bool:
    """Whether something is caught on the gripper (:func:`catch_volume_points`, at least ``MIN_CAUGHT_POINTS``)."""
    return len(catch_volume_points(points, T_base_tcp, opening)) >= MIN_CAUGHT_POINTS
