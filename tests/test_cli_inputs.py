"""Bad input to the `twin` commands gives one line and exit status 2; --out folders are replaced atomically.

Fast and headless: the sorting episode and the demo's calibration are replaced by stand-ins where only
the command's handling of its inputs and outputs is under test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import twin.fileio as fileio
from twin.calib.store import load_calibration
from twin.cell.layout import CellLayout, sim_layout
from twin.cli import build_parser, main
from twin.cli.args import SEED_MAX, random_seed
from twin.detect.data import load_data_yaml, read_labels
from twin.errors import CalibrationError, ConfigError, OutputError, TwinError
from twin.fileio import StagedFolder

BINARY = bytes(range(256)) * 4  # not UTF-8: 0x80.. bytes on their own


def one_error_line(capsys) -> str:
    """The command's stderr, checked to be a single error line without a traceback."""
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


# ---- --json FILE -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["scene", "--parts", "1"],
        ["calibrate", "handeye"],
        ["calibrate", "ninepoint"],
        ["demo"],
        ["run"],
        ["dataset", "--num", "1"],
        ["train", "--data", "data.yaml"],
    ],
    ids=lambda a: "-".join(a[:2]),
)
def test_json_into_a_folder_exits_2_before_the_work(tmp_path: Path, capsys, argv: list[str]) -> None:
    folder = tmp_path / "summaries"
    folder.mkdir()
    out = tmp_path / "out"
    extra = ["--out", str(out)] if argv[0] in ("scene", "demo", "run", "dataset", "calibrate") else []
    assert main([*argv, *extra, "--json", str(folder)]) == 2
    err = one_error_line(capsys)
    assert "--json" in err and "is a folder" in err and "summary.json" in err
    assert not out.exists() and list(folder.iterdir()) == []  # nothing ran, nothing written


def test_json_below_a_file_exits_2_and_a_missing_folder_is_made(tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["scene", "--parts", "0", "--out", str(tmp_path / "s"), "--json", str(blocker / "s.json")]) == 2
    assert "is a file, not a folder" in one_error_line(capsys)
    assert not (tmp_path / "s").exists()
    summary = tmp_path / "new" / "deeper" / "s.json"
    assert main(["scene", "--parts", "0", "--out", str(tmp_path / "s"), "--json", str(summary)]) == 0
    assert json.loads(summary.read_text())["command"] == "scene"


def test_json_into_a_folder_in_a_fresh_process_has_no_traceback(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "twin.cli", "calibrate", "handeye", "--out", str(tmp_path / "c.json")]
        + ["--json", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.startswith("twin calibrate: error: --json") and not (tmp_path / "c.json").exists()


def test_calibrate_out_into_a_folder_exits_2_before_the_work(tmp_path: Path, capsys) -> None:
    assert main(["calibrate", "ninepoint", "--out", str(tmp_path)]) == 2
    assert "--out" in one_error_line(capsys)


# ---- one seed type ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [["scene"], ["demo"], ["run"], ["calibrate", "handeye"], ["calibrate", "ninepoint"], ["dataset"]],
    ids=lambda a: "-".join(a),
)
@pytest.mark.parametrize("seed", ["-1", str(SEED_MAX + 1), "1.5", "x"])
def test_bad_seed_is_refused_by_every_command(capsys, argv: list[str], seed: str) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*argv, "--seed", seed])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"the seed must be an integer in [0, {SEED_MAX}]" in err and "Traceback" not in err


@pytest.mark.parametrize("argv", [["scene"], ["demo"], ["run"], ["calibrate", "handeye"], ["dataset"]])
def test_seed_range_ends_are_accepted(argv: list[str]) -> None:
    for seed in (0, SEED_MAX):
        assert build_parser().parse_args([*argv, "--seed", str(seed)]).seed == seed
    assert random_seed(str(SEED_MAX)) == 2**32 - 1
    np.random.default_rng(SEED_MAX)  # what the commands do with it


# ---- data.yaml and label files -----------------------------------------------------------------------------


def _data_yaml(tmp_path: Path, names) -> Path:
    (tmp_path / "images" / "train").mkdir(parents=True, exist_ok=True)
    path = tmp_path / "data.yaml"
    path.write_text(yaml.safe_dump({"path": str(tmp_path), "train": "images/train", "names": names}))
    return path


def test_binary_data_yaml_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "data.yaml"
    path.write_bytes(BINARY)
    with pytest.raises(ConfigError, match=r"data\.yaml is not a text file"):
        load_data_yaml(path)
    path.write_bytes(b"names: [a]\x00\x01 train: x")  # UTF-8, but not YAML
    with pytest.raises(ConfigError, match="is not valid YAML"):
        load_data_yaml(path)


def test_names_keys_may_mix_integers_and_digit_strings(tmp_path: Path) -> None:
    # accepted, as ultralytics reads them: "1" is class id 1
    assert load_data_yaml(_data_yaml(tmp_path, {0: "a", "1": "b", 2: "c"})).names == ("a", "b", "c")
    assert load_data_yaml(_data_yaml(tmp_path, {"1": "b", 0: "a"})).names == ("a", "b")
    for names, message in (
        ({0: "a", "0": "b"}, "class id 0 twice"),
        ({0: "a", 2: "b"}, r"ids must be 0\.\.1, each once, got \[0, 2\]"),
        ({0: "a", "one": "b"}, "keys must be class ids"),
        ({0: "a", 1.5: "b"}, "keys must be class ids"),
        ({0: "a", 1: None}, "name of class 1"),
    ):
        with pytest.raises(ConfigError, match=message):
            load_data_yaml(_data_yaml(tmp_path, names))


def test_data_yaml_wrong_types_and_nc(tmp_path: Path) -> None:
    path = _data_yaml(tmp_path, ["a", "b"])
    doc = yaml.safe_load(path.read_text())
    path.write_text(yaml.safe_dump({**doc, "nc": 3}))
    with pytest.raises(ConfigError, match="nc is 3 but 'names' lists 2"):
        load_data_yaml(path)
    path.write_text(yaml.safe_dump({**doc, "train": ["images/train"]}))
    with pytest.raises(ConfigError, match="'train' must be one folder path"):
        load_data_yaml(path)


def test_binary_or_bad_label_file_names_the_file(tmp_path: Path) -> None:
    f = tmp_path / "0001.txt"
    f.write_bytes(BINARY)
    with pytest.raises(ConfigError, match=r"0001\.txt: not a text label file"):
        read_labels(f, 3)
    f.write_text("0 nan 0.5 0.1 0.1\n")
    with pytest.raises(ConfigError, match=r"0001\.txt: label coordinates must be normalised"):
        read_labels(f, 3)
    folder = tmp_path / "0002.txt"
    folder.mkdir()
    with pytest.raises(ConfigError, match=r"0002\.txt cannot be read"):
        read_labels(folder, 3)


# ---- calibration files -------------------------------------------------------------------------------------


def _calibration_doc() -> dict:
    return {
        "format": 1,
        "kind": "handeye",
        "method": "TSAI",
        "camera": {"width": 640, "height": 480, "K": np.eye(3).tolist()},
        "cell": "sorting_cell",
        "result": {"T_base_camera": np.eye(4).tolist()},
        "residuals": {"rms_translation_m": 0.001},
    }


def test_binary_calibration_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "cal.json"
    path.write_bytes(BINARY)
    with pytest.raises(CalibrationError, match=r"cal\.json is unreadable: binary data"):
        load_calibration(path)
    with pytest.raises(CalibrationError, match="is a folder"):
        load_calibration(tmp_path)


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ([1, 2, 3], "it holds a list, not a JSON object"),
        ("handeye", "it holds a string"),
        (None, "it holds null"),
        ({**_calibration_doc(), "camera": [640, 480]}, "'camera' must be an object, got a list"),
        ({**_calibration_doc(), "colour": 1}, "unknown colour"),
        ({k: v for k, v in _calibration_doc().items() if k != "result"}, "missing result"),
        ({**_calibration_doc(), "result": {"T_base_camera": [[1, 0], [0, 1]]}}, "T_base_camera must be a 4x4"),
        ({**_calibration_doc(), "camera": {"width": 640, "height": "480", "K": []}}, "camera height"),
    ],
    ids=["list", "string", "null", "camera-list", "unknown-key", "missing-key", "shape", "type"],
)
def test_calibration_file_that_is_not_an_object_or_malformed(tmp_path: Path, doc, message: str) -> None:
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=message) as exc:
        load_calibration(path)
    assert str(path) in str(exc.value)


def test_a_good_minimal_calibration_file_loads(tmp_path: Path) -> None:
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_calibration_doc()))
    assert load_calibration(path).kind == "handeye"


# ---- twin run --layout -------------------------------------------------------------------------------------


def _good_layout() -> dict:
    return sim_layout().to_json()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "does not exist"),
        (BINARY, "is not a text file"),
        (b"{pick_region: 1", "is not valid JSON"),
        (b"[1, 2]", "must be a JSON object"),
        ({**_good_layout(), "bin": {}}, "unknown bin"),
        ({k: v for k, v in _good_layout().items() if k != "table_height"}, "missing table_height"),
        ({**_good_layout(), "table_height": "0.0"}, 'table_height must be a finite number, got "0.0"'),
        ({**_good_layout(), "pick_region": [0, 1, 0]}, "pick_region .* must be a list of 4 finite numbers"),
        ({**_good_layout(), "pick_region": [1, 0, 0, 1]}, "with min < max"),
        ({**_good_layout(), "bins": []}, "bins must be a non-empty object"),
        ({**_good_layout(), "bins": {"hammer": {"centre": [0, 0, 0], "half_size": [1, 1]}}}, "not a part class"),
        ({**_good_layout(), "bins": {"valve": {"centre": [0, 0], "half_size": [1, 1]}}}, "centre .* 3 finite"),
        ({**_good_layout(), "bins": {"valve": [0, 0, 0]}}, "bin 'valve' must be an object"),
        ({**_good_layout(), "observe_position": [0, 0, True]}, "observe_position"),
    ],
    ids=[
        "missing",
        "binary",
        "not-json",
        "list",
        "unknown-key",
        "missing-key",
        "string-number",
        "short",
        "empty-region",
        "bins-list",
        "bad-class",
        "bin-centre",
        "bin-list",
        "bool",
    ],
)
def test_bad_layout_file_is_one_clear_message(tmp_path: Path, capsys, content, message: str) -> None:
    path = tmp_path / "cell.json"
    if content is not None:
        path.write_bytes(content if isinstance(content, bytes) else json.dumps(content).encode())
    with pytest.raises(ConfigError, match=message) as exc:
        CellLayout.load(path)
    assert str(path) in str(exc.value)
    # through the command, before any camera or cabinet is opened
    argv = ["run", "--backend", "serial", "--camera", "realsense", "--port", "socket://127.0.0.1:1"]
    assert main([*argv, "--layout", str(path), "--out", str(tmp_path / "o")]) == 2
    assert str(path) in one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_layout_file_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "cell.json"
    path.write_text(json.dumps(sim_layout().to_json()))
    assert CellLayout.load(path) == sim_layout()


# ---- --out folders: staged whole and swapped in ------------------------------------------------------------


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _write_old_run(folder: Path, names=("report.md", "first.png", "last.png")) -> dict[str, bytes]:
    folder.mkdir(parents=True)
    for n in names:
        (folder / n).write_bytes(f"old {n}".encode())
    return _tree(folder)


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two-renames"])
def test_staged_folder_replaces_the_whole_folder(tmp_path: Path, monkeypatch, exchange: bool) -> None:
    if not exchange:
        monkeypatch.setattr(fileio, "_exchange", lambda a, b: (_ for _ in ()).throw(fileio._NoExchangeError()))
    target = tmp_path / "out"
    _write_old_run(target)
    with StagedFolder(target, expected=("report.md", "first.png", "last.png")) as staged:
        staged.path("report.md").write_text("new")
    assert _tree(target) == {"report.md": b"new"}  # the old first/last.png did not survive
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging or old folder left beside it


def test_staged_folder_is_old_or_new_at_every_step(tmp_path: Path, monkeypatch) -> None:
    """Every rename the commit makes is watched: before and after it the target is one complete run."""
    target = tmp_path / "out"
    old = _write_old_run(target)
    seen = []
    real_exchange, real_rename = fileio._exchange, os.rename

    def watch(fn):
        def wrapped(a, b):
            seen.append(_tree(target) if target.exists() else None)
            fn(a, b)
            seen.append(_tree(target) if target.exists() else None)

        return wrapped

    monkeypatch.setattr(fileio, "_exchange", watch(real_exchange))
    monkeypatch.setattr(fileio.os, "rename", watch(real_rename))
    with StagedFolder(target, expected=("report.md", "first.png", "last.png")) as staged:
        for n in ("report.md", "first.png"):
            staged.path(n).write_text(f"new {n}")
            seen.append(_tree(target))  # staging never touches the target
    new = {"first.png": b"new first.png", "report.md": b"new report.md"}
    assert seen and all(s in (old, new) for s in seen), seen
    assert _tree(target) == new


def test_a_kill_at_any_point_of_the_commit_leaves_one_complete_run(tmp_path: Path, monkeypatch) -> None:
    names = ("report.md", "first.png", "last.png")
    target = tmp_path / "out"
    old = _write_old_run(target)

    class Killed(BaseException):
        pass

    def kill(*args, **kwargs):
        raise Killed

    # killed while staging: the old run is untouched
    with pytest.raises(Killed), StagedFolder(target, expected=names) as staged:
        staged.path("report.md").write_text("new")
        kill()
    assert _tree(target) == old
    # killed right after the swap, before the old run is deleted: the new run is complete in place
    monkeypatch.setattr(fileio.shutil, "rmtree", kill)
    with pytest.raises(Killed), StagedFolder(target, expected=names) as staged:
        staged.path("report.md").write_text("new")
    assert _tree(target) == {"report.md": b"new"}
    monkeypatch.undo()
    # fallback without an atomic exchange, killed between its two renames (no handler runs on a kill):
    # the old run waits beside the target and the next run's staging puts it back first
    leftover = tmp_path / ".out.x.old"
    os.rename(target, leftover)
    StagedFolder(target, expected=names).discard()
    assert _tree(target) == {"report.md": b"new"} and not leftover.exists()


def test_staged_folder_refuses_to_delete_files_it_did_not_write(tmp_path: Path) -> None:
    target = tmp_path / "out"
    before = _write_old_run(target, ("report.md", "my_notes.txt"))
    with pytest.raises(OutputError, match="holds my_notes.txt, which this command does not write"):
        StagedFolder(target, expected=("report.md", "first.png", "last.png"))
    (target / "sub").mkdir()
    with pytest.raises(OutputError, match="holds sub, which"):
        StagedFolder(target, expected=("report.md", "my_notes.txt"))
    (target / "sub").rmdir()
    assert _tree(target) == before and [p.name for p in tmp_path.iterdir()] == ["out"]


def test_scene_replaces_its_folder_and_refuses_a_foreign_one(tmp_path: Path, capsys) -> None:
    out = tmp_path / "scene"
    assert main(["scene", "--parts", "1", "--seed", "1", "--out", str(out)]) == 0
    first = _tree(out)
    assert main(["scene", "--parts", "2", "--seed", "2", "--out", str(out), "--json", str(out / "s.json")]) == 0
    second = _tree(out)
    assert set(second) == {*first, "s.json"} and second["parts.json"] != first["parts.json"]
    capsys.readouterr()
    (out / "notes.txt").write_text("mine")
    assert main(["scene", "--parts", "1", "--out", str(out)]) == 2  # would delete notes.txt and s.json
    assert "notes.txt, s.json" in one_error_line(capsys)
    assert _tree(out) == {**second, "notes.txt": b"mine"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


# ---- twin run / twin demo: the whole --out folder is one run ------------------------------------------------


class FakeEpisode:
    """Stands in for run_sim_episode: feeds the observers ``frames`` frames, then ends or fails."""

    def __init__(self, frames: int, fail: str | None = None):
        self.frames, self.fail = frames, fail

    def __call__(self, classes, *, observers=(), make_observers=None, on_ready=None, **kwargs):
        from twin.camera import Frame
        from twin.cell.episode import EpisodeRecord
        from twin.cell.simulated import SimEpisode
        from twin.cell.truth import EpisodeTruth

        if self.fail == "before":
            raise TwinError("no calibration")
        if self.fail == "interrupt":
            raise KeyboardInterrupt
        rgb = np.full((48, 64, 3), 40 * self.frames, np.uint8)
        for i in range(self.frames):
            for o in observers:
                o.on_frame(i, Frame(rgb, np.zeros((48, 64), np.float32), None), [])
        record = EpisodeRecord(stop_reason="table clear", frames=self.frames, error=self.fail)
        for o in observers:
            o.on_end(record)
        if self.fail:
            raise TwinError("the camera returned no frame")
        return SimEpisode(0, list(classes), record, EpisodeTruth(list(classes), ["table"] * len(classes)))


@pytest.fixture
def fake_cell(monkeypatch):
    import twin.cell.simulated as simulated
    import twin.detect.infer as infer

    monkeypatch.setattr(infer, "load_detector", lambda weights=None, **kwargs: None)

    def use(episode: FakeEpisode) -> None:
        monkeypatch.setattr(simulated, "run_sim_episode", episode)

    return use


def test_run_replaces_out_whole_and_keeps_it_when_nothing_was_saved(tmp_path: Path, capsys, fake_cell) -> None:
    out = tmp_path / "run"
    argv = ["run", "--classes", "valve", "--out", str(out)]
    fake_cell(FakeEpisode(frames=2))
    assert main(argv) == 0
    assert sorted(_tree(out)) == ["first.png", "last.png", "report.md"]
    full = _tree(out)
    # a run that stops before a frame: only its report, no first/last.png of the run before
    fake_cell(FakeEpisode(frames=0))
    assert main([*argv, "--json", str(out / "summary.json")]) == 0
    assert sorted(_tree(out)) == ["report.md", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["files"] == [str(out / "report.md")]
    # a failed run that saved its episode so far: that is the folder now, --json inside it included
    fake_cell(FakeEpisode(frames=2, fail="camera"))
    assert main([*argv, "--json", str(out / "summary.json")]) == 2
    assert sorted(_tree(out)) == ["first.png", "last.png", "report.md", "summary.json"]
    assert _tree(out)["first.png"] == full["first.png"]
    saved = _tree(out)
    # failures with nothing saved, and a second Ctrl-C: the previous folder stays exactly as it was
    for fail in ("before", "interrupt"):
        fake_cell(FakeEpisode(frames=1, fail=fail))
        status = main([*argv, "--json", str(out / "summary.json")])
        assert status == (130 if fail == "interrupt" else 2)  # 130: the shell's status of a command Ctrl-C ended
        assert _tree(out) == saved
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    capsys.readouterr()


def test_demo_stages_calibration_and_recording_into_out(tmp_path: Path, capsys, monkeypatch, fake_cell) -> None:
    import twin.calib.simulated as calib_sim
    from twin.calib.store import CalibrationRecord

    doc = {k: v for k, v in _calibration_doc().items() if k != "format"}
    samples = argparse.Namespace(T_base_flange=[np.eye(4)] * 3)
    monkeypatch.setattr(calib_sim, "calibrate_handeye_sim", lambda seed: (CalibrationRecord(**doc), samples, {}, None))
    out = tmp_path / "demo"
    _write_old_run(out, ("report.md", "first.png", "last.png", "calibration.json", "demo.rrd"))
    fake_cell(FakeEpisode(frames=0))
    assert main(["demo", "--classes", "valve", "--out", str(out)]) == 0
    assert sorted(_tree(out)) == ["calibration.json", "demo.rrd", "report.md"]
    assert load_calibration(out / "calibration.json").method == "TSAI"
    assert (out / "demo.rrd").stat().st_size > 0 and b"old report.md" not in (out / "report.md").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]
    capsys.readouterr()
