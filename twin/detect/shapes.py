"""A toy YOLO-layout dataset of coloured shapes drawn with OpenCV, for fast tests and smoke runs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from twin.fileio import write_bytes_atomic, write_png_atomic
from twin.seeds import rng_for

SHAPE_NAMES = ("square", "disc", "triangle")
_COLOURS = ((230, 40, 40), (40, 200, 60), (50, 80, 230))


def make_shapes_dataset(
    root: str | Path,
    n_train: int = 8,
    n_val: int = 4,
    n_test: int = 0,
    size: tuple[int, int] = (128, 96),
    *,
    seed: int,
) -> Path:
    """Write ``root/images/{split}``, ``root/labels/{split}`` and ``root/data.yaml``; returns the yaml path.

    Each image has 1-3 non-overlapping shapes (square = class 0, disc = 1, triangle = 2) on a noisy grey
    background; every class has its own colour.

    Args:
        root: Output folder.
        n_train, n_val, n_test: Images per split.
        size: (width, height) [px].
        seed: Seed of the images (twin.seeds: its root stream).
    """
    root = Path(root)
    rng = rng_for(seed)
    w, h = size
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for k in range(n):
            img = rng.integers(90, 140, (h, w, 3), dtype=np.uint8)
            rows: list[str] = []
            boxes: list[tuple[int, int, int, int]] = []
            for _ in range(int(rng.integers(1, 4))):
                for _attempt in range(20):
                    s = int(rng.integers(min(w, h) // 6, min(w, h) // 3))
                    x0, y0 = int(rng.integers(2, w - s - 2)), int(rng.integers(2, h - s - 2))
                    box = (x0, y0, x0 + s, y0 + s)
                    if all(box[2] < b[0] or box[0] > b[2] or box[3] < b[1] or box[1] > b[3] for b in boxes):
                        break
                else:
                    continue
                cls = int(rng.integers(0, 3))
                colour = _COLOURS[cls]
                if cls == 0:
                    cv2.rectangle(img, (x0, y0), (x0 + s - 1, y0 + s - 1), colour, -1)
                elif cls == 1:
                    cv2.circle(img, (x0 + s // 2, y0 + s // 2), s // 2, colour, -1)
                else:
                    pts = np.array([[x0 + s // 2, y0], [x0, y0 + s - 1], [x0 + s - 1, y0 + s - 1]], np.int32)
                    cv2.fillPoly(img, [pts], colour)
                boxes.append(box)
                rows.append(f"{cls} {(x0 + s / 2) / w:.6f} {(y0 + s / 2) / h:.6f} {s / w:.6f} {s / h:.6f}")
            write_png_atomic(root / "images" / split / f"{k:04d}.png", img)
            write_bytes_atomic(root / "labels" / split / f"{k:04d}.txt", ("\n".join(rows) + "\n").encode())
    doc = {  # no "path": the folder the file is in, so a copy reads its own images
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "names": list(SHAPE_NAMES),
    }
    data_yaml = root / "data.yaml"
    write_bytes_atomic(data_yaml, yaml.safe_dump(doc, sort_keys=False).encode())
    return data_yaml
