"""``twin parts add`` on a big mesh: wall time of each step, target under a minute for 200k triangles.

The default mesh is made here, so the benchmark needs no download: a 60 mm ring (torus) with 24 bumps around
its tube, 200 000 triangles, watertight. ``--mesh FILE`` times any other mesh (for example a CAD export).

    python benchmarks/bench_parts.py [--mesh FILE] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from common import record  # noqa: E402

from twin.parts.add import AddOptions, add_part  # noqa: E402

TARGET_S = 60.0


def bumpy_ring(triangles: int = 200_000) -> trimesh.Trimesh:
    """A watertight ring [m] of 2 * major * minor triangles, its tube's radius rippled (a concave shape)."""
    major, minor = 500, triangles // 1000
    ring = trimesh.creation.torus(major_radius=0.024, minor_radius=0.008, major_sections=major, minor_sections=minor)
    v = ring.vertices
    phi = np.arctan2(v[:, 1], v[:, 0])
    centre = np.column_stack([0.024 * np.cos(phi), 0.024 * np.sin(phi), np.zeros(len(v))])
    radial = v - centre
    scale = 1.0 + 0.25 * np.sin(24 * phi)
    ring.vertices = centre + radial * scale[:, None]
    return ring


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", type=Path, help="mesh to add (default: the 200k-triangle bumpy ring)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.mesh is None:
            mesh_path = Path(tmp) / "bumpy_ring.stl"
            bumpy_ring().export(str(mesh_path))
            label = "bumpy ring (generated)"
        else:
            mesh_path, label = args.mesh, args.mesh.name
        runs = []
        for k in range(args.repeats):
            report = add_part(mesh_path, "bench_part", AddOptions(force=k > 0), Path(tmp) / "parts")
            runs.append(report)
        totals = [sum(r.seconds.values()) for r in runs]
        median = statistics.median(totals)
        steps = {s: round(statistics.median(r.seconds[s] for r in runs), 3) for s in runs[0].seconds}
        last = runs[-1]
        result = {
            "mesh": label,
            "triangles_in": last.triangles_in,
            "triangles_visual": last.triangles_visual,
            "collision": {"method": last.collision_method, "pieces": last.collision_pieces},
            "repeats": args.repeats,
            "total_s_median": round(median, 2),
            "total_s_all": [round(t, 2) for t in totals],
            "steps_s_median": steps,
            "target_s": TARGET_S,
            "target_met": median < TARGET_S,
        }
    slowest = max(steps, key=steps.get)
    record(
        "parts_add",
        result,
        f"{label}, {last.triangles_in} triangles: {median:.1f} s median of {args.repeats} (target < {TARGET_S:.0f} s; "
        f"{slowest} {steps[slowest]:.1f} s; {last.collision_pieces} {last.collision_method} pieces)",
    )


if __name__ == "__main__":
    main()
