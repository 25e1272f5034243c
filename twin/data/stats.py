"""Dataset statistics in the manner of the source paper's figures 6 and 7: instances per class, box sizes
and box centre positions, as JSON and PNG plots (``twin dataset stats DIR``).

Read from the per-image ground truth, so unlabelled (too hidden) instances are counted too, by reason.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from twin.data.config import SPLITS
from twin.data.layout import MANIFEST, dataset_names, read_gt
from twin.errors import ConfigError, OutputError
from twin.fileio import write_bytes_atomic, write_json_atomic

#: COCO's area limits of small and medium objects [px^2].
SMALL_AREA = 32**2
MEDIUM_AREA = 96**2


def collect_boxes(root: Path) -> tuple[list[dict], dict]:
    """All labelled boxes (split, class_id, x, y, w, h in px, image size) and per-split counts."""
    root = Path(root)
    if not (root / MANIFEST).exists():
        raise ConfigError(f"{root} is not a twin dataset folder (no {MANIFEST}); give the folder 'twin dataset' wrote")
    files = sorted((root / "gt").glob("[0-9]*.json"))
    if not files:
        raise ConfigError(f"dataset folder {root} holds no finished images yet")
    boxes: list[dict] = []
    per_split: dict[str, dict[str, Any]] = {
        s: {"images": 0, "background_images": 0, "unlabelled": Counter()} for s in SPLITS
    }
    for f in files:
        gt = read_gt(root, int(f.stem))
        split = per_split[gt["split"]]
        split["images"] += 1
        labelled = [i for i in gt["instances"] if i["labelled"]]
        split["background_images"] += not labelled
        for inst in gt["instances"]:
            if not inst["labelled"]:
                split["unlabelled"][inst["reason"]] += 1
        for inst in labelled:
            x, y, w, h = inst["bbox_xywh"]
            boxes.append(
                {
                    "split": gt["split"],
                    "class_id": inst["class_id"],
                    "x": x,
                    "y": y,
                    "w": w,
                    "h": h,
                    "W": gt["width"],
                    "H": gt["height"],
                    "visible_fraction": inst["visible_fraction"],
                    "truncated": inst["truncated"],
                }
            )
    return boxes, per_split


def dataset_stats(root: Path, out: Path | None = None) -> dict:
    """Write ``stats.json`` and the plots ``class_counts.png``, ``box_sizes.png``, ``box_centres.png`` and
    ``visibility.png`` into ``out`` (default ROOT/stats); returns the statistics."""
    root = Path(root)
    out = Path(out) if out is not None else root / "stats"
    boxes, per_split = collect_boxes(root)
    names = dataset_names(root)
    cls = np.array([b["class_id"] for b in boxes], int)
    split_of = np.array([b["split"] for b in boxes])
    w = np.array([b["w"] for b in boxes], float)
    h = np.array([b["h"] for b in boxes], float)
    cx = np.array([(b["x"] + b["w"] / 2) / b["W"] for b in boxes], float)
    cy = np.array([(b["y"] + b["h"] / 2) / b["H"] for b in boxes], float)
    area = w * h
    stats = {
        "dataset": str(root),
        "images": sum(s["images"] for s in per_split.values()),
        "boxes": len(boxes),
        "splits": {
            s: {
                "images": v["images"],
                "background_images": v["background_images"],
                "boxes": int((split_of == s).sum()),
                "class_counts": {c: int(((split_of == s) & (cls == i)).sum()) for i, c in enumerate(names)},
                "unlabelled_instances": dict(sorted(v["unlabelled"].items())),
            }
            for s, v in per_split.items()
        },
        "class_counts": {c: int((cls == i).sum()) for i, c in enumerate(names)},
        "box_size_px": _summary(w, h),
        "box_area_buckets": {
            "small (< 32^2 px)": int((area < SMALL_AREA).sum()),
            "medium": int(((area >= SMALL_AREA) & (area < MEDIUM_AREA)).sum()),
            "large (>= 96^2 px)": int((area >= MEDIUM_AREA).sum()),
        },
        "per_class_box_size_px": {
            c: _summary(w[cls == i], h[cls == i]) for i, c in enumerate(names) if (cls == i).any()
        },
        "box_centre_histogram_10x10": np.histogram2d(cy, cx, bins=10, range=[[0, 1], [0, 1]])[0].astype(int).tolist(),
        "truncated_boxes": int(sum(b["truncated"] for b in boxes)),
        "occluded_boxes (visible < 0.9)": int(sum(b["visible_fraction"] < 0.9 for b in boxes)),
    }
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the stats folder {out}: {exc.strerror}") from exc
    files = _plots(out, cls, split_of, w, h, cx, cy, np.array([b["visible_fraction"] for b in boxes], float), names)
    write_json_atomic(out / "stats.json", stats)
    return {"command": "dataset stats", **stats, "files": [str(out / "stats.json"), *map(str, files)]}


def _summary(w: np.ndarray, h: np.ndarray) -> dict:
    if w.size == 0:
        return {"count": 0}
    q = [5, 25, 50, 75, 95]
    return {
        "count": int(w.size),
        "width_percentiles": dict(zip(map(str, q), np.percentile(w, q).round(1).tolist(), strict=True)),
        "height_percentiles": dict(zip(map(str, q), np.percentile(h, q).round(1).tolist(), strict=True)),
        "min_side": float(np.minimum(w, h).min()),
    }


def _plots(
    out: Path,
    cls: np.ndarray,
    split_of: np.ndarray,
    w: np.ndarray,
    h: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    visible: np.ndarray,
    names: tuple[str, ...],
) -> list[Path]:
    """The four PNG plots (instances per class and split, box sizes, box centres, visible fractions)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig: plt.Figure, name: str) -> Path:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        write_bytes_atomic(out / name, buf.getvalue())
        return out / name

    files = []
    fig, ax = plt.subplots(figsize=(8, 4))
    x = np.arange(len(names))
    for k, s in enumerate(SPLITS):
        counts = [int(((split_of == s) & (cls == i)).sum()) for i in range(len(names))]
        ax.bar(x + (k - 1) * 0.27, counts, width=0.27, label=s)
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylabel("instances")
    ax.set_title("Instances per class")
    ax.legend()
    files.append(save(fig, "class_counts.png"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].hist2d(w, h, bins=40, cmap="viridis")
    axes[0].set_xlabel("box width [px]")
    axes[0].set_ylabel("box height [px]")
    axes[0].set_title("Box sizes")
    for i, c in enumerate(names):
        if (cls == i).any():
            axes[1].hist(np.sqrt(w[cls == i] * h[cls == i]), bins=30, histtype="step", label=c)
    axes[1].axvline(32, color="k", lw=0.8, ls="--")
    axes[1].axvline(96, color="k", lw=0.8, ls="--")
    axes[1].set_xlabel("sqrt(box area) [px] (COCO small < 32 < medium < 96)")
    axes[1].legend(fontsize=7)
    files.append(save(fig, "box_sizes.png"))

    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.hist2d(cx, cy, bins=32, range=[[0, 1], [0, 1]], cmap="viridis")
    ax.invert_yaxis()
    ax.set_xlabel("box centre x (normalised)")
    ax.set_ylabel("box centre y (normalised)")
    ax.set_title("Box centres")
    files.append(save(fig, "box_centres.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(visible, bins=40, range=(0, 1))
    ax.set_xlabel("visible fraction of labelled boxes")
    ax.set_ylabel("boxes")
    files.append(save(fig, "visibility.png"))
    return files
