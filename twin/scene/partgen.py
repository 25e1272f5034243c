"""Deterministic generator of the six industrial parts of the sorting cell.

Each part is modelled parametrically in millimetres with manifold3d (exact, watertight
booleans and convex hulls), measured with trimesh, and written in metres as MuJoCo assets:

* ``meshes/NAME_visual_<material>.stl``: one watertight visual mesh per material,
* ``meshes/NAME_collision_<k>.stl``: convex pieces (< 200 vertices) following the shape,
* ``NAME.xml``: a standalone Menagerie-style MJCF model with one joint-less body ``NAME``,
  an explicit inertial (volume x density of the visual meshes) and a ``grasp`` site,
* ``parts.json``: the manifest (mass, inertia, size, rest pose, grasp pose, ...).

Frames: every builder works in a *modelling frame* whose z axis points up when the part
rests on a table, so every ``rest_quat`` is the identity; the *part frame* (the ground-truth
pose) is the centre of the axis-aligned bounding box of the visual meshes, same axes.
The grasp is the pose of the gripper TCP (z = approach, straight down at rest; y = finger
closing axis; x = y cross z) in the part frame.

Output is byte-for-byte deterministic: fixed segment counts, vertices rounded to 1e-6 m,
a numpy binary STL writer with a fixed header, rounded JSON, and atomic writes.

Run ``python -m twin.scene.partgen [--out DIR]``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import manifold3d as mf
import numpy as np
import trimesh

from twin.scene.catalog import PART_CLASSES

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "assets" / "mjcf" / "parts"
MM = 1e-3  # metres per millimetre
SEG = 32  # segments around large cylinders
SEG_SMALL = 16  # segments around small cylinders (stems, bolts)
STL_HEADER = b"twin.scene.partgen binary STL, metres".ljust(80, b" ")


@dataclass(frozen=True)
class Material:
    """Physical and visual material properties (density in kg/m^3)."""

    density: float
    rgba: tuple[float, float, float, float]
    specular: float
    shininess: float
    reflectance: float


MATERIALS: dict[str, Material] = {
    "steel": Material(7900.0, (0.70, 0.71, 0.73, 1.0), 0.9, 0.85, 0.2),
    "steel_dark": Material(7850.0, (0.20, 0.20, 0.22, 1.0), 0.6, 0.6, 0.1),
    "stainless": Material(7950.0, (0.78, 0.79, 0.81, 1.0), 1.0, 0.95, 0.3),
    "brass": Material(8500.0, (0.80, 0.62, 0.26, 1.0), 0.8, 0.75, 0.2),
    "plastic_red": Material(1100.0, (0.80, 0.06, 0.05, 1.0), 0.3, 0.4, 0.0),
    "plastic_blue": Material(1100.0, (0.06, 0.27, 0.80, 1.0), 0.3, 0.4, 0.0),
    "plastic_black": Material(1100.0, (0.04, 0.04, 0.045, 1.0), 0.3, 0.35, 0.0),
    "plastic_grey": Material(1100.0, (0.21, 0.22, 0.23, 1.0), 0.25, 0.3, 0.0),
}


@dataclass
class PartGeometry:
    """A part as solids in its modelling frame [mm] plus its rest and grasp description."""

    visual: dict[str, mf.Manifold]  # material name -> watertight solid
    collision: list[mf.Manifold]  # convex pieces
    grasp_point: tuple[float, float, float]  # TCP position [mm]
    grasp_axis: tuple[float, float, float]  # finger closing direction (modelling frame)
    grasp_width: float  # width across the fingers [mm]
    rest_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # wxyz


# ----------------------------------------------------------------------------- helpers
def _basis(axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``axis`` a and cross-section axes (u, v), right-handed; v = +z if a is horizontal."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    if abs(a[2]) > 0.999:
        u = np.array([1.0, 0.0, 0.0])
    else:
        u = np.cross([0.0, 0.0, 1.0], a)
        u /= np.linalg.norm(u)
    return a, u, np.cross(a, u)


def ring(axis, origin, s: float, r: float, sides: int = SEG, phase: float = 0.0) -> np.ndarray:
    """Vertices of a regular polygon (circumradius ``r`` mm) at ``s`` mm along ``axis``.

    Vertex k lies at angle ``phase + 2 pi k / sides`` from u towards v (see ``_basis``).
    """
    a, u, v = _basis(axis)
    t = phase + 2.0 * np.pi * np.arange(sides) / sides
    c = np.asarray(origin, dtype=float) + s * a
    return c + r * (np.outer(np.cos(t), u) + np.outer(np.sin(t), v))


def loft(axis, origin, stations, sides: int = SEG, phase: float = 0.0) -> mf.Manifold:
    """Convex loft: hull of polygons at ``stations`` = [(s, circumradius), ...] in mm."""
    pts = np.vstack([ring(axis, origin, s, r, sides, phase) for s, r in stations])
    return mf.Manifold.hull_points(pts)


def cylinder(
    axis, origin, s0: float, s1: float, r: float, sides: int = SEG, phase: float = 0.0, chamfer: float = 0.0
) -> mf.Manifold:
    """Prism of a ``sides``-gon of circumradius ``r`` from s0 to s1 [mm], optional end chamfers."""
    if chamfer <= 0.0:
        return loft(axis, origin, [(s0, r), (s1, r)], sides, phase)
    c = chamfer
    return loft(axis, origin, [(s0, r - c), (s0 + c, r), (s1 - c, r), (s1, r - c)], sides, phase)


def hex_prism(axis, origin, s0: float, s1: float, across_flats: float, phase: float = 0.0) -> mf.Manifold:
    """Hexagonal prism [mm]; with phase 0 two flats face +-v (up/down for a horizontal axis)."""
    return cylinder(axis, origin, s0, s1, across_flats / np.sqrt(3.0), 6, phase)


def flat_bar(p0, p1, width: float, z0: float, z1: float, sides: int = SEG_SMALL) -> mf.Manifold:
    """Flat bar with round ends between plan points p0 and p1 (x, y), from z0 to z1 [mm]."""
    ends = [cylinder((0, 0, 1), (p[0], p[1], 0.0), z0, z1, width / 2.0, sides) for p in (p0, p1)]
    return mf.Manifold.batch_hull(ends)


def box(lo, hi) -> mf.Manifold:
    """Axis-aligned box between corners ``lo`` and ``hi`` [mm]."""
    lo = np.asarray(lo, dtype=float)
    return mf.Manifold.cube(tuple(np.asarray(hi, dtype=float) - lo)).translate(tuple(lo))


def union(solids) -> mf.Manifold:
    """Boolean union of a list of solids."""
    return mf.Manifold.batch_boolean(list(solids), mf.OpType.Add)


def swept_tube(
    centres: np.ndarray, radials: np.ndarray, normal, r_out: float, r_in: float, sides: int = SEG
) -> tuple[mf.Manifold, list[np.ndarray]]:
    """Hollow tube swept through rings (planar path) [mm]; returns solid and outer rings.

    Ring j is centred at ``centres[j]`` and spanned by ``radials[j]`` and ``normal``.
    """
    t = 2.0 * np.pi * np.arange(sides) / sides
    cos_t, sin_t = np.cos(t)[:, None], np.sin(t)[:, None]
    n = np.asarray(normal, dtype=float)

    def rings(r: float) -> list[np.ndarray]:
        return [c + r * (cos_t * rad + sin_t * n) for c, rad in zip(centres, radials, strict=True)]

    outer, inner = rings(r_out), rings(r_in)
    k = len(centres)
    verts = np.vstack(outer + inner)
    i = np.arange(sides)
    i1 = (i + 1) % sides
    faces = []
    for j in range(k - 1):  # outer and inner walls
        for base, flip in ((0, False), (k * sides, True)):
            a, b = base + j * sides + i, base + (j + 1) * sides + i
            c, d = base + (j + 1) * sides + i1, base + j * sides + i1
            quads = [np.stack([a, d, c], 1), np.stack([a, c, b], 1)]
            faces += [q[:, ::-1] if flip else q for q in quads]
    for j, flip in ((0, True), (k - 1, False)):  # end annuli
        o, q = j * sides + i, k * sides + j * sides + i
        o1, q1 = j * sides + i1, k * sides + j * sides + i1
        tris = [np.stack([o, o1, q1], 1), np.stack([o, q1, q], 1)]
        faces += [f[:, ::-1] if flip else f for f in tris]
    faces = np.vstack(faces)
    tri = verts[faces]
    if np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() < 0.0:
        faces = faces[:, ::-1]  # make the orientation outward
    mesh = mf.Mesh64(np.ascontiguousarray(verts), np.ascontiguousarray(faces, dtype=np.uint64))
    return mf.Manifold(mesh), outer


def bolt(
    centre_xy,
    z_head: float,
    z_nut: float,
    shank_r: float,
    across_flats: float,
    head_h: float,
    nut_h: float,
    tail: float,
    phase: float,
) -> mf.Manifold:
    """Hex bolt along z: head on top from z_head, nut below z_nut, shank ``tail`` past the nut."""
    o = (centre_xy[0], centre_xy[1], 0.0)
    head = hex_prism((0, 0, 1), o, z_head, z_head + head_h, across_flats, phase)
    nut = hex_prism((0, 0, 1), o, z_nut - nut_h, z_nut, across_flats, phase)
    shank = cylinder((0, 0, 1), o, z_nut - nut_h - tail, z_head + 0.5, shank_r, SEG_SMALL)
    return union([head, nut, shank])


def bolt_ring(count: int, radius: float, start_deg: float) -> list[tuple[float, float, float]]:
    """Plan positions (x, y) [mm] and angles [rad] of ``count`` bolts on a pitch circle."""
    angles = np.deg2rad(start_deg) + 2.0 * np.pi * np.arange(count) / count
    return [(radius * np.cos(a), radius * np.sin(a), a) for a in angles]


# ------------------------------------------------------------------------------- parts
def build_screwdriver() -> PartGeometry:
    """Flat screwdriver along +x: red octagonal handle, black ferrule, steel shaft and blade."""
    x_axis = (1, 0, 0)
    handle_len, handle_af = 95.0, 30.0  # octagonal handle: length, width across flats [mm]
    ferrule_len, ferrule_r0, ferrule_r1 = 10.0, 9.0, 5.0  # tapered black bolster [mm]
    shaft_r, shaft_x0 = 3.0, 40.0  # 6 mm shaft, embedded in the handle from x = 40 mm
    blade_x0, tip_x = 178.0, 190.0  # blade grind start, tip [mm]
    tip_w, tip_t = 6.0, 0.8  # flat tip width (along y) and thickness [mm]

    r8 = handle_af / 2.0 / np.cos(np.pi / 8)  # octagon circumradius
    profile = [
        (0.0, 0.3),
        (1.5, 0.6),
        (4.0, 0.82),
        (8.0, 0.95),
        (13.0, 1.0),  # domed end
        (82.0, 1.0),
        (90.0, 0.9),
        (handle_len, 0.68),
    ]  # front taper to the ferrule
    handle = loft(x_axis, (0, 0, 0), [(x, s * r8) for x, s in profile], 8, np.pi / 8)
    ferrule = loft(x_axis, (0, 0, 0), [(handle_len, ferrule_r0), (handle_len + ferrule_len, ferrule_r1)], 24)
    shaft = cylinder(x_axis, (0, 0, 0), shaft_x0, blade_x0, shaft_r, SEG_SMALL)
    tip = np.array([[tip_x, sy * tip_w / 2, sz * tip_t / 2] for sy in (-1, 1) for sz in (-1, 1)])
    blade = mf.Manifold.hull_points(np.vstack([ring(x_axis, (0, 0, 0), blade_x0, shaft_r, SEG_SMALL), tip]))
    steel = shaft + blade
    exposed_shaft = cylinder(x_axis, (0, 0, 0), handle_len + ferrule_len - 1.0, blade_x0, shaft_r, SEG_SMALL)
    return PartGeometry(
        visual={"plastic_red": handle - shaft, "plastic_black": ferrule - shaft, "steel": steel},
        collision=[handle, ferrule, exposed_shaft, blade],
        grasp_point=(67.5, 0.0, 0.0),  # on the handle flats, at the centre of mass
        grasp_axis=(0.0, 1.0, 0.0),
        grasp_width=handle_af,
    )


def build_valve() -> PartGeometry:
    """Brass ball valve, pipe along x, stem along z, steel lever along +x with a red grip."""
    x_axis, z_axis = (1, 0, 0), (0, 0, 1)
    body_r, body_half, body_flat = 20.0, 20.0, 16.0  # ball housing radius, half length, |z| clip
    hex_af, hex_end = 32.0, 44.0  # hex ends across flats, end face at |x| = 44 mm
    bore_r = 10.0  # full-port bore (ball open, lever parallel to the pipe)
    boss_r, boss_top = 8.0, 22.0  # stem boss radius and top z [mm]
    gland_af, gland_top = 16.0, 26.0  # hex packing nut
    stem_r, stem_z0, stem_top = 4.0, 14.0, 32.0
    lever_z0, lever_z1, lever_w, lever_end = 26.0, 29.0, 14.0, 70.0  # steel plate [mm]
    nut_af, nut_top = 12.0, 33.0  # lever nut
    grip_x0, grip_x1, grip_w, grip_z0, grip_z1 = 34.0, 74.0, 18.0, 23.5, 31.5  # red grip

    o = (0.0, 0.0, 0.0)
    housing = cylinder(x_axis, o, -body_half, body_half, body_r) ^ box(
        (-body_half, -body_r, -body_flat), (body_half, body_r, body_flat)
    )
    hex_l = hex_prism(x_axis, o, -hex_end, -body_half + 1.0, hex_af)
    hex_r = hex_prism(x_axis, o, body_half - 1.0, hex_end, hex_af)
    boss = cylinder(z_axis, o, 10.0, boss_top, boss_r, 24)
    gland = hex_prism(z_axis, o, boss_top, gland_top, gland_af, np.pi / 6)
    stem = cylinder(z_axis, o, stem_z0, stem_top, stem_r, SEG_SMALL)
    brass = union([housing, hex_l, hex_r, boss, gland]) - cylinder(x_axis, o, -hex_end - 1, hex_end + 1, bore_r) - stem
    lever = mf.Manifold.batch_hull(
        [
            cylinder(z_axis, o, lever_z0, lever_z1, 9.0, 24),
            box((lever_end - 1.0, -lever_w / 2, lever_z0), (lever_end, lever_w / 2, lever_z1)),
        ]
    )
    nut = hex_prism(z_axis, o, lever_z1, nut_top, nut_af, np.pi / 6)
    grip = flat_bar((grip_x0 + grip_w / 2, 0), (grip_x1 - grip_w / 2, 0), grip_w, grip_z0, grip_z1)
    return PartGeometry(
        visual={"brass": brass, "steel": union([stem, lever, nut]), "plastic_red": grip - lever},
        collision=[housing, hex_l, hex_r, boss + gland, lever, nut, grip],
        grasp_point=(0.0, 0.0, 0.0),  # across the ball housing, on the pipe axis
        grasp_axis=(0.0, 1.0, 0.0),
        grasp_width=2.0 * body_r,
    )


def build_tee_valve() -> PartGeometry:
    """Brass tee valve: run along x, branch along -y, hex bonnet and blue wing handle on top."""
    z_axis = (0, 0, 1)
    body_r, body_z0, body_z1 = 16.0, -12.0, 14.0  # central body (vertical cylinder) [mm]
    neck_r, port_af, port_len, bore_r = 10.5, 24.0, 14.0, 7.5  # ports: neck, hex nut, bore
    run_half, branch_len = 44.0, 40.0  # port end faces at x = +-44 and y = -40 mm
    bonnet_af, bonnet_top = 27.0, 38.0  # hex bonnet, flats facing +-y (grasp faces)
    stem_r, stem_z0, stem_top = 3.5, 30.0, 48.0
    hub_r, hub_z0, hub_z1 = 5.0, 40.0, 46.0  # handle hub, inside the wing's plan outline
    # Flat-ended wing along x: no round rim on the part's hull for it to rock on when tipped.
    wing_half, wing_w, wing_z0, wing_z1 = 22.0, 10.0, 43.0, 50.0

    o = (0.0, 0.0, 0.0)
    body = cylinder(z_axis, o, body_z0, body_z1, body_r)
    arms = [((1, 0, 0), run_half), ((-1, 0, 0), run_half), ((0, -1, 0), branch_len)]
    necks = [cylinder(a, o, body_r - 3.0, end - port_len + 1.0, neck_r, 24) for a, end in arms]
    nuts = [hex_prism(a, o, end - port_len, end, port_af) for a, end in arms]
    bores = [cylinder(a, o, 0.0, end + 1.0, bore_r, 24) for a, end in arms]
    bonnet = hex_prism(z_axis, o, body_z1 - 1.0, bonnet_top, bonnet_af)
    stem = cylinder(z_axis, o, stem_z0, stem_top, stem_r, SEG_SMALL)
    brass = union([body, bonnet] + necks + nuts) - union(bores) - stem
    hub = cylinder(z_axis, o, hub_z0, hub_z1, hub_r, 24)
    wing = box((-wing_half, -wing_w / 2, wing_z0), (wing_half, wing_w / 2, wing_z1))
    necks_out = [cylinder(a, o, body_r, end - port_len, neck_r, 24) for a, end in arms]
    return PartGeometry(
        visual={"brass": brass, "steel": stem, "plastic_blue": (hub + wing) - stem},
        collision=[body, bonnet, hub, wing] + necks_out + nuts,
        grasp_point=(0.0, 0.0, (body_z1 + bonnet_top) / 2.0),  # across the bonnet flats
        grasp_axis=(0.0, 1.0, 0.0),
        grasp_width=bonnet_af,
    )


def build_elbow() -> PartGeometry:
    """Stainless 90-degree long-radius elbow in the xy plane, bend centre at the origin."""
    r_out, wall = 17.0, 2.5  # 34 mm outer diameter tube, wall thickness [mm]
    bend_r, straight = 48.0, 10.0  # centreline bend radius, straight end length [mm]
    bend_sections, collision_segments = 12, 6  # visual rings in the bend, convex bend pieces

    phi = np.linspace(0.0, np.pi / 2, bend_sections + 1)
    radial = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], 1)
    centres = bend_r * radial
    centres = np.vstack([[bend_r, -straight, 0.0], centres, [-straight, bend_r, 0.0]])
    radials = np.vstack([radial[:1], radial, radial[-1:]])
    solid, outer = swept_tube(centres, radials, (0, 0, 1), r_out, r_out - wall)
    step = bend_sections // collision_segments
    groups = (
        [[0, 1]]
        + [list(range(1 + i * step, 2 + (i + 1) * step)) for i in range(collision_segments)]
        + [[len(outer) - 2, len(outer) - 1]]
    )
    pieces = [mf.Manifold.hull_points(np.vstack([outer[j] for j in g])) for g in groups]
    mid = bend_r * np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0])
    return PartGeometry(
        visual={"stainless": solid},
        collision=pieces,
        grasp_point=tuple(mid),  # across the tube at the middle of the bend
        grasp_axis=(float(np.cos(np.pi / 4)), float(np.sin(np.pi / 4)), 0.0),
        grasp_width=2.0 * r_out,
    )


def build_six_port_valve() -> PartGeometry:
    """Multiport valve: grey body with six radial ports, black top cover, red lever handle."""
    z_axis = (0, 0, 1)
    body_r, body_z0, body_z1, chamfer = 50.0, -22.0, 22.0, 2.0  # body cylinder [mm]
    port_r, port_s0, port_s1, port_bore_r = 13.0, 44.0, 66.0, 8.5  # radial stubs at z = 0
    cover_r, cover_top = 36.0, 48.0  # top cover (grasped)
    screw_r, screw_h, screw_pcd_r = 3.2, 3.0, 43.0  # cover screws on the body top
    hub_r, hub_top = 12.0, 56.0  # handle hub
    lever_x0, lever_x1, lever_w, lever_z0, lever_z1 = -14.0, 58.0, 16.0, 51.0, 59.0  # flat lever

    o = (0.0, 0.0, 0.0)
    body = cylinder(z_axis, o, body_z0, body_z1, body_r, SEG, 0.0, chamfer)
    axes = [(np.cos(a), np.sin(a), 0.0) for a in np.deg2rad(60.0 * np.arange(6))]
    ports = [cylinder(a, o, port_s0, port_s1, port_r, 24, 0.0, 1.0) for a in axes]
    bores = [cylinder(a, o, port_s0 - 8.0, port_s1 + 1.0, port_bore_r, 24) for a in axes]
    cover = cylinder(z_axis, o, body_z1, cover_top, cover_r, SEG, 0.0, chamfer)
    screws = [
        cylinder(z_axis, (x, y, 0), body_z1, body_z1 + screw_h, screw_r, 12)
        for x, y, _ in bolt_ring(6, screw_pcd_r, 0.0)
    ]
    hub = cylinder(z_axis, o, cover_top, hub_top, hub_r, 24)
    lever = box((lever_x0, -lever_w / 2, lever_z0), (lever_x1, lever_w / 2, lever_z1))
    return PartGeometry(
        visual={
            "plastic_grey": union([body] + ports) - union(bores),
            "plastic_black": cover,
            "plastic_red": hub + lever,
            "steel": union(screws),
        },
        collision=[body, cover, hub, lever] + ports,
        grasp_point=(0.0, 0.0, (body_z1 + cover_top) / 2.0),  # across the top cover
        grasp_axis=(0.0, 1.0, 0.0),
        grasp_width=2.0 * cover_r,
    )


def build_flange_coupling() -> PartGeometry:
    """Two steel hub flanges bolted face to face (axis z, joint plane z = 0), 4 M8 bolts."""
    flange_r, flange_t, edge_chamfer = 35.0, 11.0, 1.0  # 70 mm disc, 11 mm thick [mm]
    hub_r, hub_len = 17.5, 14.0  # 35 mm hub
    bore_r = 9.0  # 18 mm bore
    pcd_r, hole_r, bolts = 26.0, 4.5, 4  # bolt pitch circle radius, 9 mm holes, 4 bolts
    shank_r, bolt_af, head_h, nut_h, tail = 4.0, 13.0, 5.5, 6.5, 3.0  # M8 bolt and nut

    z_axis = (0, 0, 1)
    o = (0.0, 0.0, 0.0)
    ring_pos = bolt_ring(bolts, pcd_r, 45.0)
    holes = union([cylinder(z_axis, (x, y, 0), -flange_t - 1, flange_t + 1, hole_r, SEG_SMALL) for x, y, _ in ring_pos])
    discs, hubs = [], []
    for sign in (1.0, -1.0):  # top flange (+z), bottom flange (-z)
        z0, z1 = sorted((0.0, sign * flange_t))
        h0, h1 = sorted((sign * (flange_t - 1.0), sign * (flange_t + hub_len)))
        discs.append(cylinder(z_axis, o, z0, z1, flange_r, SEG, 0.0, edge_chamfer))
        hubs.append(cylinder(z_axis, o, h0, h1, hub_r, SEG, 0.0, 1.0))
    bore = cylinder(z_axis, o, -flange_t - hub_len - 1, flange_t + hub_len + 1, bore_r)
    steel = union(discs + hubs) - bore - holes
    bolt_solids = [
        bolt((x, y), flange_t, -flange_t, shank_r, bolt_af, head_h, nut_h, tail, a - np.pi / 6) for x, y, a in ring_pos
    ]
    bolt_hulls = [
        mf.Manifold.batch_hull(
            [
                hex_prism(z_axis, (x, y, 0), flange_t, flange_t + head_h, bolt_af, a - np.pi / 6),
                hex_prism(z_axis, (x, y, 0), -flange_t - nut_h, -flange_t, bolt_af, a - np.pi / 6),
            ]
        )
        for x, y, a in ring_pos
    ]
    return PartGeometry(
        visual={"steel": steel, "steel_dark": union(bolt_solids)},
        collision=discs + hubs + bolt_hulls,
        grasp_point=(0.0, 0.0, 0.0),  # across both flange rims at the joint plane
        grasp_axis=(0.0, 1.0, 0.0),
        grasp_width=2.0 * flange_r,
    )


BUILDERS = {
    "screwdriver": build_screwdriver,
    "valve": build_valve,
    "tee_valve": build_tee_valve,
    "elbow": build_elbow,
    "six_port_valve": build_six_port_valve,
    "flange_coupling": build_flange_coupling,
}


# ------------------------------------------------------------------------------ output
def _arrays(solid: mf.Manifold) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [mm] and triangle indices of a solid."""
    mesh = solid.to_mesh64()
    return np.asarray(mesh.vert_properties[:, :3], dtype=float), np.asarray(mesh.tri_verts, dtype=np.int64)


def stl_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Binary STL (fixed header, float32, zero attributes) of a triangle mesh."""
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"], rec["v"] = n, tri
    return STL_HEADER + np.uint32(len(tri)).astype("<u4").tobytes() + rec.tobytes()


def _write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, os.replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def quat_to_mat(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Canonical unit quaternion (w, x, y, z) of a rotation matrix (Bar-Itzhack)."""
    k = np.array(
        [
            [m[0, 0] - m[1, 1] - m[2, 2], m[1, 0] + m[0, 1], m[2, 0] + m[0, 2], m[2, 1] - m[1, 2]],
            [m[1, 0] + m[0, 1], m[1, 1] - m[0, 0] - m[2, 2], m[2, 1] + m[1, 2], m[0, 2] - m[2, 0]],
            [m[2, 0] + m[0, 2], m[2, 1] + m[1, 2], m[2, 2] - m[0, 0] - m[1, 1], m[1, 0] - m[0, 1]],
            [m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], m[0, 0] + m[1, 1] + m[2, 2]],
        ]
    )
    vals, vecs = np.linalg.eigh(k / 3.0)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.where(np.abs([w, x, y, z]) < 1e-12, 0.0, [w, x, y, z])  # drop fp noise
    return q / np.linalg.norm(q) * np.sign(q[np.nonzero(q)[0][0]]) + 0.0  # first non-zero > 0


def _num(x: float, digits: int = 6) -> str:
    """Fixed-point number with trailing zeros stripped (deterministic text)."""
    s = f"{round(float(x), digits) + 0.0:.{digits}f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


def _vec(v, digits: int = 6) -> str:
    return " ".join(_num(x, digits) for x in v)


def _sig(x: float, digits: int = 8) -> float:
    """Round to ``digits`` significant digits."""
    return float(f"{float(x):.{digits - 1}e}") + 0.0


def _mjcf(
    name: str,
    materials: list[str],
    n_collision: int,
    mass: float,
    com: np.ndarray,
    inertia: np.ndarray,
    grasp_pos: np.ndarray,
    grasp_quat: np.ndarray,
) -> str:
    """Standalone MJCF text of one part (meshes referenced relative to ``meshes/``)."""
    full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    lines = [
        "<!-- Generated by twin.scene.partgen: do not edit; regenerate with python -m twin.scene.partgen. -->",
        f'<mujoco model="{name}">',
        '  <compiler angle="radian" meshdir="meshes"/>',
        "  <!-- Collision: convex pieces, condim 4 (torsional friction for grasps), stiff contacts",
        "       (solref timeconst 5 ms = 2.5 steps of 2 ms) so that parts stacked on one another sink < 1 mm. -->",
        "  <default>",
        f'    <default class="{name}">',
        '      <default class="visual">',
        '        <geom type="mesh" group="2" contype="0" conaffinity="0" density="0"/>',
        "      </default>",
        '      <default class="collision">',
        '        <geom type="mesh" group="3" condim="4" friction="1 0.01 0.001" solref="0.005 1" density="0"/>',
        "      </default>",
        "    </default>",
        "  </default>",
        "  <asset>",
    ]
    for mat in materials:
        m = MATERIALS[mat]
        lines.append(
            f'    <material name="{name}_{mat}" rgba="{_vec(m.rgba, 3)}" '
            f'specular="{_num(m.specular, 3)}" shininess="{_num(m.shininess, 3)}" '
            f'reflectance="{_num(m.reflectance, 3)}"/>'
        )
    meshes = [f"{name}_visual_{mat}" for mat in materials]
    meshes += [f"{name}_collision_{k}" for k in range(n_collision)]
    lines += [f'    <mesh name="{m}" file="{m}.stl"/>' for m in meshes]
    lines += [
        "  </asset>",
        "  <worldbody>",
        f'    <body name="{name}" childclass="{name}">',
        f'      <inertial pos="{_vec(com)}" mass="{_num(mass)}" '
        f'fullinertia="{" ".join(f"{_sig(v):.8g}" for v in full)}"/>',
    ]
    lines += [
        f'      <geom name="{name}_visual_{mat}" class="visual" mesh="{name}_visual_{mat}" material="{name}_{mat}"/>'
        for mat in materials
    ]
    lines += [
        f'      <geom name="{name}_collision_{k}" class="collision" mesh="{name}_collision_{k}"/>'
        for k in range(n_collision)
    ]
    lines += [
        f'      <site name="grasp" type="sphere" size="0.004" group="4" rgba="0.1 0.9 0.2 0.6" '
        f'pos="{_vec(grasp_pos)}" quat="{_vec(grasp_quat)}"/>',
        "    </body>",
        "  </worldbody>",
        "</mujoco>",
        "",
    ]
    return "\n".join(lines)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def generator_versions() -> dict[str, str]:
    """Versions of the geometry libraries that shape the output bytes (pinned in the `assets` extra)."""
    return {p: importlib.metadata.version(p) for p in ("manifold3d", "trimesh")}


def export_part(name: str, geom: PartGeometry, out: Path) -> dict:
    """Write the meshes and MJCF of one part under ``out``; return its manifest entry."""
    visual = {mat: _arrays(solid) for mat, solid in sorted(geom.visual.items())}
    allv = np.vstack([v for v, _ in visual.values()])
    centre = (allv.min(0) + allv.max(0)) / 2.0  # part frame origin [mm, modelling frame]

    def to_part(v: np.ndarray) -> np.ndarray:
        return np.round((v - centre) * MM, 6) + 0.0

    meshes = {mat: trimesh.Trimesh(to_part(v), f, process=False) for mat, (v, f) in visual.items()}
    hulls = [trimesh.Trimesh(to_part(v), f, process=False) for v, f in (_arrays(c.hull()) for c in geom.collision)]
    for k, h in enumerate(hulls):
        _require(len(h.vertices) < 200, f"{name} collision piece {k} has {len(h.vertices)} vertices")
    for mat, mesh in meshes.items():
        _require(mesh.is_watertight and len(mesh.faces) <= 6000, f"{name} {mat} mesh is open or too big")

    # Mass properties: exact volume x density per material, combined about the total COM.
    props = []
    for mat, mesh in meshes.items():
        mesh.density = MATERIALS[mat].density
        props.append((mesh.mass, np.asarray(mesh.center_mass), np.asarray(mesh.moment_inertia)))
    mass = sum(m for m, _, _ in props)
    com = sum(m * c for m, c, _ in props) / mass
    inertia = sum(i + m * (np.dot(c - com, c - com) * np.eye(3) - np.outer(c - com, c - com)) for m, c, i in props)
    inertia = np.where(np.abs(inertia) < 1e-9 * np.trace(inertia), 0.0, inertia)  # fp noise

    verts = np.vstack([m.vertices for m in meshes.values()])
    rest_rot = quat_to_mat(geom.rest_quat)
    rest_height = -float((verts @ rest_rot.T)[:, 2].min())
    grasp_pos = (np.asarray(geom.grasp_point) - centre) * MM
    z_tcp = rest_rot.T @ np.array([0.0, 0.0, -1.0])  # straight down at rest, in part frame
    y_tcp = np.asarray(geom.grasp_axis, dtype=float)
    y_tcp = y_tcp - np.dot(y_tcp, z_tcp) * z_tcp
    y_tcp /= np.linalg.norm(y_tcp)
    grasp_quat = mat_to_quat(np.column_stack([np.cross(y_tcp, z_tcp), y_tcp, z_tcp]))
    _require((rest_rot @ grasp_pos)[2] + rest_height >= 0.012, f"{name}: grasp pads would hit the table")

    materials = list(meshes)
    for mat, mesh in meshes.items():
        _write(out / "meshes" / f"{name}_visual_{mat}.stl", stl_bytes(mesh))
    for k, h in enumerate(hulls):
        _write(out / "meshes" / f"{name}_collision_{k}.stl", stl_bytes(h))
    _write(out / f"{name}.xml", _mjcf(name, materials, len(hulls), mass, com, inertia, grasp_pos, grasp_quat).encode())
    entry = {
        "bounding_radius": float(np.linalg.norm(verts, axis=1).max()),
        "collision_pieces": len(hulls),
        "com": [float(x) for x in com],
        "generator": generator_versions(),
        "grasp_pos": [float(x) for x in grasp_pos],
        "grasp_quat": [float(x) for x in grasp_quat],
        "grasp_width": geom.grasp_width * MM,
        "inertia_diag": [_sig(x) for x in np.linalg.eigvalsh(inertia)],
        "mass": float(mass),
        "materials": [f"{name}_{mat}" for mat in materials],
        "rest_height": rest_height,
        "rest_quat": [float(x) for x in geom.rest_quat],
        "size": [float(x) for x in verts.max(0) - verts.min(0)],
        "triangles": int(sum(len(m.faces) for m in meshes.values())),
    }
    return _rounded(entry)


def _rounded(obj):
    """Round every float in a JSON-able object to 1e-6 (inertia is pre-rounded, kept)."""
    if isinstance(obj, dict):
        return {k: (v if k == "inertia_diag" else _rounded(v)) for k, v in sorted(obj.items())}
    if isinstance(obj, list):
        return [_rounded(v) for v in obj]
    if isinstance(obj, float):
        return round(obj, 6) + 0.0
    return obj


def generate(out: Path = DEFAULT_OUT) -> dict:
    """Build all parts of PART_CLASSES into ``out``; remove stale part meshes; return manifest."""
    out = Path(out)
    manifest = {name: export_part(name, BUILDERS[name](), out) for name in PART_CLASSES}
    written = {f"{n}_visual_{m.split(n + '_', 1)[1]}.stl" for n, e in manifest.items() for m in e["materials"]}
    written |= {f"{n}_collision_{k}.stl" for n, e in manifest.items() for k in range(e["collision_pieces"])}
    for stale in sorted((out / "meshes").glob("*.stl")):
        if stale.name not in written and stale.name.startswith(PART_CLASSES):
            stale.unlink()
    _write(out / "parts.json", (json.dumps(manifest, indent=2) + "\n").encode())
    return manifest


def main(argv: list[str] | None = None) -> None:
    """Command line entry point: ``python -m twin.scene.partgen [--out DIR]``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    args = parser.parse_args(argv)
    manifest = generate(args.out)
    for name, e in manifest.items():
        size = "x".join(f"{s * 1000:.0f}" for s in e["size"])
        print(
            f"{name:16s} {e['mass']:.3f} kg  {size} mm  {e['collision_pieces']} pieces  "
            f"{e['triangles']} tris  grasp {e['grasp_width'] * 1000:.0f} mm"
        )


if __name__ == "__main__":
    main()
