"""The simulated fixed RGB-D camera: MuJoCo offscreen rendering of the cell's ``d435_color`` camera.

One frame costs two render passes over one scene update: a shaded pass whose colour and depth
buffers are read together (mjr_readPixels), and a flat segmentation pass whose colours encode
geom ids. The GL context, MjrContext and MjvScene are made once and reused.
"""

from __future__ import annotations

import contextlib
import threading

import mujoco
import numpy as np

from twin.camera import Camera, CameraIntrinsics, Frame
from twin.errors import ConfigError
from twin.geometry import make_transform
from twin.scene.compose import CAMERA_NAME
from twin.scene.placement import WorkArea
from twin.sim.cell import SimCell
from twin.sim.depth_noise import DepthNoise

#: MuJoCo camera frame (x right, y up, looks along -z) -> OpenCV camera frame (x right, y down, z forward).
_MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
#: Geom group of the background surfaces (floor, table top) in scene.xml.
BACKGROUND_GROUP = 1


def camera_intrinsics(model: mujoco.MjModel, camera: int | str = CAMERA_NAME) -> CameraIntrinsics:
    """Intrinsics of a model camera at its own resolution.

    A camera with ``sensorsize`` uses its focal and principal values (length units converted to
    pixels through the sensor size); otherwise fx = fy = (H/2) / tan(fovy/2) with the principal
    point at the image centre.
    """
    cam = model.camera(camera)
    width, height = (int(v) for v in model.cam_resolution[cam.id])
    sensor = model.cam_sensorsize[cam.id]
    if sensor[0] > 0 and sensor[1] > 0:
        fx_len, fy_len, px_len, py_len = model.cam_intrinsic[cam.id]
        fx, fy = fx_len / sensor[0] * width, fy_len / sensor[1] * height
        # MuJoCo's principal offset points from the principal point to the image centre, in GL
        # window coordinates (pixel edges at integers); OpenCV puts pixel centres at integers.
        cx = width / 2 - px_len / sensor[0] * width - 0.5
        cy = height / 2 - py_len / sensor[1] * height - 0.5
    else:
        fx = fy = (height / 2) / np.tan(np.deg2rad(model.cam_fovy[cam.id]) / 2)
        cx, cy = width / 2, height / 2
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(K=K, width=width, height=height)


def visible_table_area(model: mujoco.MjModel, data: mujoco.MjData, margin: float = 0.0) -> WorkArea:
    """The axis-aligned rectangle on the table top (z = 0) that holds the camera's view of it, grown by
    ``margin`` [m] on every side (camera pose from ``data``'s last forward pass)."""
    cam = model.camera(CAMERA_NAME).id
    intr = camera_intrinsics(model, cam)
    R = data.cam_xmat[cam].reshape(3, 3) @ _MUJOCO_TO_OPENCV
    origin = data.cam_xpos[cam]
    corners = np.array([[0, 0], [intr.width, 0], [0, intr.height], [intr.width, intr.height]], float)
    rays = np.linalg.solve(intr.K, np.c_[corners, np.ones(4)].T).T @ R.T
    hits = origin + rays * (-origin[2] / rays[:, 2:3])
    lo, hi = hits[:, :2].min(axis=0) - margin, hits[:, :2].max(axis=0) + margin
    return WorkArea(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


class SimCamera(Camera):
    """Renders RGB, metric depth and instance segmentation of a :class:`SimCell`.

    Args:
        cell: The simulated cell.
        camera: Name or id of the model camera.
        depth_noise: Optional D435-like depth noise model applied to every depth image.
        segmentation: Render the instance segmentation pass.
        lock: Held while a capture reads the simulation state, when another thread steps it (the
            cabinet emulator's lock); None when the caller's thread owns the simulation.
    """

    def __init__(
        self,
        cell: SimCell,
        camera: int | str = CAMERA_NAME,
        *,
        depth_noise: DepthNoise | None = None,
        segmentation: bool = True,
        lock: threading.RLock | threading.Lock | None = None,
    ):
        self.cell = cell
        self._lock = lock if lock is not None else contextlib.nullcontext()
        model = cell.model
        self.camera_id = model.camera(camera).id
        self._intrinsics = camera_intrinsics(model, self.camera_id)
        self.depth_noise = depth_noise
        self.segmentation = segmentation
        w, h = self._intrinsics.width, self._intrinsics.height
        if w > model.vis.global_.offwidth or h > model.vis.global_.offheight:
            raise ValueError(f"camera resolution {w}x{h} exceeds the model's offscreen buffer")
        self._gl = mujoco.GLContext(w, h)
        self._gl.make_current()
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self._option = mujoco.MjvOption()
        # The segmentation pass leaves out group 1 (floor and table top): nothing lies beneath
        # them, so their pixels are background either way, and skipping the full-view fill makes
        # that pass cheaper on a software rasteriser.
        self._seg_option = mujoco.MjvOption()
        self._seg_option.geomgroup[BACKGROUND_GROUP] = 0
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._rect = mujoco.MjrRect(0, 0, w, h)
        self._mjcam = mujoco.MjvCamera()
        self._mjcam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._mjcam.fixedcamid = self.camera_id
        self._rgb = np.empty((h, w, 3), np.uint8)
        self._zbuf = np.empty((h, w), np.float32)
        self._seg = np.empty((h, w, 3), np.uint8)
        extent = model.stat.extent
        near, far = model.vis.map.znear * extent, model.vis.map.zfar * extent
        # Inverse of the reversed-z depth mapping (mjDEPTH_ZEROFAR: 1 at the near plane, 0 at the
        # far plane): depth = f n / (z (f - n) + n).
        self._depth_a = far * near / (far - near)
        self._depth_b = near / (far - near)
        # geom id -> instance label (part index + 1, 0 for everything else)
        self._geom_label = (cell.part_geom_owner + 1).astype(np.uint16)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def T_base_camera(self) -> np.ndarray:
        """Ground-truth pose (4x4) of the OpenCV camera frame in the base frame."""
        d = self.cell.data
        R = d.cam_xmat[self.camera_id].reshape(3, 3) @ _MUJOCO_TO_OPENCV
        return make_transform(R, d.cam_xpos[self.camera_id])

    def render_rgb(self) -> np.ndarray:
        """One shaded pass, colour only: (H, W, 3) uint8. The baseline for render benchmarks."""
        self._update()
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return self._rgb[::-1].copy()

    def capture(self, rng: np.random.Generator | None = None) -> Frame:
        """Render a labelled frame of the cell's current state.

        Args:
            rng: Generator of the depth noise, needed when the camera has one (e.g. ``twin.seeds.rng_for(seed)``);
                unused without depth noise.

        Raises:
            ConfigError: Depth noise is on and no generator was given (no silent default seed).
        """
        if self.depth_noise is not None and rng is None:
            raise ConfigError(
                "this SimCamera adds depth noise: capture(rng=...) needs a generator for it "
                "(e.g. twin.seeds.rng_for(seed)), or build the camera without depth_noise"
            )
        with self._lock:
            self._update()
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._con)
            seg = self._render_segmentation() if self.segmentation else None
            timestamp = float(self.cell.data.time)
        rgb = self._rgb[::-1].copy()  # OpenGL rows run bottom-up
        depth = self._metric_depth(self._zbuf[::-1])
        if self.depth_noise is not None and rng is not None:  # rng checked above
            depth = self.depth_noise.apply(depth, rng)
        return Frame(rgb=rgb, depth=depth, intrinsics=self._intrinsics, timestamp=timestamp, segmentation=seg)

    def close(self) -> None:
        """Free the GL resources (idempotent). Runs on garbage collection too: an MjrContext freed
        later would release its GL objects in whatever context is current then - another camera's."""
        con = getattr(self, "_con", None)
        if con is not None:
            self._gl.make_current()
            con.free()
            self._con = None
            self._gl.free()

    def __del__(self) -> None:
        # at interpreter exit EGL (and even this module's globals, contextlib among them) may already be
        # torn down: a plain try, which needs no module
        try:  # noqa: SIM105 - contextlib.suppress may be gone by then
            self.close()
        except Exception:
            pass

    # ---- internals ----------------------------------------------------------------------------

    def _update(self, option: mujoco.MjvOption | None = None) -> None:
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.cell.model,
            self.cell.data,
            option or self._option,
            None,
            self._mjcam,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )

    def _metric_depth(self, zbuf: np.ndarray) -> np.ndarray:
        depth = np.float32(self._depth_a) / (zbuf + np.float32(self._depth_b))
        depth[zbuf <= 0.0] = 0.0  # nothing hit before the far plane: no reading
        return depth

    def render_segmentation(self, option: mujoco.MjvOption | None = None) -> np.ndarray:
        """One segmentation pass: (H, W) uint16 instance labels (part index + 1, 0 = no part).

        Args:
            option: Visualisation option of the pass (which geom groups are drawn); None uses the
                camera's own segmentation option (everything but the background surfaces).
        """
        self._update(option or self._seg_option)
        return self._segment(np.concatenate([[0], self._geom_label]).astype(np.uint16), offset=1)

    def upload_texture(self, texid: int) -> None:
        """Send texture ``texid`` to the renderer again after its ``model.tex_data`` was edited in place."""
        self._gl.make_current()
        mujoco.mjr_uploadTexture(self.cell.model, self._con, texid)

    def render_geom_ids(self) -> np.ndarray:
        """Segmentation by geom: (H, W) int32 geom id of every pixel, -1 where no geom was hit."""
        self._update()
        return self._segment(np.arange(-1, self.cell.model.ngeom, dtype=np.int32), offset=1)

    def _render_segmentation(self) -> np.ndarray:
        self._update(self._seg_option)
        return self._segment(np.concatenate([[0], self._geom_label]).astype(np.uint16), offset=1)

    def _segment(self, table: np.ndarray, offset: int) -> np.ndarray:
        """Flat id-colour pass; ``table[geom_id + offset]`` is the output for a pixel of that geom,
        ``table[0]`` the output for background."""
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(self._rect, self._scene, self._con)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = False
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        mujoco.mjr_readPixels(self._seg, None, self._rect, self._con)
        # The colour encodes segid + 1 (0 = background); map segid -> geom id -> output value.
        ngeom = self._scene.ngeom
        lut = np.full(ngeom + 1, table[0], dtype=table.dtype)
        geoms = self._scene.geoms
        for i in range(ngeom):
            g = geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.segid >= 0:
                lut[g.segid + 1] = table[g.objid + offset]
        if ngeom < 255:  # every id fits the red channel: skip decoding green and blue
            return lut[self._seg[::-1, :, 0]]
        seg = self._seg[::-1].astype(np.uint32)
        segid = seg[:, :, 0] | (seg[:, :, 1] << 8) | (seg[:, :, 2] << 16)
        return lut[np.minimum(segid, ngeom)]
