"""Rerun logging of the cell and its camera frames.

Entity layout (base frame = rerun world, z up):
- ``cell/<body>/<child>/...``: the MuJoCo body tree (model.body_parentid) as a transform tree: each body
  under its parent body, with its pose relative to the parent (Transform3D: translation [m], rotation).
  Bodies without joints keep one static transform; jointed bodies (the arm's links, the fingers, the
  parts' free joints) are logged over ``sim_time``. Below each body, its visual geoms (and the table
  top) as static Boxes3D / Cylinders3D / Capsules3D / Ellipsoids3D / Mesh3D in the body frame. The arm is
  ``cell/base/shoulder_link/.../wrist_3_link/gripper_gripper/gripper_left_finger``; parts and bins
  are children of the world: ``cell/part00_screwdriver``, ``cell/bin_valve``.
- ``cell/camera``: the camera pose and Pinhole (OpenCV axes, RDF), with ``rgb``, ``depth``
  and ``segmentation`` images below it (the segmentation with its instance label table).
"""

from __future__ import annotations

import mujoco
import numpy as np
import rerun as rr

from twin.camera import Frame
from twin.sim.cell import SimCell
from twin.viz.labels import instance_context
from twin.viz.recording import start_recording

__all__ = ["CellLogger", "body_paths", "start_recording"]

#: Geom group that holds visual geoms (Menagerie convention).
VISUAL_GROUP = 2
#: Geom groups drawn: the visual geoms and the background surfaces (group 1: the table top; planes are skipped).
DRAWN_GROUPS = (1, VISUAL_GROUP)
_GeomType = mujoco.mjtGeom


def _xyzw(quat_wxyz: np.ndarray) -> list[float]:
    w, x, y, z = (float(v) for v in quat_wxyz)
    return [x, y, z, w]


def _entity(name: str) -> str:
    return name.replace("/", "_") or "world"


def body_paths(model: mujoco.MjModel, bodies: list[int] | None = None) -> dict[int, str]:
    """Entity path of each body in ``bodies`` (default: all) and of its ancestors: the names of the bodies
    from the world down to it, below ``cell`` (``cell/base/shoulder_link/...``). The world body itself is
    ``cell`` and has no entry."""
    wanted = range(1, model.nbody) if bodies is None else bodies
    paths: dict[int, str] = {}

    def path(b: int) -> str:
        if b == 0:
            return "cell"
        if b not in paths:
            paths[b] = f"{path(int(model.body_parentid[b]))}/{_entity(model.body(b).name)}"
        return paths[b]

    for b in wanted:
        path(int(b))
    return paths


def _transform(pos: np.ndarray, quat_wxyz: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=_xyzw(quat_wxyz)))


class CellLogger:
    """Logs a :class:`SimCell` (its body tree, geometry and state) and camera frames to a rerun recording."""

    def __init__(self, sim: SimCell, rec: rr.RecordingStream):
        self.sim = sim
        self.rec = rec
        m = sim.model
        visual = sorted({int(m.geom_bodyid[g]) for g in range(m.ngeom) if m.geom_group[g] in DRAWN_GROUPS})
        self.paths = body_paths(m, visual)  # the visual bodies and every body between them and the world
        # a body without joints (or mocap) never moves relative to its parent: one static transform
        self._moving = sorted(b for b in self.paths if m.body_jntnum[b] > 0 or m.body_mocapid[b] >= 0)
        for b in sorted(set(self.paths) - set(self._moving)):
            rec.log(self.paths[b], _transform(m.body_pos[b], m.body_quat[b]), static=True)
        self._log_geometry()
        rec.log("cell/camera/segmentation", instance_context((p.index, p.cls) for p in sim.parts), static=True)
        self.log_state()  # the jointed bodies' first poses, so the arm stands where it is from the start

    def _log_geometry(self) -> None:
        m = self.sim.model
        for g in range(m.ngeom):
            if m.geom_group[g] not in DRAWN_GROUPS:
                continue
            path = f"{self.paths.get(int(m.geom_bodyid[g]), 'cell')}/geom_{g}"  # the world body is cell itself
            rgba = m.geom_rgba[g] if m.geom_matid[g] < 0 else m.mat_rgba[m.geom_matid[g]]
            color = (np.clip(rgba, 0, 1) * 255).astype(np.uint8)
            pos, quat, size = m.geom_pos[g], _xyzw(m.geom_quat[g]), m.geom_size[g]
            kind = m.geom_type[g]
            item: rr.AsComponents
            if kind == _GeomType.mjGEOM_BOX:
                item = rr.Boxes3D(
                    half_sizes=[size], centers=[pos], quaternions=[quat], colors=[color], fill_mode="solid"
                )
            elif kind == _GeomType.mjGEOM_CYLINDER:
                item = rr.Cylinders3D(
                    lengths=[2 * size[1]],
                    radii=[size[0]],
                    centers=[pos],
                    quaternions=[quat],
                    colors=[color],
                    fill_mode="solid",
                )
            elif kind == _GeomType.mjGEOM_CAPSULE:
                # rerun capsules start at their translation and extend along +z
                R = np.empty(9)
                mujoco.mju_quat2Mat(R, m.geom_quat[g])
                start = pos - R.reshape(3, 3)[:, 2] * size[1]
                item = rr.Capsules3D(
                    lengths=[2 * size[1]],
                    radii=[size[0]],
                    translations=[start],
                    quaternions=[quat],
                    colors=[color],
                    fill_mode="solid",
                )
            elif kind == _GeomType.mjGEOM_SPHERE:
                item = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[pos], colors=[color], fill_mode="solid")
            elif kind == _GeomType.mjGEOM_MESH:
                mesh = int(m.geom_dataid[g])
                v0, nv = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
                f0, nf = m.mesh_faceadr[mesh], m.mesh_facenum[mesh]
                R = np.empty(9)
                mujoco.mju_quat2Mat(R, m.geom_quat[g])
                verts = m.mesh_vert[v0 : v0 + nv] @ R.reshape(3, 3).T + pos
                item = rr.Mesh3D(
                    vertex_positions=verts, triangle_indices=m.mesh_face[f0 : f0 + nf], albedo_factor=color
                )
            else:  # planes and height fields are not drawn
                continue
            self.rec.log(path, item, static=True)

    def log_state(self) -> None:
        """Log the pose of every jointed body relative to its parent at the current simulation time."""
        d = self.sim.data
        self.rec.set_time("sim_time", duration=float(d.time))
        m = self.sim.model
        inv, pos, quat = np.empty(4), np.empty(3), np.empty(4)
        for b in self._moving:
            p = int(m.body_parentid[b])
            mujoco.mju_negQuat(inv, d.xquat[p])  # T_parent_body = T_world_parent^-1 @ T_world_body
            mujoco.mju_rotVecQuat(pos, d.xpos[b] - d.xpos[p], inv)
            mujoco.mju_mulQuat(quat, inv, d.xquat[b])
            self.rec.log(self.paths[b], _transform(pos, quat))

    def log_frame(self, frame: Frame, T_base_camera: np.ndarray) -> None:
        """Log a camera frame (RGB, depth, segmentation) with the camera pose and intrinsics."""
        self.rec.set_time("sim_time", duration=float(frame.timestamp))
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(T_base_camera[:3, :3]).reshape(9))
        self.rec.log("cell/camera", _transform(T_base_camera[:3, 3], q))
        intr = frame.intrinsics
        self.rec.log(
            "cell/camera",
            rr.Pinhole(
                image_from_camera=intr.K, width=intr.width, height=intr.height, camera_xyz=rr.ViewCoordinates.RDF
            ),
        )
        self.rec.log("cell/camera/rgb", rr.Image(frame.rgb))
        self.rec.log("cell/camera/depth", rr.DepthImage(frame.depth, meter=1.0))
        if frame.segmentation is not None:
            self.rec.log("cell/camera/segmentation", rr.SegmentationImage(frame.segmentation))
