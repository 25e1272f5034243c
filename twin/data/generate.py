"""Generate a dataset: plan the scenes, skip finished images (resume), render the rest with one renderer
per worker process, and write the final files when the dataset (or shard) is complete.

Workers are started with the 'spawn' method: an EGL context must not cross a fork. Each worker renders
whole scenes and writes their files itself, so PNG encoding runs in parallel too; the parent only
counts and shows progress.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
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
from twin.errors import ConfigError, OutputError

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


def _init_worker(identity: dict, root: str, splits: list[str], single_thread_gl: bool = False) -> None:
    if single_thread_gl:
        # Several renderer processes share the cores: one rasteriser thread each (Mesa llvmpipe) beats
        # every process spawning a thread per core.
        os.environ["LP_NUM_THREADS"] = "1"
    # MUJOCO_GL is set: importing this module ran twin/__init__.py before MuJoCo loads
    from twin.data.render import DatasetRenderer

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


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def generate_dataset(
    out: Path,
    config: DatasetConfig,
    *,
    workers: int | None = None,
    shard: tuple[int, int] | None = None,
    progress: bool = True,
    max_scenes: int | None = None,
    on_image: Callable[[int], None] | None = None,
) -> dict:
    """Write (or resume) the dataset ``config`` into ``out``.

    Args:
        out: Output folder: new, empty, or holding this very dataset (finished images are skipped).
        config: The dataset settings.
        workers: Renderer processes (default: all cores); 1 renders in this process.
        shard: (i, n): make only scenes s with s % n == i (merge the shards with twin.data.merge).
        progress: Show a tqdm progress bar on stderr.
        max_scenes: Stop after this many scenes (for benchmarks and tests of interrupted runs).
        on_image: Called with each finished image index (in completion order).

    Returns:
        A JSON-ready summary: images written and skipped, split counts, boxes, timing.
    """
    workers = default_workers() if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be a whole number >= 1, got {workers!r}")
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
    try:
        for results in _run(tasks, config, out, splits, min(workers, max(len(tasks), 1))):
            for index, n_boxes in results:
                written += 1
                boxes += n_boxes
                if on_image is not None:
                    on_image(index)
            bar.update(len(results))
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    missing = len(check_complete_for_shard(out, config, shard))
    summary = {
        "command": "dataset",
        "out": str(out),
        "num": config.num,
        "seed": config.seed,
        "shard": list(shard) if shard else None,
        "workers": workers,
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
    tasks: list[Task], config: DatasetConfig, out: Path, splits: list[str], workers: int
) -> Iterator[list[tuple[int, int]]]:
    """Yield each task's results, rendering in this process (1 worker) or in a spawn pool."""
    if not tasks:
        return
    if workers == 1:
        _init_worker(config.identity(), str(out), splits)
        try:
            for task in tasks:
                yield _render_task(task)
        finally:
            _worker.pop("renderer").close()
        return
    # concurrent.futures rather than multiprocessing.Pool: a worker that dies (out of memory, a GL crash)
    # raises BrokenProcessPool here instead of hanging the run.
    init = (config.identity(), str(out), splits, True)
    with ProcessPoolExecutor(
        workers, mp_context=mp.get_context("spawn"), initializer=_init_worker, initargs=init
    ) as pool:
        pending = {pool.submit(_render_task, task) for task in tasks}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    yield future.result()
        except BrokenProcessPool as exc:
            raise OutputError(
                f"a renderer process died ({exc}); finished images are kept, re-run the same command to resume"
            ) from exc
        finally:
            for future in pending:
                future.cancel()
