"""The simulated cell: MuJoCo physics of the arm, gripper and parts, and their ground truth.

The world frame of the model is the robot base frame (DH base), so ``T_base_x`` poses are read
directly from MuJoCo's world poses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from twin.errors import ConfigError, SceneError
from twin.geometry import make_transform, mat_to_quat
from twin.scene.catalog import part_info
from twin.scene.compose import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    GRIP_ACTUATOR,
    TCP_SITE,
    CellModel,
    compile_cell,
    part_prefix,
)
from twin.scene.placement import WorkArea, check_fits, random_drop_poses
from twin.seeds import rng_for
from twin.sim.settle import SettleReport, SettleRule, settle_bodies

#: Speeds below which a part counts as at rest: [m/s] and [rad/s].
REST_LINEAR_SPEED = 0.005
REST_ANGULAR_SPEED = 0.05
#: Fall speed [m/s] the settling damping allows, and its spin decay rate [1/s].
SETTLE_TERMINAL_SPEED = 0.7
SETTLE_SPIN_DECAY = 5.0
#: Simulated time [s] between two rest checks of :meth:`SimCell.settle`.
SETTLE_CHECK_EVERY = 0.05
#: Least time [s] of the damped and of the plain phase of :meth:`SimCell.settle`.
SETTLE_MIN_TIME_DAMPED = 0.1
SETTLE_MIN_TIME_PLAIN = 0.2


@dataclass(frozen=True)
class PartInstance:
    """One part in the cell: its instance index, class, and MuJoCo ids."""

    index: int
    cls: str
    body_id: int
    qpos_adr: int
    dof_adr: int
    geom_ids: tuple[int, ...]


class SimCell:
    """MuJoCo model + data of the cell with bookkeeping of the part instances.

    Args:
        cell: A compiled cell (twin.scene.compose.compile_cell).
    """

    def __init__(self, cell: CellModel):
        self.cell = cell
        self.model = cell.model
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qpos_adr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.arm_dof_adr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self.arm_actuator_ids = np.array([m.actuator(a).id for a in ARM_ACTUATORS])
        self.grip_actuator_id = (
            m.actuator(GRIP_ACTUATOR).id if _has(m, mujoco.mjtObj.mjOBJ_ACTUATOR, GRIP_ACTUATOR) else -1
        )
        self.tcp_site_id = m.site(TCP_SITE).id if _has(m, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE) else -1
        self.parts: list[PartInstance] = []
        for index, cls in enumerate(cell.part_classes):
            body = m.body(part_prefix(index) + cls)
            joint = m.joint(part_prefix(index) + "free")
            geoms = tuple(int(g) for g in np.flatnonzero(m.geom_bodyid == body.id))
            self.parts.append(
                PartInstance(index, cls, body.id, int(m.jnt_qposadr[joint.id]), int(m.jnt_dofadr[joint.id]), geoms)
            )
        self.part_geom_owner = np.full(m.ngeom, -1, dtype=np.int32)
        for p in self.parts:
            self.part_geom_owner[list(p.geom_ids)] = p.index
        self.reset()

    # ---- construction -------------------------------------------------------------------------

    @classmethod
    def build(
        cls,
        part_classes: Sequence[str],
        *,
        poses: Sequence[npt.ArrayLike | None] | None = None,
        seed: int | None = None,
        settle: bool = True,
        piled: bool = False,
    ) -> SimCell:
        """Compile a cell with these parts, place them, and (by default) let them settle.

        Args:
            part_classes: Class of each part instance.
            poses: Optional pose T_base_part (4x4) for each instance; None (or a None entry)
                drops that part at a random pose above the work area.
            seed: Seed of the random drop poses (twin.seeds: its root stream); needed when a part is dropped
                at random (None is fine when every part has its pose, or there are none).
            settle: Run physics until the parts are at rest.
            piled: A dense table: more parts than lie side by side, resting on each other
                (twin.scene.placement.random_drop_poses).
        """
        if seed is not None and (not isinstance(seed, (int, np.integer)) or isinstance(seed, bool)):
            raise ConfigError(f"seed must be an integer, got {seed!r}")
        if poses is not None and len(poses) != len(part_classes):
            raise SceneError(f"got {len(poses)} poses for {len(part_classes)} parts; give one pose (or None) per part")
        infos = [part_info(c) for c in part_classes]
        if poses is None or any(p is None for p in poses):
            # before compiling the parts: a huge model would exhaust MuJoCo's memory first
            check_fits(infos, WorkArea.from_model(compile_cell([]).model), piled=piled)
            if infos and seed is None:
                raise ConfigError(
                    "dropping parts at random poses needs a seed: SimCell.build(classes, seed=N) (the same seed "
                    "gives the same table), or a pose for every part"
                )
        sim = cls(compile_cell(part_classes))
        # every part gets a drawn pose (the ones given replace theirs): with no seed nothing drawn is used
        random_poses = random_drop_poses(infos, WorkArea.from_model(sim.model), rng_for(seed), piled=piled)
        for part, drop in zip(sim.parts, random_poses, strict=True):
            given = None if poses is None else poses[part.index]
            sim.set_part_pose(part.index, drop if given is None else np.asarray(given, dtype=float))
        mujoco.mj_forward(sim.model, sim.data)
        if settle:
            report = sim.settle()
            if not report.at_rest:
                raise SceneError(
                    f"parts did not come to rest within {report.time:.1f} s (max speed {report.max_speed:.3f} m/s)"
                )
        return sim

    # ---- state --------------------------------------------------------------------------------

    def reset(self) -> None:
        """Arm at home with its servos holding it there, gripper open, parts at their spawn poses."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.arm_qpos_adr] = self.cell.home_qpos
        self.data.ctrl[self.arm_actuator_ids] = self.cell.home_qpos
        if self.grip_actuator_id >= 0:
            self.data.ctrl[self.grip_actuator_id] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def set_part_pose(self, index: int, T_base_part: npt.ArrayLike) -> None:
        """Teleport part ``index`` to a pose (4x4) and zero its velocity (call mj_forward after)."""
        T = np.asarray(T_base_part, dtype=float)
        if T.shape != (4, 4):
            raise SceneError(f"a part pose must be a 4x4 transform, got shape {T.shape}")
        p = self.parts[index]
        self.data.qpos[p.qpos_adr : p.qpos_adr + 3] = T[:3, 3]
        self.data.qpos[p.qpos_adr + 3 : p.qpos_adr + 7] = mat_to_quat(T[:3, :3])
        self.data.qvel[p.dof_adr : p.dof_adr + 6] = 0.0

    def part_pose(self, index: int) -> np.ndarray:
        """Ground-truth pose T_base_part (4x4) of part ``index``."""
        b = self.parts[index].body_id
        return make_transform(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def part_poses(self) -> list[np.ndarray]:
        """Ground-truth poses of all parts, by instance index."""
        return [self.part_pose(p.index) for p in self.parts]

    def tcp_pose(self) -> np.ndarray:
        """Pose T_base_tcp (4x4) of the gripper's TCP site."""
        s = self.tcp_site_id
        return make_transform(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    @property
    def arm_qpos(self) -> np.ndarray:
        """Current arm joint angles [rad] (copy)."""
        return self.data.qpos[self.arm_qpos_adr].copy()

    def part_speeds(self) -> np.ndarray:
        """(N, 2) linear [m/s] and angular [rad/s] speed of each part."""
        out = np.zeros((len(self.parts), 2))
        for p in self.parts:
            v = self.data.qvel[p.dof_adr : p.dof_adr + 6]
            out[p.index] = np.linalg.norm(v[:3]), np.linalg.norm(v[3:])
        return out

    # ---- physics ------------------------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        """Advance the physics ``n`` timesteps."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    def settle(self, max_time: float = 5.0) -> SettleReport:
        """Let the parts fall and come to rest; returns when every part is at rest.

        Phase 1 damps the parts' free joints so that they fall no faster than SETTLE_TERMINAL_SPEED
        (no tunnelling through the thin screwdriver shaft, see twin.sim.settle); phase 2 runs the
        plain physics and checks that the parts stay at rest. Each ends after two checks in a row
        (every SETTLE_CHECK_EVERY) with every part below REST_LINEAR_SPEED and REST_ANGULAR_SPEED.
        With no parts, the arm settles for the phases' least times.

        Args:
            max_time: Simulated time budget of each phase [s].
        """
        bodies = [(p.body_id, p.dof_adr) for p in self.parts]
        rule = SettleRule(
            terminal_speed=SETTLE_TERMINAL_SPEED,
            spin_decay=SETTLE_SPIN_DECAY,
            rest_linear_speed=REST_LINEAR_SPEED,
            rest_angular_speed=REST_ANGULAR_SPEED,
            check_every=SETTLE_CHECK_EVERY,
            max_time=max_time,
            min_time=SETTLE_MIN_TIME_DAMPED,
        )
        t0 = self.data.time
        settle_bodies(self.model, self.data, bodies, rule)
        plain = dataclasses.replace(rule, terminal_speed=None, min_time=SETTLE_MIN_TIME_PLAIN)
        outcome = settle_bodies(self.model, self.data, bodies, plain)
        return SettleReport(time=self.data.time - t0, at_rest=outcome.at_rest, max_speed=outcome.max_speed)

    def max_part_penetration(self) -> float:
        """Deepest penetration [m] (positive) of any contact that involves a part, 0 if none."""
        ncon = self.data.ncon
        if ncon == 0:
            return 0.0
        geoms = self.data.contact.geom[:ncon]
        involves_part = (self.part_geom_owner[geoms] >= 0).any(axis=1)
        if not involves_part.any():
            return 0.0
        return max(0.0, float(-self.data.contact.dist[:ncon][involves_part].min()))

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far, by name (empty when none)."""
        return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(self.data.warning) if w.number > 0}


def _has(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str) -> bool:
    return mujoco.mj_name2id(model, objtype, name) >= 0
