"""What every long `twin` command does alike: --version, progress only on a terminal, one JSON document on
stdout with `--json -`, a readable args.yaml in a training run."""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import pytest
import yaml

from twin.cli import main
from twin.cli.args import add_progress_flag, show_progress
from twin.detect.shapes import make_shapes_dataset


def test_version(capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("twin ") and out.split()[1][0].isdigit()


@pytest.mark.parametrize(
    ("argv", "tty", "shown"),
    [([], True, True), ([], False, False), (["--no-progress"], True, False), (["--progress"], False, True)],
)
def test_progress_defaults_to_whether_stderr_is_a_terminal(monkeypatch, argv, tty, shown) -> None:
    class Stream(io.StringIO):
        def isatty(self) -> bool:
            return tty

    monkeypatch.setattr("sys.stderr", Stream())
    p = argparse.ArgumentParser()
    add_progress_flag(p)
    assert show_progress(p.parse_args(argv)) is shown


@pytest.fixture(scope="module")
def shapes(tmp_path_factory) -> Path:
    return make_shapes_dataset(tmp_path_factory.mktemp("shapes"), n_train=4, n_val=2, n_test=0, size=(96, 96), seed=0)


def test_train_and_eval_keep_stdout_one_json_document(shapes: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    argv = ["train", "--data", str(shapes), "--out", str(run), "--scale", "n", "--imgsz", "64", "--epochs", "1"]
    assert main([*argv, "--batch", "2"]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)  # the whole of stdout: one document
    assert summary["command"] == "train" and Path(summary["last"]).is_file()
    assert '"epoch": 1' in err  # the epoch line went to stderr
    args = yaml.safe_load((run / "args.yaml").read_text())
    assert args["imgsz"] == 64 and args["epochs"] == 1 and args["scale"] == "n"

    weights = summary["last"]
    assert main(["eval", "--data", str(shapes), "--weights", weights, "--split", "val", "--json", "-"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["command"] == "eval"
    assert "twin eval" not in err  # stderr is no terminal here: no bar
    assert not Path("-").exists()
    assert main(["eval", "--data", str(shapes), "--weights", weights, "--split", "val", "--progress"]) == 0
    assert "twin eval" in capsys.readouterr().err
