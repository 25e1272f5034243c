"""``twin scene``: build the cell, settle parts, render one labelled RGB-D frame and write it."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from twin.cli.args import CLASSES_HELP, add_parts_dir_flag, check_class_names, int_at_least, random_seed
from twin.scene.catalog import part_classes

#: The files `twin scene` writes into --out (twin.scene.snapshot.write_snapshot); the folder is replaced whole.
SCENE_FILES = ("rgb.png", "depth.png", "segmentation.png", "camera.json", "parts.json")


def cmd_scene(args: argparse.Namespace) -> dict:
    """Build the cell, drop and settle parts, render one labelled RGB-D frame and write it."""
    from twin.fileio import check_output_folder, output_names
    from twin.scene.classes import draw_classes
    from twin.scene.snapshot import write_snapshot
    from twin.seeds import rng_for
    from twin.sim.camera import SimCamera
    from twin.sim.cell import SimCell
    from twin.sim.depth_noise import DepthNoise

    # Before the work: a folder that could not be replaced would otherwise fail only after it.
    check_output_folder(args.out, output_names(args.out, SCENE_FILES, args.rerun, args.json))
    t0 = time.perf_counter()
    # the seed's root stream (twin.seeds) draws the classes, SimCell.build the drop poses and the capture the
    # depth noise, each from a fresh generator of it: kept so, for the scenes made so far
    classes = draw_classes(args.parts, check_class_names(args.classes) or part_classes(), rng_for(args.seed))
    sim = SimCell.build(classes, seed=args.seed)
    t_build = time.perf_counter() - t0
    settle_time = float(sim.data.time)
    with SimCamera(sim, depth_noise=DepthNoise() if args.depth_noise else None) as cam:
        t1 = time.perf_counter()
        frame = cam.capture(rng=rng_for(args.seed))
        t_render = time.perf_counter() - t1
        T_base_camera = cam.T_base_camera
    files = write_snapshot(args.out, frame, T_base_camera, classes, sim.part_poses())
    if args.rerun or args.viewer:
        from twin.viz import CellLogger, start_recording

        rec = start_recording("twin_scene", path=args.rerun, spawn=args.viewer)
        logger = CellLogger(sim, rec)
        logger.log_state()
        logger.log_frame(frame, T_base_camera)
        rec.flush()
    return {
        "command": "scene",
        "seed": args.seed,
        "parts": [{"instance": i, "class": c} for i, c in enumerate(classes)],
        "settle_sim_time_s": round(settle_time, 4),
        "max_penetration_mm": round(sim.max_part_penetration() * 1000, 4),
        "build_and_settle_s": round(t_build, 4),
        "render_s": round(t_render, 4),
        "out": str(args.out),
        "files": [str(f) for f in files] + ([str(args.rerun)] if args.rerun else []),
    }


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``twin scene``."""
    p = sub.add_parser(
        "scene",
        help="build the cell, settle parts, render one labelled RGB-D frame",
        description="Build the simulated cell, drop parts on the work area and let them settle, render what the "
        "fixed camera sees, and write rgb.png, depth.png (16-bit mm), segmentation.png (16-bit instance labels), "
        "camera.json and parts.json.",
    )
    p.add_argument("--seed", type=random_seed, default=0, help="random seed (integer in [0, 2**32-1], default 0)")
    p.add_argument("--parts", type=int_at_least(0), default=6, help="number of parts to drop (default 6)")
    p.add_argument("--classes", nargs="+", metavar="CLASS", help=CLASSES_HELP)
    add_parts_dir_flag(p)
    p.add_argument("--out", type=Path, default=Path("out/scene"), help="output folder (default out/scene)")
    p.add_argument("--depth-noise", action="store_true", help="apply the D435 depth noise model")
    p.add_argument("--rerun", type=Path, metavar="FILE", help="also log the cell and the frame to this .rrd file")
    p.add_argument("--viewer", action="store_true", help="also stream to a live rerun viewer")
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    p.set_defaults(func=cmd_scene)
