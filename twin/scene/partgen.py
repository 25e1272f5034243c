"""Deterministic generator of the six industrial parts of the sorting cell.

Each part is modelled parametrically in millimetres with manifold3d (exact, watertight
booleans and convex hulls), measured with trimesh, and written in metres as MuJoCo assets:

* ``meshes/NAME_visual_<material>.stl``: one watertight visual mesh per material,
* ``meshes/NAME_collision_<k>.stl``: convex pieces (< 200 vertices) following the shape,
* ``NAME.xml``: a standalone Menagerie-style MJCF model with one joint-less body ``NAME``,
  an explicit inertial (volume x density of the visual meshes) and a ``grasp`` site,
* ``parts.json``: the manifest, the shipped catalog (mass, inertia, size, rest pose, grasp pose, label,
  grasp rule; the format of every catalog, see twin.scene.catalog).

Frames: every builder works in a *modelling frame* whose z axis points up when the part
rests on a table, so every ``rest_quat`` is the identity; the *part frame* (the ground-truth
pose) is the centre of the axis-aligned bounding box of the visual meshes, same axes.
The grasp is the pose of the gripper TCP (z = approach, straight down at rest; y = finger
closing axis; x = y cross z) in the part frame.

Output is byte-for-byte deterministic: fixed segment counts, vertices rounded to 1e-6 m,
a numpy binary STL writer with a fixed header, rounded JSON, and atomic writes.

The models and the export live in ``twin.scene.parts`` (``materials``, ``solids``, ``builders``,
``rotations``, ``mjcf``, ``export``); this module is the command that writes every part and
the manifest. Run ``python -m twin.scene.partgen [--out DIR]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from twin.scene.catalog import PART_CLASSES
from twin.scene.parts.builders import BUILDERS
from twin.scene.parts.export import export_part, write_atomic

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "assets" / "mjcf" / "parts"

#: Catalog labels of the shipped parts (for reports and viewers).
LABELS: dict[str, str] = {
    "screwdriver": "screwdriver",
    "valve": "valve",
    "tee_valve": "tee valve",
    "elbow": "stainless steel elbow",
    "six_port_valve": "6-port valve",
    "flange_coupling": "flange coupling",
}
#: Widths [m] the grasp planner may close on, where a shape demands it (null: the planner's default):
#: the screwdriver by its handle (not the 6 mm shaft), the elbow across the pipe (not across the L).
GRASP_RULES: dict[str, dict[str, float | None]] = {
    "screwdriver": {"min_width": 0.018, "max_width": None},
    "elbow": {"min_width": None, "max_width": 0.045},
}


def catalog_fields(name: str) -> dict:
    """The catalog fields of a shipped part beside its measured manifest entry."""
    return {
        "label": LABELS[name],
        "mjcf": f"{name}.xml",
        "grasp_rule": GRASP_RULES.get(name, {"min_width": None, "max_width": None}),
    }


def generate(out: Path = DEFAULT_OUT) -> dict:
    """Build all parts of PART_CLASSES into ``out``; remove stale part meshes; return manifest."""
    out = Path(out)
    manifest = {
        name: dict(sorted({**export_part(name, BUILDERS[name](), out), **catalog_fields(name)}.items()))
        for name in PART_CLASSES
    }
    written = {f"{n}_visual_{m.split(n + '_', 1)[1]}.stl" for n, e in manifest.items() for m in e["materials"]}
    written |= {f"{n}_collision_{k}.stl" for n, e in manifest.items() for k in range(e["collision_pieces"])}
    for stale in sorted((out / "meshes").glob("*.stl")):
        if stale.name not in written and stale.name.startswith(PART_CLASSES):
            stale.unlink()
    write_atomic(out / "parts.json", (json.dumps(manifest, indent=2) + "\n").encode())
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
