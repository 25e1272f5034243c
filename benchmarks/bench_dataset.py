"""Dataset generation speed: labelled images per second at 640x480 with 1 and with all workers, and the
ratio to the bare labelled-frame render rate (RGB + depth + segmentation, SimCamera.capture) of the same
scene, measured in the same run.

A generated image costs more than a bare labelled frame: its share of the scene's physics (one settled
pile per ``views_per_scene`` images), the view randomisation (lights, texture upload, materials,
camera), the "rendered alone" passes for the visible fraction, sensor effects, and PNG encoding and
writing of the image, label and ground-truth files.

Throughput is steady state: images after the first one of each run, over the time from the first to
the last (worker start-up of ~1 s per process is reported separately). The machine is shared, so the
load average is recorded too.

Run: ``python benchmarks/bench_dataset.py [--num N] [--no-record]``
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import median_seconds, record  # noqa: E402

from twin.data.config import DatasetConfig  # noqa: E402
from twin.data.generate import default_workers, generate_dataset  # noqa: E402


def run(config: DatasetConfig, workers: int) -> dict:
    """Generate ``config`` into a fresh temporary folder; steady-state and end-to-end rates."""
    stamps: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        c0 = time.process_time()
        generate_dataset(
            Path(tmp) / "ds",
            config,
            workers=workers,
            progress=False,
            on_image=lambda _: stamps.append(time.perf_counter()),
        )
        total = time.perf_counter() - t0
        cpu = time.process_time() - c0
    steady = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    return {
        "workers": workers,
        "images": len(stamps),
        "images_per_s": round(steady, 2),
        "end_to_end_images_per_s": round(len(stamps) / total, 2),
        "startup_s": round(stamps[0] - t0, 2),
        "parent_cpu_s_per_image": round(cpu / len(stamps), 4) if workers == 1 else None,
    }


def bare_frame_rate(config: DatasetConfig, scenes: int = 8, frames: int = 10) -> dict:
    """Bare labelled frames per second (SimCamera.capture: RGB + depth + segmentation) of the dataset's
    first ``scenes`` scenes, each under its first view's randomisation: the same scenes the runs render."""
    import numpy as np

    from twin.data.render import DatasetRenderer, view_rng

    renderer = DatasetRenderer(config)
    times, parts = [], []
    try:
        for scene in range(scenes):
            layout = renderer.layout_scene(scene)
            renderer.randomizer.apply_view(view_rng(config.seed, scene, 0))
            renderer.camera.capture()  # warm-up after the texture upload
            times.append(median_seconds(renderer.camera.capture, frames))
            parts.append(len(layout["classes"]))
    finally:
        renderer.close()
    return {"bare_labelled_fps": round(1 / float(np.mean(times)), 1), "mean_parts": round(float(np.mean(parts)), 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--num", type=int, default=160, help="images per measurement (default 160)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-format", choices=("png", "jpg"), default="png")
    parser.add_argument("--no-record", action="store_true", help="print JSON only, do not touch RESULTS.md")
    args = parser.parse_args()

    config = DatasetConfig(num=args.num, seed=args.seed, image_format=args.image_format)
    load_before = os.getloadavg()[0]
    all_workers = default_workers()
    bare = bare_frame_rate(config)
    one = run(config, 1)
    many = run(config, all_workers) if all_workers > 1 else one
    bare_after = bare_frame_rate(config)
    bare_fps = (bare["bare_labelled_fps"] + bare_after["bare_labelled_fps"]) / 2  # before and after: fair to both
    result = {
        "resolution": [640, 480],
        "views_per_scene": config.views_per_scene,
        "max_parts": config.randomization.max_parts,
        "bare_labelled_fps": round(bare_fps, 1),
        "bare_scenes_mean_parts": bare["mean_parts"],
        "one_worker": one,
        "all_workers": many,
        "image_format": args.image_format,
        # CPU seconds per image of the 1-worker run (all its threads): what the cores could sustain idle
        "cpu_bound_images_per_s_on_2_idle_cores": round(2 / one["parent_cpu_s_per_image"], 1),
        "one_worker_over_bare": round(one["images_per_s"] / bare_fps, 3),
        "all_workers_over_bare": round(many["images_per_s"] / bare_fps, 3),
        "load_average_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "targets": {"all_workers_images_per_s_min": 20},
    }
    summary = (
        f"640x480 {args.image_format}, {args.num} images, {config.views_per_scene} views/scene: "
        f"1 worker {one['images_per_s']} img/s, "
        f"{many['workers']} workers {many['images_per_s']} img/s; "
        f"bare labelled frame {result['bare_labelled_fps']} fps "
        f"(ratios {result['one_worker_over_bare']}, {result['all_workers_over_bare']}); "
        f"CPU-bound estimate on 2 idle cores {result['cpu_bound_images_per_s_on_2_idle_cores']} img/s; "
        f"load avg {result['load_average_before_after']}"
    )
    if args.no_record:
        import json

        print(json.dumps(result, indent=2))
    else:
        record("bench_dataset", result, summary)


if __name__ == "__main__":
    main()
