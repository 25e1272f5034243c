"""Inference API: load a checkpoint (it carries its config and class names), letterbox, run, batched NMS,
and return detections with class, score, box and pixel centre. :class:`Detector` runs eager PyTorch
(optionally BN-fused, channels-last, bf16); :class:`twin.detect.export.OnnxDetector` has the same API."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, overload

import cv2
import numpy as np
import torch

from twin.detect import SHIPPED_WEIGHTS
from twin.detect.augment import letterbox
from twin.detect.boxes import non_max_suppression
from twin.detect.checkpoint import load_model
from twin.detect.config import ONNX_RUNTIMES, RUNTIMES
from twin.detect.data import read_image
from twin.detect.device import resolve_device
from twin.detect.model import YOLOv5
from twin.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from twin.detect.export import OnnxDetector
    from twin.detect.openvino_runtime import OpenVinoDetector


@dataclass(frozen=True)
class Detection:
    """One detected part.

    Attributes:
        class_id: Index into the detector's class names.
        class_name: Its name.
        score: Objectness x class probability in [0, 1].
        box: (x1, y1, x2, y2) [px] in the input image.
    """

    class_id: int
    class_name: str
    score: float
    box: tuple[float, float, float, float]

    @property
    def centre(self) -> tuple[float, float]:
        """Box centre (u, v) [px]."""
        return ((self.box[0] + self.box[2]) / 2, (self.box[1] + self.box[3]) / 2)

    def to_dict(self) -> dict:
        return {
            "class_id": self.class_id,
            "class": self.class_name,
            "score": round(self.score, 5),
            "box_xyxy": [round(v, 2) for v in self.box],
            "centre_px": [round(v, 2) for v in self.centre],
        }


ImageLike = np.ndarray | str | Path


def as_rgb_image(image: ImageLike) -> np.ndarray:
    """An RGB uint8 ``(H, W, 3)`` array from an array or an image file; ConfigError otherwise."""
    if isinstance(image, (str, Path)):
        return read_image(Path(image))
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ConfigError(f"expected an RGB uint8 image of shape (H, W, 3), got dtype {arr.dtype} shape {arr.shape}")
    return arr


class BaseDetector:
    """Pre- and post-processing shared by the eager and ONNX Runtime detectors.

    Args:
        names: Class names.
        imgsz: Letterbox side [px] (multiple of 32).
        conf_threshold: Minimum score (detection default 0.25).
        iou_threshold: NMS IoU (detection default 0.45).
        max_det: Maximum detections per image.
        rect: Pad only to the next multiple of 32 (640x480 stays 640x480) when the batch shares a shape.
    """

    def __init__(
        self,
        names: tuple[str, ...],
        imgsz: int = 640,
        conf_threshold: float = 0.25,
        iou_threshold: float = 0.45,
        max_det: int = 300,
        rect: bool = True,
    ):
        if imgsz <= 0 or imgsz % 32:
            raise ConfigError(f"image size must be a positive multiple of 32 px, got {imgsz}")
        self.names = tuple(names)
        self.imgsz = imgsz
        self.conf_threshold = conf_threshold
        self.iou_threshold = iou_threshold
        self.max_det = max_det
        self.rect = rect

    def preprocess(self, images: list[np.ndarray]) -> tuple[np.ndarray, list[tuple[float, float, float]]]:
        """Letterbox a batch to ``(B, 3, H, W)`` float32 in [0, 1]; returns it and (scale, pad x, pad y) each."""
        same = len({im.shape for im in images}) == 1
        auto = self.rect and same
        batch, metas = [], []
        for im in images:
            lb, r, (px, py) = letterbox(im, self.imgsz, auto=auto)
            batch.append(lb)
            metas.append((r, px, py))
        x = np.stack(batch, 0).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        return np.ascontiguousarray(x), metas

    def forward(self, x: np.ndarray) -> torch.Tensor:
        """Raw decoded predictions ``(B, N, 5 + nc)`` for a preprocessed batch."""
        raise NotImplementedError

    def raw_output(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` for a ``(B, 3, H, W)`` float tensor in [0, 1] (what twin.detect.evaluate feeds)."""
        return self.forward(np.ascontiguousarray(x.cpu().numpy(), dtype=np.float32))

    def postprocess(
        self, raw: torch.Tensor, metas: list[tuple[float, float, float]], shapes: list[tuple[int, int]]
    ) -> list[list[Detection]]:
        dets = non_max_suppression(raw.float(), self.conf_threshold, self.iou_threshold, self.max_det)
        out = []
        for det, (r, px, py), (h, w) in zip(dets, metas, shapes, strict=True):
            d = det.cpu().numpy().astype(np.float64)
            d[:, [0, 2]] = ((d[:, [0, 2]] - px) / r).clip(0, w)
            d[:, [1, 3]] = ((d[:, [1, 3]] - py) / r).clip(0, h)
            out.append(
                [
                    Detection(int(c), self.names[int(c)], float(s), (float(x1), float(y1), float(x2), float(y2)))
                    for x1, y1, x2, y2, s, c in d
                ]
            )
        return out

    @overload
    def detect(self, images: list[ImageLike]) -> list[list[Detection]]: ...
    @overload
    def detect(self, images: ImageLike) -> list[Detection]: ...
    def detect(self, images: ImageLike | list[ImageLike]) -> list[Detection] | list[list[Detection]]:
        """Detect parts in one image (returns a list) or a list of images (returns a list per image).

        Args:
            images: RGB uint8 ``(H, W, 3)`` arrays or image file paths.
        """
        single = not isinstance(images, list)
        batch = [as_rgb_image(im) for im in (images if isinstance(images, list) else [images])]
        x, metas = self.preprocess(batch)
        raw = self.forward(x)
        out = self.postprocess(raw, metas, [im.shape[:2] for im in batch])
        return out[0] if single else out


class Detector(BaseDetector):
    """Eager PyTorch detector.

    Args:
        model: A :class:`YOLOv5`.
        names, imgsz, conf_threshold, iou_threshold, max_det, rect: See :class:`BaseDetector`.
        device: Torch device name.
        fuse: Fold BatchNorm into the convs.
        channels_last: Use the channels-last memory format.
        bf16: Autocast to bfloat16 (CPUs with AVX-512 BF16 / AMX).
    """

    def __init__(
        self,
        model: YOLOv5,
        names: tuple[str, ...],
        imgsz: int = 640,
        *,
        device: str = "cpu",
        fuse: bool = True,
        channels_last: bool = False,
        bf16: bool = False,
        **kwargs,
    ):
        super().__init__(names, imgsz, **kwargs)
        self.device = resolve_device(device)
        model = model.float().eval().to(self.device)
        if fuse:
            model.fuse()
        if channels_last:
            # Module.to takes memory_format at run time; torch's overloads of it leave the keyword out
            model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.model = model
        self.channels_last = channels_last
        self.bf16 = bf16

    @classmethod
    def from_checkpoint(cls, path: str | Path, imgsz: int | None = None, **kwargs) -> Detector:
        """Load a checkpoint; ``imgsz`` defaults to the one it was trained at."""
        model, state = load_model(path)
        return cls(model, model.config.names, imgsz or model.config.imgsz, **kwargs)

    @torch.no_grad()
    def forward(self, x: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(x).to(self.device)
        if self.channels_last:
            t = t.contiguous(memory_format=torch.channels_last)
        ctx = torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()
        with ctx:
            return self.model(t).float()


def weights_path(weights: str | Path | None = None) -> Path:
    """The checkpoint to load: ``weights``, or the shipped YOLOv5s-I (:data:`twin.detect.SHIPPED_WEIGHTS`).

    Raises CheckpointError, saying what to pass instead, when there is no such file.
    """
    path = Path(weights) if weights is not None else SHIPPED_WEIGHTS
    if not path.exists():
        raise CheckpointError(
            f"no detector weights at {path}: pass --weights FILE (a `twin train` best.pt), or leave it out "
            "for the shipped YOLOv5s-I"
        )
    return path


def runtime_model(weights: str | Path | None, runtime: str) -> Path | None:
    """The ONNX file ``runtime`` runs the checkpoint ``weights`` (:func:`weights_path`) from: its export
    (:func:`twin.detect.export.cached_onnx`, made here if it is not yet cached) for ONNX Runtime and
    OpenVINO, None for torch. ConfigError for a runtime not in :data:`RUNTIMES`."""
    if runtime not in RUNTIMES:
        raise ConfigError(f"unknown detector runtime {runtime!r}; choose one of: {', '.join(RUNTIMES)}")
    if runtime == "torch":
        return None
    from twin.detect.export import cached_onnx

    return cached_onnx(weights_path(weights))


def load_detector(
    weights: str | Path | None = None,
    *,
    onnx: str | Path | None = None,
    runtime: str = "torch",
    threads: int | None = None,
    imgsz: int | None = None,
    device: str = "cpu",
    **kwargs,
) -> BaseDetector:
    """The detector to run: the ONNX model ``onnx`` when given (on ``runtime`` if that is OpenVINO, else on
    ONNX Runtime's CPU provider), else the checkpoint ``weights`` (default: the shipped YOLOv5s-I, see
    :func:`weights_path`) on ``runtime``: torch on ``device``, or ONNX Runtime or OpenVINO on its export
    (:func:`twin.detect.export.cached_onnx`; the same detections, faster on a CPU).

    Args:
        runtime: One of :data:`RUNTIMES`.
        threads: The ONNX runtime's inference threads (None: its default; torch's are the process's own).
        imgsz: Letterbox side [px] (default: the model's own).
        **kwargs: conf_threshold, iou_threshold, max_det, rect (see :class:`BaseDetector`).
    """
    if onnx is None:
        onnx = runtime_model(weights, runtime)
    if onnx is not None:
        return open_onnx(onnx, runtime=onnx_runtime_of(runtime), imgsz=imgsz, threads=threads, **kwargs)
    return Detector.from_checkpoint(weights_path(weights), imgsz=imgsz, device=device, **kwargs)


def onnx_runtime_of(runtime: str) -> str:
    """What runs an ONNX file when ``runtime`` is asked for: itself if it is one of :data:`ONNX_RUNTIMES`,
    else ONNX Runtime (an ``--onnx`` model with the default ``--runtime torch``)."""
    return runtime if runtime in ONNX_RUNTIMES else "onnxruntime"


def open_onnx(path: str | Path, runtime: str = "onnxruntime", **kwargs) -> OnnxDetector | OpenVinoDetector:
    """The detector that runs the ONNX file ``path`` on ``runtime`` (one of :data:`ONNX_RUNTIMES`).

    Args:
        **kwargs: imgsz, threads, conf_threshold, iou_threshold, max_det, rect.
    """
    if runtime not in ONNX_RUNTIMES:
        raise ConfigError(f"an ONNX model runs on one of: {', '.join(ONNX_RUNTIMES)}; got {runtime!r}")
    if runtime == "openvino":
        from twin.detect.openvino_runtime import OpenVinoDetector

        return OpenVinoDetector(path, **kwargs)
    from twin.detect.export import OnnxDetector

    return OnnxDetector(path, **kwargs)


def draw_detections(image: np.ndarray, detections: list[Detection]) -> np.ndarray:
    """A copy of the RGB image with boxes, labels and centres drawn."""
    out = image.copy()
    palette = [
        (255, 56, 56),
        (255, 157, 151),
        (255, 112, 31),
        (255, 178, 29),
        (207, 210, 49),
        (72, 249, 10),
        (146, 204, 23),
        (61, 219, 134),
        (26, 147, 52),
        (0, 212, 187),
    ]
    for d in detections:
        colour = palette[d.class_id % len(palette)]
        x1, y1, x2, y2 = (int(round(v)) for v in d.box)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        cu, cv = (int(round(v)) for v in d.centre)
        cv2.drawMarker(out, (cu, cv), colour, cv2.MARKER_CROSS, 10, 2)
        label = f"{d.class_name} {d.score:.2f}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(out, (x1, max(y1 - th - 4, 0)), (x1 + tw + 2, max(y1, th + 4)), colour, -1)
        cv2.putText(out, label, (x1 + 1, max(y1 - 3, th + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    return out
