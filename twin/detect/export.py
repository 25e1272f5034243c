"""ONNX export of a detector checkpoint, int8 quantization of the export, and the ONNX Runtime detector with
the same API as the eager one.

The metadata is written the way ultralytics' exporter writes it (every value a ``str``; ``names``, ``imgsz``
and ``args`` Python literals; ``stride`` and ``batch`` integers), so that ultralytics' AutoBackend and the
YOLOv5 repository's DetectMultiBackend read the class names and sizes of a twin export as their own. The raw
output comes in one of two layouts (:data:`LAYOUTS`): YOLOv5's own ``(B, N, 5 + nc)`` with objectness, or
ultralytics' ``(B, 4 + nc, N)`` with the scores objectness x class, which is the one the ``ultralytics``
package's detect postprocess decodes.
"""

from __future__ import annotations

import ast
import io
import os
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from twin.detect.checkpoint import load_model
from twin.detect.config import LAYOUTS, STRIDES, ModelConfig
from twin.detect.infer import BaseDetector, as_rgb_image
from twin.errors import CheckpointError, ConfigError
from twin.fileio import write_bytes_atomic

OPSET = 17
#: Name prefix of the Detect head's 1x1 convs in the exported graph: kept in float (see quantize_onnx).
HEAD_PREFIX = "/detect/"


def export_metadata(config: ModelConfig, imgsz: int, dynamic: bool, layout: str) -> dict[str, str]:
    """The ONNX metadata of an export, ultralytics' keys first, then twin's own (``model``, ``layout``).

    Args:
        config: The model's configuration (class names, label).
        imgsz: Trace size [px] (square).
        dynamic: Whether batch, height and width are dynamic axes.
        layout: One of :data:`LAYOUTS`.
    """
    from twin._version import __version__

    meta = {
        "description": f"twin {config.label} detector ({config.nc} classes, {layout} output layout)",
        "author": "twin",
        "version": __version__,
        "license": "Apache-2.0",
        "docs": "docs/detector.md (twin)",
        "stride": max(STRIDES),
        "task": "detect",
        "batch": 1,
        "imgsz": [imgsz, imgsz],
        "names": dict(enumerate(config.names)),
        # ultralytics reads args.dynamic (whether to feed any batch and rect letterbox) and args.nms (None:
        # the consumer runs NMS; no end-to-end head)
        "args": {"batch": 1, "dynamic": dynamic, "quantize": 32, "opset": OPSET, "simplify": False, "nms": None},
        "channels": 3,
        "end2end": False,
        "model": config.label,
        "layout": layout,
    }
    return {k: str(v) for k, v in meta.items()}


@dataclass(frozen=True)
class ExportInfo:
    """What :class:`OnnxDetector` needs from an export's metadata.

    Attributes:
        names: Class names, index = class id.
        imgsz: Letterbox side [px] it was exported at.
        label: Model label (e.g. "YOLOv5s-CBAM").
        quantized: Whether :func:`quantize_onnx` wrote it.
        layout: Raw output layout, one of :data:`LAYOUTS` ("yolov5" for twin exports from before the
            ``layout`` key), or None for another exporter's file (:class:`OnnxDetector` then tells it from
            the output shape).
    """

    names: tuple[str, ...]
    imgsz: int
    label: str
    quantized: bool
    layout: str | None


def read_export_metadata(meta: dict[str, str], path: str | Path = "model") -> ExportInfo:
    """Parse ONNX metadata written by :func:`export_onnx`, now or before (names comma-joined, imgsz one int),
    or by ultralytics' exporter.

    Raises:
        ConfigError: No class names, unparsable values, or an end-to-end (NMS inside the graph) export.
    """
    if "names" not in meta:
        raise ConfigError(f"{path} has no class names in its metadata; export it with twin.detect.export")
    names = _parse_names(meta["names"], path)
    try:
        size = ast.literal_eval(meta["imgsz"]) if "imgsz" in meta else 640
        if isinstance(size, (list, tuple)):  # ultralytics' [h, w]; twin letterboxes to a square of the longer
            size = max(size)
        imgsz = int(size)
        end2end = ast.literal_eval(meta.get("end2end", "False")) is True
    except (ValueError, SyntaxError, TypeError) as exc:
        raise ConfigError(f"{path}: unreadable imgsz/end2end metadata ({exc})") from None
    if end2end:
        raise ConfigError(f"{path} is an end-to-end export (NMS inside the graph); export it without NMS")
    # twin exports from before the layout key (they carry "model") are all yolov5 layout
    layout = meta.get("layout", "yolov5" if "model" in meta else None)
    if layout is not None and layout not in LAYOUTS:
        raise ConfigError(f"{path}: unknown output layout {layout!r} in its metadata; expected one of {LAYOUTS}")
    quantized = meta.get("quantized") == "int8"
    return ExportInfo(names, imgsz, meta.get("model", "ONNX model"), quantized, layout)


def _parse_names(value: str, path: str | Path) -> tuple[str, ...]:
    """Class names from ``str({0: 'a', 1: 'b'})`` (ultralytics, twin now), ``str(['a', 'b'])`` or ``a,b``
    (twin before the ultralytics-style metadata)."""
    if not value.lstrip().startswith(("{", "[")):
        return tuple(value.split(","))
    try:
        parsed = ast.literal_eval(value)
        by_id = dict(enumerate(parsed)) if isinstance(parsed, list) else {int(k): str(v) for k, v in parsed.items()}
    except (ValueError, SyntaxError, TypeError, AttributeError) as exc:
        raise ConfigError(f"{path}: unreadable class names in its metadata ({exc})") from None
    if sorted(by_id) != list(range(len(by_id))):
        raise ConfigError(f"{path}: class ids in its metadata are not 0..{len(by_id) - 1}: {sorted(by_id)}")
    return tuple(str(by_id[i]) for i in range(len(by_id)))


def _ultralytics_layout(module: torch.nn.Module, inputs: tuple, out: torch.Tensor) -> torch.Tensor:
    """Forward hook: YOLOv5's ``(B, N, 5 + nc)`` -> ultralytics' ``(B, 4 + nc, N)``, scores obj x cls.

    A hook rather than a wrapper module, so that the head's convs keep their ``/detect/`` names.
    """
    return torch.cat((out[..., :4], out[..., 5:] * out[..., 4:5]), 2).transpose(1, 2)


def export_onnx(
    checkpoint: str | Path,
    out: str | Path,
    imgsz: int | None = None,
    dynamic: bool = True,
    layout: str = "ultralytics",
) -> Path:
    """Export the BN-fused model to ONNX with ultralytics-style metadata (class names, image size, stride).

    Args:
        checkpoint: Detector checkpoint.
        out: ``.onnx`` file to write.
        imgsz: Trace size [px] (default: the checkpoint's).
        dynamic: Dynamic batch, height and width axes.
        layout: Raw output layout, one of :data:`LAYOUTS`: "ultralytics" (default: what
            ``ultralytics.YOLO(path, task="detect")`` decodes; read as YOLOv5's layout it gives garbage
            silently) or "yolov5" (what twin wrote before and YOLOv5's own tools read). Both give the same
            detections in twin's :class:`OnnxDetector`. No date goes into the metadata: the same checkpoint
            exports to the same bytes.

    Returns:
        The written path.
    """
    import onnx

    if layout not in LAYOUTS:
        raise ConfigError(f"unknown ONNX output layout {layout!r}; choose one of {LAYOUTS}")
    model, _ = load_model(checkpoint)
    model.fuse().eval()
    if layout == "ultralytics":
        model.register_forward_hook(_ultralytics_layout)
    size = imgsz or model.config.imgsz
    dummy = torch.zeros(1, 3, size, size)
    anchors_axis = 2 if layout == "ultralytics" else 1
    axes = {"images": {0: "batch", 2: "height", 3: "width"}, "output": {0: "batch", anchors_axis: "anchors"}}
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (dummy,),
            buf,  # type: ignore[arg-type]  # typed str | PathLike; the dynamo=False exporter writes file objects too
            input_names=["images"],
            output_names=["output"],
            opset_version=OPSET,
            dynamic_axes=axes if dynamic else None,
            dynamo=False,
        )
    proto = onnx.load_from_string(buf.getvalue())
    # the tracer leaves the channel axis symbolic; readers that size buffers from the graph want 5 + nc / 4 + nc
    channels = proto.graph.output[0].type.tensor_type.shape.dim[1 if layout == "ultralytics" else 2]
    channels.dim_value = model.config.nc + (4 if layout == "ultralytics" else 5)
    for key, value in export_metadata(model.config, size, dynamic, layout).items():
        proto.metadata_props.add(key=key, value=value)
    out = Path(out)
    write_bytes_atomic(out, proto.SerializeToString())
    return out


def onnx_cache_dir() -> Path:
    """Where :func:`cached_onnx` keeps its exports: ``$TWIN_CACHE_DIR``, else ``$XDG_CACHE_HOME/twin``, else
    ``~/.cache/twin``."""
    if os.environ.get("TWIN_CACHE_DIR"):
        return Path(os.environ["TWIN_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "twin"


def cached_onnx(checkpoint: str | Path) -> Path:
    """``checkpoint`` exported to ONNX (:func:`export_onnx`, its own image size, the default layout) in
    :func:`onnx_cache_dir`: exported on first use, then read from there. The file is named by the
    checkpoint's bytes (SHA-256), so a retrained checkpoint gets its own export; processes that export the
    same one at once each write whole files under that name (the last rename wins, the bytes are equal)."""
    import hashlib

    checkpoint = Path(checkpoint)
    try:
        digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()[:16]
    except OSError as exc:
        raise CheckpointError(f"cannot read the detector checkpoint {checkpoint}: {exc}") from None
    folder = onnx_cache_dir() / "onnx"
    path = folder / f"{checkpoint.stem}-{digest}.onnx"
    if not path.is_file():
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CheckpointError(
                f"cannot create the ONNX cache folder {folder} ({exc}); set TWIN_CACHE_DIR to a writable folder"
            ) from None
        export_onnx(checkpoint, path)
    return path


def quantize_onnx(
    src: str | Path, out: str | Path, calibration_images: Sequence[str | Path | np.ndarray], imgsz: int | None = None
) -> Path:
    """Static int8 quantization (ONNX Runtime, QDQ) of an exported detector for fast CPU inference.

    Conv weights are int8 per output channel, 7-bit (``reduce_range``), and activations uint8 with ranges
    from the calibration images (min/max): the U8S8 path that CPUs with AVX-512 VNNI run fast. The 7-bit
    weights keep ONNX Runtime's U8S8 sums from saturating on CPUs without VNNI (AVX2 only), where full-range
    weights cost a toy model 0.94 -> 0.62 mAP@0.5 (7-bit: 0.78; S8S8: 0.77) on an AMD EPYC.
    Only convs are quantized, and not the Detect head's three output convs: the box decoding,
    CBAM's sigmoid gates and products, SiLU and the concatenations stay float. Quantizing every op
    including the decoded output tensor, where pixel boxes sit next to probabilities, cost most of the
    mAP when this was developed (0.63 -> 0.25 mAP@0.5:0.95 on 100 test images at 256 px); the convs-only
    model keeps it (benchmarks/RESULTS.md, bench_detector fps).

    Args:
        src: Float ONNX file written by :func:`export_onnx` (either output layout).
        out: ``.onnx`` file to write (the metadata is kept, with ``quantized: int8`` added and ``args``
            saying ``quantize: 8``).
        calibration_images: RGB uint8 arrays or image files like the ones the model will see (a few dozen
            training images; see :func:`calibration_subset`).
        imgsz: Letterbox size [px] of the calibration images (default: the exported one).

    Returns:
        The written path.
    """
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if len(calibration_images) == 0:
        raise ConfigError("int8 quantization needs calibration images (a few dozen training images)")
    reference = OnnxDetector(src, imgsz=imgsz)
    if reference.quantized:
        raise ConfigError(f"{src} is already quantized; quantize the float export (twin export without --int8)")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.images = iter(calibration_images)

        def get_next(self):
            im = next(self.images, None)  # one at a time: 64 letterboxed 640 px images would be 300 MB
            return None if im is None else {"images": reference.preprocess([as_rgb_image(im)])[0]}

    model = onnx.load(str(src))
    out = Path(out)
    with tempfile.TemporaryDirectory() as tmp:
        pre, q = os.path.join(tmp, "pre.onnx"), os.path.join(tmp, "int8.onnx")
        # the graph's symbolic (dynamic) shapes defeat the symbolic pass; ONNX shape inference suffices
        quant_pre_process(str(src), pre, skip_symbolic_shape=True)
        nodes = onnx.load(pre).graph.node
        head = [n.name for n in nodes if n.op_type == "Conv" and n.name.startswith(HEAD_PREFIX)]
        if len(head) != 3:
            raise ConfigError(f"{src}: expected the Detect head's 3 output convs ({HEAD_PREFIX}...), found {head}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_static(
                pre,
                q,
                Reader(),
                quant_format=QuantFormat.QDQ,
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                op_types_to_quantize=["Conv"],
                nodes_to_exclude=head,
                calibrate_method=CalibrationMethod.MinMax,
                # 7-bit weights: without VNNI (AVX2 only, e.g. this project's AMD EPYC) ONNX Runtime's U8S8
                # convs sum in int16 with saturation, which cost 0.94 -> 0.62 mAP@0.5 on the tests' model;
                # the file must run right on any CPU, and the lost bit costs little where VNNI is
                reduce_range=True,
            )
        proto = onnx.load(q)
    # quantize_static drops the metadata: carry the float export's over, marked int8
    meta = {entry.key: entry.value for entry in model.metadata_props}
    if "args" in meta:
        args = ast.literal_eval(meta["args"])
        meta["args"] = str({**args, "quantize": 8})
    meta["quantized"] = "int8"
    del proto.metadata_props[:]
    for key, value in meta.items():
        proto.metadata_props.add(key=key, value=value)
    write_bytes_atomic(out, proto.SerializeToString())
    return out


def calibration_subset(images: Sequence[Path], count: int = 64) -> list[Path]:
    """``count`` images spread evenly over ``images`` (a split's sorted files) for int8 calibration."""
    step = max(len(images) // max(count, 1), 1)
    return list(images[::step][:count])


class OnnxDetector(BaseDetector):
    """ONNX Runtime detector (CPU execution provider by default); same ``detect`` API as :class:`Detector`.

    Reads both output layouts (:data:`LAYOUTS`) and both metadata styles (ultralytics-style, and the
    comma-joined names of twin exports before it). :meth:`forward` always returns twin's ``(B, N, 5 + nc)``.

    Args:
        path: ``.onnx`` file written by :func:`export_onnx`.
        imgsz: Letterbox side [px] (default: the exported one).
        threads: Intra-op threads (None = ONNX Runtime's default).
        providers: ONNX Runtime execution providers.
        **kwargs: conf_threshold, iou_threshold, max_det, rect.
    """

    def __init__(
        self,
        path: str | Path,
        imgsz: int | None = None,
        threads: int | None = None,
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
        **kwargs,
    ):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"ONNX model not found: {path}")
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=list(providers))
        except Exception as exc:  # onnxruntime raises its own exception types for bad files
            raise CheckpointError(f"{path} is not a loadable ONNX model ({type(exc).__name__}: {exc})") from None
        info = read_export_metadata(self.session.get_modelmeta().custom_metadata_map, path)
        super().__init__(info.names, imgsz or info.imgsz, **kwargs)
        #: Whether the model was quantized to int8 by :func:`quantize_onnx`.
        self.quantized = info.quantized
        #: Model label from the export (e.g. "YOLOv5s-CBAM"), with " int8" when quantized.
        self.label = info.label + (" int8" if self.quantized else "")
        output = self.session.get_outputs()[0]
        self.input_name, self.output_name = self.session.get_inputs()[0].name, output.name
        #: Raw output layout of the file, one of :data:`LAYOUTS`.
        self.layout = info.layout or layout_from_shape(output.shape, len(self.names), path)
        shape = self.session.get_inputs()[0].shape
        self.dynamic = not all(isinstance(s, int) for s in shape)
        self.rect = self.rect and self.dynamic

    def forward(self, x: np.ndarray) -> torch.Tensor:
        (out,) = self.session.run([self.output_name], {self.input_name: x})
        return torch.from_numpy(np.ascontiguousarray(to_twin_layout(out, self.layout)))


def to_twin_layout(out: np.ndarray, layout: str) -> np.ndarray:
    """A raw output in ``layout`` (:data:`LAYOUTS`) as twin's ``(B, N, 5 + nc)``."""
    if layout == "ultralytics":
        # (B, 4 + nc, N) with scores obj x cls -> (B, N, 5 + nc) with obj 1: twin's NMS then keeps the same
        # boxes as from the yolov5 layout (its obj > conf pre-filter is implied by obj x cls > conf)
        out = out.transpose(0, 2, 1)
        out = np.concatenate((out[..., :4], np.ones_like(out[..., :1]), out[..., 4:]), 2)
    return out


def layout_from_shape(shape: Sequence[int | str | None], nc: int, path: str | Path) -> str:
    """The layout of an output whose metadata does not name one: 5 + nc values last, or 4 + nc first."""
    if len(shape) == 3 and shape[2] == 5 + nc:
        return "yolov5"
    if len(shape) == 3 and shape[1] == 4 + nc:
        return "ultralytics"
    raise ConfigError(f"{path}: output shape {list(shape)} is neither (B, N, 5 + {nc}) nor (B, 4 + {nc}, N)")
