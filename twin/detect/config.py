"""The detector's model configuration: scale, classes, CBAM, image size. Carried inside every checkpoint."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from twin.errors import ConfigError

#: Depth and width multiples of the YOLOv5 scales (ultralytics/yolov5 v7.0 models/yolov5{n,s,m}.yaml).
SCALES: dict[str, tuple[float, float]] = {"n": (0.33, 0.25), "s": (0.33, 0.50), "m": (0.67, 0.75)}

#: v7.0 default anchors in pixels for strides 8, 16, 32 (shared/REFERENCE.md section 2).
ANCHORS: tuple[tuple[float, ...], ...] = (
    (10, 13, 16, 30, 33, 23),
    (30, 61, 62, 45, 59, 119),
    (116, 90, 156, 198, 373, 326),
)
STRIDES: tuple[int, ...] = (8, 16, 32)
BOX_LOSSES: tuple[str, ...] = ("ciou", "eiou", "giou", "diou", "iou")


@dataclass(frozen=True)
class ModelConfig:
    """What is needed to rebuild a detector.

    Attributes:
        names: Class names, index = class id.
        scale: YOLOv5 scale, one of ``SCALES``.
        cbam: Insert CBAM after the four neck C3 blocks (the paper's YOLOv5s-I).
        imgsz: Training / default inference image size [px] (square letterbox side, multiple of 32).
        width_override: Optional width multiple replacing the scale's (tiny models in tests).
    """

    names: tuple[str, ...]
    scale: str = "s"
    cbam: bool = True
    imgsz: int = 640
    width_override: float | None = None

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ConfigError(f"unknown model scale {self.scale!r}; choose one of {sorted(SCALES)}")
        if not self.names:
            raise ConfigError("a detector needs at least one class name")
        if self.imgsz <= 0 or self.imgsz % 32:
            raise ConfigError(f"image size must be a positive multiple of 32 px, got {self.imgsz}")

    @property
    def nc(self) -> int:
        """Number of classes."""
        return len(self.names)

    @property
    def depth_multiple(self) -> float:
        return SCALES[self.scale][0]

    @property
    def width_multiple(self) -> float:
        return self.width_override if self.width_override is not None else SCALES[self.scale][1]

    @property
    def label(self) -> str:
        """Human name, e.g. ``YOLOv5s-CBAM``."""
        return f"YOLOv5{self.scale}" + ("-CBAM" if self.cbam else "")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["names"] = list(self.names)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown model config keys {sorted(unknown)}; valid keys: {sorted(known)}")
        return cls(**{**d, "names": tuple(d["names"])})


#: Optimisers `twin train` offers (Adam is the paper's).
OPTIMIZERS: tuple[str, ...] = ("adam", "sgd")


#: Raw output layouts of an ONNX export (twin.detect.export; here so that the CLI lists them without torch).
#: "yolov5": ``(B, N, 5 + nc)`` = (cx, cy, w, h [px], objectness, class
#: probabilities), what YOLOv5 v7.0 exports and twin wrote before 2026-12-18. "ultralytics": ``(B, 4 + nc, N)`` =
#: (cx, cy, w, h [px], objectness x class probability), the YOLOv8-style head the ultralytics package decodes
#: (`twin export`'s default).
LAYOUTS = ("yolov5", "ultralytics")
#: What a checkpoint can run on (twin.detect.infer.load_detector): ONNX Runtime's CPU provider or OpenVINO's
#: CPU plugin (both on its export, made once to a cache), or torch.
RUNTIMES = ("onnxruntime", "openvino", "torch")
#: The runtimes that run an ONNX file (twin export's, float or int8).
ONNX_RUNTIMES = ("onnxruntime", "openvino")
