"""How often the detector's class is wrong, per predicted class and score: the pick thresholds.

One frame each of random development tables (seeds 200..499 by default, 6-12 parts, as the sorting
benchmark lays them out; not the held-out seeds of bench_sort). Every detection with score >= 0.5 is
matched to the visible parts (>= 200 px) at IoU >= 0.5; for each predicted class and threshold the share
of matched detections whose true class differs, also split into isolated boxes and boxes overlapped by
another detection. twin.cell.config.CLASS_PICK_CONFIDENCE comes from this table.

With ``--weights`` another checkpoint than the shipped one is measured (its pick thresholds go into a
``twin run --cell-config`` file as ``class_confidence``).

Run: ``python benchmarks/bench_class_confidence.py [--first-seed 200] [--tables 300] [--weights FILE] [--no-record]``
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import record  # noqa: E402

THRESHOLDS = (0.6, 0.7, 0.75, 0.8, 0.85)


def _tables(job: tuple[list[int], str | None]) -> list[tuple[str, str | None, float, float]]:
    """(predicted class, true class or None, score, overlap) of every detection >= 0.5 on these tables."""
    import numpy as np
    import torch

    from twin.cell.perception import box_overlaps
    from twin.cell.simulated import random_classes
    from twin.data.labels import mask_boxes
    from twin.detect import SHIPPED_WEIGHTS
    from twin.detect.boxes import box_iou_matrix
    from twin.detect.infer import Detector
    from twin.sim.camera import SimCamera
    from twin.sim.cell import SimCell

    seeds, weights = job
    torch.set_num_threads(1)
    detector = Detector.from_checkpoint(weights or SHIPPED_WEIGHTS)
    rows = []
    for seed in seeds:
        classes = random_classes(seed)
        sim = SimCell.build(classes, seed=seed)
        with SimCamera(sim) as cam:
            frame = cam.capture()
        truth = []
        for i, b in enumerate(mask_boxes(frame.segmentation, len(classes))):
            if b.bbox_xywh is not None and b.pixels >= 200:
                x, y, w, h = b.bbox_xywh
                truth.append(((x, y, x + w, y + h), classes[i]))
        dets = detector.detect(frame.rgb)
        overlaps = box_overlaps(np.array([d.box for d in dets], float).reshape(-1, 4))
        true_boxes = torch.tensor([b for b, _ in truth], dtype=torch.float64).reshape(-1, 4)
        for d, ov in zip(dets, overlaps, strict=True):
            if d.score < 0.5:
                continue
            iou = box_iou_matrix(torch.tensor([d.box], dtype=torch.float64), true_boxes)[0]
            best, best_cls = (float(iou.max()), truth[int(iou.argmax())][1]) if len(truth) else (0.0, None)
            rows.append((d.class_name, best_cls if best >= 0.5 else None, float(d.score), float(ov)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--first-seed", type=int, default=200)
    ap.add_argument("--tables", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--weights", type=Path, help="detector checkpoint (default: the shipped YOLOv5s-I)")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    weights = str(args.weights) if args.weights else None
    seeds = list(range(args.first_seed, args.first_seed + args.tables))
    chunks = [seeds[i :: args.workers] for i in range(args.workers)]
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
        rows = [r for part in pool.map(_tables, [(c, weights) for c in chunks]) for r in part]
    table = {}
    for cls in sorted({r[0] for r in rows}):
        table[cls] = {}
        for th in THRESHOLDS:
            entry = {}
            for name, keep in (
                ("all", lambda o: True),
                ("isolated", lambda o: o < 0.05),
                ("overlapped", lambda o: o >= 0.05),
            ):
                sel = [r for r in rows if r[0] == cls and r[2] >= th and r[1] is not None and keep(r[3])]
                wrong = [r for r in sel if r[1] != cls]
                entry[name] = {
                    "matched": len(sel),
                    "wrong": len(wrong),
                    "wrong_pct": round(100 * len(wrong) / max(len(sel), 1), 2),
                }
            table[cls][str(th)] = entry
    result = {
        "tables": args.tables,
        "seeds": [seeds[0], seeds[-1]],
        "weights": weights or "shipped",
        "detections_matched": sum(r[1] is not None for r in rows),
        "per_class": table,
    }
    line = "; ".join(
        f"{cls} wrong " + ", ".join(f">={th}: {table[cls][str(th)]['all']['wrong_pct']}%" for th in (0.6, 0.7, 0.8))
        for cls in table
    )
    line = (
        f"{args.tables} development tables (seeds {seeds[0]}..{seeds[-1]}), weights {weights or 'shipped'}, class "
        f"errors of matched detections: {line}"
    )
    if args.no_record:
        import json

        print(json.dumps(result, indent=2))
    else:
        record("bench_class_confidence", result, line)


if __name__ == "__main__":
    main()
