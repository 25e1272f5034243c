"""One renderer of dataset images: a pool model compiled once, scenes laid out and settled in it,
each scene rendered under several randomised views, labels read from the segmentation.

Scene ``s`` (images ``s * V .. s * V + V - 1``) depends only on the dataset seed and ``s``; view ``v``
of it only on the seed, ``s`` and ``v``. Every scene starts from a reset MjData, so the images do not
depend on which renderer made them, in which order, or on how many workers ran.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.data.config import DatasetConfig
from twin.data.labels import labelling_decision, mask_boxes, yolo_line
from twin.data.silhouette import part_model, silhouette
from twin.errors import AssetError
from twin.geometry import invert, mat_to_quat
from twin.scene.catalog import part_info
from twin.scene.compose import CellModel
from twin.scene.placement import WorkArea, drop_poses
from twin.scene.randomize import (
    DISTRACTOR_PREFIX,
    DISTRACTOR_SHAPES,
    HIDDEN_GROUP,
    PARK_ORIGIN,
    VISUAL_GROUP,
    SceneRandomizer,
    SensorEffects,
    build_pool_spec,
    draw_part_classes,
    pool_classes,
)
from twin.seeds import rng_for
from twin.sim.camera import SimCamera, visible_table_area
from twin.sim.cell import SimCell
from twin.sim.settle import SettleRule, settle_bodies

#: Geom group that shows the parts of one "rendered alone" pass.
ALONE_GROUP = 4
#: Settling of a scene: damped fall no faster than SETTLE_TERMINAL_SPEED [m/s] (no tunnelling through
#: the 6 mm screwdriver shaft at 2 mm steps) with spin decay SETTLE_SPIN_DECAY [1/s], until every active
#: body is slower than REST_LINEAR_SPEED [m/s] and REST_ANGULAR_SPEED [rad/s] at two checks in a row;
#: then velocities are zeroed (labels are exact for whatever pose results).
SETTLE_TERMINAL_SPEED = 1.0
SETTLE_SPIN_DECAY = 20.0
REST_LINEAR_SPEED = 0.02
REST_ANGULAR_SPEED = 0.2
SETTLE_MAX_TIME = 1.5
#: After SETTLE_MAX_TIME a scene is frozen once nothing moves faster than FROZEN_LINEAR_SPEED [m/s] (what still
#: moves only rocks in place); a falling or sliding body gets up to SETTLE_HARD_LIMIT [s].
FROZEN_LINEAR_SPEED = 0.05
SETTLE_HARD_LIMIT = 4.0
SETTLE_CHECK_EVERY = 0.02
#: The settle phase of a scene (twin.sim.settle, the cell's routine) with these values.
SETTLE_RULE = SettleRule(
    terminal_speed=SETTLE_TERMINAL_SPEED,
    spin_decay=SETTLE_SPIN_DECAY,
    rest_linear_speed=REST_LINEAR_SPEED,
    rest_angular_speed=REST_ANGULAR_SPEED,
    check_every=SETTLE_CHECK_EVERY,
    max_time=SETTLE_HARD_LIMIT,
    freeze_after=SETTLE_MAX_TIME,
    freeze_speed=FROZEN_LINEAR_SPEED,
)
#: Parts are dropped no further than this from the table's centre line [m], so that none lands on the
#: sorting bins (their inner walls start at |y| = 0.39 m); the bins still occlude the image edge.
SPAWN_MAX_ABS_Y = 0.36
#: Extent of the table top along x [m] (scene.xml: 1.5 m centred at x = 0.3).
TABLE_X = (-0.45, 1.05)


def scene_rng(seed: int, scene: int) -> np.random.Generator:
    """Generator of scene ``scene``'s layout: the dataset seed's sub-stream ``(scene,)`` (twin.seeds)."""
    return rng_for(seed, scene)


def view_rng(seed: int, scene: int, view: int) -> np.random.Generator:
    """Generator of view ``view`` of scene ``scene`` (lights, textures, materials, camera, sensor): the dataset
    seed's sub-stream ``(scene, view + 1)`` (twin.seeds)."""
    return rng_for(seed, scene, view + 1)


@dataclass
class RenderedImage:
    """One labelled image: the pixels and everything that goes into its label files.

    Attributes:
        index: Image index in the dataset.
        rgb: (H, W, 3) uint8 after sensor effects.
        depth: (H, W) float32 [m] or None when depth is not written.
        segmentation: (H, W) uint16 instance labels of this image (instance index + 1, 0 = no part).
        yolo_lines: ``class cx cy w h`` lines of the labelled instances.
        gt: Per-image ground truth (JSON-ready).
    """

    index: int
    rgb: np.ndarray
    depth: np.ndarray | None
    segmentation: np.ndarray
    yolo_lines: list[str]
    gt: dict


@dataclass(frozen=True)
class _Body:
    """A pool body that scenes switch on and off: a part instance or a distractor."""

    body_id: int
    qpos_adr: int
    dof_adr: int
    geoms: np.ndarray
    visual_geoms: np.ndarray
    contype: np.ndarray
    conaffinity: np.ndarray
    radius: float


class DatasetRenderer:
    """Makes the images of a dataset, scene by scene. Holds one GL context: one per process.

    Args:
        config: The dataset settings.
    """

    def __init__(self, config: DatasetConfig):
        self.config = config
        self.pool = pool_classes(config.classes, config.randomization.max_parts)
        spec, home_qpos = build_pool_spec(self.pool)
        try:
            model = spec.compile()
        except Exception as exc:
            raise AssetError(f"the dataset pool model does not compile: {exc}") from exc
        self.sim = SimCell(CellModel(model=model, part_classes=tuple(self.pool), home_qpos=home_qpos))
        self.model, self.data = self.sim.model, self.sim.data
        self.camera = SimCamera(self.sim)
        self.randomizer = SceneRandomizer(model, config.randomization, self.camera.upload_texture)
        m = model
        self.part_bodies = [self._body(p.body_id, part_info(p.cls).bounding_radius) for p in self.sim.parts]
        self.distractor_bodies = []
        for k in range(len(DISTRACTOR_SHAPES)):
            b = m.body(f"{DISTRACTOR_PREFIX}{k:02d}").id
            self.distractor_bodies.append(self._body(b, float(m.geom_rbound[m.body_geomadr[b]])))
        # Geoms that can hide a part in the shaded pass: pool bodies' visual geoms (when active) and every
        # other drawn geom but the background surfaces (group 1: nothing lies beneath them).
        pool_geoms = np.concatenate([b.visual_geoms for b in self.part_bodies + self.distractor_bodies])
        self._occluder_geoms = pool_geoms
        drawn_geoms = np.flatnonzero(np.isin(m.geom_group, [0, VISUAL_GROUP]))
        self._static_occluders = np.setdiff1d(
            drawn_geoms, np.concatenate([b.geoms for b in self.part_bodies + self.distractor_bodies])
        )
        self.last_alone_passes = 0
        self._alone_option = mujoco.MjvOption()
        self._alone_option.geomgroup[:] = 0
        self._alone_option.geomgroup[ALONE_GROUP] = 1
        self.sim.reset()
        self._park_all()
        mujoco.mj_forward(m, self.data)
        area = visible_table_area(m, self.data, config.randomization.spawn_margin)
        self.spawn_area = WorkArea(
            max(area.x_min, TABLE_X[0] + 0.05),
            min(area.x_max, TABLE_X[1] - 0.05),
            max(area.y_min, -SPAWN_MAX_ABS_Y),
            min(area.y_max, SPAWN_MAX_ABS_Y),
        )
        self.intrinsics = self.camera.intrinsics
        self.sensor = SensorEffects()

    def _body(self, body_id: int, radius: float) -> _Body:
        m = self.model
        geoms = np.flatnonzero(m.geom_bodyid == body_id)
        joint = m.body_jntadr[body_id]
        return _Body(
            body_id=body_id,
            qpos_adr=int(m.jnt_qposadr[joint]),
            dof_adr=int(m.jnt_dofadr[joint]),
            geoms=geoms,
            visual_geoms=geoms[m.geom_group[geoms] == VISUAL_GROUP],
            contype=m.geom_contype[geoms].copy(),
            conaffinity=m.geom_conaffinity[geoms].copy(),
            radius=radius,
        )

    def close(self) -> None:
        self.camera.close()

    # ---- scene layout and physics -------------------------------------------------------------

    def _all_bodies(self) -> list[_Body]:
        return self.part_bodies + self.distractor_bodies

    def _set_pose(self, body: _Body, T: np.ndarray) -> None:
        self.data.qpos[body.qpos_adr : body.qpos_adr + 3] = T[:3, 3]
        self.data.qpos[body.qpos_adr + 3 : body.qpos_adr + 7] = mat_to_quat(T[:3, :3])
        self.data.qvel[body.dof_adr : body.dof_adr + 6] = 0.0

    def _activate(self, body: _Body, on: bool) -> None:
        m = self.model
        m.geom_contype[body.geoms] = body.contype if on else 0
        m.geom_conaffinity[body.geoms] = body.conaffinity if on else 0
        m.body_contype[body.body_id] = int(np.bitwise_or.reduce(body.contype)) if on else 0
        m.body_conaffinity[body.body_id] = int(np.bitwise_or.reduce(body.conaffinity)) if on else 0
        m.geom_group[body.visual_geoms] = VISUAL_GROUP if on else HIDDEN_GROUP

    def _park_all(self) -> None:
        for k, body in enumerate(self._all_bodies()):
            self._activate(body, False)
            T = np.eye(4)
            T[:3, 3] = PARK_ORIGIN + [0.5 * k, 0.0, 0.0]
            self._set_pose(body, T)

    def layout_scene(self, scene: int) -> dict:
        """Reset the cell and drop this scene's parts and distractors; returns the layout drawn."""
        rng = scene_rng(self.config.seed, scene)
        rc = self.config.randomization
        classes = draw_part_classes(rng, rc, self.pool, self.config.classes)
        pile = bool(rng.random() < rc.pile_fraction)
        n_distractors = int(rng.integers(0, rc.max_distractors + 1)) if rc.distractors else 0
        distractors = sorted(int(k) for k in rng.choice(len(DISTRACTOR_SHAPES), n_distractors, replace=False))
        self.sim.reset()
        self._park_all()
        instances: list[int] = []  # pool index of each scene instance
        for cls in classes:
            instances.append(next(i for i, c in enumerate(self.pool) if c == cls and i not in instances))
        bodies = [self.part_bodies[i] for i in instances] + [self.distractor_bodies[k] for k in distractors]
        order = rng.permutation(len(bodies)) if bodies else np.zeros(0, int)
        poses = drop_poses([bodies[j].radius for j in order], self.spawn_area, rng, pile)
        for j, T in zip(order, poses, strict=True):
            self._activate(bodies[j], True)
            self._set_pose(bodies[j], T)
        mujoco.mj_forward(self.model, self.data)
        settle_time, at_rest, speed = self._settle(bodies)
        return {
            "scene": scene,
            "classes": classes,
            "pool_instances": instances,
            "distractors": distractors,
            "pile": pile,
            "settle_time_s": round(settle_time, 4),
            "at_rest": at_rest,
            "max_speed_at_freeze": round(speed, 4),
            "mujoco_warnings": self.sim.warnings(),
        }

    def _settle(self, bodies: Sequence[_Body]) -> tuple[float, bool, float]:
        """One damped phase (SETTLE_RULE) until the active bodies rest or the budget ends, then every velocity
        zeroed; returns (simulated time [s], at rest, largest speed at the end [m/s]).

        Velocity damping does not move a resting equilibrium, so the damped phase alone gives
        physically resting poses; it stops parts from tunnelling through the thin screwdriver.
        """
        m, d = self.model, self.data
        if not bodies:
            return 0.0, True, 0.0
        outcome = settle_bodies(m, d, [(b.body_id, b.dof_adr) for b in bodies], SETTLE_RULE)
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        return outcome.time, outcome.at_rest, outcome.max_speed

    # ---- rendering ------------------------------------------------------------------------------

    def render_scene(self, scene: int, views: Sequence[int], first_index: int) -> list[RenderedImage]:
        """Lay out and settle ``scene`` and render the given views of it (image index = first_index + view)."""
        layout = self.layout_scene(scene)
        return [self._render_view(layout, v, first_index + v) for v in views]

    def _render_view(self, layout: dict, view: int, index: int) -> RenderedImage:
        cfg, m, d = self.config, self.model, self.data
        rng = view_rng(cfg.seed, layout["scene"], view)
        drawn = self.randomizer.apply_view(rng)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        if cfg.depth:
            frame = self.camera.capture()
            rgb, depth, seg_pool = frame.rgb, frame.depth, frame.segmentation
        else:
            rgb, depth = self.camera.render_rgb(), None
            seg_pool = self.camera.render_segmentation()
        if cfg.randomization.sensor:
            rgb, drawn["sensor"] = self.sensor.apply(rgb, rng)
        instances = layout["pool_instances"]
        lut = np.zeros(len(self.pool) + 1, np.uint16)
        for k, pool_index in enumerate(instances):
            lut[pool_index + 1] = k + 1
        seg = lut[seg_pool]
        boxes = mask_boxes(seg, len(instances))
        alone = self._alone_pixels(instances, [b.pixels for b in boxes])
        in_frame = self._in_frame_fractions(instances, [b.pixels for b in boxes])
        T_base_camera = self.camera.T_base_camera
        w, h = self.intrinsics.width, self.intrinsics.height
        records, lines = [], []
        for k, (pool_index, box, alone_px, inside) in enumerate(zip(instances, boxes, alone, in_frame, strict=True)):
            cls = self.pool[pool_index]
            class_id = part_info(cls).class_id
            labelled, reason, fraction = labelling_decision(
                box.pixels,
                alone_px,
                box.bbox_xywh,
                min_pixels=cfg.min_pixels,
                min_visible_fraction=cfg.min_visible_fraction,
                min_box_side=cfg.min_box_side,
                in_frame_fraction=inside,
            )
            bbox = box.bbox_xywh
            truncated = bbox is not None and (
                bbox[0] == 0 or bbox[1] == 0 or bbox[0] + bbox[2] == w or bbox[1] + bbox[3] == h
            )
            if labelled:
                assert bbox is not None  # labelling_decision labels only instances with a box
                lines.append(yolo_line(class_id, bbox, w, h))
            records.append(
                {
                    "instance": k,
                    "class": cls,
                    "class_id": class_id,
                    "T_base_part": self.sim.part_pose(pool_index).tolist(),
                    "bbox_xywh": list(bbox) if bbox is not None else None,
                    "visible_pixels": box.pixels,
                    "alone_pixels": int(alone_px),
                    "visible_fraction": round(float(fraction), 6),
                    "in_frame_fraction": round(float(inside), 6),
                    "truncated": bool(truncated),
                    "labelled": labelled,
                    "reason": reason,
                }
            )
        distractors = []
        for k in layout["distractors"]:
            b = self.distractor_bodies[k].body_id
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = d.xmat[b].reshape(3, 3), d.xpos[b]
            distractors.append({"shape": DISTRACTOR_SHAPES[k][0], "T_base_object": T.tolist()})
        gt = {
            "index": index,
            "scene": layout["scene"],
            "view": view,
            "width": w,
            "height": h,
            "K": self.intrinsics.K.tolist(),
            "T_base_camera": T_base_camera.tolist(),
            "instances": records,
            "distractors": distractors,
            "layout": {k: layout[k] for k in _GT_LAYOUT_KEYS},
            "randomization": drawn,
        }
        return RenderedImage(index=index, rgb=rgb, depth=depth, segmentation=seg, yolo_lines=lines, gt=gt)

    def _alone_pixels(self, instances: Sequence[int], pixels: Sequence[int]) -> list[int]:
        """Pixels of each scene instance rendered with nothing else in view (0 for invisible ones).

        Every visible geom gets a conservative screen box (its bounding box's corners projected).
        An instance whose box meets no other geom's box cannot be occluded: its alone count is its
        visible count, no pass needed. The others are rendered alone, sharing a pass when their
        boxes are disjoint (a greedy colouring of the overlap graph gives the passes).
        """
        out = [0] * len(instances)
        todo = [k for k, n in enumerate(pixels) if n > 0]
        if not todo:
            return out
        m = self.model
        geoms = self._occluder_geoms[m.geom_group[self._occluder_geoms] == VISUAL_GROUP]
        geoms = np.concatenate([geoms, self._static_occluders])
        boxes, in_view = self._geom_screen_boxes(geoms)
        geoms, boxes = geoms[in_view], boxes[in_view]
        owner = self.sim.part_geom_owner[geoms]
        inst_box: dict[int, np.ndarray] = {}
        need_pass = []
        for k in todo:
            mine = owner == instances[k]
            box = np.r_[boxes[mine, :2].min(axis=0), boxes[mine, 2:].max(axis=0)] if mine.any() else np.full(4, np.nan)
            inst_box[k] = box
            others = boxes[~mine]
            hit = (
                (others[:, 0] <= box[2])
                & (box[0] <= others[:, 2])
                & (others[:, 1] <= box[3])
                & (box[1] <= others[:, 3])
            )
            if hit.any() or not mine.any():
                need_pass.append(k)
            else:
                out[k] = int(pixels[k])
        passes: list[list[int]] = []
        for k in need_pass:
            for group in passes:
                if not any(_overlap(inst_box[k], inst_box[j]) for j in group):
                    group.append(k)
                    break
            else:
                passes.append([k])
        for group in passes:
            group_geoms = np.concatenate([self.part_bodies[instances[k]].visual_geoms for k in group])
            m.geom_group[group_geoms] = ALONE_GROUP
            try:
                seg = self.camera.render_segmentation(self._alone_option)
            finally:
                m.geom_group[group_geoms] = VISUAL_GROUP
            counts = np.bincount(seg.ravel(), minlength=len(self.pool) + 1)
            for k in group:
                out[k] = int(counts[instances[k] + 1])
        self.last_alone_passes = len(passes)
        return out

    def _in_frame_fractions(self, instances: Sequence[int], pixels: Sequence[int]) -> list[float]:
        """Share of each visible scene instance's silhouette that lies inside the image (1.0 for invisible ones).

        An instance whose geoms' screen boxes stay inside the image lies wholly in it; the others have their
        visual surface rasterised at their pose on a canvas reaching beyond the border
        (:func:`twin.data.silhouette.silhouette`; it matches the renderer's pixels to under 1 %).
        """
        out = [1.0] * len(instances)
        w, h = self.intrinsics.width, self.intrinsics.height
        T_camera_base = invert(self.camera.T_base_camera)
        for k, pool_index in enumerate(instances):
            if pixels[k] == 0:
                continue
            boxes, _ = self._geom_screen_boxes(self.part_bodies[pool_index].visual_geoms)
            # pixel centres lie at 0 .. w - 1 (OpenCV's convention, that of K)
            if boxes[:, :2].min() >= 0 and boxes[:, 2].max() <= w - 1 and boxes[:, 3].max() <= h - 1:
                continue
            T_camera_part = T_camera_base @ self.sim.part_pose(pool_index)
            sil = silhouette(part_model(self.pool[pool_index]), self.intrinsics.K, T_camera_part, w, h)
            total = int(sil.mask.sum())
            if total:
                out[k] = min(1.0, float(sil.in_image(w, h).sum()) / total)
        return out

    def _geom_screen_boxes(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 4) pixel boxes (u0, v0, u1, v1) of the geoms' bounding boxes, and which can be seen at all.

        A box that reaches behind the near plane is clipped there first (only its part in front can be drawn).
        """
        m, d = self.model, self.data
        T_camera_base = invert(self.camera.T_base_camera)
        aabb = m.geom_aabb[geoms]
        local = aabb[:, None, :3] + _CUBE[None] * aabb[:, None, 3:]
        world = np.einsum("nij,nkj->nki", d.geom_xmat[geoms].reshape(-1, 3, 3), local) + d.geom_xpos[geoms][:, None]
        cam = world @ T_camera_base[:3, :3].T + T_camera_base[:3, 3]
        z = cam[..., 2]
        near = m.vis.map.znear * m.stat.extent
        behind = (z < near).all(axis=1)
        crossing = (z < near).any(axis=1) & ~behind
        K = self.intrinsics.K
        zs = np.where(z < near, near, z)
        u = K[0, 0] * cam[..., 0] / zs + K[0, 2]
        v = K[1, 1] * cam[..., 1] / zs + K[1, 2]
        boxes = np.stack([u.min(axis=1), v.min(axis=1), u.max(axis=1), v.max(axis=1)], axis=1)
        for n in np.flatnonzero(crossing):  # clip the box's edges at the near plane, project what is in front
            c = cam[n]
            front = [c[i] for i in range(8) if c[i, 2] >= near]
            for i, j in _CUBE_EDGES:
                if (c[i, 2] - near) * (c[j, 2] - near) < 0:
                    t = (near - c[i, 2]) / (c[j, 2] - c[i, 2])
                    front.append(c[i] + t * (c[j] - c[i]))
            pts = np.array(front)
            uv = pts[:, :2] / pts[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            boxes[n] = [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]
        w, h = self.intrinsics.width, self.intrinsics.height
        in_view = ~behind & (boxes[:, 2] >= 0) & (boxes[:, 0] <= w) & (boxes[:, 3] >= 0) & (boxes[:, 1] <= h)
        return boxes, in_view


#: Layout facts copied into every image's ground truth.
_GT_LAYOUT_KEYS = ("pile", "settle_time_s", "at_rest", "max_speed_at_freeze", "mujoco_warnings")
#: Corners of the unit cube, for projecting bounding boxes.
_CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)

_CUBE_EDGES = [(i, i | bit) for i in range(8) for bit in (1, 2, 4) if not i & bit]


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3])
