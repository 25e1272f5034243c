"""Training loop for YOLOv5 / YOLOv5s-I: Adam (paper) or SGD, warmup, linear or cosine LR, EMA, bf16/AMP,
per-epoch checkpoints with exact resume, metrics CSV and plots, and torchrun DDP.

Paper recipe (shared/REFERENCE.md section 1): Adam, batch 8, beta1 0.92, weight decay 5e-4. Warmup, LR
schedule, parameter groups (no decay on BatchNorm weights and biases), nominal batch size 64 with gradient
accumulation and EMA follow ultralytics/yolov5 v7.0 train.py.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from twin.detect.augment import AugmentConfig
from twin.detect.checkpoint import pack_checkpoint, read_checkpoint, save_checkpoint, unpack_optimizer_state
from twin.detect.config import BOX_LOSSES, OPTIMIZERS, ModelConfig
from twin.detect.data import DetectionDataset, EpochDataset, EpochSampler, collate, load_data_yaml
from twin.detect.device import cpu_has_native_bf16, resolve_device
from twin.detect.evaluate import EvalResult, evaluate
from twin.detect.loss import YoloLoss
from twin.detect.model import YOLOv5
from twin.detect.optim import ModelEMA, build_optimizer
from twin.errors import ConfigError


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (saved into every checkpoint).

    Attributes:
        data: data.yaml path.
        out: Run folder (weights/, results.csv, plots).
        scale, cbam, box_loss: Model variant (YOLOv5s-I = "s", True, "eiou").
        imgsz: Square training size [px].
        load_size: Long side [px] images are cached and validated at; None = ``imgsz``. Larger than
            ``imgsz`` = native-scale training: random ``imgsz`` windows of images kept at ``load_size``
            (the camera's 640 px), so the model learns parts at the pixel size it infers them at; the
            checkpoint's inference size is then ``load_size``.
        init_weights: Start from this checkpoint's (EMA) weights with a fresh schedule (a warm restart;
            None = random init; a checkpoint for fewer classes, the first of this run's, fine-tunes for added
            parts). Not used by ``--resume``, which restores everything.
        epochs, batch: Length and batch size.
        optimizer: "adam" (paper) or "sgd".
        lr0, lrf: Initial LR and final LR fraction.
        momentum: Adam beta1 / SGD momentum (paper 0.92).
        weight_decay: Decoupled by parameter group like v7.0 (paper 5e-4).
        warmup_epochs, warmup_bias_lr: Linear warmup (at least 100 iterations).
        cos_lr: Cosine instead of linear LR decay.
        nbs: Nominal batch size (gradients accumulate to it).
        ema_decay, ema_tau: EMA decay = ema_decay (1 - exp(-updates / tau)); v7.0 uses 0.9999 and 2000, which
            suit runs of many thousand updates; short runs need a smaller decay.
        close_mosaic: Turn mosaic off for the last N epochs.
        seed: Seed of weights init, shuffling and augmentation.
        limit_train, limit_val: Use only the first N images of a split (None = all).
        workers: DataLoader worker processes.
        device: "cpu", "cuda", "cuda:N".
        bf16: Autocast to bfloat16 (CPU) / float16 AMP (CUDA). On a CPU without native bf16
            (``avx512_bf16`` / ``amx_bf16``) it is emulated and slower than float32; the run says so.
        channels_last: NHWC memory format for the model and batches (with bf16 on an AMX CPU, 1.8x the
            images/s of NCHW at 320 px: benchmarks/bench_detector.py --part train).
        width: Width multiple override (tiny test models).
        eval_every: Validate every N epochs (and always at the last).
        aug: Augmentation strengths.
    """

    data: str
    out: str
    scale: str = "s"
    cbam: bool = True
    box_loss: str = "eiou"
    imgsz: int = 640
    load_size: int | None = None
    init_weights: str | None = None
    epochs: int = 100
    batch: int = 8
    optimizer: str = "adam"
    lr0: float = 0.001
    lrf: float = 0.01
    momentum: float = 0.92
    weight_decay: float = 5e-4
    warmup_epochs: float = 3.0
    warmup_bias_lr: float = 0.1
    cos_lr: bool = False
    nbs: int = 64
    ema_decay: float = 0.9999
    ema_tau: float = 2000.0
    close_mosaic: int = 0
    seed: int = 0
    limit_train: int | None = None
    limit_val: int | None = None
    workers: int = 0
    device: str = "cpu"
    bf16: bool = False
    channels_last: bool = False
    width: float | None = None
    eval_every: int = 1
    aug: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"unknown optimizer {self.optimizer!r}; choose one of {list(OPTIMIZERS)}")
        if self.box_loss not in BOX_LOSSES:
            raise ConfigError(f"unknown box loss {self.box_loss!r}; choose one of {list(BOX_LOSSES)}")
        if self.load_size is not None and (self.load_size < self.imgsz or self.load_size % 32):
            raise ConfigError(
                f"load size must be a multiple of 32 px and at least the training size {self.imgsz}, "
                f"got {self.load_size}"
            )
        if self.epochs < 1 or self.batch < 1:
            raise ConfigError(f"epochs and batch must be >= 1, got epochs={self.epochs}, batch={self.batch}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        d["aug"] = AugmentConfig(**d.get("aug", {}))
        return cls(**d)


#: Settings a resumed run takes from the command line instead of its checkpoint: how this machine runs the
#: steps, not what is trained (model, data, schedule and augmentation stay the run's own).
MACHINE_SETTINGS = ("device", "bf16", "channels_last", "workers", "eval_every")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass
class TrainState:
    epoch: int = 0  # next epoch to run
    best_fitness: float = -1.0
    history: list[dict] = field(default_factory=list)


CSV_FIELDS = (
    "epoch",
    "box_loss",
    "obj_loss",
    "cls_loss",
    "precision",
    "recall",
    "map50",
    "map50_95",
    "lr",
    "epoch_s",
    "images_per_s",
)


def _ddp_env() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def write_args_yaml(out: Path, cfg: TrainConfig) -> None:
    """The run's settings as a readable ``OUT/args.yaml`` (rewritten on resume: a machine's settings may change)."""
    import yaml

    from twin.fileio import write_bytes_atomic

    write_bytes_atomic(out / "args.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False).encode())


def prepare_run_folder(out: Path, resume: bool) -> None:
    """Refuse to overwrite a previous run's weights unless resuming it."""
    weights = out / "weights"
    if not resume and weights.exists() and any(weights.glob("*.pt")):
        raise ConfigError(
            f"{out} already holds a training run ({weights}); pass --resume to continue it or choose a new --out "
            "(a previous run's best weights are never overwritten)"
        )
    weights.mkdir(parents=True, exist_ok=True)


def train(
    cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    log=print,
    epochs: int | None = None,
    resume_from: str | Path | None = None,
    pack: str | Path | None = None,
    machine: dict[str, Any] | None = None,
) -> dict:
    """Train a detector; returns a summary with the best metrics and the weight paths.

    Args:
        cfg: Run settings (ignored in favour of the saved ones when ``resume``, except ``data`` and ``out``:
            the dataset may have been regenerated elsewhere and the run folder moved).
        resume: Continue ``cfg.out/weights/last.pt`` exactly where it stopped.
        epochs: With ``resume``, a new total epoch count (the LR schedule and mosaic switch-off follow it);
            None keeps the saved one, which continues the run exactly.
        resume_from: With ``resume`` and no ``last.pt`` in ``cfg.out`` yet: continue from this checkpoint
            (a packed one from ``pack``, committed at the end of a session, or any ``last.pt``).
        pack: After every epoch also write the packed checkpoint (:func:`pack_checkpoint`) here.
        machine: With ``resume``, settings of MACHINE_SETTINGS given on this command line, which replace the
            saved ones (a run continued on another machine). Without a ``bf16`` entry, a run saved with bf16
            autocast continues in float32 on a CPU that lacks native bf16: emulated there, it is about 10x
            slower (benchmarks/RESULTS.md, bench_detector_train).
        progress: Show a tqdm bar with the running losses.
        log: Where per-epoch lines go.
    """
    out = Path(cfg.out)
    rank, world, local_rank = _ddp_env()
    ckpt = None
    if resume:
        last = out / "weights" / "last.pt"
        if resume_from is not None and last.exists():
            raise ConfigError(f"{out} already holds {last}; resume it without --resume-from, or choose a new --out")
        ckpt = read_checkpoint(resume_from if resume_from is not None else last)
        saved = TrainConfig.from_dict(ckpt["train_config"])
        if saved.data != cfg.data:
            log(f"resuming on {cfg.data} (the run was started on {saved.data})")
        cfg = dataclasses.replace(saved, data=cfg.data, out=cfg.out)
        unknown = sorted(set(machine or {}) - set(MACHINE_SETTINGS))
        if unknown:
            raise ConfigError(f"a resumed run keeps its {unknown}; only {list(MACHINE_SETTINGS)} may change")
        cfg = dataclasses.replace(cfg, **(machine or {}))
        if (
            cfg.bf16
            and "bf16" not in (machine or {})
            and resolve_device(cfg.device).type == "cpu"
            and not cpu_has_native_bf16()
        ):
            log("resuming in float32: the run used bf16 autocast, which this CPU only emulates (--bf16 keeps it)")
            cfg = dataclasses.replace(cfg, bf16=False)
        if epochs is not None:
            if epochs <= ckpt["epoch"] + 1:
                raise ConfigError(f"--epochs {epochs} must exceed the {ckpt['epoch'] + 1} epochs {out} has done")
            cfg = dataclasses.replace(cfg, epochs=epochs)
    spec = load_data_yaml(cfg.data)
    device = resolve_device(cfg.device)
    if world > 1:
        backend = "nccl" if device.type == "cuda" else "gloo"
        torch.distributed.init_process_group(backend)
        if device.type == "cuda":
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)
    if rank == 0:
        prepare_run_folder(out, resume)
        write_args_yaml(out, cfg)
    seed_everything(cfg.seed)
    infer_size = cfg.load_size or cfg.imgsz
    mcfg = ModelConfig(names=spec.names, scale=cfg.scale, cbam=cfg.cbam, imgsz=infer_size, width_override=cfg.width)
    model = YOLOv5(mcfg)
    if cfg.init_weights is not None and ckpt is None:
        _init_from(model, cfg.init_weights)
    memory_format = torch.channels_last if cfg.channels_last else torch.contiguous_format
    model = model.to(device).to(memory_format=memory_format)  # type: ignore[call-overload]  # torch's stub lacks memory_format
    if cfg.bf16 and device.type == "cpu" and not cpu_has_native_bf16() and rank == 0:
        log(
            "warning: this CPU has no native bf16 (avx512_bf16 / amx_bf16); bf16 autocast is emulated and slower "
            "than float32 here: train without --bf16"
        )
    train_set = DetectionDataset(
        spec,
        "train",
        cfg.imgsz,
        augment=True,
        aug=cfg.aug,
        seed=cfg.seed,
        limit=cfg.limit_train,
        load_size=cfg.load_size,
    )
    val_split = "val" if "val" in spec.splits else "test"
    val_set = DetectionDataset(spec, val_split, infer_size, augment=False, limit=cfg.limit_val)
    accumulate = max(round(cfg.nbs / (cfg.batch * world)), 1)
    weight_decay = cfg.weight_decay * cfg.batch * world * accumulate / cfg.nbs
    optimizer = build_optimizer(model, cfg, weight_decay)
    ema = ModelEMA(model, decay=cfg.ema_decay, tau=cfg.ema_tau) if rank == 0 else None
    state = TrainState()
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])  # a packed float16 copy is widened by load_state_dict
        optimizer.load_state_dict(unpack_optimizer_state(ckpt) if ckpt.get("packed") else ckpt["optimizer"])
        if ema is not None:
            ema.ema.load_state_dict(ckpt["ema"])
            ema.updates = ckpt["ema_updates"]
        state = TrainState(epoch=ckpt["epoch"] + 1, best_fitness=ckpt["best_fitness"], history=ckpt["history"])
        if state.epoch >= cfg.epochs:
            raise ConfigError(f"{out} already finished all {cfg.epochs} epochs; nothing to resume")
    loss_fn = YoloLoss(model, cfg.box_loss, cfg.imgsz)
    train_model = model
    if world > 1:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.type == "cuda" else None
        )
    sampler = EpochSampler(len(train_set), cfg.seed, rank, world)
    mosaic_off = cfg.epochs - cfg.close_mosaic if cfg.close_mosaic else None
    loader = torch.utils.data.DataLoader(
        EpochDataset(train_set, mosaic_off),
        batch_size=cfg.batch,
        sampler=sampler,
        collate_fn=collate,
        num_workers=cfg.workers,
        persistent_workers=cfg.workers > 0,
        drop_last=False,
    )
    nb = len(loader)
    warmup_iters = max(round(cfg.warmup_epochs * nb), 100) if cfg.warmup_epochs > 0 else 0

    def lr_factor(epoch: float) -> float:
        x = epoch / cfg.epochs
        if cfg.cos_lr:
            return ((1 - math.cos(x * math.pi)) / 2) * (cfg.lrf - 1) + 1
        return (1 - x) * (1.0 - cfg.lrf) + cfg.lrf

    use_amp = cfg.bf16
    amp_dtype = torch.bfloat16 if device.type == "cpu" else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and device.type == "cuda")
    csv_path = out / "results.csv"
    result: EvalResult | None = None
    for epoch in range(state.epoch, cfg.epochs):
        t_epoch = time.perf_counter()
        sampler.epoch = epoch
        model.train()
        mloss = torch.zeros(3)
        bar = None
        if progress and rank == 0:
            from tqdm import tqdm

            bar = tqdm(loader, total=nb, desc=f"epoch {epoch + 1}/{cfg.epochs}", file=sys.stderr, mininterval=5)
        optimizer.zero_grad()
        for i, (imgs, targets, _, _, _) in enumerate(loader if bar is None else bar):
            it = i + nb * epoch
            imgs = (imgs.to(device).float() / 255).contiguous(memory_format=memory_format)
            targets = targets.to(device)
            if it <= warmup_iters and warmup_iters:
                accumulate = max(1, round(np.interp(it, [0, warmup_iters], [1, cfg.nbs / (cfg.batch * world)])))
                for j, g in enumerate(optimizer.param_groups):
                    # biases (group 0) start high; warmup_bias_lr is relative to the SGD reference lr0 = 0.01
                    start = cfg.warmup_bias_lr * cfg.lr0 / 0.01 if j == 0 else 0.0
                    g["lr"] = float(np.interp(it, [0, warmup_iters], [start, cfg.lr0 * lr_factor(epoch)]))
            with torch.autocast(device.type, dtype=amp_dtype, enabled=use_amp):
                preds = train_model(imgs)
            loss, items = loss_fn([p.float() for p in preds], targets)
            if world > 1:
                loss = loss * world
            scaler.scale(loss).backward()
            if (i + 1) % accumulate == 0 or i == nb - 1:
                scaler.unscale_(optimizer)
                nn.utils.clip_grad_norm_(model.parameters(), max_norm=10.0)
                scaler.step(optimizer)
                scaler.update()
                optimizer.zero_grad()
                if ema is not None:
                    ema.update(model)
            mloss = (mloss * i + items.cpu()) / (i + 1)
            if bar is not None:
                bar.set_postfix(box=f"{mloss[0]:.4f}", obj=f"{mloss[1]:.4f}", cls=f"{mloss[2]:.4f}", refresh=False)
        for g in optimizer.param_groups:
            g["lr"] = cfg.lr0 * lr_factor(epoch + 1)
        if rank != 0 or ema is None:  # only rank 0 keeps the EMA, validates and writes
            continue
        epoch_s = time.perf_counter() - t_epoch
        row = {
            "epoch": epoch + 1,
            "box_loss": float(mloss[0]),
            "obj_loss": float(mloss[1]),
            "cls_loss": float(mloss[2]),
            "lr": optimizer.param_groups[1]["lr"],
            "epoch_s": round(epoch_s, 2),
            "images_per_s": round(len(train_set) / epoch_s, 3),
            "precision": "",
            "recall": "",
            "map50": "",
            "map50_95": "",
        }
        last_epoch = epoch == cfg.epochs - 1
        fitness = None
        if last_epoch or (epoch + 1) % cfg.eval_every == 0:
            result = evaluate(ema.ema, val_set, spec.names, batch_size=cfg.batch, bf16=False, device=device)
            row.update(precision=result.precision, recall=result.recall, map50=result.map50, map50_95=result.map)
            fitness = result.fitness
        state.history.append(row)
        improved = fitness is not None and fitness > state.best_fitness
        if fitness is not None and improved:
            state.best_fitness = fitness
        payload = {
            "model_config": mcfg.to_dict(),
            "train_config": cfg.to_dict(),
            "epoch": epoch,
            "model": model.state_dict(),
            "ema": ema.ema.state_dict(),
            "ema_updates": ema.updates,
            "optimizer": optimizer.state_dict(),
            "best_fitness": state.best_fitness,
            "history": state.history,
            "metrics": result.summary() if result is not None and fitness is not None else None,
        }
        save_checkpoint(out / "weights" / "last.pt", payload)
        if improved:
            save_checkpoint(out / "weights" / "best.pt", payload)
        if pack is not None:
            pack_checkpoint(out / "weights" / "last.pt", pack)
        _write_csv(csv_path, state.history)
        log(json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in row.items()}))
    if world > 1:
        torch.distributed.destroy_process_group()
    if rank != 0:
        return {}
    from twin.detect.plots import plot_run

    plots = plot_run(out, state.history, result) if result is not None else []
    best = out / "weights" / "best.pt"
    return {
        "command": "train",
        "out": str(out),
        "model": mcfg.label,
        "box_loss": cfg.box_loss,
        "epochs": cfg.epochs,
        "best_fitness": round(state.best_fitness, 5),
        "best": str(best) if best.exists() else None,
        "last": str(out / "weights" / "last.pt"),
        "final_val": result.summary() if result is not None else None,
        "plots": [str(p) for p in plots],
        "train_s": round(sum(r["epoch_s"] for r in state.history), 1),
        "bf16": cfg.bf16,
        "cpu_native_bf16": cpu_has_native_bf16() if device.type == "cpu" else None,
    }


def _init_from(model: YOLOv5, path: str) -> None:
    """Copy a checkpoint's weights into ``model``; ConfigError if its variant differs or its classes are not
    the first of this run's.

    Fine-tuning for more classes (a user part added after the shipped six, twin.scene.catalog): when the
    checkpoint's class names are a prefix of the run's, every weight is copied and the detection head's
    outputs of the known classes too (box, objectness and those class channels of each anchor); the new
    classes' channels keep their fresh initialisation (YOLOv5's class prior bias).
    """
    from twin.detect.checkpoint import load_model

    src, _ = load_model(path)
    same_variant = (src.config.scale, src.config.cbam) == (model.config.scale, model.config.cbam)
    old, new = tuple(src.config.names), tuple(model.config.names)
    if not same_variant or new[: len(old)] != old:
        raise ConfigError(
            f"--init-weights {path} is a {src.config.label} for {list(old)}; this run trains a "
            f"{model.config.label} for {list(new)} (the checkpoint's classes must be the first of the run's)"
        )
    if old == new:
        model.load_state_dict(src.state_dict())
        return
    source = src.state_dict()
    target = model.state_dict()
    na, no_old, no_new = model.detect.na, len(old) + 5, len(new) + 5
    for key, value in source.items():
        if key.startswith("detect.m.") and value.ndim >= 1 and value.shape[0] == na * no_old:
            grown = target[key].clone().view(na, no_new, *value.shape[1:])
            grown[:, :no_old] = value.view(na, no_old, *value.shape[1:])
            target[key] = grown.view(na * no_new, *value.shape[1:])
        else:
            target[key] = value
    model.load_state_dict(target)


def _write_csv(path: Path, rows: list[dict]) -> None:
    import io

    from twin.fileio import write_bytes_atomic

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: r.get(k, "") for k in CSV_FIELDS})
    write_bytes_atomic(path, buf.getvalue().encode())
