"""ONNX export of a detector checkpoint and the ONNX Runtime detector with the same API as the eager one."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import torch

from twin.detect.checkpoint import load_model
from twin.detect.infer import BaseDetector
from twin.errors import CheckpointError, ConfigError
from twin.fileio import write_bytes_atomic

OPSET = 17


def export_onnx(checkpoint: str | Path, out: str | Path, imgsz: int | None = None, dynamic: bool = True) -> Path:
    """Export the BN-fused model to ONNX; class names and image size go into the metadata.

    Args:
        checkpoint: Detector checkpoint.
        out: ``.onnx`` file to write.
        imgsz: Trace size [px] (default: the checkpoint's).
        dynamic: Dynamic batch, height and width axes.

    Returns:
        The written path.
    """
    import onnx

    model, _ = load_model(checkpoint)
    model.fuse().eval()
    size = imgsz or model.config.imgsz
    dummy = torch.zeros(1, 3, size, size)
    axes = {"images": {0: "batch", 2: "height", 3: "width"}, "output": {0: "batch", 1: "anchors"}} if dynamic else None
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (dummy,),
            buf,
            input_names=["images"],
            output_names=["output"],
            opset_version=OPSET,
            dynamic_axes=axes,
            dynamo=False,
        )
    proto = onnx.load_from_string(buf.getvalue())
    for key, value in (("names", ",".join(model.config.names)), ("imgsz", str(size)), ("model", model.config.label)):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    out = Path(out)
    write_bytes_atomic(out, proto.SerializeToString())
    return out


class OnnxDetector(BaseDetector):
    """ONNX Runtime detector (CPU execution provider by default); same ``detect`` API as :class:`Detector`.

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
        meta = self.session.get_modelmeta().custom_metadata_map
        if "names" not in meta:
            raise ConfigError(f"{path} has no class names in its metadata; export it with twin.detect.export")
        super().__init__(tuple(meta["names"].split(",")), imgsz or int(meta["imgsz"]), **kwargs)
        shape = self.session.get_inputs()[0].shape
        self.dynamic = not all(isinstance(s, int) for s in shape)
        self.rect = self.rect and self.dynamic

    def forward(self, x: np.ndarray) -> torch.Tensor:
        (out,) = self.session.run(["output"], {"images": x})
        return torch.from_numpy(out)
