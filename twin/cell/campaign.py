"""Episode campaigns: many seeded simulated episodes on an executor (local pool or Ray), one summary.

Each episode is one task (twin.executor): a random table drawn from its seed (``random_classes``), the
sorting loop with the detector loaded once per worker process, the truth scored at the end. Episodes are
deterministic in their seed (the loop's cell time is simulated; only the ``wall`` fields vary), so a
campaign gives the same per-episode records on any executor and any number of workers.

An episode that raises is run once more and, if it raises again, reported as crashed with its seed
(:class:`twin.executor.TaskFailure`); Ctrl-C stops the campaign and keeps the episodes that finished
(:attr:`Campaign.interrupted`). ``twin run --episodes N`` and ``benchmarks/bench_sort.py`` run on this.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from twin.cell.config import CELL_RUNTIME, CellConfig
from twin.cell.simulated import SimEpisode
from twin.executor import Executor, TaskDone, TaskFailure, worker_env


@dataclass(frozen=True)
class EpisodeJob:
    """One episode of a campaign (picklable: it travels to the worker).

    Attributes:
        seed: The episode seed (table, drops, noise).
        calibration: Hand-eye calibration file; every worker must see this path.
        parts: (fewest, most) parts on a random table.
        piled: A dense table (parts may rest on each other).
        settings: The cell's settings (CellConfig.to_json()).
        classes: The exact parts to lay out instead of a random table.
    """

    seed: int
    calibration: str
    parts: tuple[int, int] = (6, 12)
    piled: bool = False
    settings: dict = field(default_factory=dict)
    classes: tuple[str, ...] | None = None


@dataclass(frozen=True)
class EpisodeResult:
    """A finished episode and how long it took on its worker [s of wall time]."""

    episode: SimEpisode
    wall_s: float


@dataclass
class Campaign:
    """What a campaign gave: the finished episodes (in seed order), those that crashed twice, and whether
    Ctrl-C ended it early."""

    results: list[EpisodeResult]
    crashed: list[TaskFailure]
    interrupted: bool = False

    @property
    def episodes(self) -> list[SimEpisode]:
        return [r.episode for r in self.results]

    def crashed_dicts(self) -> list[dict]:
        return [{"seed": f.key, "error": f.error, "attempts": f.attempts} for f in self.crashed]


# ---- worker side ----------------------------------------------------------------------------------

_worker: dict = {}


def _init_worker(weights: str | None, threads: int, runtime: str = CELL_RUNTIME, onnx: str | None = None) -> None:
    import torch

    from twin.detect.infer import load_detector

    torch.set_num_threads(threads)  # the workers share the cores: one thread each
    _worker["detector"] = load_detector(
        Path(weights) if weights else None, onnx=Path(onnx) if onnx else None, runtime=runtime, threads=threads
    )


def run_job(job: EpisodeJob) -> EpisodeResult:
    """One episode in a worker whose detector :func:`_init_worker` loaded (or this process's)."""
    from twin.cell.simulated import random_classes, run_sim_episode

    t0 = time.perf_counter()
    lo, hi = job.parts
    classes = list(job.classes) if job.classes else random_classes(job.seed, lo, hi)
    episode = run_sim_episode(
        classes,
        seed=job.seed,
        detector=_worker["detector"],
        calibration=Path(job.calibration),
        config=CellConfig.from_json(job.settings),
        piled=job.piled,
    )
    return EpisodeResult(episode, time.perf_counter() - t0)


# ---- parent side ----------------------------------------------------------------------------------


def run_campaign(
    jobs: Sequence[EpisodeJob],
    executor: Executor,
    *,
    weights: Path | None = None,
    runtime: str = CELL_RUNTIME,
    onnx: Path | None = None,
    on_result: Callable[[TaskDone | TaskFailure], None] | None = None,
) -> Campaign:
    """Run ``jobs`` on ``executor``; ``on_result`` sees each outcome as it arrives (progress lines).

    Args:
        weights: Detector checkpoint every worker loads (default: the shipped YOLOv5s-I); on Ray a path
            every node sees.
        runtime: What the workers run it on (twin.detect.infer.RUNTIMES); for ONNX Runtime and OpenVINO it
            is exported here first, once (twin.detect.export.cached_onnx), not by every worker at the same time.
        onnx: An ONNX model to run instead of ``weights`` (``twin export``, fp32 or int8; on OpenVINO with
            ``runtime="openvino"``, else on ONNX Runtime); opened here once to check it.
    """
    from twin.detect.infer import load_detector, runtime_model

    if onnx is None:
        runtime_model(weights, runtime)  # checked, and exported here once
    else:
        load_detector(onnx=onnx, runtime=runtime, threads=1)  # a missing or unreadable file fails here, once
    results: list[EpisodeResult] = []
    crashed: list[TaskFailure] = []
    interrupted = False
    outcomes = executor.run(
        run_job,
        jobs,
        setup=_init_worker,
        setup_args=(str(weights) if weights else None, 1, runtime, str(onnx) if onnx else None),
        env=worker_env(),
        key=lambda job: job.seed,
    )
    try:
        for outcome in outcomes:
            if isinstance(outcome, TaskDone):
                results.append(outcome.result)
            else:
                crashed.append(outcome)
            if on_result is not None:
                on_result(outcome)
    except KeyboardInterrupt:
        interrupted = True  # what finished stays; the rest was cancelled as the generator closed
    finally:
        outcomes.close()
    results.sort(key=lambda r: r.episode.seed)
    crashed.sort(key=lambda f: f.key)
    return Campaign(results, crashed, interrupted)


def comparable(episode: SimEpisode) -> dict:
    """The episode's record without the fields that measure this machine's wall time: what must be equal
    between two runs of one seed, on any executor."""

    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if "wall" not in k}
        if isinstance(value, list):
            return [strip(v) for v in value]
        return value

    return strip(episode.to_dict())


def campaign_summary(campaign: Campaign) -> dict:
    """The campaign's figures: twin.cell.report.summarise over the finished episodes, the crashed ones with
    their seeds, and one short row per episode (seed, parts, sorted, attempts, cell time)."""
    from twin.cell.report import summarise

    episodes = campaign.episodes
    summary = summarise([e.record for e in episodes], [e.truth for e in episodes])
    rows = [
        {
            "seed": e.seed,
            "parts": len(e.classes),
            "correct_bin": e.truth.correct,
            "placed": e.record.placed,
            "attempts": len(e.record.picks),
            "sim_time_s": round(e.record.sim_time, 2),
            "wall_s": round(r.wall_s, 2),
        }
        for r, e in zip(campaign.results, episodes, strict=True)
    ]
    return {
        **summary,
        "episodes_finished": len(episodes),
        "crashed": campaign.crashed_dicts(),
        "interrupted": campaign.interrupted,
        "per_episode": rows,
    }
