"""ONNX exports that other runtimes read as their own: ultralytics-style metadata (parsed here exactly the way
ultralytics' AutoBackend parses it), both output layouts, OpenCV dnn and the ONNX checker, files exported
before the metadata change, and, where the ``ultralytics`` package is installed, its own predict."""

from __future__ import annotations

import ast
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch

from twin.detect.checkpoint import save_checkpoint
from twin.detect.config import ModelConfig
from twin.detect.export import LAYOUTS, OnnxDetector, export_onnx, quantize_onnx
from twin.detect.model import YOLOv5
from twin.errors import ConfigError

NAMES = ("screwdriver", "wrench", "tee valve")  # a space: the old comma-joined names broke literal_eval on it
IMGSZ = 96


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, Path]:
    """A tiny random twin model (no training) exported in both layouts, plus a 128 x 96 px test image.

    Random weights give near-constant features; BatchNorm statistics taken from one batch keep them at unit
    scale, and the head's objectness and class biases are raised, so that it finds boxes at conf 0.25.
    """
    root = tmp_path_factory.mktemp("interop")
    torch.manual_seed(0)
    config = ModelConfig(names=NAMES, scale="n", cbam=True, imgsz=IMGSZ, width_override=0.125)
    model = YOLOv5(config)
    for bn in model.modules():
        if isinstance(bn, torch.nn.BatchNorm2d):
            bn.momentum = 1.0  # running statistics = the one batch's
    with torch.no_grad():
        model.train()(torch.rand(4, 3, IMGSZ, 128))
        for conv in model.detect.m:
            bias = conv.bias.view(model.detect.na, -1)
            bias[:, 4] += 6.0
            bias[:, 5:] += 1.5
    save_checkpoint(root / "tiny.pt", {"model_config": config.to_dict(), "model": model.eval().state_dict()})
    out = {layout: export_onnx(root / "tiny.pt", root / f"{layout}.onnx", layout=layout) for layout in LAYOUTS}
    image = np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    cv2.imwrite(str(root / "image.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    out["image"] = root / "image.png"
    return out


def _metadata(path: Path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def _as_ultralytics_reads_it(meta: dict[str, str]) -> dict:
    """ultralytics 8.4 ``BaseBackend.apply_metadata`` and ``check_class_names``, step for step."""
    meta = dict(meta)
    for k, v in meta.items():
        if k in {"stride", "batch", "channels"}:
            meta[k] = int(v)
        elif k in {"imgsz", "names", "kpt_shape", "kpt_names", "args", "end2end"} and isinstance(v, str):
            meta[k] = ast.literal_eval(v)
    meta["end2end"] = bool(meta.get("end2end", False) or meta.get("args", {}).get("nms", False))
    meta["dynamic"] = meta.get("args", {}).get("dynamic", False)
    names = meta["names"]
    assert isinstance(names, dict)
    meta["names"] = {int(k): str(v) for k, v in names.items()}
    assert max(meta["names"]) < len(meta["names"])
    return meta


def _detections(found) -> list[tuple[int, float, list[float]]]:
    return sorted(((d.class_id, d.score, list(d.box)) for d in found), key=lambda t: (-t[1], t[2]))


def _assert_same(a: list, b: list, score_tol: float, box_tol: float) -> None:
    """Same detections: classes in the same order, scores and boxes [px] within the tolerances."""
    assert [t[0] for t in a] == [t[0] for t in b]
    np.testing.assert_allclose([t[1] for t in a], [t[1] for t in b], atol=score_tol)
    np.testing.assert_allclose([t[2] for t in a], [t[2] for t in b], atol=box_tol)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_metadata_parses_the_way_ultralytics_reads_it(exports: dict[str, Path], layout: str) -> None:
    raw = _metadata(exports[layout])
    assert {"description", "author", "version", "license", "docs"} <= set(raw)
    assert "date" not in raw  # the same checkpoint exports to the same bytes
    meta = _as_ultralytics_reads_it(raw)
    assert meta["names"] == dict(enumerate(NAMES)) and meta["task"] == "detect"
    assert meta["stride"] == 32 and meta["batch"] == 1 and meta["imgsz"] == [IMGSZ, IMGSZ] and meta["channels"] == 3
    assert meta["dynamic"] is True and meta["end2end"] is False and meta["args"]["nms"] is None
    # YOLOv5's DetectMultiBackend: ``if "stride" in meta: stride, names = int(meta["stride"]), eval(meta["names"])``
    assert ast.literal_eval(raw["names"]) == dict(enumerate(NAMES))
    # twin's own keys
    assert raw["model"] == "YOLOv5n-CBAM" and raw["layout"] == layout


def test_both_layouts_give_the_same_detections(exports: dict[str, Path]) -> None:
    v5, ul = OnnxDetector(exports["yolov5"]), OnnxDetector(exports["ultralytics"])
    assert (v5.layout, ul.layout) == LAYOUTS and v5.names == ul.names == NAMES and v5.imgsz == ul.imgsz == IMGSZ
    # the declared output shapes carry the channel count (readers size their buffers from them)
    shapes = {
        layout: [
            d.dim_value or d.dim_param
            for d in onnx.load(str(exports[layout])).graph.output[0].type.tensor_type.shape.dim
        ]
        for layout in LAYOUTS
    }
    assert shapes == {
        "yolov5": ["batch", "anchors", 5 + len(NAMES)],
        "ultralytics": ["batch", 4 + len(NAMES), "anchors"],
    }
    image = cv2.cvtColor(cv2.imread(str(exports["image"])), cv2.COLOR_BGR2RGB)
    x, _ = v5.preprocess([image])
    (a,) = v5.session.run(None, {"images": x})
    (b,) = ul.session.run(None, {"images": x})
    assert a.shape == (1, b.shape[2], 5 + len(NAMES)) and b.shape[1] == 4 + len(NAMES)
    np.testing.assert_allclose(b.transpose(0, 2, 1)[..., :4], a[..., :4], atol=1e-4)
    np.testing.assert_allclose(b.transpose(0, 2, 1)[..., 4:], a[..., 5:] * a[..., 4:5], atol=1e-6)
    found = v5.detect(image)
    assert len(found) > 5 and len({d.class_id for d in found}) > 1
    _assert_same(_detections(ul.detect(image)), _detections(found), 1e-6, 1e-3)


def test_files_exported_before_still_load(exports: dict[str, Path], tmp_path: Path) -> None:
    """Comma-joined names and an int imgsz (twin before the ultralytics-style metadata); a file without
    twin's keys (another exporter's) has its layout told from the output shape."""
    proto = onnx.load(str(exports["yolov5"]))
    del proto.metadata_props[:]
    for key, value in (("names", ",".join(NAMES)), ("imgsz", str(IMGSZ)), ("model", "YOLOv5n-CBAM")):
        proto.metadata_props.add(key=key, value=value)
    onnx.save(proto, str(tmp_path / "old.onnx"))
    old = OnnxDetector(tmp_path / "old.onnx")
    assert old.names == NAMES and old.imgsz == IMGSZ and old.layout == "yolov5" and old.label == "YOLOv5n-CBAM"
    assert _detections(old.detect(exports["image"])) == _detections(
        OnnxDetector(exports["yolov5"]).detect(exports["image"])
    )

    proto = onnx.load(str(exports["ultralytics"]))
    kept = [p for p in proto.metadata_props if p.key not in ("layout", "model")]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    onnx.save(proto, str(tmp_path / "foreign.onnx"))
    assert OnnxDetector(tmp_path / "foreign.onnx").layout == "ultralytics"

    for key, value, message in (("end2end", "True", "end-to-end"), ("names", "{0: 'a', 2: 'b'}", "not 0..1")):
        proto = onnx.load(str(exports["ultralytics"]))
        next(p for p in proto.metadata_props if p.key == key).value = value
        onnx.save(proto, str(tmp_path / "bad.onnx"))
        with pytest.raises(ConfigError, match=message):
            OnnxDetector(tmp_path / "bad.onnx")
    with pytest.raises(ConfigError, match="unknown ONNX output layout"):
        export_onnx(tmp_path / "unused.pt", tmp_path / "x.onnx", layout="yolov8")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_opencv_dnn_and_the_onnx_checker_accept_the_export(exports: dict[str, Path], layout: str) -> None:
    path = exports[layout]
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    detector = OnnxDetector(path)
    image = cv2.cvtColor(cv2.imread(str(exports["image"])), cv2.COLOR_BGR2RGB)
    x, _ = detector.preprocess([image])
    (ort,) = detector.session.run(None, {"images": x})
    net = cv2.dnn.readNetFromONNX(str(path))
    net.setInput(x)
    np.testing.assert_allclose(net.forward(), ort, atol=2e-3)  # boxes in px: 2e-3 px; scores in [0, 1]


def test_int8_export_keeps_the_metadata(exports: dict[str, Path], tmp_path: Path) -> None:
    image = cv2.cvtColor(cv2.imread(str(exports["image"])), cv2.COLOR_BGR2RGB)
    int8 = quantize_onnx(exports["ultralytics"], tmp_path / "int8.onnx", [image, image[:, ::-1].copy()])
    fp32_meta, int8_meta = _metadata(exports["ultralytics"]), _metadata(int8)
    assert int8_meta.pop("quantized") == "int8"
    assert ast.literal_eval(int8_meta.pop("args")) == {**ast.literal_eval(fp32_meta.pop("args")), "quantize": 8}
    assert int8_meta == fp32_meta
    meta = _as_ultralytics_reads_it(_metadata(int8))
    assert meta["names"] == dict(enumerate(NAMES)) and meta["imgsz"] == [IMGSZ, IMGSZ]
    detector = OnnxDetector(int8)
    assert detector.quantized and detector.layout == "ultralytics" and detector.label == "YOLOv5n-CBAM int8"
    onnx.checker.check_model(onnx.load(str(int8)), full_check=True)


def test_ultralytics_predict_agrees_with_twin(exports: dict[str, Path], tmp_path: Path, monkeypatch) -> None:
    """The ultralytics package itself (an optional extra that CI does not install: see docs/detector.md)."""
    monkeypatch.setenv("YOLO_CONFIG_DIR", str(tmp_path))  # its settings file, kept out of the home folder
    monkeypatch.setenv("YOLO_OFFLINE", "1")
    pytest.importorskip("torchvision")
    ultralytics = pytest.importorskip("ultralytics")
    twin = OnnxDetector(exports["ultralytics"])
    # twin's defaults: iou 0.45 (ultralytics' is 0.7); imgsz: a dynamic export letterboxes to predict's imgsz
    result = ultralytics.YOLO(str(exports["ultralytics"]), task="detect").predict(
        str(exports["image"]), imgsz=IMGSZ, conf=twin.conf_threshold, iou=twin.iou_threshold, verbose=False
    )[0]
    assert result.names == dict(enumerate(NAMES))
    theirs = sorted(
        zip(result.boxes.cls.int().tolist(), result.boxes.conf.tolist(), result.boxes.xyxy.tolist(), strict=True),
        key=lambda t: (-t[1], t[2]),
    )
    ours = _detections(twin.detect(exports["image"]))
    assert len(ours) > 5
    _assert_same(theirs, ours, 1e-5, 1e-3)


def test_the_onnx_runtime_of_a_checkpoint_is_exported_once_and_detects_as_torch_does(
    exports: dict[str, Path], tmp_path: Path, monkeypatch
) -> None:
    from twin.detect.export import cached_onnx
    from twin.detect.infer import load_detector

    monkeypatch.setenv("TWIN_CACHE_DIR", str(tmp_path / "cache"))
    checkpoint = exports["yolov5"].parent / "tiny.pt"
    path = cached_onnx(checkpoint)
    assert path.parent == tmp_path / "cache" / "onnx" and path.name.startswith("tiny-")
    stamp = path.stat().st_mtime_ns
    assert cached_onnx(checkpoint) == path and path.stat().st_mtime_ns == stamp  # read, not exported again
    # another checkpoint's bytes, another export
    other = tmp_path / "tiny.pt"
    other.write_bytes(checkpoint.read_bytes() + b"\0")
    assert cached_onnx(other) != path
    image = cv2.cvtColor(cv2.imread(str(exports["image"])), cv2.COLOR_BGR2RGB)
    on_ort = load_detector(checkpoint, runtime="onnxruntime", threads=1)
    assert isinstance(on_ort, OnnxDetector)
    _assert_same(_detections(on_ort.detect(image)), _detections(load_detector(checkpoint).detect(image)), 1e-4, 1e-2)
    message = "unknown detector runtime 'tensorrt'; choose one of: onnxruntime, openvino, torch"
    with pytest.raises(ConfigError, match=message):
        load_detector(checkpoint, runtime="tensorrt")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_openvino_detects_what_onnx_runtime_detects(exports: dict[str, Path], layout: str) -> None:
    """The same file on OpenVINO: same names, layout and detections, also for a second input shape (compiled
    once per shape) and a batch."""
    from twin.detect.openvino_runtime import OpenVinoDetector

    ort, ov = OnnxDetector(exports[layout]), OpenVinoDetector(exports[layout])
    assert (ov.names, ov.imgsz, ov.layout, ov.label, ov.quantized) == (ort.names, IMGSZ, layout, ort.label, False)
    image = cv2.cvtColor(cv2.imread(str(exports["image"])), cv2.COLOR_BGR2RGB)
    x, _ = ort.preprocess([image])
    np.testing.assert_allclose(ov.forward(x).numpy(), ort.forward(x).numpy(), atol=2e-3)  # px and [0, 1]
    strip = np.ascontiguousarray(image[:48])
    for im in (image, strip, image):  # 128x96 letterboxes to 96x96, 128x48 to 96x64 (rect): two compiled shapes
        found = ov.detect(im)
        assert len(found) > 5
        _assert_same(_detections(found), _detections(ort.detect(im)), 1e-4, 1e-2)
    assert sorted(ov._requests) == [(1, 3, 64, 96), (1, 3, 96, 96)]
    both = ov.detect([image, image])
    assert len(both) == 2 and _detections(both[1]) == _detections(ov.detect(image))


def test_openvino_reads_int8_exports_and_says_what_is_wrong(exports: dict[str, Path], tmp_path: Path) -> None:
    from twin.detect.infer import load_detector, open_onnx
    from twin.detect.openvino_runtime import OpenVinoDetector
    from twin.errors import CheckpointError

    image = cv2.cvtColor(cv2.imread(str(exports["image"])), cv2.COLOR_BGR2RGB)
    int8 = quantize_onnx(exports["yolov5"], tmp_path / "int8.onnx", [image, image[:, ::-1].copy()])
    detector = load_detector(onnx=int8, runtime="openvino", threads=1)
    assert isinstance(detector, OpenVinoDetector) and detector.quantized and detector.label == "YOLOv5n-CBAM int8"
    assert detector.detect(image)
    with pytest.raises(CheckpointError, match="ONNX model not found"):
        OpenVinoDetector(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="is not a loadable ONNX model"):
        OpenVinoDetector(tmp_path / "junk.onnx")
    with pytest.raises(ConfigError, match="an ONNX model runs on one of: onnxruntime, openvino; got 'torch'"):
        open_onnx(int8, runtime="torch")
