"""Generate a dataset: plan the scenes, skip finished images (resume), render the rest with one renderer
per worker process, and write the final files when the dataset (or shard) is complete.

Each scene is a task of an executor (twin.executor: a local spawn pool by default, or Ray): a worker
renders whole scenes and writes their files itself, so PNG encoding runs in parallel too; the parent only
counts and shows progress. On Ray the output folder must be one path that every worker sees (a shared
folder); the files are the same bytes whichever executor wrote them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

from twin.data.config import DatasetConfig
from twin.data.layout import (
    check_complete,
    finished_images,
    prepare_folder,
    remove_stale_temporaries,
    write_final_files,
    write_image,
)
from twin.data.splits import assign_splits
from twin.errors import OutputError
from twin.executor import Executor, LocalExecutor, TaskDone, default_workers, worker_env

Task = tuple[int, list[int]]  # (scene, views still to render)


def plan(config: DatasetConfig, done: set[int], shard: tuple[int, int] | None = None) -> list[Task]:
    """The scenes of this shard with the views not yet finished (shard (i, n) takes scenes s % n == i)."""
    i, n = shard or (0, 1)
    tasks = []
    v = config.views_per_scene
    for scene in range(i, config.num_scenes, n):
        views = [k for k in range(v) if scene * v + k < config.num and scene * v + k not in done]
        if views:
            tasks.append((scene, views))
    return tasks


# ---- worker side --------------------------------------------------------------------------------

_worker: dict = {}


def _init_worker(identity: dict, root: str, splits: list[str]) -> None:
    # MUJOCO_GL is set: importing this module ran twin/__init__.py before MuJoCo loads
    from twin.data.render import DatasetRenderer

    if "renderer" in _worker:  # a Ray worker reused for another dataset
        _worker.pop("renderer").close()
    config = DatasetConfig.from_identity(identity)
    _worker.update(renderer=DatasetRenderer(config), root=Path(root), splits=splits, config=config)


def _render_task(task: Task) -> list[tuple[int, int]]:
    """Render and write one scene's missing views; returns (image index, labelled boxes) of each."""
    scene, views = task
    renderer, root, splits = _worker["renderer"], _worker["root"], _worker["splits"]
    first = scene * renderer.config.views_per_scene
    out = []
    for image in renderer.render_scene(scene, views, first):
        write_image(
            root, splits[image.index], image, masks=renderer.config.masks, image_format=renderer.config.image_format
        )
        out.append((image.index, len(image.yolo_lines)))
    return out


# ---- parent side --------------------------------------------------------------------------------


def generate_dataset(
    out: Path,
    config: DatasetConfig,
    *,
    workers: int | None = None,
    shard: tuple[int, int] | None = None,
    progress: bool = True,
    max_scenes: int | None = None,
    on_image: Callable[[int], None] | None = None,
    executor: Executor | None = None,
) -> dict:
    """Write (or resume) the dataset ``config`` into ``out``.

    Args:
        out: Output folder: new, empty, or holding this very dataset (finished images are skipped).
        config: The dataset settings.
        workers: Renderer processes of the local executor (default: all cores); 1 renders in this process.
        shard: (i, n): make only scenes s with s % n == i (merge the shards with twin.data.merge).
        progress: Show a tqdm progress bar on stderr.
        max_scenes: Stop after this many scenes (for benchmarks and tests of interrupted runs).
        on_image: Called with each finished image index (in completion order).
        executor: Where the scenes render (default: a local pool of ``workers``); a scene that fails twice
            raises an OutputError naming it after the rest have finished (re-running resumes).

    Returns:
        A JSON-ready summary: images written and skipped, split counts, boxes, timing.
    """
    if executor is None:  # LocalExecutor checks the number and uses no more processes than scenes
        executor = LocalExecutor(default_workers() if workers is None else workers)
    workers = executor.workers
    out = Path(out)
    prepare_folder(out, config, shard)
    stale = remove_stale_temporaries(out)
    splits = assign_splits(config.num, config.views_per_scene, config.split, config.seed)
    done = finished_images(out)
    tasks = plan(config, done, shard)
    if max_scenes is not None:
        tasks = tasks[:max_scenes]
    total = sum(len(v) for _, v in tasks)
    t0 = time.perf_counter()
    written = boxes = 0
    from tqdm import tqdm

    bar = tqdm(total=total, unit="img", desc="twin dataset", disable=not progress, dynamic_ncols=True)
    failed: list[str] = []
    try:
        for results in _run(tasks, config, out, splits, executor, failed):
            for index, n_boxes in results:
                written += 1
                boxes += n_boxes
                if on_image is not None:
                    on_image(index)
            bar.update(len(results))
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    if failed:
        raise OutputError(
            f"{len(failed)} scene(s) failed twice ({'; '.join(failed[:5])}); the other images are written, re-run the "
            "same command to retry the rest"
        )
    missing = len(check_complete_for_shard(out, config, shard))
    summary = {
        "command": "dataset",
        "out": str(out),
        "num": config.num,
        "seed": config.seed,
        "shard": list(shard) if shard else None,
        "workers": workers,
        "executor": executor.name,
        "images_written": written,
        "images_skipped": len(done) if shard is None else sum(1 for i in done if _in_shard(i, config, shard)),
        "boxes_written": boxes,
        "stale_temporaries_removed": stale,
        "missing": missing,
        "elapsed_s": round(elapsed, 3),
        "images_per_s": round(written / elapsed, 2) if written and elapsed > 0 else None,
        "complete": missing == 0,
    }
    if missing == 0 and shard is None:
        summary["splits"] = write_final_files(out, splits, config.masks)
        summary["data_yaml"] = str(out / "data.yaml")
    return summary


def _in_shard(index: int, config: DatasetConfig, shard: tuple[int, int] | None) -> bool:
    i, n = shard or (0, 1)
    return (index // config.views_per_scene) % n == i


def check_complete_for_shard(out: Path, config: DatasetConfig, shard: tuple[int, int] | None) -> list[int]:
    """Images of this shard (all images when None) not finished yet."""
    return [i for i in check_complete(out, config.num) if _in_shard(i, config, shard)]


def _run(
    tasks: list[Task], config: DatasetConfig, out: Path, splits: list[str], executor: Executor, failed: list[str]
) -> Iterator[list[tuple[int, int]]]:
    """Yield each scene's results as it finishes; a scene that failed twice goes into ``failed``."""
    if not tasks:
        return
    env = worker_env()
    if min(executor.workers, len(tasks)) > 1 or executor.name != "local":
        # Several renderer processes share the cores: one rasteriser thread each (Mesa llvmpipe) beats
        # every process spawning a thread per core.
        env["LP_NUM_THREADS"] = "1"
    setup_args = (config.identity(), str(out.resolve()), splits)
    outcomes = executor.run(_render_task, tasks, setup=_init_worker, setup_args=setup_args, env=env, key=_scene)
    try:
        for outcome in outcomes:
            if isinstance(outcome, TaskDone):
                yield outcome.result
            else:
                failed.append(f"scene {outcome.key}: {outcome.error}")
    finally:
        outcomes.close()
        if "renderer" in _worker:  # rendered in this process (one local worker)
            _worker.pop("renderer").close()


def _scene(task: Task) -> int:
    return task[0]
