"""Validation of a detector on a dataset split with the YOLOv5 rules (conf 0.001, NMS IoU 0.6, 300 per image),
plus COCO reference numbers (faster-coco-eval) and COCO-format predictions."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from twin.detect.boxes import non_max_suppression
from twin.detect.data import DetectionDataset, collate
from twin.detect.metrics import ConfusionMatrix, ap_per_class, bootstrap_map, coco_eval, match_detections

if TYPE_CHECKING:
    from twin.detect.infer import BaseDetector


@dataclass
class EvalResult:
    """Metrics of one evaluation; ``summary()`` gives the JSON-ready dict."""

    names: tuple[str, ...]
    precision: float
    recall: float
    map50: float
    map: float
    per_class: dict[str, dict[str, float]]
    coco: dict
    n_images: int
    n_labels: int
    seconds_per_image: float
    confusion: np.ndarray
    pr_curve: tuple[np.ndarray, np.ndarray]
    predictions: list[dict]
    #: Per image: (tp ``(n, 10)``, scores ``(n,)``, predicted classes ``(n,)``, label classes ``(m,)``).
    per_image: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)

    def bootstrap(
        self, resamples: int = 200, seed: int | None = None, reference: EvalResult | None = None
    ) -> dict[str, float]:
        """Spread of the mAPs over the test images, and of the difference to ``reference`` (another model
        on the same images) when given (see :func:`twin.detect.metrics.bootstrap_map`; ``seed`` None: fresh
        entropy)."""
        return bootstrap_map(self.per_image, resamples, seed, None if reference is None else reference.per_image)

    @property
    def fitness(self) -> float:
        """YOLOv5 model-selection score: 0.1 mAP@0.5 + 0.9 mAP@0.5:0.95."""
        return 0.1 * self.map50 + 0.9 * self.map

    def summary(self) -> dict:
        return {
            "precision": round(self.precision, 5),
            "recall": round(self.recall, 5),
            "map50": round(self.map50, 5),
            "map50_95": round(self.map, 5),
            "coco": {
                k: (round(v, 5) if isinstance(v, float) else [round(x, 5) for x in v]) for k, v in self.coco.items()
            },
            "per_class": self.per_class,
            "images": self.n_images,
            "labels": self.n_labels,
            "model_ms_per_image": round(self.seconds_per_image * 1000, 2),
        }


def _labels_pixels(labels: np.ndarray, w: int, h: int) -> np.ndarray:
    out = np.zeros((len(labels), 5))
    if len(labels):
        out[:, 0] = labels[:, 0]
        out[:, 1] = (labels[:, 1] - labels[:, 3] / 2) * w
        out[:, 2] = (labels[:, 2] - labels[:, 4] / 2) * h
        out[:, 3] = (labels[:, 1] + labels[:, 3] / 2) * w
        out[:, 4] = (labels[:, 2] + labels[:, 4] / 2) * h
    return out


@dataclass(frozen=True)
class CocoTruth:
    """What a split's own COCO file says about its images (see :func:`dataset_coco_truth`).

    Attributes:
        image_ids: COCO image id of each image of the split, in the dataset's order.
        category_ids: COCO category id of each class index.
        annotations: The file's annotations of these images (their ``area`` decides the AP size buckets),
            or None when there is no COCO file: then the YOLO labels are the truth, with box areas.
    """

    image_ids: list[int]
    category_ids: list[int]
    annotations: list[dict] | None


def _coco_file(paths: list) -> Path | None:
    first = Path(paths[0])
    return first.parents[2] / f"coco_{first.parent.name}.json" if len(first.parents) > 2 else None


def dataset_coco_truth(paths: list, names: tuple[str, ...]) -> CocoTruth:
    """The COCO ground truth of a split's images: that of the dataset's own ``coco_{split}.json``.

    Images live at ``ROOT/images/SPLIT/NAME``; the COCO file ``ROOT/coco_SPLIT.json`` (written by ``twin
    dataset``) names them ``images/SPLIT/NAME``. Predictions carrying its image and category ids load against
    that file in pycocotools / faster-coco-eval unchanged, and twin's COCO numbers are those tools' numbers
    on the file. Without a readable file that holds every image and class, the ids are the split indices
    0..N-1 and class index + 1, and the truth is the YOLO labels.
    """
    import json

    from twin.data.layout import COCO_FIRST_CATEGORY_ID

    fallback = CocoTruth(list(range(len(paths))), [i + COCO_FIRST_CATEGORY_ID for i in range(len(names))], None)
    coco_file = _coco_file(paths) if paths else None
    if coco_file is None or not coco_file.is_file():
        return fallback
    try:
        doc = json.loads(coco_file.read_text())
        by_name = {str(im["file_name"]): int(im["id"]) for im in doc["images"]}
        category_of = {str(c["name"]): int(c["id"]) for c in doc["categories"]}
        annotations = list(doc["annotations"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        return fallback
    ids = []
    for p in paths:
        p = Path(p)
        key = f"{p.parents[1].name}/{p.parent.name}/{p.name}"
        if key not in by_name:
            return fallback
        ids.append(by_name[key])
    if any(n not in category_of for n in names):
        return fallback
    wanted = set(ids)
    return CocoTruth(ids, [category_of[n] for n in names], [a for a in annotations if a.get("image_id") in wanted])


def dataset_image_ids(paths: list) -> list[int]:
    """COCO image ids of a split's images: those of the dataset's own ``coco_{split}.json``, or the split
    indices 0..N-1 without it (see :func:`dataset_coco_truth`)."""
    return dataset_coco_truth(paths, ()).image_ids


def evaluate(
    model: torch.nn.Module | Callable[[torch.Tensor], torch.Tensor],
    dataset: DetectionDataset,
    names: tuple[str, ...],
    batch_size: int = 8,
    conf_threshold: float = 0.001,
    iou_threshold: float = 0.6,
    max_det: int = 300,
    bf16: bool = False,
    device: str | torch.device = "cpu",
    progress: bool = False,
) -> EvalResult:
    """Run ``model`` over ``dataset`` (letterboxed, no augmentation) and score it in original pixels.

    Args:
        model: A :class:`YOLOv5` (put in eval mode here, restored after), or any function from a
            ``(B, 3, S, S)`` float batch in [0, 1] to raw ``(B, N, 5 + nc)`` predictions, such as
            :meth:`twin.detect.infer.BaseDetector.raw_output` of an ONNX Runtime detector.
        dataset: The split (``augment=False``).
        names: Class names.
        batch_size: Images per forward pass.
        conf_threshold, iou_threshold, max_det: YOLOv5 validation NMS settings.
        bf16: CPU/GPU autocast to bfloat16.
        device: Where the model lives.
        progress: A bar over the batches on stderr.
    """
    module = model if isinstance(model, torch.nn.Module) else None
    was_training = module is not None and module.training
    if module is not None:
        module.eval()
    index = {str(p): i for i, p in enumerate(dataset.paths)}
    truth = dataset_coco_truth(dataset.paths, names)
    image_ids, category_ids = truth.image_ids, truth.category_ids
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate)
    stats_tp: list[np.ndarray] = []
    stats_conf: list[np.ndarray] = []
    stats_cls: list[np.ndarray] = []
    target_cls: list[np.ndarray] = []
    confusion = ConfusionMatrix(len(names))
    images: list[dict] = []
    annotations: list[dict] = []
    predictions: list[dict] = []
    model_time = 0.0
    device = torch.device(device)
    dtype = torch.bfloat16 if bf16 else torch.float32
    from tqdm import tqdm

    for imgs, _, paths, shapes0, shapes in tqdm(loader, desc="twin eval", unit="batch", disable=not progress):
        x = imgs.to(device).float() / 255
        t0 = time.perf_counter()
        ctx = torch.autocast(device.type, dtype=dtype) if bf16 else contextlib.nullcontext()
        with ctx, torch.no_grad():  # a model fresh from training still tracks gradients
            raw = model(x)
        dets = non_max_suppression(raw.float(), conf_threshold, iou_threshold, max_det)
        model_time += time.perf_counter() - t0
        for det_t, path, (h0, w0), (scale, padx, pady) in zip(dets, paths, shapes0, shapes, strict=True):
            i = index[path]
            det = det_t.cpu().numpy().astype(np.float64)
            if len(det):
                det[:, [0, 2]] = ((det[:, [0, 2]] - padx) / scale).clip(0, w0)
                det[:, [1, 3]] = ((det[:, [1, 3]] - pady) / scale).clip(0, h0)
            labels = _labels_pixels(dataset.labels[i], w0, h0)
            stats_tp.append(match_detections(det, labels))
            stats_conf.append(det[:, 4])
            stats_cls.append(det[:, 5])
            target_cls.append(labels[:, 0])
            confusion.update(det, labels)
            images.append({"id": image_ids[i], "width": int(w0), "height": int(h0), "file_name": path})
            for lab in labels:
                bw, bh = lab[3] - lab[1], lab[4] - lab[2]
                annotations.append(
                    {
                        "id": len(annotations) + 1,
                        "image_id": image_ids[i],
                        "category_id": category_ids[int(lab[0])],
                        "bbox": [float(lab[1]), float(lab[2]), float(bw), float(bh)],
                        "area": float(bw * bh),
                        "iscrowd": 0,
                    }
                )
            for d in det:
                predictions.append(
                    {
                        "image_id": image_ids[i],
                        "category_id": category_ids[int(d[5])],
                        "bbox": [
                            round(float(d[0]), 3),
                            round(float(d[1]), 3),
                            round(float(d[2] - d[0]), 3),
                            round(float(d[3] - d[1]), 3),
                        ],
                        "score": round(float(d[4]), 5),
                    }
                )
    if module is not None:
        module.train(was_training)
    tp = np.concatenate(stats_tp, 0)
    metrics = ap_per_class(tp, np.concatenate(stats_conf), np.concatenate(stats_cls), np.concatenate(target_cls))
    # the COCO numbers on the dataset's own file (its areas decide AP small/medium/large), or on the labels
    coco = coco_eval(
        images, annotations if truth.annotations is None else truth.annotations, predictions, names, category_ids
    )
    per_class = {}
    for k, c in enumerate(metrics.classes):
        per_class[names[c]] = {
            "precision": round(float(metrics.precision[k]), 5),
            "recall": round(float(metrics.recall[k]), 5),
            "map50": round(float(metrics.ap[k, 0]), 5),
            "map50_95": round(float(metrics.ap[k].mean()), 5),
            "labels": int((np.concatenate(target_cls) == c).sum()),
        }
    return EvalResult(
        names=names,
        precision=metrics.mp,
        recall=metrics.mr,
        map50=metrics.map50,
        map=metrics.map,
        per_class=per_class,
        coco=coco,
        n_images=len(images),
        n_labels=len(annotations),
        seconds_per_image=model_time / max(len(images), 1),
        confusion=confusion.matrix,
        pr_curve=metrics.pr_curve,
        predictions=predictions,
        per_image=list(zip(stats_tp, stats_conf, stats_cls, target_cls, strict=True)),
    )


@dataclass
class EvalModel:
    """A detector opened for :func:`evaluate` (see :func:`open_for_eval`).

    Attributes:
        forward: What :func:`evaluate` scores: the BN-fused torch model, or the ONNX model's raw output.
        detector: The same model behind the ``detect`` API (pre- and post-processing), for timing.
        source: The checkpoint or ONNX file.
        label: Model label (e.g. "YOLOv5s-CBAM", " int8" appended for a quantized ONNX model).
        device: Where ``forward`` runs.
        onnx: Whether it is an ONNX model (ONNX Runtime or OpenVINO).
    """

    forward: Callable[[torch.Tensor], torch.Tensor]
    detector: BaseDetector
    source: str
    label: str
    device: torch.device
    onnx: bool

    @property
    def names(self) -> tuple[str, ...]:
        return self.detector.names

    @property
    def imgsz(self) -> int:
        return self.detector.imgsz

    def check_classes(self, names: tuple[str, ...], data: str | Path) -> None:
        """CheckpointError unless the model detects as many classes as the dataset ``data`` has (``names``)."""
        from twin.errors import CheckpointError

        if len(self.names) != len(names):
            raise CheckpointError(
                f"{self.source} detects {len(self.names)} classes {list(self.names)} but {data} has {len(names)} "
                f"{list(names)}; use weights trained on this class list"
            )


def open_for_eval(
    weights: str | Path | None = None,
    *,
    onnx: str | Path | None = None,
    runtime: str = "torch",
    imgsz: int | None = None,
    device: str = "cpu",
) -> EvalModel:
    """Open the ONNX model ``onnx`` (on ``runtime`` if that is OpenVINO, else ONNX Runtime; CPU only), or
    else the checkpoint ``weights`` (default: the shipped YOLOv5s-I): BN-fused on ``device`` for torch, its
    cached export for ONNX Runtime and OpenVINO; at ``imgsz`` (default: the model's own)."""
    from twin.detect.device import resolve_device
    from twin.detect.infer import onnx_runtime_of, open_onnx, runtime_model
    from twin.errors import ConfigError

    if onnx is None and runtime != "torch":
        onnx = runtime_model(weights, runtime)  # ConfigError for an unknown runtime
    if onnx is not None:
        if device != "cpu":
            raise ConfigError(
                "ONNX models run on the CPU (ONNX Runtime, OpenVINO); leave --device out (or use --weights with "
                "--runtime torch)"
            )
        onnx_det = open_onnx(onnx, onnx_runtime_of(runtime), imgsz=imgsz)
        return EvalModel(onnx_det.raw_output, onnx_det, str(onnx), onnx_det.label, torch.device("cpu"), onnx=True)
    from twin.detect.checkpoint import load_model
    from twin.detect.infer import Detector, weights_path

    where = resolve_device(device)
    path = weights_path(weights)
    model, _ = load_model(path)
    label = model.config.label
    model.fuse()
    forward = model.to(where)
    det = Detector(model, model.config.names, imgsz or model.config.imgsz, device=device, fuse=False)
    return EvalModel(forward, det, str(path), label, where, onnx=False)


def time_batch1(detector, images: list) -> float:
    """Median seconds per image of ``detector.detect`` at batch 1, pre- and post-processing included
    (after one warm-up call on the first image)."""
    import statistics

    detector.detect(images[0])  # warm-up
    times = []
    for image in images:
        t0 = time.perf_counter()
        detector.detect(image)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
