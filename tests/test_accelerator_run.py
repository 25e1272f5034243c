"""benchmarks/accelerator_run.py end to end on the CPU with a tiny budget (12 images, a tiny model, seconds
of training), in a subprocess that, like the accelerator machine, cannot import mink, rerun or pyserial."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from twin.detect import SHIPPED_WEIGHTS
from twin.detect.checkpoint import read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "accelerator_run.py"

#: Installed here, absent on the accelerator machine: the run must not need them.
BLOCKER = """
import importlib.abc, sys
class _Absent(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"mink", "rerun", "serial"}:
            raise ModuleNotFoundError(f"No module named {name!r} (absent on the accelerator machine)", name=name)
        return None
sys.meta_path.insert(0, _Absent())
"""


def _module():
    spec = importlib.util.spec_from_file_location("accelerator_run", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("accel")
    (tmp / "site").mkdir()
    (tmp / "site" / "sitecustomize.py").write_text(BLOCKER)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tmp / "site"), str(ROOT)]),
        "OMP_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    out, work = tmp / "out", tmp / "work"
    args = [
        *("--out", str(out), "--work", str(work), "--num", "12", "--seed", "0", "--workers", "1"),
        *("--minutes", "0.2", "--device", "cpu", "--scale", "n", "--width", "0.125", "--imgsz", "64"),
        *("--batch", "2", "--nbs", "2", "--train-workers", "0", "--measure-steps", "2", "--max-epochs", "2"),
        *("--export-every-s", "0"),
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *args], env=env, cwd=tmp, capture_output=True, text=True, timeout=300
    )
    seconds = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return {"out": out, "work": work, "seconds": seconds, "stdout": proc.stdout}


def test_out_holds_at_most_8_files_with_fp16_weights_and_provenance(run: dict) -> None:
    from twin.detect.checkpoint import load_model, read_checkpoint

    files = sorted(p.name for p in run["out"].iterdir())
    assert len(files) <= 8, files
    assert {"weights_fp16.pt", "figures.json", "results.csv", "dataset_digest.json", "run.log"} <= set(files)
    assert all((run["out"] / f).stat().st_size < 16_000_000 for f in files)
    weights = run["out"] / "weights_fp16.pt"
    model, state = load_model(weights)  # weights_only load: plain values only
    assert model.config.imgsz == 64 and model.config.scale == "n"
    floats = [v for v in read_checkpoint(weights)["model"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    prov = state["provenance"]
    assert prov["dataset"].startswith("twin dataset --out ") and "--num 12 --seed 0" in prov["dataset"]
    assert prov["dataset_seed"] == 0 and len(prov["dataset_digest"]) == 64
    assert prov["recipe"]["preset"] == "paper" and prov["recipe"]["train_config"]["imgsz"] == 64
    assert prov["epochs_done"] == prov["epochs_planned"] >= 1
    assert prov["minutes_budget"] == 0.2 and prov["torch"] == str(torch.__version__)
    assert prov["device"] and "commit" in prov["git"] and prov["status"] == "complete"
    assert "--preset paper" in prov["train"] and state["test_metrics"]["imgsz"] == 64
    for key in ("map50", "map50_95", "precision", "recall"):
        assert 0.0 <= state["test_metrics"][key] <= 1.0


def test_figures_hold_throughput_val_curve_test_metrics_and_the_digest(run: dict) -> None:
    mod = _module()
    figures = json.loads((run["out"] / "figures.json").read_text())
    assert figures["status"] == "complete"
    train = figures["train"]
    assert train["images_per_s"] > 0 and train["epochs_done"] == len(train["history"]) == figures["plan"]["epochs"]
    assert train["val_curve"] and train["val_curve"][-1]["epoch"] == train["epochs_done"]
    assert figures["plan"]["measure"]["images_per_s"] > 0 and figures["plan"]["measure"]["steps"] == 2
    test = figures["test"]
    for key in ("precision", "recall", "map50", "map50_95", "ap_small", "per_class"):
        assert key in test
    assert test["images"] == figures["plan"]["n_test"] > 0
    shipped_size = read_checkpoint(SHIPPED_WEIGHTS)["model_config"]["imgsz"]
    assert "map50_95" in figures["shipped"] and figures["shipped"]["imgsz"] == shipped_size  # at its own size
    assert isinstance(figures["beats_shipped_on_this_test_split"], bool)
    digest = mod.dataset_digest(run["work"] / "data", threads=1)
    assert figures["dataset"]["digest"]["combined"] == digest["combined"]
    assert json.loads((run["out"] / "dataset_digest.json").read_text())["combined"] == digest["combined"]
    assert figures["dataset"]["digest"]["counts"] == {"gt": 12, "images": 12, "labels": 12, "meta": 5}
    assert mod.compare_digests(digest, digest)["identical"]
    lines = (run["out"] / "results.csv").read_text().splitlines()
    assert lines[0].startswith("epoch,") and len(lines) == 1 + train["epochs_done"]
    assert run["seconds"] < 60, run["seconds"]


def test_plan_fits_the_budget_and_keeps_validation_to_its_share() -> None:
    mod = _module()
    # an H100-like guess: 2712 training images at 500 images/s, 678 validation images at 10 ms each
    plan = mod.plan_epochs(480.0, 2712, 678, 500.0, 0.01, startup_s=10.0)
    assert plan["epochs"] >= 30 and plan["train_s_estimate"] <= 480.0
    assert plan["validations"] * plan["val_s_estimate"] <= mod.VAL_SHARE * 480.0
    assert plan["validations"] == -(-plan["epochs"] // plan["eval_every"])
    slow = mod.plan_epochs(60.0, 2712, 678, 20.0, 0.05, startup_s=5.0)  # not even one epoch fits
    assert slow["epochs"] == 1 and slow["eval_every"] == 1
    assert mod.plan_epochs(480.0, 2712, 678, 500.0, 0.01, startup_s=10.0, max_epochs=3)["epochs"] == 3


def test_the_epoch_hook_stops_before_the_deadline_and_keeps_messages(tmp_path: Path) -> None:
    mod = _module()

    class FakeRun:
        cfg = type("Cfg", (), {"epochs": 5})()
        figures: dict = {"train": {}}
        exported: list = []

        def export_partial(self, epoch):
            self.exported.append(epoch)

        def save_figures(self):
            pass

    log = mod.Log(tmp_path / "run.log")
    fake = FakeRun()
    hook = mod.EpochHook(fake, log, deadline=time.perf_counter() + 3600, reserve_s=0, export_every_s=0)
    hook("warning: a message, not a row")
    hook(json.dumps({"epoch": 1, "epoch_s": 0.1, "images_per_s": 10.0, "map50_95": ""}))
    assert fake.exported == [1] and len(hook.rows) == 1 and not hook.stopped_early
    hook.deadline = time.perf_counter() + 1.0
    hook.reserve_s = 5.0
    with pytest.raises(mod.DeadlineError):
        hook(json.dumps({"epoch": 2, "epoch_s": 0.1, "images_per_s": 10.0, "map50_95": 0.1}))
    assert hook.stopped_early and fake.figures["train"]["epochs_done"] == 2
    assert "a message" in (tmp_path / "run.log").read_text()


def test_the_device_wrapper_parses() -> None:
    subprocess.run(["bash", "-n", str(ROOT / "benchmarks" / "accelerator_run.sh")], check=True)


def test_the_documented_device_call_is_valid() -> None:
    mod = _module()
    doc = mod.__doc__
    command = next(line.split("command: ", 1)[1] for line in doc.splitlines() if line.strip().startswith("command: "))
    assert len(command) <= 2000 and command.startswith("bash benchmarks/accelerator_run.sh device ")
    assert 'carry: [".wheels"]' in doc and "timeout_s: 600" in doc
    args = mod._parser().parse_args(["--out", "o", *command.split()[3:]])
    assert args.minutes <= 8 and args.deadline_minutes * 60 < 590 and len(args.expect_digest) == 64
    assert (ROOT / args.init_weights).is_file()


def test_loader_workers_follow_the_cores_and_the_shared_memory() -> None:
    mod = _module()
    assert mod.loader_workers(32, 640, cores=16, shm=64 * 2**30) == 14
    assert mod.loader_workers(32, 640, cores=16, shm=None) == 14
    assert 1 <= mod.loader_workers(32, 640, cores=16, shm=1 * 2**30) < 14
    assert mod.loader_workers(32, 640, cores=16, shm=64 * 2**20) == 0  # a container's 64 MB default


def test_the_gpu_config_is_the_paper_preset_with_batch_32_amp_and_channels_last(tmp_path: Path) -> None:
    mod = _module()
    args = mod._parser().parse_args(["--out", str(tmp_path), "--device", "cuda", "--init-weights", "w.pt"])
    cfg = mod.base_train_config(args, tmp_path / "data.yaml", tmp_path / "run")
    assert (cfg.imgsz, cfg.batch, cfg.nbs, cfg.optimizer, cfg.momentum, cfg.weight_decay) == (
        640,
        32,
        64,
        "adam",
        0.92,
        5e-4,
    )
    assert cfg.bf16 and cfg.channels_last and cfg.device == "cuda" and cfg.init_weights == "w.pt"
    assert 0 <= cfg.workers <= 14 and cfg.scale == "s" and cfg.cbam and cfg.box_loss == "eiou"
    cpu = mod.base_train_config(mod._parser().parse_args(["--out", "o", "--device", "cpu"]), tmp_path, tmp_path)
    assert cpu.batch == 8 and not cpu.bf16 and not cpu.channels_last
