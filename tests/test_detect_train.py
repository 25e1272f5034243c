"""Training, checkpoints, resume, inference, ONNX and the CLI on a tiny model and a toy shapes dataset."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from twin.cli import main
from twin.detect.augment import AugmentConfig
from twin.detect.checkpoint import export_fp16, load_model, read_checkpoint
from twin.detect.data import DetectionDataset, load_data_yaml, read_image
from twin.detect.device import resolve_device
from twin.detect.evaluate import evaluate
from twin.detect.export import OnnxDetector, export_onnx
from twin.detect.infer import Detector
from twin.detect.shapes import make_shapes_dataset
from twin.detect.train import TrainConfig, train
from twin.errors import CheckpointError, ConfigError

NO_AUG = AugmentConfig(hsv_h=0, hsv_s=0, hsv_v=0, translate=0, scale=0, fliplr=0, mosaic=0)


def _tiny(data: Path, out: Path, **kw) -> TrainConfig:
    settings = dict(
        data=str(data),
        out=str(out),
        scale="n",
        width=0.125,
        imgsz=96,
        epochs=2,
        batch=4,
        nbs=4,
        lr0=0.01,
        warmup_epochs=0,
        ema_decay=0.9,
        ema_tau=5,
        seed=0,
    )
    settings.update(kw)
    return TrainConfig(**settings)


@pytest.fixture(scope="module")
def shapes(tmp_path_factory) -> Path:
    """8 training images of 128 x 96 px, validated on the same images (an overfitting check)."""
    root = tmp_path_factory.mktemp("shapes")
    data = make_shapes_dataset(root, n_train=8, n_val=0, n_test=0, size=(128, 96), seed=0)
    doc = yaml.safe_load(data.read_text())
    doc["val"] = "images/train"
    doc["test"] = "images/train"
    data.write_text(yaml.safe_dump(doc))
    return data


@pytest.fixture(scope="module")
def overfit(shapes: Path, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("run") / "overfit"
    # 8 images / batch 4 x 60 epochs = 120 Adam steps (about 60 were too few to learn objectness)
    cfg = _tiny(shapes, out, imgsz=128, epochs=60, eval_every=60, aug=NO_AUG)
    return train(cfg, progress=False, log=lambda line: None)


def test_tiny_model_overfits_few_images(overfit: dict) -> None:
    assert overfit["final_val"]["map50"] > 0.9
    assert Path(overfit["best"]).is_file()
    out = Path(overfit["out"])
    for name in ("results.csv", "results.png", "pr_curve.png", "confusion_matrix.png"):
        assert (out / name).stat().st_size > 0
    assert len((out / "results.csv").read_text().splitlines()) == 61  # header + one row per epoch


def test_checkpoint_round_trip_and_fp16(overfit: dict, shapes: Path, tmp_path: Path) -> None:
    model, state = load_model(overfit["best"])
    assert model.config.names == ("square", "disc", "triangle") and model.config.imgsz == 128
    x = torch.rand(1, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    ema = state["ema"]
    again, _ = load_model(overfit["best"])
    with torch.no_grad():
        torch.testing.assert_close(model(x), again(x))
    assert all(torch.equal(v.float(), again.state_dict()[k].float()) for k, v in ema.items())
    slim = tmp_path / "slim.pt"
    export_fp16(overfit["best"], slim, extra={"note": "test"})
    assert slim.stat().st_size < Path(overfit["best"]).stat().st_size / 3
    half, slim_state = load_model(slim)
    assert slim_state["note"] == "test" and "optimizer" not in slim_state
    spec = load_data_yaml(shapes)
    ds = DetectionDataset(spec, "val", 128)
    full_map = evaluate(model, ds, spec.names).map50
    half_map = evaluate(half, ds, spec.names).map50
    assert abs(full_map - half_map) < 0.01


def test_resume_continues_the_same_run(shapes: Path, tmp_path: Path) -> None:
    straight = train(_tiny(shapes, tmp_path / "straight", epochs=2, eval_every=2), progress=False, log=lambda r: None)

    class InterruptError(Exception):
        pass

    def stop_after_first_epoch(line: str) -> None:
        raise InterruptError  # called right after epoch 1's checkpoint is written

    cfg = _tiny(shapes, tmp_path / "resumed", epochs=2, eval_every=2)
    with pytest.raises(InterruptError):
        train(cfg, progress=False, log=stop_after_first_epoch)
    assert read_checkpoint(tmp_path / "resumed" / "weights" / "last.pt")["epoch"] == 0
    resumed = train(cfg, resume=True, progress=False, log=lambda r: None)
    a = read_checkpoint(straight["last"])
    b = read_checkpoint(resumed["last"])
    assert b["epoch"] == 1 and len(b["history"]) == 2
    for key in ("model", "ema"):
        for name, value in a[key].items():
            torch.testing.assert_close(value, b[key][name], rtol=0, atol=0, msg=f"{key}.{name} differs")


def test_a_packed_checkpoint_continues_the_run_in_another_folder(shapes: Path, tmp_path: Path) -> None:
    # the end of a session: a packed checkpoint (half the size) is all that survives; the next session
    # continues the same schedule from it in a fresh folder, on the dataset wherever it was regenerated
    class InterruptError(Exception):
        pass

    def stop_after_first_epoch(line: str) -> None:
        raise InterruptError

    packed = tmp_path / "carry" / "run.pt"
    packed.parent.mkdir()
    cfg = _tiny(shapes, tmp_path / "session1", epochs=3, eval_every=3)
    with pytest.raises(InterruptError):
        train(cfg, progress=False, log=stop_after_first_epoch, pack=packed)
    full = read_checkpoint(tmp_path / "session1" / "weights" / "last.pt")
    small = read_checkpoint(packed)
    assert small["packed"] and small["epoch"] == 0 and small["ema_updates"] == full["ema_updates"]
    assert all(v.dtype == torch.float16 for v in small["model"].values() if v.is_floating_point())
    assert all("exp_avg" not in v for v in small["optimizer"]["state"].values())
    assert packed.stat().st_size < 0.35 * (tmp_path / "session1" / "weights" / "last.pt").stat().st_size
    for name, value in small["model"].items():  # the model continues from the EMA weights
        torch.testing.assert_close(value, small["ema"][name])
    cfg2 = dataclasses.replace(cfg, out=str(tmp_path / "session2"))
    resumed = train(cfg2, resume=True, resume_from=packed, progress=False, log=lambda r: None)
    last = read_checkpoint(resumed["last"])
    assert last["epoch"] == 2 and [r["epoch"] for r in last["history"]] == [1, 2, 3]
    assert last["ema_updates"] > full["ema_updates"]
    assert np.isfinite(resumed["best_fitness"])
    with pytest.raises(ConfigError, match="already holds"):
        train(cfg2, resume=True, resume_from=packed, progress=False, log=lambda r: None)


def test_a_resumed_run_takes_this_machines_settings_and_leaves_emulated_bf16(
    shapes: Path, tmp_path: Path, monkeypatch
) -> None:
    import twin.detect.train as train_module

    class InterruptError(Exception):
        pass

    def stop(line: str) -> None:
        if line.startswith("{"):  # an epoch's row: its checkpoint is written
            raise InterruptError

    cfg = _tiny(shapes, tmp_path / "run", epochs=3, eval_every=3, bf16=True)
    monkeypatch.setattr(train_module, "cpu_has_native_bf16", lambda: True)  # the first machine has bf16
    with pytest.raises(InterruptError):
        train(cfg, progress=False, log=stop)
    monkeypatch.setattr(train_module, "cpu_has_native_bf16", lambda: False)  # this one emulates it
    with pytest.raises(ConfigError, match="keeps its"):
        train(cfg, resume=True, progress=False, log=lambda r: None, machine={"imgsz": 64})
    lines: list[str] = []

    def stop_again(line: str) -> None:
        lines.append(line)
        stop(line)

    with pytest.raises(InterruptError):
        train(cfg, resume=True, progress=False, log=stop_again, machine={"eval_every": 1})
    assert any("float32" in line for line in lines)
    saved = read_checkpoint(tmp_path / "run" / "weights" / "last.pt")
    assert saved["epoch"] == 1
    assert saved["train_config"]["bf16"] is False and saved["train_config"]["eval_every"] == 1
    assert saved["train_config"]["imgsz"] == cfg.imgsz  # what is trained stays the run's own
    kept = train(cfg, resume=True, progress=False, log=lambda r: None, machine={"bf16": True})
    assert read_checkpoint(kept["last"])["train_config"]["bf16"] is True


def test_training_never_overwrites_a_previous_run(overfit: dict, shapes: Path) -> None:
    best = Path(overfit["best"])
    before = best.read_bytes()
    with pytest.raises(ConfigError, match="--resume"):
        train(_tiny(shapes, Path(overfit["out"]), epochs=1), progress=False)
    assert best.read_bytes() == before


def test_detector_returns_classes_boxes_centres(overfit: dict, shapes: Path) -> None:
    det = Detector.from_checkpoint(overfit["best"], conf_threshold=0.1)
    image_path = sorted((shapes.parent / "images" / "train").glob("*.png"))[0]
    found = det.detect(image_path)
    labels = np.loadtxt(shapes.parent / "labels" / "train" / (image_path.stem + ".txt"), ndmin=2)
    h, w = read_image(image_path).shape[:2]
    centres = np.array([d.centre for d in found])
    for c, cx, cy, _, _ in labels:
        # every part is found: a detection of its class with its centre within 4 px
        dist = np.hypot(centres[:, 0] - cx * w, centres[:, 1] - cy * h)
        k = int(dist.argmin())
        assert dist[k] < 4.0 and found[k].class_id == int(c)
        assert found[k].class_name == ("square", "disc", "triangle")[int(c)]
    batch = det.detect([image_path, image_path])
    assert len(batch) == 2 and len(batch[0]) == len(found)


def test_eager_and_onnx_agree(overfit: dict, shapes: Path, tmp_path: Path) -> None:
    eager = Detector.from_checkpoint(overfit["best"], conf_threshold=0.1)
    images = sorted((shapes.parent / "images" / "train").glob("*.png"))[:4]
    x, _ = eager.preprocess([read_image(p) for p in images])
    for layout in ("yolov5", "ultralytics"):
        ort = OnnxDetector(export_onnx(overfit["best"], tmp_path / f"{layout}.onnx", layout=layout), conf_threshold=0.1)
        assert ort.names == eager.names
        if layout == "yolov5":  # the eager model's own raw layout
            np.testing.assert_allclose(ort.forward(x).numpy(), eager.forward(x).numpy(), rtol=1e-3, atol=1e-3)
        for p in images:
            a, b = eager.detect(p), ort.detect(p)
            assert a and [d.class_id for d in a] == [d.class_id for d in b]
            np.testing.assert_allclose([d.box for d in a], [d.box for d in b], atol=0.05)
            np.testing.assert_allclose([d.score for d in a], [d.score for d in b], atol=1e-4)


def test_int8_onnx_quantizes_the_body_and_keeps_the_metadata(overfit: dict, shapes: Path, tmp_path: Path) -> None:
    """Static int8 quantization of the convs (head and decoding in float): same names, a quantized graph."""
    import onnx

    from twin.detect.export import HEAD_PREFIX, quantize_onnx

    images = sorted((shapes.parent / "images" / "train").glob("*.png"))
    fp32 = OnnxDetector(export_onnx(overfit["best"], tmp_path / "tiny.onnx"), conf_threshold=0.1)
    int8 = OnnxDetector(quantize_onnx(tmp_path / "tiny.onnx", tmp_path / "tiny_int8.onnx", images), conf_threshold=0.1)
    assert int8.quantized and not fp32.quantized and int8.names == fp32.names and int8.label.endswith(" int8")
    graph = onnx.load(str(tmp_path / "tiny_int8.onnx")).graph
    dequantized = {n.output[0] for n in graph.node if n.op_type == "DequantizeLinear"}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    head = [n for n in convs if n.name.startswith(HEAD_PREFIX)]
    assert len(head) == 3 and not any(n.input[1] in dequantized for n in head)  # float head weights
    body = [n for n in convs if not n.name.startswith(HEAD_PREFIX)]
    assert all(n.input[1] in dequantized for n in body)  # every other conv has int8 weights


def test_int8_onnx_keeps_the_shipped_detectors_detections(tmp_path: Path) -> None:
    """On rendered cell images the int8 model finds what the float one finds, at nearly its mAP. Checked on the
    shipped YOLOv5s-I, the model users quantize: the tests' 8-channel toy model loses 0.94 -> 0.78 mAP@0.5 in
    int8 on a CPU without VNNI (AMD EPYC, AVX2 only) whatever the int8 scheme, while keeping it on a Xeon."""
    from twin.data.config import DatasetConfig
    from twin.data.generate import generate_dataset
    from twin.detect import SHIPPED_WEIGHTS
    from twin.detect.export import quantize_onnx
    from twin.detect.openvino_runtime import OpenVinoDetector

    data = tmp_path / "cell"
    generate_dataset(data, DatasetConfig(num=8, seed=11), workers=1, progress=False)
    spec = load_data_yaml(data / "data.yaml")
    images = [p for split in spec.splits for p in spec.images(split)]
    # at the shipped model's own size: trained at the parts' native scale, at 320 it sees them at half their
    # size, where int8 moves boxes of the 2026-12-24 weights by up to 20 px (at 640 by less than 8)
    size = read_checkpoint(SHIPPED_WEIGHTS)["model_config"]["imgsz"]
    fp32 = OnnxDetector(export_onnx(SHIPPED_WEIGHTS, tmp_path / "s.onnx", imgsz=size), imgsz=size)
    quantize_onnx(tmp_path / "s.onnx", tmp_path / "s8.onnx", images[:4], imgsz=size)
    dataset = DetectionDataset(spec, "train", size)
    m32 = evaluate(fp32.raw_output, dataset, fp32.names).map50
    assert m32 > 0.5
    # the int8 file on both runtimes: OpenVINO runs it with its own int8 kernels
    for int8 in (OnnxDetector(tmp_path / "s8.onnx", imgsz=size), OpenVinoDetector(tmp_path / "s8.onnx", imgsz=size)):
        found = 0
        for p in images:
            a, b = fp32.detect(p), int8.detect(p)
            for d in a:  # every float detection >= 0.5 has an int8 twin of its class
                if d.score < 0.5:
                    continue
                twins = [e for e in b if e.class_id == d.class_id and np.abs(np.subtract(e.box, d.box)).max() < 8.0]
                assert twins, f"{p.name}: int8 on {type(int8).__name__} lost {d}"
                found += 1
        assert found >= len(images)
        assert evaluate(int8.raw_output, dataset, int8.names).map50 > m32 - 0.05


def test_cli_detect_eval_export(overfit: dict, shapes: Path, tmp_path: Path, capsys) -> None:
    image = sorted((shapes.parent / "images" / "train").glob("*.png"))[0]
    summary = tmp_path / "detect.json"
    rc = main(
        [
            "detect",
            str(image),
            "--weights",
            overfit["best"],
            "--save-vis",
            str(tmp_path / "vis"),
            "--json",
            str(summary),
        ]
    )
    assert rc == 0
    doc = json.loads(summary.read_text())
    dets = doc["images"][0]["detections"]
    assert dets and {"class", "score", "box_xyxy", "centre_px"} <= set(dets[0])
    assert Path(doc["images"][0]["vis"]).is_file()
    preds = tmp_path / "preds.json"
    rc = main(
        [
            "eval",
            "--data",
            str(shapes),
            "--weights",
            overfit["best"],
            "--split",
            "val",
            "--fps-images",
            "2",
            "--save-predictions",
            str(preds),
            "--json",
            str(tmp_path / "eval.json"),
        ]
    )
    assert rc == 0
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert ev["map50"] > 0.9 and ev["fps_batch1"] > 0 and "ap_small" in ev["coco"]
    assert {"image_id", "category_id", "bbox", "score"} <= set(json.loads(preds.read_text())[0])
    rc = main(["export", "--weights", overfit["best"], "--out", str(tmp_path / "m.onnx")])
    assert rc == 0 and (tmp_path / "m.onnx").stat().st_size > 0
    int8 = tmp_path / "m8.onnx"
    assert main(["export", "--weights", overfit["best"], "--out", str(int8), "--int8"]) != 0
    assert "--int8 needs --calib-data" in capsys.readouterr().err and not int8.exists()
    rc = main(["export", "--weights", overfit["best"], "--out", str(int8), "--int8", "--calib-data", str(shapes)])
    assert rc == 0 and int8.stat().st_size < (tmp_path / "m.onnx").stat().st_size
    rc = main(
        ["eval", "--data", str(shapes), "--onnx", str(int8), "--split", "val", "--json", str(tmp_path / "e8.json")]
    )
    ev8 = json.loads((tmp_path / "e8.json").read_text())
    # the CLI path; how much mAP int8 keeps is tested on the shipped detector (the toy model's int8 mAP depends on
    # the CPU: test_int8_onnx_keeps_the_shipped_detectors_detections)
    assert rc == 0 and ev8["model"].endswith(" int8") and ev8["images"] == ev["images"] and ev8["map50"] > 0.3
    # the same file on OpenVINO, and the checkpoint's own export on it
    args = ["eval", "--data", str(shapes), "--split", "val", "--fps-images", "0", "--runtime", "openvino", "--json"]
    assert main([*args[:1], "--onnx", str(int8), *args[1:], str(tmp_path / "ov8.json")]) == 0
    ov8 = json.loads((tmp_path / "ov8.json").read_text())
    assert ov8["model"] == ev8["model"] and ov8["images"] == ev["images"] and ov8["map50"] > 0.3
    assert main([*args[:1], "--weights", overfit["best"], *args[1:], str(tmp_path / "ov.json")]) == 0
    assert json.loads((tmp_path / "ov.json").read_text())["map50"] == pytest.approx(ev["map50"], abs=0.01)
    rc = main(["detect", str(image), "--weights", overfit["best"], "--runtime", "openvino", "--json", str(summary)])
    doc = json.loads(summary.read_text())
    assert rc == 0 and doc["backend"] == "openvino" and len(doc["images"][0]["detections"]) == len(dets)
    capsys.readouterr()


def test_bad_inputs_give_one_clear_message(overfit: dict, shapes: Path, tmp_path: Path, capsys) -> None:
    # data.yaml naming a missing folder
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"path": str(tmp_path), "train": "images/train", "names": ["a"]}))
    with pytest.raises(ConfigError, match="does not exist"):
        load_data_yaml(bad)
    # a label outside [0, 1]
    root = tmp_path / "ds"
    data = make_shapes_dataset(root, n_train=2, n_val=1, size=(96, 96), seed=1)
    (root / "labels" / "train" / "0000.txt").write_text("0 0.5 1.7 0.1 0.1\n")
    with pytest.raises(ConfigError, match=r"normalised to \[0, 1\]"):
        DetectionDataset(load_data_yaml(data), "train", 96)
    # class count that does not match the weights
    doc = yaml.safe_load(data.read_text())
    doc["names"] = ["a", "b"]
    doc["path"] = str(root)  # a data.yaml kept outside its dataset names the dataset's folder
    two = tmp_path / "two.yaml"
    two.write_text(yaml.safe_dump(doc))
    assert main(["eval", "--data", str(two), "--weights", overfit["best"], "--split", "val"]) == 2
    assert "detects 3 classes" in capsys.readouterr().err
    # a corrupt checkpoint
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(Path(overfit["best"]).read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable detector checkpoint"):
        load_model(corrupt)
    # a file that is not an image
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    assert main(["detect", str(text), "--weights", overfit["best"]]) == 2
    assert "is not an image" in capsys.readouterr().err
    # CUDA where there is none
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA"):
            resolve_device("cuda")
    with pytest.raises(ConfigError, match="choose cpu"):
        resolve_device("tpu")
