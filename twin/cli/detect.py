"""``twin train``, ``twin eval``, ``twin detect`` and ``twin export``: thin wrappers over twin.detect."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from twin.cli.args import add_progress_flag, fraction, int_at_least, random_seed, show_progress
from twin.detect import SHIPPED_WEIGHTS
from twin.detect.config import LAYOUTS as ONNX_LAYOUTS
from twin.detect.config import RUNTIMES
from twin.errors import ConfigError

_positive = int_at_least(1)


def _weights_help() -> str:
    return f"detector checkpoint (default: the shipped YOLOv5s-I, {SHIPPED_WEIGHTS.name})"


def add_runtime_flag(p: argparse.ArgumentParser) -> None:
    """``--runtime``: what runs the detector (twin.detect.config.RUNTIMES)."""
    p.add_argument(
        "--runtime",
        choices=RUNTIMES,
        default="torch",
        help="what runs the detector: torch (default; an --onnx model then runs on onnxruntime), onnxruntime or "
        "openvino (the --onnx model, else the checkpoint's ONNX export, cached)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    """Add the detector subcommands to the ``twin`` parser."""
    from twin.detect.config import BOX_LOSSES, OPTIMIZERS, SCALES
    from twin.detect.presets import PRESETS

    p = sub.add_parser(
        "train",
        help="train YOLOv5 / YOLOv5s-I on a YOLO-layout dataset",
        description="Train a detector (default: the paper's YOLOv5s-I = YOLOv5s + CBAM after the neck C3 blocks + "
        "EIoU box loss; Adam, batch 8, beta1 0.92, weight decay 5e-4). Writes OUT/weights/{last,best}.pt every "
        "epoch, results.csv and plots. Flags override the preset; the preset overrides the defaults.",
    )
    p.add_argument("--data", type=Path, required=True, help="data.yaml (ultralytics style)")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="cpu: 256 px, 500 imgs x 10 epochs (7-42 min on 2 cores); paper: 640 px, 300 epochs, a GPU",
    )
    p.add_argument("--out", type=Path, default=Path("runs/train"), help="run folder (default runs/train)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue OUT/weights/last.pt where it stopped, with its saved settings but for how this machine runs "
        "it (--device, --bf16/--no-bf16, --workers, --eval-every; saved bf16 becomes float32 on a CPU without "
        "native bf16); --epochs may set a new total",
    )
    p.add_argument(
        "--resume-from",
        type=Path,
        metavar="CKPT",
        help="with --resume and an OUT without weights: continue this checkpoint (a packed one from --pack)",
    )
    p.add_argument(
        "--pack",
        type=Path,
        metavar="FILE",
        help="after every epoch also write a ~29 MB packed checkpoint here (to commit; resume it with --resume-from)",
    )
    p.add_argument("--scale", choices=sorted(SCALES), help="model scale (default s)")
    p.add_argument("--no-cbam", dest="cbam", action="store_false", default=None, help="plain YOLOv5 (no CBAM)")
    p.add_argument("--box-loss", choices=BOX_LOSSES, help="box regression loss (default eiou)")
    p.add_argument("--imgsz", type=_positive, help="square training size in px, multiple of 32 (default 640)")
    p.add_argument(
        "--load-size",
        type=_positive,
        help="long side [px] images are kept at; above --imgsz, training sees random --imgsz windows at that "
        "scale and the model infers at it (native scale: --imgsz 320 --load-size 640)",
    )
    p.add_argument("--init-weights", type=Path, help="start from this checkpoint's weights (fresh schedule)")
    p.add_argument("--epochs", type=_positive, help="epochs (default 100)")
    p.add_argument("--batch", type=_positive, help="batch size (default 8)")
    p.add_argument("--optimizer", choices=OPTIMIZERS, help="adam (paper, default) or sgd")
    p.add_argument("--lr0", type=float, help="initial learning rate (default 0.001)")
    p.add_argument("--cos-lr", action="store_true", default=None, help="cosine LR decay instead of linear")
    p.add_argument("--seed", type=random_seed, help="seed (default 0)")
    p.add_argument("--device", help="cpu, cuda or cuda:N (default cpu); multi-GPU: torchrun --nproc_per_node N")
    p.add_argument(
        "--bf16",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="bfloat16 autocast on CPU / float16 AMP on CUDA",
    )
    p.add_argument("--workers", type=int, help="data loader processes (default 0)")
    p.add_argument("--limit-train", type=_positive, help="use only the first N training images")
    p.add_argument("--limit-val", type=_positive, help="use only the first N validation images")
    p.add_argument("--eval-every", type=_positive, help="validate every N epochs (default 1)")
    add_progress_flag(p)
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "eval",
        help="P, R, mAP@0.5, mAP@0.5:0.95 (per class, COCO sizes) and FPS of a detector",
        description="Evaluate with the YOLOv5 validation rules (conf 0.001, NMS IoU 0.6, 300 detections, IoU "
        "0.50:0.05:0.95, 101-point AP, P/R at max mean F1) plus COCO AP small/medium/large (faster-coco-eval), "
        "and FPS at batch 1 including pre- and post-processing.",
    )
    p.add_argument("--data", type=Path, required=True, help="data.yaml")
    p.add_argument("--weights", type=Path, default=SHIPPED_WEIGHTS, help=_weights_help())
    p.add_argument("--onnx", type=Path, help="evaluate this ONNX model (twin export, fp32 or --int8) instead")
    add_runtime_flag(p)
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split (default test)")
    p.add_argument("--imgsz", type=_positive, help="letterbox size in px (default: the checkpoint's)")
    p.add_argument("--batch", type=_positive, default=8, help="batch size for the metrics pass (default 8)")
    p.add_argument("--limit", type=_positive, help="evaluate only the first N images")
    p.add_argument("--fps-images", type=int, default=20, help="images timed at batch 1 for FPS (0 = skip)")
    p.add_argument("--save-predictions", type=Path, metavar="FILE", help="write COCO-format detections (JSON)")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write PR curve and confusion matrix PNGs here")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    add_progress_flag(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "detect",
        help="find parts in images",
        description="Run a detector on image files; prints class, score, box and pixel centre of each detection.",
    )
    p.add_argument("images", nargs="+", type=Path, help="image files (PNG/JPEG)")
    p.add_argument("--weights", type=Path, default=SHIPPED_WEIGHTS, help=_weights_help())
    p.add_argument("--onnx", type=Path, help="run this ONNX model (on ONNX Runtime or --runtime openvino)")
    add_runtime_flag(p)
    p.add_argument("--conf", type=fraction, default=0.25, help="score threshold (default 0.25)")
    p.add_argument("--iou", type=fraction, default=0.45, help="NMS IoU (default 0.45)")
    p.add_argument("--imgsz", type=_positive, help="letterbox size in px (default: the checkpoint's)")
    p.add_argument("--save-vis", type=Path, metavar="DIR", help="write images with the detections drawn here")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser(
        "export",
        help="export a detector checkpoint to ONNX",
        description="Export to ONNX (BN fused, "
        "dynamic batch/height/width, class names in the metadata) for ONNX Runtime; with --int8, also "
        "quantize the convs to int8 (static, calibrated on training images) for the fastest CPU path.",
    )
    p.add_argument("--weights", type=Path, default=SHIPPED_WEIGHTS, help=_weights_help())
    p.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    p.add_argument("--imgsz", type=_positive, help="trace size in px (default: the checkpoint's)")
    p.add_argument(
        "--layout",
        choices=ONNX_LAYOUTS,
        default="ultralytics",
        help="raw output layout: ultralytics (default: (B, 4+nc, N), what ultralytics' YOLO() decodes) or yolov5 "
        "((B, N, 5+nc) with objectness, YOLOv5's own); twin reads both",
    )
    p.add_argument("--int8", action="store_true", help="write an int8-quantized model (needs --calib-data)")
    p.add_argument("--calib-data", type=Path, metavar="DATA_YAML", help="data.yaml whose train images calibrate int8")
    p.add_argument(
        "--calib-images", type=_positive, default=64, help="calibration images, spread over the split (default 64)"
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    p.set_defaults(func=cmd_export)


def cmd_train(args: argparse.Namespace) -> dict:
    from twin.detect.presets import preset
    from twin.detect.train import TrainConfig, train

    settings: dict[str, Any] = {"data": str(args.data), "out": str(args.out)}
    if args.preset:
        settings.update(preset(args.preset))
    flags = {
        "scale": args.scale,
        "cbam": args.cbam,
        "box_loss": args.box_loss,
        "imgsz": args.imgsz,
        "load_size": args.load_size,
        "init_weights": str(args.init_weights) if args.init_weights else None,
        "epochs": args.epochs,
        "batch": args.batch,
        "optimizer": args.optimizer,
        "lr0": args.lr0,
        "cos_lr": args.cos_lr,
        "seed": args.seed,
        "device": args.device,
        "bf16": args.bf16,
        "workers": args.workers,
        "limit_train": args.limit_train,
        "limit_val": args.limit_val,
        "eval_every": args.eval_every,
    }
    settings.update({k: v for k, v in flags.items() if v is not None})
    if settings.get("imgsz", 640) % 32:
        raise ConfigError(f"--imgsz must be a multiple of 32 px, got {settings['imgsz']}")
    if args.resume_from is not None and not args.resume:
        raise ConfigError("--resume-from continues a run: add --resume")
    if args.resume:  # the run's saved settings apply (data and out from this command, and how this machine
        # runs the steps); --epochs may change its length
        from twin.detect.train import MACHINE_SETTINGS

        return train(
            TrainConfig(**settings),
            resume=True,
            progress=show_progress(args),
            log=_log,
            epochs=args.epochs,
            resume_from=args.resume_from,
            pack=args.pack,
            machine={k: flags[k] for k in MACHINE_SETTINGS if flags.get(k) is not None},
        )
    return train(TrainConfig(**settings), progress=show_progress(args), log=_log, pack=args.pack)


def _log(line: str) -> None:
    """Training's per-epoch lines go to stderr: stdout holds the one summary document."""
    print(line, file=sys.stderr, flush=True)


def cmd_eval(args: argparse.Namespace) -> dict:
    from twin.detect.data import DetectionDataset, load_data_yaml
    from twin.detect.evaluate import evaluate, open_for_eval, time_batch1
    from twin.fileio import write_json_atomic

    spec = load_data_yaml(args.data)
    model = open_for_eval(args.weights, onnx=args.onnx, runtime=args.runtime, imgsz=args.imgsz, device=args.device)
    model.check_classes(spec.names, args.data)
    dataset = DetectionDataset(spec, args.split, model.imgsz, augment=False, limit=args.limit)
    result = evaluate(
        model.forward, dataset, model.names, batch_size=args.batch, device=model.device, progress=show_progress(args)
    )
    summary = {
        "command": "eval",
        ("onnx" if model.onnx else "weights"): model.source,
        "model": model.label,
        "split": args.split,
        "imgsz": model.imgsz,
        **result.summary(),
    }
    if args.fps_images and dataset.paths:
        seconds = time_batch1(model.detector, dataset.paths[: args.fps_images])
        summary["fps_batch1"] = round(1 / seconds, 2)
        summary["ms_per_image_batch1"] = round(seconds * 1000, 2)
    if args.save_predictions:
        write_json_atomic(args.save_predictions, result.predictions)
        summary["predictions"] = str(args.save_predictions)
    if args.plots:
        from twin.detect.plots import plot_run

        args.plots.mkdir(parents=True, exist_ok=True)
        summary["plots"] = [str(p) for p in plot_run(args.plots, [], result)[1:]]
    return summary


def cmd_detect(args: argparse.Namespace) -> dict:
    from twin.detect.infer import as_rgb_image, draw_detections, load_detector
    from twin.fileio import write_png_atomic

    det = load_detector(
        args.weights,
        onnx=args.onnx,
        runtime=args.runtime,
        imgsz=args.imgsz,
        device=args.device,
        conf_threshold=args.conf,
        iou_threshold=args.iou,
    )
    results = []
    if args.save_vis:
        args.save_vis.mkdir(parents=True, exist_ok=True)
    for path in args.images:
        image = as_rgb_image(path)
        t0 = time.perf_counter()
        found = det.detect(image)
        ms = (time.perf_counter() - t0) * 1000
        entry = {"image": str(path), "ms": round(ms, 2), "detections": [d.to_dict() for d in found]}
        if args.save_vis:
            vis = args.save_vis / (path.stem + "_det.png")
            write_png_atomic(vis, draw_detections(image, found))
            entry["vis"] = str(vis)
        results.append(entry)
    backend = args.runtime if args.runtime != "torch" else ("onnxruntime" if args.onnx else "torch")
    return {"command": "detect", "backend": backend, "images": results}


def cmd_export(args: argparse.Namespace) -> dict:
    from twin.detect.data import load_data_yaml
    from twin.detect.export import calibration_subset, export_onnx, quantize_onnx

    if not args.int8 and args.calib_data is not None:
        raise ConfigError("--calib-data only calibrates an int8 export; add --int8 or leave it out")
    if not args.int8:
        path = export_onnx(args.weights, args.out, imgsz=args.imgsz, layout=args.layout)
        return {"command": "export", "weights": str(args.weights), "onnx": str(path), "bytes": path.stat().st_size}
    if args.calib_data is None:
        raise ConfigError("--int8 needs --calib-data DATA_YAML (its train images calibrate the activation ranges)")
    images = load_data_yaml(args.calib_data).images("train")
    if not images:
        raise ConfigError(f"the train split of {args.calib_data} has no images to calibrate int8 with")
    calib = calibration_subset(images, args.calib_images)
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = export_onnx(args.weights, Path(tmp) / "fp32.onnx", imgsz=args.imgsz, layout=args.layout)
        path = quantize_onnx(fp32, args.out, calib)
    return {
        "command": "export",
        "weights": str(args.weights),
        "onnx": str(path),
        "bytes": path.stat().st_size,
        "int8": True,
        "calibration_images": len(calib),
    }
