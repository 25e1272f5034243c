"""``twin dataset`` (generate or resume; ``--bop`` also exports BOP), ``twin dataset stats DIR``,
``twin dataset merge`` and ``twin dataset bop DIR``."""

from __future__ import annotations

import argparse
from pathlib import Path

from twin.cli.args import (
    CLASSES_HELP,
    add_executor_flags,
    add_parts_dir_flag,
    add_progress_flag,
    check_class_names,
    executor_from_args,
    random_seed,
    show_progress,
    whole_number,
)
from twin.errors import ConfigError
from twin.scene.randomize import RANDOMIZERS


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def cmd_generate(args: argparse.Namespace) -> dict:
    from twin.data.config import DatasetConfig, parse_shard, parse_split
    from twin.data.generate import generate_dataset
    from twin.scene.randomize import RandomizationConfig

    if args.out is None:
        raise ConfigError("give the output folder with --out DIR")
    if args.num is None:
        raise ConfigError("give the number of images with --num N (N >= 1)")
    randomization = RandomizationConfig(
        min_parts=min(args.min_parts, args.max_parts), max_parts=args.max_parts, max_distractors=args.max_distractors
    ).without(args.no_randomize or [])
    config = DatasetConfig(
        num=args.num,
        seed=args.seed,
        split=parse_split(args.split),
        classes=tuple(check_class_names(args.classes) or ()),
        views_per_scene=args.views_per_scene,
        min_visible_fraction=args.min_visible,
        min_pixels=args.min_pixels,
        min_box_side=args.min_box_side,
        depth=args.depth or args.bop,  # --bop implies --depth --masks: BOP needs both
        masks=args.masks or args.bop,
        image_format=args.image_format,
        randomization=randomization,
    )
    shard = parse_shard(args.shard) if args.shard else None
    if args.bop and shard:
        raise ConfigError("--bop exports a whole dataset, not a shard; merge the shards, then 'twin dataset bop DIR'")
    from twin.executor import default_workers

    workers = args.workers if args.workers is not None else default_workers()
    with executor_from_args(args, workers) as executor:
        summary = generate_dataset(args.out, config, shard=shard, progress=show_progress(args), executor=executor)
    if args.bop and summary["complete"]:
        from twin.data.bop import export_bop

        summary["bop"] = export_bop(args.out, Path(args.out) / "bop", progress=show_progress(args))
    if args.rerun and summary["complete"]:
        from twin.viz.dataset import log_dataset_sample

        summary["rerun"] = log_dataset_sample(args.out, args.rerun, count=args.rerun_count, seed=args.seed)
    return summary


#: The files `twin dataset stats` writes into its --out folder (twin.data.stats); the folder is replaced whole.
STATS_FILES = ("stats.json", "class_counts.png", "box_sizes.png", "box_centres.png", "visibility.png")


def cmd_stats(args: argparse.Namespace) -> dict:
    """Statistics and plots, staged beside the stats folder and swapped in (never a mix of two runs)."""
    from twin.data.layout import MANIFEST
    from twin.data.stats import dataset_stats
    from twin.fileio import StagedFolder, output_names

    if not (Path(args.dir) / MANIFEST).is_file():  # first: staging would create the folders above --out
        raise ConfigError(
            f"{args.dir} is not a twin dataset folder (no {MANIFEST}); give the folder 'twin dataset' wrote"
        )
    out = args.out if args.out is not None else Path(args.dir) / "stats"
    with StagedFolder(out, expected=output_names(out, STATS_FILES, args.json)) as staged:
        summary = dataset_stats(args.dir, out=staged.staging)
    summary["files"] = [str(staged.published(Path(f))) for f in summary["files"]]
    return summary


def cmd_merge(args: argparse.Namespace) -> dict:
    from twin.data.merge import merge_shards

    return merge_shards(args.shards, args.out)


def cmd_bop(args: argparse.Namespace) -> dict:
    from twin.data.bop import export_bop

    out = args.out if args.out is not None else Path(args.dir) / "bop"
    return export_bop(args.dir, out, progress=show_progress(args))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``twin dataset`` and its ``stats``, ``merge`` and ``bop`` subcommands."""
    p = subparsers.add_parser(
        "dataset",
        help="generate a synthetic detection dataset (YOLO + data.yaml + COCO + poses); stats; merge shards",
        description="Generate (or resume) a synthetic detection dataset of the simulated cell: randomised scenes "
        "rendered by MuJoCo, boxes from the renderer's instance segmentation, YOLO labels, data.yaml "
        "(ultralytics), COCO json and per-image pose ground truth, split train:val:test by seed. Re-running the "
        "same command resumes; 'twin dataset stats DIR' plots statistics; 'twin dataset merge' joins shards.",
    )
    p.add_argument("--out", type=Path, help="output folder (new, empty, or this dataset to resume)")
    p.add_argument("--num", type=whole_number, help="number of images (>= 1)")
    p.add_argument("--seed", type=random_seed, default=0, help="random seed (integer in [0, 2**32-1], default 0)")
    p.add_argument("--split", default="4:1:1", help="train:val:test ratio (default 4:1:1)")
    p.add_argument("--classes", nargs="+", metavar="CLASS", help=CLASSES_HELP)
    add_parts_dir_flag(p)
    p.add_argument("--workers", type=whole_number, help="renderer processes (default: all cores)")
    add_executor_flags(p, "scenes")
    p.add_argument("--shard", metavar="I/N", help="make only shard I of N (0-based); merge shards with 'merge'")
    p.add_argument("--views-per-scene", type=whole_number, default=4, help="images per settled pile (default 4)")
    p.add_argument("--max-parts", type=whole_number, default=15, help="most parts in an image (default 15)")
    p.add_argument("--min-parts", type=whole_number, default=1, help="fewest parts in a non-empty image (default 1)")
    p.add_argument(
        "--max-distractors", type=whole_number, default=4, help="most distractor objects in an image (default 4)"
    )
    p.add_argument(
        "--min-visible", type=_float, default=0.15, help="label instances at least this visible (default 0.15)"
    )
    p.add_argument("--min-pixels", type=whole_number, default=20, help="label instances with at least this many pixels")
    p.add_argument(
        "--min-box-side", type=whole_number, default=3, help="label instances whose box sides are >= this [px]"
    )
    p.add_argument(
        "--no-randomize",
        nargs="+",
        metavar="NAME",
        choices=RANDOMIZERS,
        help=f"switch randomisers off: {', '.join(RANDOMIZERS)}",
    )
    p.add_argument("--depth", action="store_true", help="also write 16-bit depth PNGs [mm]")
    p.add_argument(
        "--image-format", choices=("png", "jpg"), default="png", help="png (lossless, default) or jpg (fast, small)"
    )
    p.add_argument("--masks", action="store_true", help="also write 16-bit instance masks (instance index + 1)")
    p.add_argument("--bop", action="store_true", help="then export DIR/bop in the BOP format (implies --depth --masks)")
    p.add_argument("--rerun", type=Path, metavar="FILE", help="log a sample of images with their boxes to an .rrd")
    p.add_argument("--rerun-count", type=whole_number, default=16, help="images in the rerun sample (default 16)")
    add_progress_flag(p)
    p.add_argument("--json", type=Path, metavar="FILE", help="write the summary here (- : stdout)")
    p.set_defaults(func=cmd_generate)
    sub = p.add_subparsers(dest="dataset_command", metavar="{stats,merge,bop}")

    s = sub.add_parser("stats", help="class counts, box sizes and centres as JSON and PNG plots")
    s.add_argument("dir", type=Path, help="dataset folder")
    s.add_argument("--out", type=Path, help="folder for stats.json and the plots (default DIR/stats)")
    s.add_argument("--json", type=Path, metavar="FILE", help="also write the summary here (- : stdout)")
    s.set_defaults(func=cmd_stats)

    m = sub.add_parser("merge", help="merge shard folders (--shard I/N runs) into one dataset")
    m.add_argument("shards", type=Path, nargs="+", help="shard folders of one dataset")
    m.add_argument("--out", type=Path, required=True, help="merged dataset folder (new or a partial merge)")
    m.add_argument("--json", type=Path, metavar="FILE", help="also write the summary here (- : stdout)")
    m.set_defaults(func=cmd_merge)

    b = sub.add_parser("bop", help="export a dataset made with --depth --masks in the BOP format (6D poses, models)")
    b.add_argument("dir", type=Path, help="dataset folder")
    b.add_argument("--out", type=Path, help="BOP dataset folder (default DIR/bop): new, empty or an earlier export")
    add_progress_flag(b)
    b.add_argument("--json", type=Path, metavar="FILE", help="also write the summary here (- : stdout)")
    b.set_defaults(func=cmd_bop)
