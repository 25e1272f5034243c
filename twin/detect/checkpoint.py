"""Detector checkpoints: one torch file holding the model config (scale, CBAM, classes, image size), the
weights, and for training runs the optimiser, EMA and history needed by ``--resume``."""

from __future__ import annotations

import io
from pathlib import Path

import torch

from twin.detect.config import ModelConfig
from twin.detect.model import YOLOv5
from twin.errors import CheckpointError
from twin.fileio import write_bytes_atomic

FORMAT = "twin-yolov5/1"


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write ``state`` (must hold ``model_config`` and ``model``) atomically."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, **state}, buf)
    write_bytes_atomic(Path(path), buf.getvalue())


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict on the CPU; raises CheckpointError naming what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path} is not a readable detector checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a twin detector checkpoint (expected format {FORMAT!r})")
    for key in ("model_config", "model"):
        if key not in state:
            raise CheckpointError(f"{path} lacks the {key!r} entry; it is not a complete checkpoint")
    return state


def load_model(path: str | Path, use_ema: bool = True) -> tuple[YOLOv5, dict]:
    """Rebuild the model of a checkpoint in float32 eval mode.

    Args:
        path: Checkpoint file.
        use_ema: Prefer the EMA weights when the checkpoint has them.

    Returns:
        (model, the checkpoint dict).
    """
    state = read_checkpoint(path)
    config = ModelConfig.from_dict(state["model_config"])
    model = YOLOv5(config)
    weights = state.get("ema") if use_ema and state.get("ema") is not None else state["model"]
    try:
        model.load_state_dict({k: v.float() for k, v in weights.items()})
    except RuntimeError as exc:
        raise CheckpointError(
            f"{path}: the weights do not fit a {config.label} with {config.nc} classes: {exc}"
        ) from None
    return model.eval(), state


def export_fp16(src: str | Path, dst: str | Path, extra: dict | None = None) -> None:
    """Write a slim inference checkpoint: model config, fp16 EMA (or plain) weights, metrics, no optimiser."""
    model, state = load_model(src)
    slim = {
        "model_config": state["model_config"],
        "model": {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()},
        "train_config": state.get("train_config"),
        "epoch": state.get("epoch"),
        "metrics": state.get("metrics"),
        **(extra or {}),
    }
    save_checkpoint(dst, slim)


def publish_weights(src: str | Path, dst: str | Path, test_metrics: dict, provenance: dict) -> bool:
    """Write ``src`` as the slim fp16 checkpoint ``dst`` unless ``dst`` already scores better.

    The comparison is the test mAP@0.5:0.95 recorded in the checkpoints (``test_metrics["map50_95"]``).

    Returns:
        True if ``dst`` was written.
    """
    dst = Path(dst)
    if dst.exists():
        old = read_checkpoint(dst).get("test_metrics") or {}
        if old.get("map50_95", -1.0) >= test_metrics["map50_95"]:
            return False
    export_fp16(src, dst, extra={"test_metrics": test_metrics, "provenance": provenance})
    return True
