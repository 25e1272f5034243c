"""Part silhouettes: a part's visual surface (its MuJoCo meshes in the part frame) rasterised at a pose with
the camera's intrinsics, on a canvas larger than the image, so that the share of a part inside the image can
be counted. The dataset's labelling rule uses it (a part mostly outside the frame is as hidden as one
mostly behind others: twin/data/render.py), the BOP export its full masks (twin/data/bop.py).

Units: model vertices in millimetres (BOP's unit, and that of the exported PLY), poses with translations
in metres, pixels with their centres at integer coordinates (OpenCV's convention, that of twin's K).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from twin.assets import asset_path
from twin.errors import AssetError
from twin.geometry import quat_to_mat
from twin.scene.catalog import part_info
from twin.scene.randomize import VISUAL_GROUP  # the part XMLs' "visual" geom class

#: Metres -> millimetres (BOP's unit for models and translations).
MM = 1000.0
#: Triangles with a vertex closer to the camera plane than this [mm] are not rasterised (no valid projection).
NEAR_MM = 1.0
#: Decimals of the model coordinates in the PLY [mm] (1 nm); models_info is computed from the written values.
PLY_DECIMALS = 6


@dataclass(frozen=True)
class PartModel:
    """The visual surface of one part class in its part frame.

    Attributes:
        vertices: (n, 3) float64 [mm], as written to the PLY (rounded to PLY_DECIMALS).
        faces: (m, 3) int64 vertex indices, counter-clockwise seen from outside (MuJoCo's winding).
        normals: (n, 3) unit vertex normals (angle-weighted face normals, as BOP's MeshLab models).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray


@functools.cache
def part_model(cls: str) -> PartModel:
    """The part's visual meshes as MuJoCo compiles them, in the body (= part) frame.

    MuJoCo re-centres every mesh on its own centroid and principal axes and puts the inverse offset into
    the geom's pos/quat; applying those gives the surface where the renderer draws it relative to the
    body, whose pose is T_base_part.

    Raises:
        AssetError: The part XML does not compile, or its visual geoms are not meshes.
    """
    import mujoco

    path = part_info(cls).mjcf or asset_path(f"parts/{cls}.xml")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with a parser message
        raise AssetError(f"cannot load part model {path}: {exc}") from exc
    body = model.body(cls).id
    geoms = np.flatnonzero((model.geom_bodyid == body) & (model.geom_group == VISUAL_GROUP))
    if geoms.size == 0 or np.any(model.geom_type[geoms] != mujoco.mjtGeom.mjGEOM_MESH):
        raise AssetError(f"part model {path} needs mesh geoms in group {VISUAL_GROUP} (its visual surface)")
    vertices, faces, count = [], [], 0
    for g in geoms:
        mesh = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        local = model.mesh_vert[v0 : v0 + nv].astype(np.float64)
        vertices.append(local @ quat_to_mat(model.geom_quat[g]).T + model.geom_pos[g])
        faces.append(model.mesh_face[f0 : f0 + nf].astype(np.int64) + count)
        count += nv
    v = np.round(np.concatenate(vertices) * MM, PLY_DECIMALS)
    f = np.concatenate(faces)
    return PartModel(vertices=v, faces=f, normals=vertex_normals(v, f))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals: face normals summed with the face's corner angle at the vertex as weight."""
    tri = vertices[faces]  # (m, 3 corners, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    out = np.zeros_like(vertices)
    for k in range(3):
        a = tri[:, (k + 1) % 3] - tri[:, k]
        b = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        np.add.at(out, faces[:, k], n * np.arccos(np.clip(cos, -1.0, 1.0))[:, None])
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def rasterize(uv: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width) bool: pixels whose centre lies in at least one triangle ``uv[faces]``.

    Pixel (x, y) has its centre at (x, y) (OpenCV's convention, that of twin's K). The silhouette of a
    surface is the union of its projected triangles, so no depth test is needed. Scanline fill: each
    triangle meets pixel row y in one span [x_left, x_right]; spans are summed into a difference image.
    """
    tri = uv[faces]  # (m, 3, 2)
    y0 = np.maximum(np.ceil(tri[..., 1].min(axis=1)), 0).astype(np.int64)
    y1 = np.minimum(np.floor(tri[..., 1].max(axis=1)), height - 1).astype(np.int64)
    rows = np.maximum(y1 - y0 + 1, 0)
    t = np.repeat(np.arange(len(tri)), rows)
    y = (y0[t] + np.arange(int(rows.sum())) - np.repeat(np.cumsum(rows) - rows, rows)).astype(float)
    left, right = np.full(len(t), np.inf), np.full(len(t), -np.inf)
    for k in range(3):  # where each edge crosses the row (both ends of an edge lying on it)
        p, q = tri[t, k], tri[t, (k + 1) % 3]
        lo, hi = np.minimum(p[:, 1], q[:, 1]), np.maximum(p[:, 1], q[:, 1])
        meets = (lo <= y) & (y <= hi)
        flat = meets & (lo == hi)
        slope = meets & ~flat
        x = np.where(slope, p[:, 0] + (y - p[:, 1]) * (q[:, 0] - p[:, 0]) / np.where(slope, q[:, 1] - p[:, 1], 1.0), 0)
        for xs, on in ((x, slope), (p[:, 0], flat), (q[:, 0], flat)):
            left = np.where(on, np.minimum(left, xs), left)
            right = np.where(on, np.maximum(right, xs), right)
    xa = np.maximum(np.ceil(left), 0)
    xb = np.minimum(np.floor(right), width - 1)
    span = xa <= xb
    row, xa, xb = y[span].astype(np.int64), xa[span].astype(np.int64), xb[span].astype(np.int64)
    diff = np.bincount(row * (width + 1) + xa, minlength=height * (width + 1))
    diff -= np.bincount(row * (width + 1) + xb + 1, minlength=height * (width + 1))
    return np.cumsum(diff.reshape(height, width + 1), axis=1)[:, :width] > 0


@dataclass(frozen=True)
class Silhouette:
    """The full silhouette of an instance on BOP's enlarged canvas (3 W x 3 H, the image in its middle).

    Attributes:
        mask: bool mask of the silhouette's box on that canvas.
        x0: Image column of ``mask[:, 0]`` (negative left of the image).
        y0: Image row of ``mask[0]``.
    """

    mask: np.ndarray
    x0: int
    y0: int

    def in_image(self, width: int, height: int) -> np.ndarray:
        """The part inside the image, as a (height, width) bool mask."""
        out = np.zeros((height, width), bool)
        h, w = self.mask.shape
        ax, ay = max(self.x0, 0), max(self.y0, 0)
        bx, by = min(self.x0 + w, width), min(self.y0 + h, height)
        if ax < bx and ay < by:
            out[ay:by, ax:bx] = self.mask[ay - self.y0 : by - self.y0, ax - self.x0 : bx - self.x0]
        return out


def silhouette(model: PartModel, K: np.ndarray, T_camera_part: np.ndarray, width: int, height: int) -> Silhouette:
    """Rasterise ``model`` at pose ``T_camera_part`` (translation [m]) with intrinsics ``K`` (canvas as BOP's
    calc_gt_info: the image grown by its own size on every side)."""
    pts = model.vertices @ T_camera_part[:3, :3].T + T_camera_part[:3, 3] * MM
    front = pts[:, 2] > NEAR_MM
    faces = model.faces[front[model.faces].all(axis=1)]
    z = np.where(front, pts[:, 2], 1.0)
    uv = (pts @ K.T)[:, :2] / z[:, None]
    used = np.unique(faces)
    if used.size == 0:
        return Silhouette(np.zeros((0, 0), bool), 0, 0)
    # Work on the box of the projection, clipped to the canvas [-W, 2W) x [-H, 2H).
    x0 = int(max(np.floor(uv[used, 0].min()), -width))
    y0 = int(max(np.floor(uv[used, 1].min()), -height))
    x1 = int(min(np.ceil(uv[used, 0].max()), 2 * width - 1))
    y1 = int(min(np.ceil(uv[used, 1].max()), 2 * height - 1))
    if x1 < x0 or y1 < y0:
        return Silhouette(np.zeros((0, 0), bool), 0, 0)
    mask = rasterize(uv - [x0, y0], faces, x1 - x0 + 1, y1 - y0 + 1)
    return Silhouette(mask, x0, y0)
