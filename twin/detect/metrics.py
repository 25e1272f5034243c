"""Detection metrics: YOLOv5-rule P, R, mAP@0.5, mAP@0.5:0.95 (v7.0 ``metrics.py``), confusion matrix,
and the COCO reference numbers (mAP, AP small/medium/large) from faster-coco-eval.

YOLOv5 rules (shared/REFERENCE.md section 2): IoU thresholds 0.50:0.05:0.95, AP by 101-point interpolation
of the precision envelope, P and R reported at the confidence that maximises the mean F1. Matching and the
101-point sampling follow COCO (greedy by score, step interpolation) rather than v7.0's continuous
interpolation, which adds area beyond the highest recall reached (its perfect score is 0.995); so this
AP agrees with faster-coco-eval (tests/test_detect_metrics.py).
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from twin.seeds import rng_for

IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)


def box_iou_np(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Pairwise IoU ``(N, M)`` of (x1, y1, x2, y2) boxes."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(2)
    area_a = (a[:, 2:] - a[:, :2]).prod(1)
    area_b = (b[:, 2:] - b[:, :2]).prod(1)
    return inter / (area_a[:, None] + area_b[None] - inter + eps)


def match_detections(detections: np.ndarray, labels: np.ndarray, iouv: np.ndarray = IOU_THRESHOLDS) -> np.ndarray:
    """Which detections are true positives at each IoU threshold.

    Greedy in descending score order, each detection takes the unmatched same-class ground truth of highest
    IoU >= threshold: the COCO rule (pycocotools ``evaluateImg``), so the AP agrees with the reference.

    Args:
        detections: ``(N, 6)`` x1, y1, x2, y2, score, class.
        labels: ``(M, 5)`` class, x1, y1, x2, y2 (same pixel frame).
        iouv: IoU thresholds.

    Returns:
        ``(N, len(iouv))`` bool, in the input order of ``detections``.
    """
    correct = np.zeros((detections.shape[0], len(iouv)), dtype=bool)
    if not len(detections) or not len(labels):
        return correct
    iou = box_iou_np(detections[:, :4], labels[:, 1:])
    iou[detections[:, 5:6] != labels[:, 0][None]] = -1.0  # other classes never match
    order = np.argsort(-detections[:, 4], kind="stable")
    for k, t in enumerate(iouv):
        taken = np.zeros(len(labels), dtype=bool)
        for d in order:
            cand = np.where(taken, -1.0, iou[d])
            g = int(cand.argmax())
            if cand[g] >= t - 1e-10:
                taken[g] = True
                correct[d, k] = True
    return correct


def _smooth(y: np.ndarray, f: float = 0.05) -> np.ndarray:
    nf = round(len(y) * f * 2) // 2 + 1
    pad = np.ones(nf // 2)
    yp = np.concatenate((pad * y[0], y, pad * y[-1]), 0)
    return np.convolve(yp, np.ones(nf) / nf, mode="valid")


def compute_ap(recall: np.ndarray, precision: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """AP as the mean of the precision envelope at 101 recall points (COCO step interpolation; 0 beyond
    the highest recall reached).

    Returns:
        (AP, envelope precision at the 101 recall points, the 101 recall points).
    """
    envelope = np.flip(np.maximum.accumulate(np.flip(precision))) if len(precision) else precision
    x = np.linspace(0, 1, 101)
    idx = np.searchsorted(recall, x, side="left")
    q = np.zeros(101)
    ok = idx < len(recall)
    q[ok] = envelope[idx[ok]]
    return float(q.mean()), q, x


@dataclass
class DetectionMetrics:
    """Results of :func:`ap_per_class` (per-class arrays follow ``classes``)."""

    classes: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    f1: np.ndarray
    ap: np.ndarray  # (nc, 10)
    best_conf: float
    pr_curve: tuple[np.ndarray, np.ndarray] = field(default_factory=lambda: (np.zeros(0), np.zeros((0, 0))))

    @property
    def mp(self) -> float:
        return float(self.precision.mean()) if len(self.precision) else 0.0

    @property
    def mr(self) -> float:
        return float(self.recall.mean()) if len(self.recall) else 0.0

    @property
    def map50(self) -> float:
        return float(self.ap[:, 0].mean()) if len(self.ap) else 0.0

    @property
    def map(self) -> float:
        return float(self.ap.mean()) if len(self.ap) else 0.0


def ap_per_class(
    tp: np.ndarray, conf: np.ndarray, pred_cls: np.ndarray, target_cls: np.ndarray, eps: float = 1e-16
) -> DetectionMetrics:
    """Per-class AP at every IoU threshold, P and R at the max-mean-F1 confidence (v7.0 ``ap_per_class``).

    Args:
        tp: ``(N, T)`` true-positive flags of all detections of the set.
        conf: ``(N,)`` scores.
        pred_cls: ``(N,)`` predicted classes.
        target_cls: ``(M,)`` classes of all ground-truth boxes.
    """
    order = np.argsort(-conf, kind="stable")
    tp, conf, pred_cls = tp[order], conf[order], pred_cls[order]
    classes, nt = np.unique(target_cls, return_counts=True)
    nc = classes.shape[0]
    px = np.linspace(0, 1, 1000)
    ap = np.zeros((nc, tp.shape[1]))
    p, r = np.zeros((nc, 1000)), np.zeros((nc, 1000))
    py = np.zeros((nc, 1000))
    for ci, c in enumerate(classes):
        sel = pred_cls == c
        n_l, n_p = nt[ci], int(sel.sum())
        if n_p == 0 or n_l == 0:
            continue
        fpc = (1 - tp[sel]).cumsum(0)
        tpc = tp[sel].cumsum(0)
        recall = tpc / (n_l + eps)
        r[ci] = np.interp(-px, -conf[sel], recall[:, 0], left=0)
        precision = tpc / (tpc + fpc)
        p[ci] = np.interp(-px, -conf[sel], precision[:, 0], left=1)
        for j in range(tp.shape[1]):
            ap[ci, j], q, x = compute_ap(recall[:, j], precision[:, j])
            if j == 0:
                py[ci] = np.interp(px, x, q)
    f1 = 2 * p * r / (p + r + eps)
    i = int(_smooth(f1.mean(0), 0.1).argmax()) if nc else 0
    return DetectionMetrics(
        classes=classes.astype(int),
        precision=p[:, i],
        recall=r[:, i],
        f1=f1[:, i],
        ap=ap,
        best_conf=float(px[i]),
        pr_curve=(px, py),
    )


class ConfusionMatrix:
    """Confusion matrix at conf 0.25, IoU 0.45 (v7.0); row = predicted, column = true; last = background."""

    def __init__(self, nc: int, conf: float = 0.25, iou_threshold: float = 0.45):
        self.matrix = np.zeros((nc + 1, nc + 1), dtype=np.int64)
        self.nc, self.conf, self.iou_threshold = nc, conf, iou_threshold

    def update(self, detections: np.ndarray, labels: np.ndarray) -> None:
        """Args: detections ``(N, 6)`` x1 y1 x2 y2 score class; labels ``(M, 5)`` class x1 y1 x2 y2."""
        det = detections[detections[:, 4] > self.conf]
        gt_cls = labels[:, 0].astype(int)
        if not len(det):
            for c in gt_cls:
                self.matrix[self.nc, c] += 1
            return
        det_cls = det[:, 5].astype(int)
        if not len(labels):
            for c in det_cls:
                self.matrix[c, self.nc] += 1
            return
        iou = box_iou_np(labels[:, 1:], det[:, :4])
        li, di = np.nonzero(iou > self.iou_threshold)
        matches = np.stack((li, di, iou[li, di]), 1) if len(li) else np.zeros((0, 3))
        if len(matches) > 1:
            matches = matches[matches[:, 2].argsort()[::-1]]
            matches = matches[np.unique(matches[:, 1], return_index=True)[1]]
            matches = matches[matches[:, 2].argsort()[::-1]]
            matches = matches[np.unique(matches[:, 0], return_index=True)[1]]
        m_gt, m_det = matches[:, 0].astype(int), matches[:, 1].astype(int)
        for g, c in enumerate(gt_cls):
            hit = np.nonzero(m_gt == g)[0]
            if len(hit):
                self.matrix[det_cls[m_det[hit[0]]], c] += 1
            else:
                self.matrix[self.nc, c] += 1
        for d, c in enumerate(det_cls):
            if d not in set(m_det.tolist()):
                self.matrix[c, self.nc] += 1


def coco_eval(
    images: list[dict],
    annotations: list[dict],
    predictions: list[dict],
    names: tuple[str, ...],
    category_ids: Sequence[int] | None = None,
) -> dict[str, float | list[float]]:
    """COCO bbox evaluation by faster-coco-eval (the reference implementation).

    Args:
        images: ``{"id", "width", "height", "file_name"}`` per image.
        annotations: ground truth ``{"id", "image_id", "category_id", "bbox": [x, y, w, h], "area", "iscrowd"}``.
        predictions: ``{"image_id", "category_id", "bbox": [x, y, w, h], "score"}``.
        names: Class names.
        category_ids: COCO category id of each class (default: the class index).

    Returns:
        map, map50, map75, ap_small, ap_medium, ap_large (-1 where a size has no objects) and per-class map.
    """
    from faster_coco_eval import COCO, COCOeval_faster

    gt_doc = {
        "images": images,
        "annotations": annotations,
        "categories": [
            {"id": int(c), "name": n}
            for c, n in zip(range(len(names)) if category_ids is None else category_ids, names, strict=True)
        ],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(gt_doc)
        dt = gt.loadRes(predictions) if predictions else None
        if dt is None:
            return {"map": 0.0, "map50": 0.0, "map75": 0.0, "ap_small": 0.0, "ap_medium": 0.0, "ap_large": 0.0}
        ev = COCOeval_faster(gt, dt, "bbox", print_function=lambda *a, **k: None)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = ev.stats
    precision = ev.eval["precision"]  # (T, R, K, A, M)
    per_class = []
    for k in range(precision.shape[2]):
        pk = precision[:, :, k, 0, -1]
        pk = pk[pk > -1]
        per_class.append(float(pk.mean()) if pk.size else -1.0)
    return {
        "map": float(s[0]),
        "map50": float(s[1]),
        "map75": float(s[2]),
        "ap_small": float(s[3]),
        "ap_medium": float(s[4]),
        "ap_large": float(s[5]),
        "per_class_map": per_class,
    }


def bootstrap_map(
    per_image: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    resamples: int = 200,
    seed: int | None = None,
    reference: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None,
) -> dict[str, float]:
    """How much the mAPs of a test set could move with another test set of the same size.

    Args:
        per_image: Per image (tp ``(n, T)``, scores ``(n,)``, predicted classes ``(n,)``, label classes
            ``(m,)``), as :class:`twin.detect.evaluate.EvalResult` keeps them.
        resamples: Resamplings of the images with replacement (at least 2).
        seed: Seed of the resampling (twin.seeds: its root stream); None: fresh entropy (another estimate of the
            same spread each call; give a seed to repeat one, as the benchmarks do).
        reference: Another model's ``per_image`` on the same images: then the same resamplings also give
            the spread of the difference (this minus reference), paired image by image, which is what
            decides whether two models differ (their errors on shared images move together).

    Returns:
        The standard deviations of mAP@0.5 and mAP@0.5:0.95 over the resamplings, with ``reference`` also
        ``map50_95_diff_std``, and the number of resamplings.
    """
    if not per_image:
        raise ValueError("bootstrap_map needs at least one image")
    if resamples < 2:
        raise ValueError(f"bootstrap_map needs at least 2 resamplings, got {resamples}")
    if reference is not None and len(reference) != len(per_image):
        raise ValueError(f"the reference has {len(reference)} images, this result {len(per_image)}")
    rng = rng_for(seed)
    n = len(per_image)

    def score(images, idx):
        return ap_per_class(*(np.concatenate([images[i][k] for i in idx], 0) for k in range(4)))

    m50, m, diff = [], [], []
    for _ in range(resamples):
        idx = rng.integers(0, n, n)
        res = score(per_image, idx)
        m50.append(res.map50)
        m.append(res.map)
        if reference is not None:
            diff.append(res.map - score(reference, idx).map)
    out = {"map50_std": float(np.std(m50)), "map50_95_std": float(np.std(m)), "resamples": resamples}
    if reference is not None:
        out["map50_95_diff_std"] = float(np.std(diff))
    return out
