"""Domain randomisation of the compiled cell, in place: lights, table and background textures and colours,
part materials, distractor objects, camera pose jitter, part counts and sensor effects (the drop layouts
are twin.scene.placement.drop_poses, the cell's too).

Compiling a model and making a renderer cost far more than an image, so one *pool* model is built
once per renderer (:func:`build_pool_spec`): several instances of every part class, a fixed set of
distractor bodies and extra lights. Each scene then activates a subset of the pool and parks the
rest out of sight (hidden geom group, collisions off); each view edits model fields in place
(``light_*``, ``mat_rgba``, ``tex_data`` uploaded with ``mjr_uploadTexture``, ``cam_pos``/``cam_quat``).

Every function takes an explicit numpy Generator: the same generator state gives the same result.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields

import cv2
import mujoco
import numpy as np

from twin.errors import ConfigError
from twin.geometry import mat_to_quat, quat_to_mat
from twin.scene.catalog import check_class, part_classes
from twin.scene.compose import CAMERA_NAME, build_cell_spec, part_prefix
from twin.seeds import SENSOR_NOISE_TABLE_SEED, rng_for

#: Names of the switchable randomisers (``RandomizationConfig`` booleans of the same names).
RANDOMIZERS: tuple[str, ...] = ("lights", "textures", "materials", "distractors", "camera", "sensor")
#: Geom group of visual geoms (Menagerie convention) and the group that hides a parked body.
VISUAL_GROUP = 2
HIDDEN_GROUP = 5
#: Side [px] of the procedural table texture.
TEXTURE_SIZE = 128
#: Names of the lights added to the scene's own ``key`` and ``fill`` lights.
EXTRA_LIGHTS: tuple[str, ...] = ("dr_light0", "dr_light1")
DISTRACTOR_PREFIX = "distractor"
#: Where parked bodies wait [m]: far outside the camera's view, each 0.5 m from the next.
PARK_ORIGIN = np.array([6.0, 0.0, 3.0])


@dataclass(frozen=True)
class RandomizationConfig:
    """What varies from scene to scene and view to view. Lengths in [m], angles in [deg].

    Attributes:
        min_parts: Fewest parts in a scene that is not background-only.
        max_parts: Most parts in a scene.
        empty_fraction: Share of scenes with no part at all (background and distractors only).
        pile_fraction: Share of scenes whose parts are dropped onto a small patch, so they pile up.
        spawn_margin: How far beyond the camera's view of the table parts may be dropped, so that
            some lie partly outside the image [m].
        max_distractors: Most distractor objects in a scene.
        camera_jitter_mm: Largest camera offset per axis from its calibrated mount [mm].
        camera_jitter_deg: Largest camera rotation from its calibrated mount [deg].
        lights, textures, materials, distractors, camera, sensor: Switch each randomiser on or off.
    """

    min_parts: int = 1
    max_parts: int = 15
    empty_fraction: float = 0.03
    pile_fraction: float = 0.35
    spawn_margin: float = 0.04
    max_distractors: int = 4
    camera_jitter_mm: float = 5.0
    camera_jitter_deg: float = 2.0
    lights: bool = True
    textures: bool = True
    materials: bool = True
    distractors: bool = True
    camera: bool = True
    sensor: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.min_parts <= self.max_parts:
            raise ConfigError(f"need 0 <= min_parts <= max_parts, got {self.min_parts} and {self.max_parts}")
        if self.max_parts > 40:
            raise ConfigError(f"max_parts {self.max_parts} is more than the work area holds; use at most 40")
        for name in ("empty_fraction", "pile_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"{name} must lie in [0, 1], got {value}")
        if self.max_distractors < 0 or self.max_distractors > len(DISTRACTOR_SHAPES):
            raise ConfigError(f"max_distractors must lie in 0..{len(DISTRACTOR_SHAPES)}, got {self.max_distractors}")
        if self.camera_jitter_mm < 0 or self.camera_jitter_deg < 0 or self.spawn_margin < 0:
            raise ConfigError("camera_jitter_mm, camera_jitter_deg and spawn_margin must be >= 0")

    def without(self, names: Sequence[str]) -> RandomizationConfig:
        """A copy with the named randomisers switched off (names from RANDOMIZERS)."""
        unknown = [n for n in names if n not in RANDOMIZERS]
        if unknown:
            raise ConfigError(f"unknown randomiser(s) {unknown}; valid names: {', '.join(RANDOMIZERS)}")
        values = asdict(self)
        values.update(dict.fromkeys(names, False))
        return RandomizationConfig(**values)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> RandomizationConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown randomisation settings {unknown}; valid: {sorted(known)}")
        return cls(**data)


# ---- the pool model ---------------------------------------------------------------------------

#: Distractor shapes (MuJoCo geom type, size [m]): bolts, cans, blocks, balls, a pen, a tape roll.
DISTRACTOR_SHAPES: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("box", (0.03, 0.02, 0.012)),
    ("cylinder", (0.022, 0.035, 0.0)),
    ("capsule", (0.006, 0.05, 0.0)),
    ("sphere", (0.022, 0.0, 0.0)),
    ("ellipsoid", (0.035, 0.022, 0.014)),
    ("box", (0.05, 0.008, 0.008)),
    ("cylinder", (0.035, 0.012, 0.0)),
    ("capsule", (0.012, 0.025, 0.0)),
)


def pool_classes(classes: Sequence[str], max_parts: int) -> list[str]:
    """Part classes of the pool model: enough instances of each allowed class for ``max_parts``.

    With one allowed class the pool holds ``max_parts`` of it; with several, each class gets
    ``min(max_parts, ceil(max_parts / n) + 2)`` instances, so that a scene may hold several of one class.
    """
    allowed = [check_class(c) for c in classes]
    if not allowed:
        raise ConfigError(f"no part classes given; choose from {', '.join(part_classes())}")
    per_class = max_parts if len(allowed) == 1 else min(max_parts, -(-max_parts // len(allowed)) + 2)
    return [c for c in allowed for _ in range(per_class)]


def build_pool_spec(part_classes: Sequence[str]) -> tuple[mujoco.MjSpec, np.ndarray]:
    """The cell spec with the pool's parts, the distractor bodies, extra lights and large textures."""
    spec, home_qpos = build_cell_spec(part_classes)
    # Parked from the start (qpos0), not piled up at the origin with thousands of contacts.
    for index, cls in enumerate(part_classes):
        spec.body(part_prefix(index) + cls).pos = PARK_ORIGIN + [0.5 * index, 0.0, 0.0]
    spec.texture("tabletop").width = spec.texture("tabletop").height = TEXTURE_SIZE
    for name in EXTRA_LIGHTS:
        light = spec.worldbody.add_light(name=name, pos=[0.5, 0.0, 1.5], dir=[0, 0, -1])
        light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        light.castshadow = False
        light.active = False
    geom_types = {
        "box": mujoco.mjtGeom.mjGEOM_BOX,
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
        "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    }
    for k, (shape, size) in enumerate(DISTRACTOR_SHAPES):
        name = f"{DISTRACTOR_PREFIX}{k:02d}"
        body = spec.worldbody.add_body(name=name, pos=PARK_ORIGIN + [0.5 * (len(part_classes) + k), 0, 0])
        body.add_freejoint(name=name + "/free")
        material = spec.add_material(name=name + "/material", rgba=[0.5, 0.5, 0.5, 1], specular=0.3, shininess=0.3)
        body.add_geom(
            name=name + "/geom",
            type=geom_types[shape],
            size=list(size),
            density=800.0,
            material=material.name,
            group=VISUAL_GROUP,
            condim=6,  # rolling friction: balls and cans must not roll on for seconds
            friction=[0.8, 0.02, 0.01],
        )
    return spec, home_qpos


# ---- procedural textures ----------------------------------------------------------------------


def _smooth_noise(rng: np.random.Generator, size: int, cells: float, aspect: float = 1.0) -> np.ndarray:
    """Periodic smooth noise in [0, 1], size x size: white noise low-passed in Fourier space to about
    ``cells`` blobs per side (``aspect`` > 1 stretches the blobs along x). Periodic, so that a texture
    repeated over the table shows no seams."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None] * size / cells
    fx = np.fft.rfftfreq(size)[None, :] * size / cells * aspect
    smooth = np.fft.irfft2(np.fft.rfft2(white) * np.exp(-(fx**2 + fy**2) * 4.0), s=(size, size))
    lo, hi = smooth.min(), smooth.max()
    return ((smooth - lo) / (hi - lo + 1e-12)).astype(np.float32)


def _random_colour(rng: np.random.Generator, low: float = 0.15, high: float = 0.85) -> np.ndarray:
    return rng.uniform(low, high, 3).astype(np.float32)


def procedural_texture(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> tuple[np.ndarray, str]:
    """A random surface texture (size, size, 3) uint8 and its kind: plain, noise, wood, checker, speckle, brushed."""
    kinds: dict[str, Callable[[], np.ndarray]] = {}
    a, b = _random_colour(rng), _random_colour(rng)
    # Saturation from grey (workshop tables) to vivid (wild backgrounds that teach shape over colour).
    saturation = rng.uniform(0.0, 1.0)
    a, b = (c.mean() + saturation * (c - c.mean()) for c in (a, b))
    u = np.linspace(0.0, 1.0, size, endpoint=False, dtype=np.float32)

    def plain() -> np.ndarray:
        return _smooth_noise(rng, size, 3)[..., None] * 0.1 - 0.05

    def noise() -> np.ndarray:
        return _smooth_noise(rng, size, int(rng.integers(2, 24)))[..., None]

    def wood() -> np.ndarray:
        warp = _smooth_noise(rng, size, 3) * rng.uniform(2.0, 6.0)
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (u[None, :] * int(rng.integers(6, 24)) + warp))
        return rings[..., None]

    def checker() -> np.ndarray:
        n = 2 * int(rng.integers(1, 7))  # even: the pattern repeats seamlessly
        cells = (np.floor(u * n)[None, :] + np.floor(u * n)[:, None]) % 2
        return cells[..., None]

    def speckle() -> np.ndarray:
        return (rng.random((size, size)) < rng.uniform(0.05, 0.4)).astype(np.float32)[..., None]

    def brushed() -> np.ndarray:
        return _smooth_noise(rng, size, int(rng.integers(24, 64)), aspect=12.0)[..., None]

    kinds.update(plain=plain, noise=noise, wood=wood, checker=checker, speckle=speckle, brushed=brushed)
    kind = str(rng.choice(list(kinds)))
    t = kinds[kind]()
    image = a[None, None, :] + t if kind == "plain" else a[None, None, :] * (1.0 - t) + b[None, None, :] * t
    return (np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8), kind


# ---- sensor effects ---------------------------------------------------------------------------


class SensorEffects:
    """Exposure, white balance, blur and noise of a colour camera, applied to rendered images.

    Exposure and white balance are one per-channel lookup table; the Gaussian noise is a window at a
    random offset into a fixed table of unit normal values (made once from a fixed seed), scaled by
    the drawn sigma: as reproducible as drawing fresh noise from ``rng`` and ten times cheaper.
    """

    def __init__(self) -> None:
        self._noise: np.ndarray | None = None

    def _noise_window(self, rng: np.random.Generator, size: int) -> np.ndarray:
        if self._noise is None or self._noise.size < 2 * size:
            self._noise = rng_for(SENSOR_NOISE_TABLE_SEED).standard_normal(2 * size, dtype=np.float32)
        offset = int(rng.integers(0, self._noise.size - size + 1))
        return self._noise[offset : offset + size]

    def apply(self, rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        """Effects on an (H, W, 3) uint8 image.

        Returns:
            The new image and the parameters drawn (exposure gain, per-channel white-balance gains,
            Gaussian blur sigma [px], noise sigma [grey levels of 255]).
        """
        exposure = float(np.exp(rng.uniform(np.log(0.7), np.log(1.35))))
        white_balance = rng.uniform(0.9, 1.1, 3)
        blur_sigma = float(rng.choice([0.0, 0.0, rng.uniform(0.4, 1.4)]))
        noise_sigma = float(rng.uniform(0.0, 5.0))
        levels = np.arange(256, dtype=np.float64)[:, None] * (exposure * white_balance)[None, :]
        lut = np.clip(levels + 0.5, 0, 255).astype(np.uint8).reshape(256, 1, 3)
        image = cv2.LUT(np.ascontiguousarray(rgb), lut)
        if blur_sigma > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_sigma)
        if noise_sigma > 0:
            noisy: np.ndarray = image.astype(np.float32)
            noise = self._noise_window(rng, image.size).reshape(image.shape)
            noisy = cv2.scaleAdd(noise, noise_sigma, noisy)
            image = np.clip(noisy + 0.5, 0, 255, out=noisy).astype(np.uint8)
        params = {
            "exposure": round(exposure, 4),
            "white_balance": [round(float(g), 4) for g in white_balance],
            "blur_sigma_px": round(blur_sigma, 4),
            "noise_sigma": round(noise_sigma, 4),
        }
        return image, params


# ---- scene layouts ----------------------------------------------------------------------------


def draw_part_classes(
    rng: np.random.Generator, config: RandomizationConfig, pool: Sequence[str], classes: Sequence[str]
) -> list[str]:
    """Classes of one scene's parts: a random count (0 for background-only scenes), drawn with replacement
    from ``classes`` but never more of a class than the pool holds."""
    if config.max_parts == 0 or rng.random() < config.empty_fraction:
        return []
    count = int(rng.integers(max(config.min_parts, 1), config.max_parts + 1))
    left = {c: pool.count(c) for c in classes}
    chosen: list[str] = []
    for _ in range(count):
        open_classes = [c for c in classes if left[c] > 0]
        if not open_classes:
            break
        cls = str(open_classes[int(rng.integers(len(open_classes)))])
        left[cls] -= 1
        chosen.append(cls)
    return chosen


# ---- in-place randomiser of a compiled pool model ---------------------------------------------


@dataclass
class _Defaults:
    mat_rgba: np.ndarray
    mat_specular: np.ndarray
    mat_shininess: np.ndarray
    mat_texrepeat: np.ndarray
    light: dict[str, np.ndarray]
    headlight: tuple[np.ndarray, np.ndarray]
    cam_pos: np.ndarray
    cam_quat: np.ndarray
    tex: dict[int, np.ndarray] = field(default_factory=dict)


class SceneRandomizer:
    """Applies the view randomisation of a :class:`RandomizationConfig` to a compiled pool model in place.

    Args:
        model: The compiled pool model (from :func:`build_pool_spec`).
        config: What to randomise.
        upload_texture: Called with a texture id after its ``tex_data`` changed (the renderer's
            ``upload_texture``), or None when nothing renders the model.
    """

    def __init__(
        self, model: mujoco.MjModel, config: RandomizationConfig, upload_texture: Callable[[int], None] | None = None
    ):
        self.model = model
        self.config = config
        self.upload_texture = upload_texture
        m = model
        self.camera_id = m.camera(CAMERA_NAME).id
        self.light_ids = [m.light(n).id for n in ("key", "fill", *EXTRA_LIGHTS)]
        self.table_mat = m.material("tabletop").id
        self.bin_mat = m.material("bin_grey").id
        self.table_tex = m.texture("tabletop").id
        self.part_mats = sorted(
            {int(m.geom_matid[g]) for g in range(m.ngeom) if m.geom(g).name.startswith("part") and m.geom_matid[g] >= 0}
        )
        self.distractor_bodies = [m.body(f"{DISTRACTOR_PREFIX}{k:02d}").id for k in range(len(DISTRACTOR_SHAPES))]
        self.distractor_mats = [
            m.material(f"{DISTRACTOR_PREFIX}{k:02d}/material").id for k in range(len(DISTRACTOR_SHAPES))
        ]
        self.defaults = _Defaults(
            mat_rgba=m.mat_rgba.copy(),
            mat_specular=m.mat_specular.copy(),
            mat_shininess=m.mat_shininess.copy(),
            mat_texrepeat=m.mat_texrepeat.copy(),
            light={
                k: getattr(m, k).copy()
                for k in (
                    "light_active",
                    "light_dir",
                    "light_pos",
                    "light_diffuse",
                    "light_ambient",
                    "light_specular",
                    "light_type",
                )
            },
            headlight=(m.vis.headlight.ambient.copy(), m.vis.headlight.diffuse.copy()),
            cam_pos=m.cam_pos[self.camera_id].copy(),
            cam_quat=m.cam_quat[self.camera_id].copy(),
            tex={self.table_tex: self._tex_view(self.table_tex).copy()},
        )

    def _tex_view(self, texid: int) -> np.ndarray:
        m = self.model
        n = int(m.tex_width[texid] * m.tex_height[texid] * m.tex_nchannel[texid])
        adr = int(m.tex_adr[texid])
        return m.tex_data[adr : adr + n].reshape(m.tex_height[texid], m.tex_width[texid], m.tex_nchannel[texid])

    def _set_texture(self, texid: int, image: np.ndarray) -> None:
        self._tex_view(texid)[:] = image
        if self.upload_texture is not None:
            self.upload_texture(texid)

    def reset(self, textures: bool = True) -> None:
        """Every randomised field back to the value it was compiled with (texture pixels only if ``textures``)."""
        m, d = self.model, self.defaults
        m.mat_rgba[:] = d.mat_rgba
        m.mat_specular[:] = d.mat_specular
        m.mat_shininess[:] = d.mat_shininess
        m.mat_texrepeat[:] = d.mat_texrepeat
        for k, v in d.light.items():
            getattr(m, k)[:] = v
        m.vis.headlight.ambient[:], m.vis.headlight.diffuse[:] = d.headlight
        m.cam_pos[self.camera_id] = d.cam_pos
        m.cam_quat[self.camera_id] = d.cam_quat
        for texid, image in d.tex.items() if textures else ():
            if not np.array_equal(self._tex_view(texid), image):
                self._set_texture(texid, image)

    def apply_view(self, rng: np.random.Generator) -> dict:
        """Randomise lights, textures, materials and the camera pose for one view; returns what was drawn.

        Fields whose randomiser is off keep their compiled values. Call mj_kinematics and mj_camlight
        afterwards so that the camera and light poses take effect.
        """
        c, m = self.config, self.model
        self.reset(textures=not c.textures)  # a new texture replaces the old one: no upload of the default
        drawn: dict = {}
        if c.lights:
            drawn["lights"] = self._lights(rng)
        if c.textures:
            drawn["textures"] = self._textures(rng)
        if c.materials:
            self._materials(rng)
        if c.distractors:
            for mat in self.distractor_mats:
                m.mat_rgba[mat, :3] = _random_colour(rng, 0.05, 0.95)
                m.mat_specular[mat] = rng.uniform(0.0, 0.8)
        if c.camera:
            drawn["camera"] = self._camera(rng)
        return drawn

    def _lights(self, rng: np.random.Generator) -> dict:
        m = self.model
        n_on = int(rng.integers(1, len(self.light_ids) + 1))
        on = rng.permutation(len(self.light_ids))[:n_on]
        m.light_active[self.light_ids] = 0
        total = rng.uniform(0.5, 1.1)  # summed diffuse intensity: dim to bright
        temperature_tint = []
        for share, i in zip(rng.dirichlet(np.ones(n_on)), on, strict=True):
            lid = self.light_ids[i]
            m.light_active[lid] = 1
            tilt, azimuth = np.deg2rad(rng.uniform(0, 60)), rng.uniform(0, 2 * np.pi)
            direction = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
            m.light_dir[lid] = direction
            m.light_pos[lid] = np.array([0.52, 0.0, 0.0]) - 1.5 * direction
            spot = rng.random() < 0.3
            m.light_type[lid] = mujoco.mjtLightType.mjLIGHT_SPOT if spot else mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
            tint = np.array([1.0, 1.0, 1.0]) + rng.uniform(-0.12, 0.12) * np.array([1.0, 0.0, -1.0])  # warm..cool
            m.light_diffuse[lid] = total * share * tint * (1.6 if spot else 1.0)
            m.light_specular[lid] = rng.uniform(0.0, 0.4)
            m.light_ambient[lid] = 0.0
            temperature_tint.append(round(float(tint[0]), 3))
        ambient = rng.uniform(0.15, 0.45)
        m.vis.headlight.ambient[:] = ambient
        m.vis.headlight.diffuse[:] = rng.uniform(0.05, 0.4)
        return {"count": n_on, "ambient": round(float(ambient), 3), "tints": temperature_tint}

    def _textures(self, rng: np.random.Generator) -> dict:
        m = self.model
        table, kind = procedural_texture(rng)
        self._set_texture(self.table_tex, table)
        m.mat_rgba[self.table_mat, :3] = rng.uniform(0.7, 1.0, 3)
        m.mat_texrepeat[self.table_mat] = rng.uniform(1.0, 8.0)
        m.mat_specular[self.table_mat] = rng.uniform(0.0, 0.5)
        m.mat_shininess[self.table_mat] = rng.uniform(0.0, 0.6)
        m.mat_rgba[self.bin_mat, :3] = _random_colour(rng, 0.1, 0.8)
        return {"table": kind}

    def _materials(self, rng: np.random.Generator) -> None:
        m, d = self.model, self.defaults
        mats = np.array(self.part_mats, dtype=int)
        if mats.size == 0:
            return
        # Same base colour, realistic spread: brightness +-25 %, small tint, gloss +-30 %.
        brightness = rng.uniform(0.75, 1.25, (mats.size, 1))
        tint = rng.uniform(-0.04, 0.04, (mats.size, 3))
        m.mat_rgba[mats, :3] = np.clip(d.mat_rgba[mats, :3] * brightness + tint, 0.0, 1.0)
        m.mat_specular[mats] = np.clip(d.mat_specular[mats] * rng.uniform(0.7, 1.3, mats.size), 0.0, 1.0)
        m.mat_shininess[mats] = np.clip(d.mat_shininess[mats] * rng.uniform(0.7, 1.3, mats.size), 0.0, 1.0)

    def _camera(self, rng: np.random.Generator) -> dict:
        m, d, c = self.model, self.defaults, self.config
        offset = rng.uniform(-1.0, 1.0, 3) * c.camera_jitter_mm / 1000.0
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(rng.uniform(0.0, c.camera_jitter_deg))
        R_jitter = cv2.Rodrigues(axis * angle)[0]
        m.cam_pos[self.camera_id] = d.cam_pos + offset
        m.cam_quat[self.camera_id] = mat_to_quat(quat_to_mat(d.cam_quat) @ R_jitter)
        return {
            "offset_mm": [round(float(v) * 1000, 3) for v in offset],
            "angle_deg": round(float(np.rad2deg(angle)), 4),
        }


__all__ = [
    "DISTRACTOR_SHAPES",
    "RANDOMIZERS",
    "RandomizationConfig",
    "SceneRandomizer",
    "SensorEffects",
    "build_pool_spec",
    "draw_part_classes",
    "pool_classes",
    "procedural_texture",
]
