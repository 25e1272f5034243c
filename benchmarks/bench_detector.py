"""The paper's detector ablation and the CPU inference paths, measured on this machine.

Part ``ablation``: baseline YOLOv5s, +CBAM, +EIoU, +CBAM+EIoU (YOLOv5s-I) trained from scratch with the same
recipe (``--recipe cpu``: that of ``twin train --preset cpu``, 256 px letterboxed; ``--recipe native``: that of
``--preset native``, 320 px windows of 640 px images, evaluated at 640, the shipped model's), seed and data on a
budget set by flags (2 CPU cores cannot train the paper's 300 epochs at 640), then evaluated on the test split
at the recipe's inference size: P, R, mAP@0.5, mAP@0.5:0.95 with
its bootstrap spread over the test images, COCO small-object AP, params, GFLOPs (640), eager FPS (640, batch 1,
with pre/post-processing, timed round-robin after all training) and training time. A difference to the baseline
within twice the standard deviation of the paired bootstrap difference (same images, same resamplings) is
called noise. Runs already finished in ``--out`` are scored again, not retrained.

Part ``fps``: one checkpoint (default the shipped YOLOv5s-I) on the 640x480 test images, batch 1 including
pre- and post-processing: eager fp32, BN-fused + channels-last, ONNX Runtime fp32, ONNX Runtime int8 (static,
convs only, calibrated on 64 training images), the same two ONNX files on OpenVINO, BN-fused + bf16 autocast
(only on a CPU with native bf16), at 640
and at the checkpoint's own size; the paths are timed round-robin (a shared machine's load hits all alike),
medians and ratios to eager within the same run, and each path's mAP on a test subset at the checkpoint's size
(where its accuracy is meaningful) to show what a faster path loses.

Part ``train``: training throughput of YOLOv5s-I on this machine's cores, one step profiled phase by phase
(data loading + augmentation + collate, forward, loss with target assignment, backward, optimiser, EMA) at
256 and 320 px (full images letterboxed) and 320 px windows of 640 px images (``--preset native``) and 640 px,
for fp32 NCHW, bf16 autocast NCHW and bf16 + channels-last (and ``torch.compile`` with ``--compile``). The
variants are timed round-robin on the same batches; medians; ratios to fp32 within the run. Whether the CPU
has native bf16 (avx512_bf16 / amx_bf16) is reported: without it bf16 is emulated and slower.

Part ``curve``: the learning curve of a long run that continues across sessions (``--run`` a run folder's
``weights/last.pt`` or the packed checkpoint committed between sessions): per validated epoch, image-steps,
cumulative training hours and validation P / mAP@0.5 / mAP@0.5:0.95; one RESULTS.md row per continuation
(``--run-label`` names a phase that started from other weights, whose history starts again at epoch 1).

Run: ``python benchmarks/bench_detector.py --data runs/data/data.yaml [--part ablation|fps|train|curve|both]
[--recipe cpu|native] [--train-images 500 --epochs 12 --imgsz 256] [--out runs/ablation] [--no-record]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import record  # noqa: E402

from twin.detect import SHIPPED_WEIGHTS  # noqa: E402
from twin.detect.checkpoint import load_model  # noqa: E402
from twin.detect.data import DetectionDataset, load_data_yaml, read_image  # noqa: E402
from twin.detect.evaluate import evaluate  # noqa: E402
from twin.detect.model import count_parameters, gflops  # noqa: E402
from twin.detect.train import TrainConfig, train  # noqa: E402

VARIANTS = {
    "baseline": {"cbam": False, "box_loss": "ciou"},
    "+CBAM": {"cbam": True, "box_loss": "ciou"},
    "+EIoU": {"cbam": False, "box_loss": "eiou"},
    "+CBAM+EIoU": {"cbam": True, "box_loss": "eiou"},
}


def _finished_run(out: Path, epochs: int) -> tuple[Path | None, float]:
    """(best or last weights, training seconds summed from results.csv) of a run in ``out`` that finished
    ``epochs`` epochs; (None, 0) if there is none."""
    csv = out / "results.csv"
    weights = [out / "weights" / n for n in ("best.pt", "last.pt") if (out / "weights" / n).is_file()]
    if not csv.is_file() or not weights:
        return None, 0.0
    rows = [line.split(",") for line in csv.read_text().splitlines()[1:] if line.strip()]
    if len(rows) < epochs:
        return None, 0.0
    header = csv.read_text().splitlines()[0].split(",")
    col = header.index("epoch_s")
    return weights[0], float(sum(float(r[col]) for r in rows))


def _map_of(detector, dataset: DetectionDataset, names) -> float:
    """mAP@0.5:0.95 of a detector object (eager or ONNX Runtime) with the validation rules."""
    return evaluate(detector.raw_output, dataset, names, batch_size=1).map


def run_ablation(args) -> dict:
    from twin.detect.infer import Detector
    from twin.detect.presets import preset

    spec = load_data_yaml(args.data)
    recipe = preset(args.recipe)  # a training preset's recipe, on the budget set by the flags
    imgsz = args.imgsz or recipe["imgsz"]
    # evaluated at the size the recipe infers at: the full 640 px frame for windows of 640 px images
    eval_size = recipe.get("load_size") or imgsz
    test = DetectionDataset(spec, "test", eval_size, limit=args.test_images)
    fps_images = [read_image(p) for p in test.paths[:10]]
    rows, detectors = {}, {}
    root = Path(args.out or tempfile.mkdtemp(prefix="bench_detector_"))
    recipe.update(
        imgsz=imgsz,
        epochs=args.epochs,
        limit_train=args.train_images,
        limit_val=args.val_images,
        eval_every=args.epochs,
        close_mosaic=min(recipe["close_mosaic"], args.epochs // 2),
        bf16=args.bf16,
    )
    results = {}
    for name in args.variants:
        out = root / name.replace("+", "plus_")
        best, train_s = _finished_run(out, args.epochs)
        if best is None:  # train it (a finished run in --out is scored again, not retrained)
            cfg = TrainConfig(data=str(args.data), out=str(out), scale="s", seed=args.seed, **recipe, **VARIANTS[name])
            summary = train(cfg, progress=False, log=lambda line: None)
            best = summary["best"] or summary["last"]
            train_s = _finished_run(out, args.epochs)[1]  # summed epoch times, as for a re-scored run
        model, _ = load_model(best)
        res = results[name] = evaluate(model, test, spec.names)
        # paired with the baseline on the same images and resamplings: the spread of the difference
        ref = results.get("baseline") if name != "baseline" else None
        spread = res.bootstrap(args.bootstrap, seed=args.seed, reference=ref)
        rows[name] = {
            "precision": round(res.precision, 4),
            "recall": round(res.recall, 4),
            "map50": round(res.map50, 4),
            "map50_95": round(res.map, 4),
            "map50_std": round(spread["map50_std"], 4),
            "map50_95_std": round(spread["map50_95_std"], 4),
            "map50_95_diff_std": round(spread["map50_95_diff_std"], 4) if ref is not None else None,
            "ap_small": round(res.coco["ap_small"], 4),
            "params": count_parameters(model),
            "gflops_640": round(gflops(model, 640), 2),
            "train_s": round(train_s, 1),
        }
        detectors[name] = Detector(model, spec.names, 640)
        print(json.dumps({name: rows[name]}), flush=True)
    # timed after all training, round-robin, so every variant sees the same load
    for name, sec in _interleaved_seconds(detectors, fps_images, args.fps_repeats).items():
        rows[name]["fps_640"] = round(1 / sec, 2)
    base = rows.get("baseline")
    if base:
        for name, row in rows.items():
            diff = row["map50_95"] - base["map50_95"]
            row["map50_95_vs_baseline"] = round(diff, 4)
            if name == "baseline":
                row["vs_baseline"] = "baseline"
            else:
                row["vs_baseline"] = "noise" if abs(diff) <= 2 * row["map50_95_diff_std"] else "real"
    return {
        "budget": {
            "train_images": args.train_images,
            "epochs": args.epochs,
            "imgsz": imgsz,
            "eval_imgsz": eval_size,
            "seed": args.seed,
            "test_images": len(test),
            "bf16": args.bf16,
            "recipe": f"twin train --preset {args.recipe} with the budget above, from scratch",
            "noise_rule": "a difference to the baseline within 2 x the std of the paired bootstrap difference "
            "(same test images, same resamplings) is called noise",
        },
        "variants": rows,
    }


def _interleaved_seconds(detectors: dict, images: list, repeats: int) -> dict[str, float]:
    """Median seconds per image of each detector, timed round-robin so a changing load hits all alike."""
    for det in detectors.values():
        det.detect(images[0])  # warm-up
    times: dict[str, list[float]] = {name: [] for name in detectors}
    for k in range(repeats):
        im = images[k % len(images)]
        for name, det in detectors.items():
            t = time.perf_counter()
            det.detect(im)
            times[name].append(time.perf_counter() - t)
    return {name: statistics.median(v) for name, v in times.items()}


def run_fps(args) -> dict:
    from twin.detect.device import cpu_has_native_bf16
    from twin.detect.export import OnnxDetector, calibration_subset, export_onnx, quantize_onnx
    from twin.detect.infer import Detector
    from twin.detect.openvino_runtime import OpenVinoDetector

    spec = load_data_yaml(args.data)
    weights = Path(args.weights)
    model_cfg = load_model(weights)[0].config
    native = model_cfg.imgsz
    test = DetectionDataset(spec, "test", native, limit=args.map_images)
    images = [read_image(p) for p in test.paths[:10]]
    onnx_path = Path(tempfile.mkdtemp(prefix="bench_onnx_")) / "model.onnx"
    export_onnx(weights, onnx_path, imgsz=640)
    int8_path = onnx_path.with_name("model_int8.onnx")
    train_images = spec.images("train")
    quantize_onnx(onnx_path, int8_path, calibration_subset(train_images, 64), imgsz=native)

    # bf16 only where the CPU computes it natively: emulated, it is ~10x slower and the run takes hours
    bf16 = cpu_has_native_bf16()

    def make(size: int) -> dict:
        paths = {
            "eager_fp32": Detector(load_model(weights)[0], model_cfg.names, size, fuse=False),
            "fused_channels_last": Detector(load_model(weights)[0], model_cfg.names, size, channels_last=True),
            "onnxruntime": OnnxDetector(onnx_path, imgsz=size),
            "onnxruntime_int8": OnnxDetector(int8_path, imgsz=size),
            # the same two files on OpenVINO: its int8 kernels pay off on CPUs without VNNI, ONNX Runtime's not
            "openvino": OpenVinoDetector(onnx_path, imgsz=size),
            "openvino_int8": OpenVinoDetector(int8_path, imgsz=size),
        }
        if bf16:
            paths["fused_bf16"] = Detector(load_model(weights)[0], model_cfg.names, size, bf16=True)
        return paths

    native_dets = make(native)
    at_native = _interleaved_seconds(native_dets, images, args.fps_repeats)
    at640 = at_native if native == 640 else _interleaved_seconds(make(640), images, args.fps_repeats)
    out = {}
    for name in at640:
        m = _map_of(native_dets[name], test, spec.names) if args.map_images else None
        out[name] = {
            "ms_640": round(at640[name] * 1000, 1),
            "fps_640": round(1 / at640[name], 2),
            "speedup_vs_eager_640": round(at640["eager_fp32"] / at640[name], 2),
            f"fps_{native}": round(1 / at_native[name], 2),
            f"map50_95_at_{native}": None if m is None else round(m, 4),
        }
        print(json.dumps({name: out[name]}), flush=True)
    return {
        "weights": str(weights),
        "model": model_cfg.label,
        "native_imgsz": native,
        "image": "640x480 test images, letterboxed to 640x480 (640) or the native size",
        "map_images": args.map_images,
        "repeats": args.fps_repeats,
        "cpu_native_bf16": bf16,
        "paths": out,
    }


TRAIN_SIZES = {"256": (256, None), "320": (320, None), "320_native": (320, 640), "640": (640, None)}
TRAIN_VARIANTS = {
    "fp32": {"bf16": False, "channels_last": False},
    "fp32_channels_last": {"bf16": False, "channels_last": True},  # what a CPU without native bf16 trains with
    "bf16": {"bf16": True, "channels_last": False},
    "bf16_channels_last": {"bf16": True, "channels_last": True},
}


def run_train_throughput(args) -> dict:
    """Seconds per phase of one training step per size and variant (see the module docstring)."""
    import torch

    from twin.detect.config import ModelConfig
    from twin.detect.data import collate
    from twin.detect.device import cpu_has_native_bf16
    from twin.detect.loss import YoloLoss
    from twin.detect.model import YOLOv5
    from twin.detect.optim import ModelEMA, build_optimizer

    spec = load_data_yaml(args.data)
    variants = dict(TRAIN_VARIANTS)
    if args.compile:
        variants["bf16_channels_last_compiled"] = {"bf16": True, "channels_last": True, "compile": True}
    batch = 8
    sizes = {}
    for size_name in args.train_sizes:
        imgsz, load_size = TRAIN_SIZES[size_name]
        data = DetectionDataset(
            spec,
            "train",
            imgsz,
            augment=True,
            seed=args.seed,
            limit=batch * (args.train_steps + 1),
            load_size=load_size,
        )
        for i in range(len(data)):  # decode into the cache first: the loader caches decoded images in RAM
            data.load(i)
        t = time.perf_counter()
        batches = [collate([data[b * batch + k] for k in range(batch)]) for b in range(args.train_steps + 1)]
        data_s = (time.perf_counter() - t) / len(batches)
        setups = {}
        for name, v in variants.items():
            torch.manual_seed(args.seed)
            model = YOLOv5(ModelConfig(names=spec.names, imgsz=load_size or imgsz)).train()
            fmt = torch.channels_last if v["channels_last"] else torch.contiguous_format
            model = model.to(memory_format=fmt)
            step_model = torch.compile(model) if v.get("compile") else model
            setups[name] = (
                model,
                step_model,
                fmt,
                v["bf16"],
                YoloLoss(model, "eiou", imgsz),
                build_optimizer(model, TrainConfig(data="", out=""), 5e-4),
                ModelEMA(model, 0.999, 500),
            )
        phases = ("forward", "loss", "backward", "optimizer", "ema")
        times = {name: {ph: [] for ph in phases} for name in variants}
        for step, (imgs, targets, *_) in enumerate(batches):
            for name, (model, step_model, fmt, bf16, loss_fn, opt, ema) in setups.items():
                x = (imgs.float() / 255).contiguous(memory_format=fmt)
                t0 = time.perf_counter()
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    preds = step_model(x)
                t1 = time.perf_counter()
                loss, _ = loss_fn([p.float() for p in preds], targets)
                t2 = time.perf_counter()
                loss.backward()
                t3 = time.perf_counter()
                opt.step()
                opt.zero_grad()
                t4 = time.perf_counter()
                ema.update(model)
                t5 = time.perf_counter()
                if step:  # the first step of each variant warms up (allocations, compilation)
                    for ph, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
                        times[name][ph].append(dt)
        rows = {}
        for name in variants:
            med = {ph: statistics.median(times[name][ph]) for ph in phases}
            step_s = sum(med.values())
            rows[name] = {
                **{f"{ph}_ms": round(med[ph] * 1000, 1) for ph in phases},
                "step_ms": round(step_s * 1000, 1),
                "images_per_s": round(batch / step_s, 2),
            }
        base = rows["fp32"]["step_ms"]
        for row in rows.values():
            row["speedup_vs_fp32"] = round(base / row["step_ms"], 2)
        sizes[size_name] = {
            "imgsz": imgsz,
            "load_size": load_size or imgsz,
            "data_ms_per_batch": round(data_s * 1000, 1),
            "data_images_per_s_one_core": round(batch / data_s, 1),
            "variants": rows,
        }
        print(json.dumps({size_name: sizes[size_name]}), flush=True)
    return {
        "model": "YOLOv5s-I",
        "batch": batch,
        "steps": args.train_steps,
        "torch_threads": torch.get_num_threads(),
        "cpu_native_bf16": cpu_has_native_bf16(),
        "sizes": sizes,
    }


def learning_curve(args) -> dict:
    """The validated epochs of a (packed or full) training checkpoint's history."""
    from twin.detect.checkpoint import read_checkpoint

    state = read_checkpoint(args.run)
    cfg = state["train_config"]
    n_train = len(DetectionDataset(load_data_yaml(args.data), "train", 32).paths)
    if cfg.get("limit_train"):
        n_train = min(n_train, cfg["limit_train"])
    points, hours = [], 0.0
    for row in state["history"]:
        hours += float(row["epoch_s"]) / 3600
        if row.get("map50_95") not in (None, ""):
            points.append(
                {
                    "epoch": row["epoch"],
                    "image_steps": row["epoch"] * n_train,
                    "train_h": round(hours, 2),
                    "precision": row["precision"],
                    "map50": row["map50"],
                    "map50_95": row["map50_95"],
                }
            )
    return {
        "run": str(args.run),
        "epochs_done": state["epoch"] + 1,
        "epochs_total": cfg["epochs"],
        "recipe": {k: cfg.get(k) for k in ("imgsz", "load_size", "batch", "lr0", "cos_lr", "init_weights")},
        "train_h": round(hours, 2),
        "val_images": cfg.get("limit_val"),
        "points": points,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="data.yaml made by twin dataset")
    p.add_argument("--part", choices=("ablation", "fps", "train", "curve", "both"), default="both")
    p.add_argument("--run", type=Path, help="checkpoint (last.pt or packed) whose learning curve --part curve records")
    p.add_argument("--run-label", help="what that run is, for its row (e.g. a phase continued from other weights)")
    p.add_argument("--train-sizes", nargs="+", choices=list(TRAIN_SIZES), default=list(TRAIN_SIZES))
    p.add_argument("--train-steps", type=int, default=6, help="timed training steps per size and variant")
    p.add_argument("--compile", action="store_true", help="also time torch.compile (minutes of compilation)")
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    p.add_argument("--train-images", type=int, default=500, help="training budget: images per epoch")
    p.add_argument("--epochs", type=int, default=12, help="training budget: epochs")
    p.add_argument(
        "--recipe",
        choices=("cpu", "native"),
        default="cpu",
        help="the ablation's training preset: cpu (256 px letterboxed) or native (320 px windows of 640 px "
        "images, evaluated at 640)",
    )
    p.add_argument("--imgsz", type=int, help="training size for the ablation [px] (default: the recipe's)")
    p.add_argument("--val-images", type=int, default=100)
    p.add_argument("--test-images", type=int, default=300)
    p.add_argument("--bootstrap", type=int, default=200, help="resamplings of the test images for the mAP spread")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True, help="bf16 autocast training")
    p.add_argument("--out", type=Path, help="keep the ablation runs here (default: a temporary folder)")
    p.add_argument("--weights", type=Path, default=SHIPPED_WEIGHTS, help="checkpoint for the FPS part")
    p.add_argument("--fps-repeats", type=int, default=15)
    p.add_argument("--map-images", type=int, default=60, help="test images for each path's mAP (0 = skip)")
    p.add_argument("--no-record", action="store_true", help="print JSON only, no RESULTS.md row")
    args = p.parse_args()
    import torch

    threads = torch.get_num_threads()
    if args.part == "curve":
        if args.run is None:
            p.error("--part curve needs --run CHECKPOINT")
        res = learning_curve(args)
        pts = ", ".join(
            f"ep {q['epoch']} ({q['image_steps'] / 1000:.1f}k img, {q['train_h']} h): P {q['precision']:.3f} "
            f"mAP50 {q['map50']:.3f} mAP50-95 {q['map50_95']:.3f}"
            for q in res["points"]
        )
        r = res["recipe"]
        summary = (
            "learning curve"
            + (f" of {args.run_label}" if args.run_label else "")
            + f", {res['epochs_done']}/{res['epochs_total']} epochs, {res['train_h']} h of training, "
            f"imgsz {r['imgsz']} load {r['load_size']} lr0 {r['lr0']}, val on {res['val_images']} imgs: {pts}"
        )
        if args.no_record:
            print(json.dumps(res, indent=2))
        else:
            record("bench_detector_curve", res, summary)
        return
    if args.part == "train":
        res = run_train_throughput(args)
        cells = "; ".join(
            f"{k} ({v['imgsz']} px"
            + (f" windows of {v['load_size']}" if v["load_size"] != v["imgsz"] else "")
            + f", data {v['data_images_per_s_one_core']} img/s on one core): "
            + ", ".join(
                f"{n} {r['images_per_s']} img/s (x{r['speedup_vs_fp32']}; fwd {r['forward_ms']} loss {r['loss_ms']} "
                f"bwd {r['backward_ms']} opt {r['optimizer_ms']} ema {r['ema_ms']} ms)"
                for n, r in v["variants"].items()
            )
            for k, v in res["sizes"].items()
        )
        summary = (
            f"training throughput, YOLOv5s-I batch {res['batch']}, {res['torch_threads']} threads, native bf16 "
            f"{'yes' if res['cpu_native_bf16'] else 'no'}, medians of {res['steps']} steps: {cells}"
        )
        if args.no_record:
            print(json.dumps(res, indent=2))
        else:
            record("bench_detector_train", res, summary)
        return
    if args.part in ("ablation", "both"):
        res = run_ablation(args)
        res["torch_threads"] = threads
        b = res["budget"]
        cells = "; ".join(
            f"{k}: mAP50 {v['map50']:.3f}, mAP50-95 {v['map50_95']:.3f} +- {v['map50_95_std']:.3f}"
            + (
                f" ({v['map50_95_vs_baseline']:+.3f} vs baseline, paired std {v['map50_95_diff_std']:.3f}: "
                f"{v['vs_baseline']})"
                if v.get("map50_95_diff_std") is not None
                else ""
            )
            + f", P {v['precision']:.3f}, R {v['recall']:.3f}, "
            f"APs {v['ap_small']:.3f}, {v['params']} params, {v['gflops_640']} GFLOPs, "
            f"{v['fps_640']} FPS, train {v['train_s']:.0f} s"
            for k, v in res["variants"].items()
        )
        summary = (
            f"ablation, --preset {args.recipe} recipe, budget {b['train_images']} imgs x {b['epochs']} ep at "
            f"{b['imgsz']} px (evaluated at {b['eval_imgsz']}), seed {b['seed']}, "
            f"{b['test_images']} test imgs: {cells}"
        )
        if args.no_record:
            print(json.dumps(res, indent=2))
        else:
            record("bench_detector_ablation", res, summary)
    if args.part in ("fps", "both"):
        res = run_fps(args)
        res["torch_threads"] = threads
        n = res["native_imgsz"]
        cells = "; ".join(
            f"{k} {v['fps_640']} FPS at 640 (x{v['speedup_vs_eager_640']}), {v[f'fps_{n}']} FPS at {n}, "
            f"mAP50-95 {v[f'map50_95_at_{n}']}"
            for k, v in res["paths"].items()
        )
        summary = (
            f"{res['model']} batch 1 incl. pre/post, {threads} threads, interleaved medians of "
            f"{res['repeats']}, mAP on {res['map_images']} test imgs"
            + ("" if res["cpu_native_bf16"] else " (no bf16 path: this CPU has no native bf16)")
            + f": {cells}"
        )
        if args.no_record:
            print(json.dumps(res, indent=2))
        else:
            record("bench_detector_fps", res, summary)


if __name__ == "__main__":
    main()
