"""Local pool against Ray on this machine: dataset images/s and sorting episodes/min, and what one task costs.

The same dataset (``--num`` images, seed 11) and the same episodes (``--episodes`` seeds from 50000, 6-12 parts)
run on the local executor and on a Ray started here with the same number of CPUs, interleaved (local, Ray,
local, Ray for ``--repeats`` rounds) so that the ratio sees the same machine load; the figures are medians
over the rounds, end to end (worker start-up included: a user pays it). Ray's overhead on one machine is
the local rate over Ray's.

The per-task cost sizes a cluster: one dataset scene (in this process, one worker) split into its settle
(the drop and physics), its renders (``views_per_scene`` labelled views) and the files' writing, and one
episode's wall time; a node of C cores makes about C / cost tasks per second.

Run: ``python benchmarks/bench_executor.py [--num 96] [--episodes 6] [--workers 2] [--repeats 2] [--no-record]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import record  # noqa: E402

from twin.data.config import DatasetConfig  # noqa: E402
from twin.data.generate import generate_dataset  # noqa: E402
from twin.executor import LocalExecutor, RayExecutor  # noqa: E402


def dataset_rate(config: DatasetConfig, executor) -> float:
    """Images per second, end to end, of ``config`` generated on ``executor`` into a fresh folder."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = generate_dataset(Path(tmp) / "ds", config, progress=False, executor=executor)
        assert summary["complete"], summary
        return config.num / (time.perf_counter() - t0)


def episode_rate(jobs, executor) -> tuple[float, list[float]]:
    """Episodes per minute, end to end, and each episode's wall time [s] on its worker."""
    from twin.cell.campaign import run_campaign

    t0 = time.perf_counter()
    campaign = run_campaign(jobs, executor)
    assert not campaign.crashed, campaign.crashed
    return len(jobs) / (time.perf_counter() - t0) * 60, [r.wall_s for r in campaign.results]


def scene_cost(config: DatasetConfig, scenes: int) -> dict:
    """Median seconds per scene of settle, render (all its views) and write, in this process."""
    from twin.data.layout import prepare_folder, write_image
    from twin.data.render import DatasetRenderer

    renderer = DatasetRenderer(config)
    parts: dict[str, list[float]] = {"settle_s": [], "render_s": [], "write_s": []}
    v = config.views_per_scene
    try:
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp) / "ds"
            prepare_folder(root, config, None)
            for scene in range(scenes):
                t0 = time.perf_counter()
                layout = renderer.layout_scene(scene)
                t1 = time.perf_counter()
                images = [renderer._render_view(layout, k, scene * v + k) for k in range(v)]
                t2 = time.perf_counter()
                for image in images:
                    write_image(root, "train", image, masks=config.masks, image_format=config.image_format)
                t3 = time.perf_counter()
                parts["settle_s"].append(t1 - t0)
                parts["render_s"].append(t2 - t1)
                parts["write_s"].append(t3 - t2)
    finally:
        renderer.close()
    return {k: round(statistics.median(x), 3) for k, x in parts.items()} | {"views_per_scene": v}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num", type=int, default=96, help="images per dataset run")
    ap.add_argument("--episodes", type=int, default=6, help="episodes per campaign run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2, help="interleaved rounds of local and Ray")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args()

    import ray

    from twin.calib.simulated import calibrate_handeye_sim
    from twin.calib.store import save_calibration
    from twin.cell.campaign import EpisodeJob

    config = DatasetConfig(num=args.num, seed=11)
    cost = scene_cost(config, scenes=4)
    from twin.executor import worker_env

    env = worker_env(("MUJOCO_GL", "TWIN_PARTS_DIR", "PYTHONPATH"))  # Ray's workers run this checkout too
    ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
    rates: dict[str, dict[str, list[float]]] = {"local": {"img": [], "ep": []}, "ray": {"img": [], "ep": []}}
    episode_walls: list[float] = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            calibration = Path(tmp) / "calibration.json"
            cal, *_ = calibrate_handeye_sim(seed=0)
            save_calibration(calibration, cal)
            jobs = [EpisodeJob(s, str(calibration)) for s in range(50000, 50000 + args.episodes)]
            for _ in range(args.repeats):
                for name, ex in (("local", LocalExecutor(args.workers)), ("ray", RayExecutor(args.workers))):
                    rates[name]["img"].append(dataset_rate(config, ex))
                    per_min, walls = episode_rate(jobs, ex)
                    rates[name]["ep"].append(per_min)
                    episode_walls += walls
    finally:
        ray.shutdown()
    med = {n: {k: statistics.median(v) for k, v in r.items()} for n, r in rates.items()}
    result = {
        "workers": args.workers,
        "images": args.num,
        "episodes": args.episodes,
        "repeats": args.repeats,
        "local_images_per_s": round(med["local"]["img"], 2),
        "ray_images_per_s": round(med["ray"]["img"], 2),
        "ray_overhead_images": round(med["local"]["img"] / med["ray"]["img"], 3),
        "local_episodes_per_min": round(med["local"]["ep"], 2),
        "ray_episodes_per_min": round(med["ray"]["ep"], 2),
        "ray_overhead_episodes": round(med["local"]["ep"] / med["ray"]["ep"], 3),
        "scene_cost": cost,
        "episode_wall_s_median": round(statistics.median(episode_walls), 1),
        "rounds": rates,
    }
    c = cost
    line = (
        f"{args.workers} workers, {args.num} images x {args.repeats} rounds: local {result['local_images_per_s']} "
        f"img/s, Ray (started here) {result['ray_images_per_s']} img/s (local/Ray x{result['ray_overhead_images']}); "
        f"{args.episodes} episodes (6-12 parts): local {result['local_episodes_per_min']} episodes/min, Ray "
        f"{result['ray_episodes_per_min']} (x{result['ray_overhead_episodes']}); one scene of {c['views_per_scene']} "
        f"views: settle {c['settle_s']} s, render {c['render_s']} s, write {c['write_s']} s (one process); one "
        f"episode {result['episode_wall_s_median']} s wall (median, {args.workers} workers sharing the cores)"
    )
    if args.no_record:
        import json

        print(json.dumps(result, indent=2))
    else:
        record("bench_executor", result, line)


if __name__ == "__main__":
    main()
