"""The sorting cell end to end over many seeded episodes: success, correct bins, speed, failure causes.

Each episode lays 6-12 random parts (classes uniform; ``--parts MIN MAX`` for another density: the dense table
is ``--parts 15 20 --piled``, parts resting on each other; the sparse one ``--parts 1 3``) on the simulated
table, and the loop (``twin.cell``) sorts them with the shipped YOLOv5s-I, the hand-eye calibration made once
at the start (simulated, REFINED), mink IK and the simulated backend; SimTruth scores where every part ended.
Episodes run in ``--workers`` processes (one torch thread each; ``--executor ray`` on a Ray cluster or a Ray
started here: twin.cell.campaign); the real-time factor of an episode is its
simulated time over its wall time with the other workers sharing the cores, so on 2 cores and 2 workers each
loop had about one core.

Held-out seeds: the default seeds 10000.. were not used while developing the loop (that used 0..199).

Targets (the standard 6-12 parts): >= 99 % of the parts in the bin of their class, >= 99.5 % of the binned
parts in the right bin, >= 10 picks per minute of simulated time, no crashed episode, the loop (rendering and
detection included) at least 5x real time on 2 CPU cores. The dense and sparse tables have no targets.

The summary adds the cell time per phase and the clean picks' median cycle time (``twin.cell.report``), the
perception time allowed on the simulated clock beside the measured wall time, and per class the sorted rate.

Run: ``python benchmarks/bench_sort.py [--episodes 100] [--first-seed 10000] [--parts 6 12] [--piled] [--workers 2]
[--executor local|ray] [--ray-address ADDR] [--weights FILE | --onnx FILE] [--runtime onnxruntime|openvino|torch]
[--cell-config FILE] [--json FILE] [--no-record]``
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=10000)
    ap.add_argument("--parts", type=int, nargs=2, default=(6, 12), metavar=("MIN", "MAX"), help="parts per table")
    ap.add_argument("--piled", action="store_true", help="parts may rest on each other (the dense table)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--executor", choices=("local", "ray"), default="local", help="where the episodes run")
    ap.add_argument("--ray-address", help="Ray cluster (auto, ray://HOST:PORT; default: a Ray started here)")
    ap.add_argument("--weights", type=Path, help="detector checkpoint (default: the shipped YOLOv5s-I)")
    ap.add_argument(
        "--runtime",
        choices=("onnxruntime", "openvino", "torch"),
        default="onnxruntime",
        help="what the detector runs on",
    )
    ap.add_argument("--onnx", type=Path, help="an ONNX model instead of --weights (twin export, fp32 or --int8)")
    ap.add_argument("--cell-config", type=Path, help="cell settings file (twin run --cell-config)")
    ap.add_argument("--json", type=Path, help="write every episode's record and truth here")
    ap.add_argument("--no-record", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args()

    from twin.calib.simulated import calibrate_handeye_sim
    from twin.calib.store import save_calibration
    from twin.cell.campaign import EpisodeJob, run_campaign
    from twin.cell.config import CellConfig
    from twin.cell.report import summarise
    from twin.executor import TaskDone, make_executor
    from twin.fileio import write_json_atomic

    settings = CellConfig.load(args.cell_config).to_json() if args.cell_config else {}
    if args.weights and args.onnx:
        ap.error("--weights and --onnx each name the detector: give one")
    weights = str(args.onnx or args.weights) if args.onnx or args.weights else None
    done = 0

    def progress(outcome) -> None:
        nonlocal done
        done += 1
        if isinstance(outcome, TaskDone):
            ep, wall = outcome.result.episode, outcome.result.wall_s
            status = (
                f"{ep.truth.correct}/{len(ep.classes)} correct, {ep.record.placed} placed in "
                f"{len(ep.record.picks)} attempts, {ep.record.sim_time:.0f} s sim / {wall:.1f} s wall"
            )
            if ep.record.stop_reason != "table clear":
                status += f"; stopped: {ep.record.stop_reason}"
        else:
            status = f"crashed twice: {outcome.error}"
        print(f"[{done}/{args.episodes}] seed {outcome.key}: {status}", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp, make_executor(args.executor, args.workers, args.ray_address) as ex:
        calibration = Path(tmp) / "calibration.json"
        cal, *_ = calibrate_handeye_sim(seed=0)
        save_calibration(calibration, cal)
        seeds = range(args.first_seed, args.first_seed + args.episodes)
        jobs = [EpisodeJob(s, str(calibration), tuple(args.parts), args.piled, settings) for s in seeds]
        t0 = time.perf_counter()
        campaign = run_campaign(
            jobs, ex, weights=args.weights, runtime=args.runtime, onnx=args.onnx, on_result=progress
        )
        total_wall = time.perf_counter() - t0
    if campaign.interrupted:
        print(f"interrupted: {len(campaign.results)} episodes finished, nothing recorded", file=sys.stderr)
        sys.exit(130)
    episodes = campaign.episodes
    crashed = campaign.crashed_dicts()
    summary = summarise([e.record for e in episodes], [e.truth for e in episodes])
    rtf = [e.record.sim_time / e.record.wall_time for e in episodes if e.record.wall_time > 0]
    t = summary["truth"]
    lo, hi = args.parts
    standard = (lo, hi) == (6, 12) and not args.piled
    result = {
        "episodes": args.episodes,
        "parts_per_table": [lo, hi],
        "piled": args.piled,
        "weights": weights or "shipped",
        "runtime": args.runtime,
        "cell_config": str(args.cell_config) if args.cell_config else "defaults",
        "seeds": [args.first_seed, args.first_seed + args.episodes - 1],
        "workers": args.workers,
        "executor": args.executor,
        "crashed": crashed,
        **summary,
        "real_time_factor_median_episode": round(statistics.median(rtf), 2) if rtf else None,
        "real_time_factor_min_episode": round(min(rtf), 2) if rtf else None,
        "bench_wall_s": round(total_wall, 1),
        "targets": {
            "sorted_rate_ge_0.99": t["sorted_rate"] >= 0.99,
            "correct_bin_rate_ge_0.995": t["correct_bin_rate"] >= 0.995,
            "picks_per_minute_ge_10": summary["picks_per_minute_sim"] >= 10,
            "no_crash": not crashed,
            "real_time_factor_ge_5": bool(rtf) and min(rtf) >= 5.0,
        }
        if standard
        else "none (a harder table, reported beside the standard one)",
    }
    if args.json:
        write_json_atomic(args.json, {**result, "per_episode": [e.to_dict() for e in episodes]})
    tl = summary["timeline"]
    shares = ", ".join(f"{k} {v * 100:.0f} %" for k, v in tl["phase_share"].items())
    per_class = ", ".join(f"{c} {v['sorted_rate'] * 100:.1f} %" for c, v in t["per_class"].items())
    line = (
        f"{args.episodes} episodes (seeds {args.first_seed}..{args.first_seed + args.episodes - 1}, {lo}-{hi} parts"
        f"{' piled' if args.piled else ''}, "
        f"weights {weights or 'shipped'} on {args.runtime}, cell settings {result['cell_config']}, "
        f"{t['parts']} parts): {t['correct_bin']} in the right bin = sorted {t['sorted_rate'] * 100:.1f} %, "
        f"correct-bin rate {t['correct_bin_rate'] * 100:.2f} % ({t['mis_sorted']} mis-sorted, {t['left_on_table']} "
        f"left, {t['lost_on_floor']} on the floor); pick success {summary['pick_success_rate'] * 100:.1f} % of "
        f"{summary['attempts']} attempts; {summary['picks_per_minute_sim']} picks/min sim; real-time factor median "
        f"{result['real_time_factor_median_episode']} (min {result['real_time_factor_min_episode']}, "
        f"{args.workers} workers); {len(crashed)} crashed; failures {summary['failures']}; cell time {shares}; "
        f"clean pick {tl['clean_pick_cycle_median_s']} s median of {tl['clean_picks']}; perception allowed "
        f"{tl['perception_allowed_s']} s per frame (wall here median {tl['perception_wall_median_s']} s, max "
        f"{tl['perception_wall_max_s']} s); sorted per class: {per_class}"
    )
    if args.no_record:
        import json

        print(json.dumps(result, indent=2))
    else:
        record("bench_sort", result, line)


if __name__ == "__main__":
    main()
