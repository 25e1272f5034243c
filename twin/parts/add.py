"""``twin parts add``: a CAD mesh (STL, OBJ, PLY, glTF, ...) becomes a part class of the cell.

Steps, each with a clear refusal where the mesh cannot be used:

1. **Load** with trimesh (a scene is flattened into one mesh).
2. **Check and repair**: merge duplicate vertices, drop degenerate and duplicate faces and unused vertices,
   fill small holes, make the normals consistent and outward. A mesh that is still not a closed solid is
   refused: its volume, and so its mass and inertia, would be meaningless.
3. **Units**: ``--units m|mm|cm|in`` or ``auto``, which takes metres or millimetres, whichever makes the
   largest extent a size a sorting cell handles (PLAUSIBLE_EXTENT), and says which it took. An absurd size
   is refused.
4. **Rest pose and frame**: the most probable kind of resting pose on a flat table (trimesh's stable poses
   from the convex hull and centre of mass, those at one height of the centre of mass summed), turned so
   that the longest footprint extent lies along x. The part frame is the centre of the bounding box in that
   pose (the shipped parts' convention: every ``rest_quat`` is identity).
5. **Visual mesh** simplified to a triangle budget (quadric decimation, fast-simplification).
6. **Collision**: convex decomposition with CoACD (seeded), V-HACD (vhacdx) if CoACD fails, the convex
   hull as the last resort (said so in the entry).
7. **Mass and inertia** from the closed mesh's volume and the material density.
8. **Grasp**: the top-down grasp across the narrowest horizontal width through the centre of mass, at the
   height the pads reach; a part the 0-90 mm gripper cannot close on is entered as ungraspable.
9. **Write** ``DIR/NAME/NAME.xml`` and its meshes (staged, checked by compiling with MuJoCo, then moved in),
   then the entry in ``DIR/catalog.json`` (atomic replace).

Units: metres, kilograms, radians.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from twin.errors import ConfigError
from twin.parts.materials import DEFAULT_MATERIAL, PART_MATERIALS, PartMaterial
from twin.scene.catalog import CATALOG_FILE, SHIPPED_CLASSES, parts_dir, read_catalog_file
from twin.scene.parts.export import stl_bytes, write_atomic
from twin.scene.parts.mjcf import fmt_num, fmt_vec, round_sig
from twin.scene.parts.rotations import mat_to_quat

#: Metres per unit of ``--units``.
UNITS: dict[str, float] = {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "in": 0.0254}
#: Largest extent [m] a part of the cell may have: what fits the table, the bins and the camera's view.
PLAUSIBLE_EXTENT = (0.005, 0.5)
#: Default triangle budget of the visual mesh (the shipped parts have 400..2400; rendering cost grows with it).
DEFAULT_MAX_TRIANGLES = 8000
#: Triangles of the mesh CoACD decomposes (its run time grows with them; the pieces are hulls anyway).
COLLISION_INPUT_TRIANGLES = 1500
#: CoACD settings: at most MAX_COLLISION_PIECES pieces of at most MAX_PIECE_VERTICES vertices (MuJoCo collides
#: convex meshes by their hull; fewer vertices, faster contacts), concavity threshold 0.1 and a shallow tree
#: search. Measured on the M24 nut (6156 triangles, a threaded bore; 2 busy cores): CoACD's defaults took 93 s;
#: these 4.6 s, the hulls' total volume 1.11 x the solid's (1.14 at threshold 0.08 in 16 s).
MAX_COLLISION_PIECES = 8
MAX_PIECE_VERTICES = 64
COACD_SETTINGS = {
    "threshold": 0.05,
    "mcts_iterations": 40,
    "mcts_nodes": 10,
    "mcts_max_depth": 2,
    "resolution": 800,
    "preprocess_resolution": 30,
}
NAME_PATTERN = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
#: Surface samples used to measure the width across the fingers.
GRASP_SAMPLES = 20000


@dataclass(frozen=True)
class AddOptions:
    """What ``twin parts add`` was asked for (see the module docstring)."""

    units: str = "auto"
    material: str = DEFAULT_MATERIAL
    density: float | None = None
    colour: tuple[float, float, float, float] | None = None
    texture: Path | None = None
    max_triangles: int = DEFAULT_MAX_TRIANGLES
    label: str | None = None
    force: bool = False

    def __post_init__(self) -> None:
        if self.units != "auto" and self.units not in UNITS:
            raise ConfigError(f"unknown units {self.units!r}; valid: auto, {', '.join(UNITS)}")
        if self.material not in PART_MATERIALS:
            raise ConfigError(f"unknown material {self.material!r}; valid: {', '.join(PART_MATERIALS)}")
        if self.density is not None and not 10.0 <= self.density <= 25000.0:
            raise ConfigError(f"density must lie in 10..25000 kg/m^3, got {self.density}")
        if self.max_triangles < 100:
            raise ConfigError(f"the triangle budget must be >= 100, got {self.max_triangles}")


@dataclass
class AddReport:
    """What happened to the mesh, for the command's summary."""

    name: str
    source: str
    units: str
    units_guessed: bool
    triangles_in: int
    triangles_visual: int
    repairs: list[str] = field(default_factory=list)
    collision_method: str = ""
    collision_pieces: int = 0
    seconds: dict[str, float] = field(default_factory=dict)
    entry: dict = field(default_factory=dict)
    folder: str = ""

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "source": self.source,
            "units": self.units,
            "units_guessed": self.units_guessed,
            "triangles_in": self.triangles_in,
            "triangles_visual": self.triangles_visual,
            "repairs": self.repairs,
            "collision": {"method": self.collision_method, "pieces": self.collision_pieces},
            "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
            "folder": self.folder,
            "entry": self.entry,
        }


def check_name(name: str, folder: Path, force: bool) -> str:
    """A valid new class name: lower case, digits and '_', not a shipped class, not taken unless ``force``."""
    if not NAME_PATTERN.match(name):
        raise ConfigError(
            f"part name {name!r} must start with a letter and hold only a-z, 0-9 and '_' (at most 32 characters)"
        )
    if name in SHIPPED_CLASSES:
        raise ConfigError(f"{name!r} is a shipped class ({', '.join(SHIPPED_CLASSES)}); choose another name")
    catalog = folder / CATALOG_FILE
    if not force and catalog.is_file() and name in read_catalog_file(catalog):
        raise ConfigError(f"{folder} already holds a part {name!r}; give --force to replace it")
    return name


def load_mesh(path: Path) -> trimesh.Trimesh:
    """The mesh in ``path`` as one Trimesh (a scene's geometry joined); ConfigError naming the problem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"mesh file {path} does not exist")
    ext = path.suffix.lower().lstrip(".")
    formats = sorted(trimesh.available_formats())
    if ext not in formats:
        raise ConfigError(f"mesh file {path}: format {ext!r} is not readable; readable: {', '.join(formats)}")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for a broken file
        raise ConfigError(f"mesh file {path} cannot be read: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) < 4:
        raise ConfigError(f"mesh file {path} holds no triangles")
    if not np.isfinite(loaded.vertices).all():
        raise ConfigError(f"mesh file {path} has vertices that are not finite numbers")
    return loaded


def repair(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, list[str]]:
    """Merge, clean, fill holes and orient the mesh; the repairs done, in words. ConfigError if it stays open."""
    notes: list[str] = []
    m = mesh.copy()
    v0, f0 = len(m.vertices), len(m.faces)
    m.merge_vertices()
    if len(m.vertices) < v0:
        notes.append(f"merged {v0 - len(m.vertices)} duplicate vertices")
    keep = m.nondegenerate_faces(height=1e-12)
    if not keep.all():
        notes.append(f"removed {int((~keep).sum())} degenerate faces")
        m.update_faces(keep)
    unique = m.unique_faces()
    if not unique.all():
        notes.append(f"removed {int((~unique).sum())} duplicate faces")
        m.update_faces(unique)
    m.remove_unreferenced_vertices()
    if len(m.faces) == 0:
        raise ConfigError("the mesh has no faces left after removing degenerate ones: it is not a solid")
    if not m.is_watertight:
        edges = trimesh.grouping.group_rows(m.edges_sorted, require_count=1)
        trimesh.repair.fill_holes(m)
        if m.is_watertight:
            notes.append(f"filled holes ({len(edges)} open edges)")
    if not m.is_watertight:
        open_edges = len(trimesh.grouping.group_rows(m.edges_sorted, require_count=1))
        raise ConfigError(
            f"the mesh is not a closed solid ({open_edges} open edges after filling holes): its volume, mass and "
            "inertia would be meaningless; close it in the CAD tool (export as a solid) and add it again"
        )
    was_winding = m.is_winding_consistent
    trimesh.repair.fix_normals(m)
    if not was_winding:
        notes.append("made face winding consistent")
    if m.volume < 0:
        m.invert()
        notes.append("turned the normals outward")
    if m.volume <= 0:
        raise ConfigError("the mesh encloses no volume: it is not a solid")
    if len(m.faces) != f0 and not notes:
        notes.append(f"{f0 - len(m.faces)} faces removed")
    return m, notes


def choose_units(extent: float, units: str) -> tuple[str, bool]:
    """The unit of the file (and whether it was guessed) for a mesh whose largest extent is ``extent`` file
    units; ConfigError for an absurd size."""
    lo, hi = PLAUSIBLE_EXTENT
    if units != "auto":
        size = extent * UNITS[units]
        if not lo <= size <= hi:
            raise ConfigError(
                f"in {units} the part would be {size * 1000:.4g} mm across: outside the "
                f"{lo * 1000:g}..{hi * 1000:g} mm a sorting cell handles; check --units"
            )
        return units, False
    for unit in ("m", "mm"):  # what CAD tools export; they never both fit (1000x apart). cm and inches: ask
        if lo <= extent * UNITS[unit] <= hi:
            return unit, True
    raise ConfigError(
        f"the mesh is {extent:.4g} units across: in neither metres nor millimetres is that a part the cell can "
        f"sort ({lo * 1000:g}..{hi * 1000:g} mm); give --units ({', '.join(UNITS)}) if the file's unit is another"
    )


def rest_transform(mesh: trimesh.Trimesh) -> np.ndarray:
    """4x4 transform that puts the mesh in its most probable rest pose on a table at z = 0, turned so that its
    longest footprint extent lies along x and centred on its bounding box in x and y."""
    transforms, probabilities = trimesh.poses.compute_stable_poses(mesh, n_samples=1, threshold=0.0)
    T = np.eye(4)
    if len(transforms):
        # Poses the symmetry makes alike (a bolt on any of its head's six flats) share a height of the centre
        # of mass: the likeliest *kind* of pose wins (a bolt lies on its side, 0.8, more than it stands, 0.19).
        com = np.append(mesh.center_mass, 1.0)
        heights = np.round([(np.asarray(t) @ com)[2] * 1000.0 for t in transforms]).astype(int)  # [mm]
        totals = {h: float(np.sum(np.asarray(probabilities)[heights == h])) for h in set(heights.tolist())}
        kind = max(totals, key=lambda h: (totals[h], -h))
        members = np.flatnonzero(heights == kind)
        T = np.asarray(transforms[members[int(np.argmax(np.asarray(probabilities)[members]))]])
    rested = mesh.copy().apply_transform(T)
    xy = rested.convex_hull.vertices[:, :2]
    # the footprint's minimum-area rectangle has a side along an edge of the footprint's hull
    from scipy.spatial import ConvexHull

    ring = xy[ConvexHull(xy).vertices]
    edges = np.roll(ring, -1, axis=0) - ring
    best = (np.inf, 0.0)
    for angle in np.arctan2(edges[:, 1], edges[:, 0]) % np.pi:
        for a in (angle, angle + np.pi / 2):  # the long side along x
            c, s = np.cos(a), np.sin(a)
            r = xy @ np.array([[c, -s], [s, c]])
            ext = r.max(0) - r.min(0)
            if ext[0] >= ext[1] - 1e-12 and ext[0] * ext[1] < best[0] - 1e-15:
                best = (ext[0] * ext[1], a)
    c, s = np.cos(best[1]), np.sin(best[1])
    Rz = np.eye(4)
    Rz[:2, :2] = np.array([[c, s], [-s, c]])  # the rotation that takes the chosen direction onto x
    T = Rz @ T
    lo, hi = mesh.copy().apply_transform(T).bounds
    shift = np.eye(4)
    shift[:3, 3] = -(lo + hi) / 2.0  # part frame = bounding-box centre (rest height = half the height)
    return shift @ T


def simplify(mesh: trimesh.Trimesh, max_triangles: int) -> trimesh.Trimesh:
    """The mesh decimated to at most ``max_triangles`` (quadric error; unchanged if already within)."""
    if len(mesh.faces) <= max_triangles:
        return mesh.copy()
    out = mesh.simplify_quadric_decimation(face_count=max_triangles)
    out.remove_unreferenced_vertices()
    return out


def convex_pieces(mesh: trimesh.Trimesh) -> tuple[list[trimesh.Trimesh], str]:
    """Convex pieces covering the mesh and the method that made them (CoACD, V-HACD, or the convex hull)."""
    source = simplify(mesh, COLLISION_INPUT_TRIANGLES)
    pieces: list[trimesh.Trimesh] = []
    method = ""
    try:
        import coacd

        coacd.set_log_level("error")
        parts = coacd.run_coacd(
            coacd.Mesh(np.asarray(source.vertices), np.asarray(source.faces)),
            max_convex_hull=MAX_COLLISION_PIECES,
            max_ch_vertex=MAX_PIECE_VERTICES,
            seed=0,
            **COACD_SETTINGS,
        )
        pieces = [trimesh.Trimesh(v, f).convex_hull for v, f in parts]
        method = "coacd"
    except Exception as exc:  # not installed, or it failed on this mesh: the fallbacks below say so
        method = f"coacd failed ({type(exc).__name__}: {exc})"
    if not pieces:
        try:
            found = trimesh.decomposition.convex_decomposition(source, maxConvexHulls=MAX_COLLISION_PIECES)
            found = found if isinstance(found, list) else [found]  # vhacdx gives dicts of vertices and faces
            pieces = [(trimesh.Trimesh(**p) if isinstance(p, dict) else p).convex_hull for p in found]
            method = "vhacd" if not method else f"vhacd ({method})"
        except Exception as exc:
            pieces = [source.convex_hull]
            method = f"convex hull (no decomposition: {method}; vhacd: {type(exc).__name__})"
    pieces = [p for p in pieces if len(p.vertices) >= 4 and p.volume > 1e-10]
    if not pieces:
        pieces, method = [source.convex_hull], "convex hull"
    return pieces, method


def grasp_for(mesh: trimesh.Trimesh, com: np.ndarray) -> dict:
    """The catalog's top-down grasp of the rested, centred mesh (part frame), and whether the gripper can
    close on it: across the narrowest horizontal width through the centre of mass, at the pads' height."""
    from twin.cell.grasp import CLEARANCE, FINGER_WIDTH, MAX_OPENING, MIN_GRASP_HEIGHT, PAD_HALF_HEIGHT

    lo, hi = mesh.bounds
    height = hi[2] - lo[2]
    rest_height = -lo[2]
    # TCP height above the table: the pads' centre a little below the top, never below the lowest grasp
    tcp_above_table = float(np.clip(height - max(PAD_HALF_HEIGHT, 0.3 * height), MIN_GRASP_HEIGHT, None))
    z = tcp_above_table - rest_height  # part frame
    points, _ = trimesh.sample.sample_surface(mesh, GRASP_SAMPLES, seed=0)
    band = points[np.abs(points[:, 2] - z) <= PAD_HALF_HEIGHT]
    best = None
    for angle in np.deg2rad(np.arange(0.0, 180.0, 15.0)):
        closing = np.array([-np.sin(angle), np.cos(angle)])  # closing axis; the jaw runs along (cos, sin)
        jaw = np.array([np.cos(angle), np.sin(angle)])
        rel = band[:, :2] - com[:2]
        row = band[np.abs(rel @ jaw) <= FINGER_WIDTH / 2]
        if len(row) < 2:
            continue
        across = (row[:, :2] - com[:2]) @ closing
        width = float(across.max() - across.min())
        centre = float((across.max() + across.min()) / 2)
        if best is None or width < best[0] - 1e-6:
            best = (width, angle, centre)
    max_width = MAX_OPENING - 2 * CLEARANCE
    reasons = []
    if height < MIN_GRASP_HEIGHT:
        reasons.append(f"it stands {height * 1000:.1f} mm high: the pads need {MIN_GRASP_HEIGHT * 1000:.0f} mm")
    if best is None:
        reasons.append("no surface at the pads' height")
        best = (float(max(hi[:2] - lo[:2])), 0.0, 0.0)
    width, angle, centre = best
    if width > max_width:
        reasons.append(
            f"its narrowest width across the fingers is {width * 1000:.0f} mm: the gripper opens "
            f"{MAX_OPENING * 1000:.0f} mm and needs {CLEARANCE * 1000:.0f} mm clearance each side"
        )
    closing = np.array([-np.sin(angle), np.cos(angle), 0.0])
    pos = np.array([com[0], com[1], z]) + centre * closing
    z_tcp = np.array([0.0, 0.0, -1.0])
    R = np.column_stack([np.cross(closing, z_tcp), closing, z_tcp])
    return {
        "grasp_pos": [float(v) for v in pos],
        "grasp_quat": [float(v) for v in mat_to_quat(R)],
        "grasp_width": width,
        "graspable": not reasons,
        "grasp_note": "; ".join(reasons) if reasons else "",
    }


def user_part_mjcf(
    name: str,
    material: PartMaterial,
    rgba: tuple[float, float, float, float],
    n_collision: int,
    mass: float,
    com: np.ndarray,
    inertia: np.ndarray,
    grasp_pos: np.ndarray,
    grasp_quat: np.ndarray,
    visual_file: str,
    texture_file: str | None,
) -> str:
    """Standalone MJCF of a user part, in the shipped parts' structure (visual group 2, collision group 3)."""
    full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    texture = f' texture="{name}_texture"' if texture_file else ""
    lines = [
        "<!-- Generated by twin parts add: do not edit; re-add the mesh to change it. -->",
        f'<mujoco model="{name}">',
        '  <compiler angle="radian" meshdir="meshes" texturedir="meshes"/>',
        "  <!-- Collision: convex pieces (CoACD), condim 4 (torsional friction for grasps), stiff contacts",
        "       (solref timeconst 5 ms) as the shipped parts. -->",
        "  <default>",
        f'    <default class="{name}">',
        '      <default class="visual">',
        '        <geom type="mesh" group="2" contype="0" conaffinity="0" density="0"/>',
        "      </default>",
        '      <default class="collision">',
        f'        <geom type="mesh" group="3" condim="4" friction="{fmt_num(material.friction, 3)} 0.01 0.001" '
        'solref="0.005 1" density="0"/>',
        "      </default>",
        "    </default>",
        "  </default>",
        "  <asset>",
    ]
    if texture_file:
        lines.append(f'    <texture name="{name}_texture" type="2d" file="{texture_file}"/>')
    lines.append(
        f'    <material name="{name}_surface" rgba="{fmt_vec(rgba, 3)}" specular="{fmt_num(material.specular, 3)}" '
        f'shininess="{fmt_num(material.shininess, 3)}" reflectance="{fmt_num(material.reflectance, 3)}"{texture}/>'
    )
    lines.append(f'    <mesh name="{name}_visual" file="{visual_file}"/>')
    lines += [f'    <mesh name="{name}_collision_{k}" file="{name}_collision_{k}.stl"/>' for k in range(n_collision)]
    lines += [
        "  </asset>",
        "  <worldbody>",
        f'    <body name="{name}" childclass="{name}">',
        f'      <inertial pos="{fmt_vec(com)}" mass="{fmt_num(mass)}" '
        f'fullinertia="{" ".join(f"{round_sig(v):.8g}" for v in full)}"/>',
        f'      <geom name="{name}_visual" class="visual" mesh="{name}_visual" material="{name}_surface"/>',
    ]
    lines += [
        f'      <geom name="{name}_collision_{k}" class="collision" mesh="{name}_collision_{k}"/>'
        for k in range(n_collision)
    ]
    lines += [
        f'      <site name="grasp" type="sphere" size="0.004" group="4" rgba="0.1 0.9 0.2 0.6" '
        f'pos="{fmt_vec(grasp_pos)}" quat="{fmt_vec(grasp_quat)}"/>',
        "    </body>",
        "  </worldbody>",
        "</mujoco>",
        "",
    ]
    return "\n".join(lines)


def _obj_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Wavefront OBJ with the mesh's texture coordinates (what MuJoCo maps a 2D texture with)."""
    uv = np.asarray(getattr(mesh.visual, "uv", None))
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (mesh.faces + 1)]
    return ("# twin parts add, metres\n" + "\n".join(lines) + "\n").encode()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def add_part(mesh_path: Path, name: str, options: AddOptions | None = None, folder: Path | None = None) -> AddReport:
    """Turn the mesh at ``mesh_path`` into the part class ``name`` in the parts ``folder`` (default: the
    active parts folder, twin.scene.catalog.parts_dir). Returns what was done; ConfigError where the mesh
    cannot be used (nothing is written then)."""
    import mujoco

    options = options or AddOptions()
    folder = Path(folder) if folder is not None else parts_dir()
    check_name(name, folder, options.force)
    seconds: dict[str, float] = {}
    t = time.perf_counter()

    def lap(key: str) -> None:
        nonlocal t
        now = time.perf_counter()
        seconds[key] = now - t
        t = now

    raw = load_mesh(mesh_path)
    uv = getattr(raw.visual, "uv", None)
    has_uv = uv is not None and len(uv) == len(raw.vertices)
    if options.texture is not None:
        if not Path(options.texture).is_file():
            raise ConfigError(f"texture file {options.texture} does not exist")
        if Path(options.texture).suffix.lower() != ".png":
            raise ConfigError(f"texture {options.texture} must be a PNG image (MuJoCo reads PNG textures)")
        if not has_uv:
            raise ConfigError(
                f"--texture needs texture coordinates, and {mesh_path} has none (an STL never has): export the mesh "
                "as OBJ or glTF with UVs, or give --color instead"
            )
        if len(raw.faces) > options.max_triangles:
            raise ConfigError(
                f"a textured mesh is kept as it is (simplifying would lose its UVs), and it has {len(raw.faces)} "
                f"triangles: raise --max-triangles to at least that or simplify it in the CAD tool"
            )
    lap("load")
    solid, repairs = repair(raw)
    lap("repair")
    unit, guessed = choose_units(float(np.max(solid.extents)), options.units)
    scale = UNITS[unit]
    solid.apply_scale(scale)
    T = rest_transform(solid)
    solid.apply_transform(T)
    lap("rest_pose")
    visual = simplify(solid, options.max_triangles)
    if options.texture is not None:
        textured = raw.copy()
        textured.apply_scale(scale)
        textured.apply_transform(T)
        visual = textured
    lap("simplify")
    pieces, method = convex_pieces(solid)
    lap("collision")

    material = PART_MATERIALS[options.material]
    density = options.density if options.density is not None else material.density
    solid.density = density
    mass = float(solid.mass)
    com = np.asarray(solid.center_mass, dtype=float)
    inertia = np.asarray(solid.moment_inertia, dtype=float)
    grasp = grasp_for(solid, com)
    lap("mass_grasp")

    rgba = options.colour or material.rgba
    visual_file = f"{name}_visual.obj" if options.texture is not None else f"{name}_visual.stl"
    texture_file = f"{name}_texture.png" if options.texture is not None else None
    folder.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=folder, prefix=f".{name}."))
    try:
        meshes = stage / "meshes"
        meshes.mkdir()
        if options.texture is not None:
            (meshes / visual_file).write_bytes(_obj_bytes(visual))
            shutil.copyfile(options.texture, meshes / str(texture_file))
        else:
            (meshes / visual_file).write_bytes(stl_bytes(visual))
        for k, piece in enumerate(pieces):
            (meshes / f"{name}_collision_{k}.stl").write_bytes(stl_bytes(piece))
        xml = user_part_mjcf(
            name,
            material,
            rgba,
            len(pieces),
            mass,
            com,
            inertia,
            np.asarray(grasp["grasp_pos"]),
            np.asarray(grasp["grasp_quat"]),
            visual_file,
            texture_file,
        )
        (stage / f"{name}.xml").write_text(xml)
        try:
            model = mujoco.MjModel.from_xml_path(str(stage / f"{name}.xml"))
        except Exception as exc:
            raise ConfigError(f"the part's model does not compile in MuJoCo: {exc}") from exc
        if model.nbody < 2:
            raise ConfigError("the part's model compiled without its body")
        lo, hi = solid.bounds
        entry = {
            "mjcf": f"{name}/{name}.xml",
            "label": options.label or name.replace("_", " "),
            "mass": round(mass, 6),
            "size": [round(float(v), 6) for v in hi - lo],
            "bounding_radius": round(float(np.linalg.norm(solid.vertices, axis=1).max()), 6),
            "rest_quat": [1.0, 0.0, 0.0, 0.0],
            "rest_height": round(float(-lo[2]), 6),
            "com": [round(float(v), 6) for v in com],
            "inertia_diag": [round_sig(v) for v in np.linalg.eigvalsh(inertia)],
            "grasp_pos": [round(v, 6) for v in grasp["grasp_pos"]],
            "grasp_quat": [round(v, 6) for v in grasp["grasp_quat"]],
            "grasp_width": round(grasp["grasp_width"], 6),
            "grasp_rule": {"min_width": None, "max_width": None},
            "graspable": grasp["graspable"],
            "grasp_note": grasp["grasp_note"],
            "collision_pieces": len(pieces),
            "collision_method": method,
            "triangles": len(visual.faces),
            "material": options.material,
            "density": density,
            "friction": material.friction,
            "volume": round(float(solid.volume), 9),
            "source": {
                "mesh": str(Path(mesh_path).resolve()),
                "sha256": _sha256(Path(mesh_path)),
                "units": unit,
                "units_guessed": guessed,
                "triangles": len(raw.faces),
                "repairs": repairs,
            },
        }
        target = folder / name
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=folder, prefix=f".{name}.old."))
            os.replace(target, old / name)
            os.replace(stage, target)
            shutil.rmtree(old)
        else:
            os.replace(stage, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    catalog_path = folder / CATALOG_FILE
    catalog = read_catalog_file(catalog_path) if catalog_path.is_file() else {}
    catalog[name] = entry
    write_atomic(catalog_path, (json.dumps(catalog, indent=2) + "\n").encode())
    lap("write")
    return AddReport(
        name=name,
        source=str(mesh_path),
        units=unit,
        units_guessed=guessed,
        triangles_in=len(raw.faces),
        triangles_visual=len(visual.faces),
        repairs=repairs,
        collision_method=method,
        collision_pieces=len(pieces),
        seconds=seconds,
        entry=entry,
        folder=str(folder / name),
    )


def remove_part(name: str, folder: Path | None = None) -> None:
    """Take the user part ``name`` out of the parts folder (catalog entry first, then its files)."""
    folder = Path(folder) if folder is not None else parts_dir()
    if name in SHIPPED_CLASSES:
        raise ConfigError(f"{name!r} is a shipped class and cannot be removed")
    catalog_path = folder / CATALOG_FILE
    catalog = read_catalog_file(catalog_path) if catalog_path.is_file() else {}
    if name not in catalog:
        raise ConfigError(f"{folder} holds no part {name!r}; its parts: {', '.join(catalog) or 'none'}")
    del catalog[name]
    write_atomic(catalog_path, (json.dumps(catalog, indent=2) + "\n").encode())
    shutil.rmtree(folder / name, ignore_errors=True)
