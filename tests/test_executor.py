"""twin.executor: local pool and Ray give the same datasets and episodes; retry once, report, cancel on Ctrl-C."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import ray

from twin.calib.simulated import calibrate_handeye_sim
from twin.calib.store import save_calibration
from twin.cell.campaign import EpisodeJob, comparable, run_campaign
from twin.cli import main
from twin.data import layout
from twin.data.config import DatasetConfig
from twin.data.generate import generate_dataset
from twin.errors import ConfigError
from twin.executor import LocalExecutor, RayExecutor, TaskDone, TaskFailure, make_executor

# ---- tasks (module level: pickled by reference locally, by value for Ray) ------------------------


def _flaky(task: tuple[str, int]) -> int:
    """Raises on its first run for this task (a marker file remembers), then returns the number doubled."""
    folder, n = task
    marker = Path(folder) / f"tried-{n}"
    if n % 2 == 0 and not marker.exists():
        marker.touch()
        raise RuntimeError(f"first try of {n}")
    return 2 * n


def _broken(task: int) -> int:
    raise ValueError(f"seed {task} always fails")


def _slow(task: tuple[str, int]) -> int:
    folder, n = task
    time.sleep(0.3)
    (Path(folder) / f"ran-{n}").touch()
    return n


def _env_value(task: str) -> str | None:
    return os.environ.get(task)


def _setup_env(name: str) -> None:
    os.environ[name + "_SETUP"] = os.environ.get(name, "") + "+setup"


@pytest.fixture(scope="module")
def local_ray():
    """One Ray on this machine for the module: loopback only, 2 CPUs."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    yield
    ray.shutdown()


def executors(ray_ready: bool) -> list:
    out = [LocalExecutor(1), LocalExecutor(2)]
    return [*out, RayExecutor(2)] if ray_ready else out


def test_a_task_that_raises_once_is_retried_and_one_that_always_raises_is_reported(tmp_path, local_ray) -> None:
    for i, ex in enumerate(executors(True)):
        folder = tmp_path / str(i)
        folder.mkdir()
        tasks = [(str(folder), n) for n in range(6)]
        out = list(ex.run(_flaky, tasks, key=lambda t: t[1]))
        assert sorted(o.result for o in out) == [0, 2, 4, 6, 8, 10], ex.describe()
        assert {o.key: o.attempts for o in out} == {0: 2, 1: 1, 2: 2, 3: 1, 4: 2, 5: 1}, ex.describe()
        failed = list(ex.run(_broken, [7, 8]))
        assert all(isinstance(f, TaskFailure) for f in failed), ex.describe()
        assert sorted((f.key, f.attempts) for f in failed) == [(7, 2), (8, 2)]
        assert {f.error for f in failed} == {"ValueError: seed 7 always fails", "ValueError: seed 8 always fails"}


def test_setup_and_environment_reach_every_worker(local_ray) -> None:
    for ex in executors(True):
        out = list(
            ex.run(_env_value, ["TWIN_X_SETUP"] * 4, setup=_setup_env, setup_args=("TWIN_X",), env={"TWIN_X": "a"})
        )
        assert [o.result for o in out] == ["a+setup"] * 4, ex.describe()


def test_leaving_the_loop_cancels_the_tasks_not_started(tmp_path, local_ray) -> None:
    for i, ex in enumerate([LocalExecutor(2), RayExecutor(2)]):
        folder = tmp_path / str(i)
        folder.mkdir()
        run = ex.run(_slow, [(str(folder), n) for n in range(24)])
        first = next(run)
        assert isinstance(first, TaskDone)
        run.close()  # what a KeyboardInterrupt in the caller's loop does to the generator
        time.sleep(1.0)  # a cancelled task that still ran would have written its marker by now
        ran = len(list(folder.glob("ran-*")))
        assert 1 <= ran <= 10, f"{ex.describe()}: {ran} of 24 tasks ran after the caller left"


def test_ray_dataset_is_byte_identical_to_the_local_one(tmp_path, local_ray) -> None:
    config = DatasetConfig(num=8, seed=5, views_per_scene=4, masks=True)
    generate_dataset(tmp_path / "local", config, workers=2, progress=False)
    summary = generate_dataset(tmp_path / "ray", config, progress=False, executor=RayExecutor(2))
    assert summary["complete"] and summary["executor"] == "ray"

    def hashes(root: Path) -> dict[str, str]:
        return {
            str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*") if p.is_file()
        }

    local, remote = hashes(tmp_path / "local"), hashes(tmp_path / "ray")
    assert len(local) > 20 and local == remote


@pytest.fixture(scope="module")
def calibration(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    record, *_ = calibrate_handeye_sim(seed=0)
    save_calibration(path, record)
    return path


def test_ray_episodes_equal_the_local_ones(calibration, local_ray) -> None:
    jobs = [EpisodeJob(seed, str(calibration), (1, 1)) for seed in range(40, 44)]
    local = run_campaign(jobs, LocalExecutor(2))
    remote = run_campaign(jobs, RayExecutor(2))
    assert not local.crashed and not remote.crashed and len(local.results) == 4
    assert [comparable(e) for e in local.episodes] == [comparable(e) for e in remote.episodes]
    assert sum(e.truth.correct for e in local.episodes) >= 4  # the episodes did sort parts


def test_twin_run_episodes_summarises_a_campaign(calibration, tmp_path) -> None:
    out, summary_file = tmp_path / "campaign", tmp_path / "campaign.json"
    argv = ["run", "--episodes", "2", "--seed", "40", "--parts", "1", "--workers", "2", "--no-progress"]
    assert main([*argv, "--calibration", str(calibration), "--out", str(out), "--json", str(summary_file)]) == 0
    summary = json.loads(summary_file.read_text())
    assert summary["episodes_finished"] == 2 and summary["crashed"] == [] and not summary["interrupted"]
    assert [r["seed"] for r in summary["per_episode"]] == [40, 41] and summary["truth"]["parts"] == 2
    assert summary["placed"] == sum(r["placed"] for r in summary["per_episode"])
    assert "2 episodes" in (out / "report.md").read_text()


def test_a_campaign_runs_an_onnx_model_on_openvino(calibration, tmp_path, capsys) -> None:
    """`twin run --episodes N --onnx F --runtime openvino`: every worker runs that file (as an int8 export
    would run, the fastest path on a CPU); a file that is not a model is refused once, before any episode."""
    from twin.detect import SHIPPED_WEIGHTS
    from twin.detect.export import export_onnx

    model = export_onnx(SHIPPED_WEIGHTS, tmp_path / "m.onnx")
    summary_file = tmp_path / "campaign.json"
    argv = ["run", "--episodes", "2", "--seed", "40", "--parts", "1", "--workers", "2", "--no-progress"]
    argv += ["--calibration", str(calibration), "--onnx", str(model), "--runtime", "openvino"]
    assert main([*argv, "--out", str(tmp_path / "o"), "--json", str(summary_file)]) == 0
    summary = json.loads(summary_file.read_text())
    assert summary["episodes_finished"] == 2 and summary["crashed"] == [] and summary["truth"]["correct_bin"] == 2
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a model")
    argv[argv.index(str(model))] = str(broken)
    assert main([*argv, "--out", str(tmp_path / "o2")]) == 2
    assert "broken.onnx" in capsys.readouterr().err and not (tmp_path / "o2").exists()
    assert main([*argv, "--weights", str(SHIPPED_WEIGHTS), "--out", str(tmp_path / "o3")]) == 2
    assert "--weights and --onnx" in capsys.readouterr().err


def test_ctrl_c_in_a_campaign_keeps_the_episodes_that_finished(calibration) -> None:
    def interrupt(outcome) -> None:
        raise KeyboardInterrupt  # as Ctrl-C arriving while the first result is handled

    jobs = [EpisodeJob(seed, str(calibration), (1, 1)) for seed in (40, 41, 42)]
    campaign = run_campaign(jobs, LocalExecutor(1), on_result=interrupt)
    assert campaign.interrupted and [e.seed for e in campaign.episodes] == [40] and not campaign.crashed


def test_a_crashing_episode_is_reported_with_its_seed(tmp_path) -> None:
    missing = tmp_path / "no-calibration.json"
    campaign = run_campaign([EpisodeJob(3, str(missing), (1, 1))], LocalExecutor(1))
    assert campaign.results == [] and [c["seed"] for c in campaign.crashed_dicts()] == [3]
    assert campaign.crashed[0].attempts == 2 and "no-calibration.json" in campaign.crashed[0].error


def test_ctrl_c_stops_a_dataset_keeps_finished_images_and_resumes(tmp_path) -> None:
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "twin.cli", "dataset", "--out", str(out), "--num", "40", "--seed", "2"]
    cmd += ["--views-per-scene", "1", "--workers", "2", "--no-progress"]
    # SIGINT handled as in a terminal even when this suite runs in the background (a shell starts background
    # jobs with SIGINT ignored, and Python then keeps it ignored)
    restore = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=restore)
    deadline = time.time() + 120
    while time.time() < deadline and len(layout.finished_images(out)) < 2 and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)  # the parent only, as a terminal's Ctrl-C reaches it first
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted; what finished is kept" in err
    done = layout.finished_images(out)
    assert 2 <= len(done) < 40 and not list(out.rglob("*.tmp*"))
    resumed = generate_dataset(out, DatasetConfig(num=40, seed=2, views_per_scene=1), workers=2, progress=False)
    assert resumed["complete"] and resumed["images_skipped"] == len(done)


def test_executor_choices_and_missing_ray_are_explained(monkeypatch, capsys) -> None:
    with pytest.raises(ConfigError, match="choose one of local, ray"):
        make_executor("dask", 2)
    with pytest.raises(ConfigError, match="--ray-address is for --executor ray"):
        make_executor("local", 2, "auto")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(ConfigError, match=r"pip install 'twin\[ray\]'"):
        make_executor("ray", 2)
    assert main(["dataset", "--out", "x", "--num", "4", "--executor", "ray"]) == 2
    assert "pip install 'twin[ray]'" in capsys.readouterr().err


def test_run_episodes_flags_that_do_not_fit_a_campaign_are_refused(tmp_path, capsys) -> None:
    cal = tmp_path / "cal.json"
    assert main(["run", "--episodes", "3", "--backend", "serial", "--calibration", str(cal)]) == 2
    assert "--episodes runs campaigns on the simulated cell" in capsys.readouterr().err
    assert main(["run", "--episodes", "3", "--rerun", "x.rrd", "--calibration", str(cal)]) == 2
    assert "--rerun records one episode" in capsys.readouterr().err
    assert main(["run", "--episodes", "3", "--calibration", str(cal)]) == 2
    assert "no hand-eye calibration file" in capsys.readouterr().err
