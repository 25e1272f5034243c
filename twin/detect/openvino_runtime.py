"""The OpenVINO detector: a twin ONNX export (float or int8, either output layout) run by OpenVINO's CPU plugin,
with the same ``detect`` API as the eager and ONNX Runtime detectors.

Why a second ONNX runtime: OpenVINO runs the int8 QDQ model of :func:`twin.detect.export.quantize_onnx` with
int8 kernels on CPUs without VNNI (AVX2 only), where ONNX Runtime's int8 convs are no faster than its float
ones; on the project's 2-core AMD EPYC the int8 model ran a 640x480 frame in about 0.7x the time of ONNX
Runtime's float model (benchmarks/RESULTS.md, ``bench_detector --part fps``). On float models both run alike.

OpenVINO compiles a model for one input shape: each new ``(B, 3, H, W)`` the detector meets is compiled once
and kept (a cell meets one: 640x480 at batch 1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from twin.detect.export import layout_from_shape, read_export_metadata, to_twin_layout
from twin.detect.infer import BaseDetector
from twin.errors import CheckpointError, ConfigError

#: OpenVINO's CPU plugin (the only device twin runs it on: the cell's computer has no accelerator).
DEVICE = "CPU"


class OpenVinoDetector(BaseDetector):
    """OpenVINO detector for a ``.onnx`` file written by :func:`twin.detect.export.export_onnx` or
    :func:`twin.detect.export.quantize_onnx`; same ``detect`` API as :class:`twin.detect.infer.Detector`.

    Args:
        path: The ``.onnx`` file.
        imgsz: Letterbox side [px] (default: the exported one).
        threads: Inference threads (None = OpenVINO's default, all cores).
        **kwargs: conf_threshold, iou_threshold, max_det, rect.
    """

    def __init__(self, path: str | Path, imgsz: int | None = None, threads: int | None = None, **kwargs):
        import onnx

        try:
            import openvino as ov
        except ImportError:
            raise ConfigError(
                "the openvino runtime needs OpenVINO: pip install 'twin[openvino]' (or choose --runtime onnxruntime)"
            ) from None
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"ONNX model not found: {path}")
        try:
            meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
            self._core = ov.Core()
            self._model = self._core.read_model(str(path))
        except Exception as exc:  # onnx and OpenVINO raise their own exception types for bad files
            raise CheckpointError(f"{path} is not a loadable ONNX model ({type(exc).__name__}: {exc})") from None
        info = read_export_metadata(meta, path)
        super().__init__(info.names, imgsz or info.imgsz, **kwargs)
        #: Whether the model was quantized to int8 by :func:`twin.detect.export.quantize_onnx`.
        self.quantized = info.quantized
        #: Model label from the export, with " int8" when quantized.
        self.label = info.label + (" int8" if self.quantized else "")
        self.layout = info.layout or _layout_of(self._model, len(self.names), path)
        self.dynamic = self._model.inputs[0].get_partial_shape().is_dynamic
        self.rect = self.rect and self.dynamic
        # LATENCY: one stream, all threads on the one request (batch 1, a frame at a time)
        self._config: dict[str, object] = {"PERFORMANCE_HINT": "LATENCY"}
        if threads:
            self._config["INFERENCE_NUM_THREADS"] = int(threads)
        self._requests: dict[tuple[int, ...], object] = {}

    def _request(self, shape: tuple[int, ...]):
        """The infer request of the model compiled for input ``shape`` (compiled at the first call)."""
        request = self._requests.get(shape)
        if request is None:
            model = self._model.clone()
            if self.dynamic:
                model.reshape({model.inputs[0].any_name: list(shape)})
            request = self._core.compile_model(model, DEVICE, self._config).create_infer_request()
            self._requests[shape] = request
        return request

    def forward(self, x: np.ndarray) -> torch.Tensor:
        request = self._request(tuple(int(s) for s in x.shape))
        request.infer({0: x})
        out = np.array(request.get_output_tensor(0).data)  # a copy: the request reuses its buffer
        return torch.from_numpy(np.ascontiguousarray(to_twin_layout(out, self.layout)))


def _layout_of(model, nc: int, path: str | Path) -> str:
    """The output layout of a model whose metadata names none, from its output shape."""
    shape = model.outputs[0].get_partial_shape()
    dims = [d.get_length() if d.is_static else None for d in shape]
    return layout_from_shape(dims, nc, path)
