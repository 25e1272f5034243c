"""`twin calibrate`: files written, refused overwrites, mismatched files, bad arguments."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from twin.calib.convert import DepthConverter, PlaneConverter
from twin.calib.store import converter_from_file, load_calibration
from twin.cli import main
from twin.errors import CalibrationError

K = np.array([[612.0, 0, 314], [0, 611, 238], [0, 0, 1]])


@pytest.fixture(scope="module")
def handeye_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    assert main(["calibrate", "handeye", "--poses", "8", "--out", str(path)]) == 0
    return path


def test_handeye_file_holds_result_residuals_samples_and_date(handeye_file: Path) -> None:
    record = load_calibration(handeye_file)
    assert record.kind == "handeye" and record.method == "REFINED"
    assert np.array(record.result["T_base_camera"]).shape == (4, 4)
    assert len(record.samples["T_base_flange"]) >= 6
    assert record.created.startswith("20")
    assert record.extra["methods"]["TSAI"]["error_vs_truth_mm"] < 0.5
    assert record.extra["methods"]["REFINED"]["error_vs_truth_mm"] < 0.1
    converter = converter_from_file(handeye_file, width=640, height=480, K=K, cell="sorting_cell")
    assert isinstance(converter, DepthConverter)


def test_a_worse_result_never_replaces_a_better_file(handeye_file: Path) -> None:
    before = handeye_file.read_bytes()
    code = main(["calibrate", "handeye", "--poses", "6", "--corner-noise", "2.0", "--out", str(handeye_file)])
    assert code == 2
    assert handeye_file.read_bytes() == before


def test_mismatched_camera_or_cell_is_refused(handeye_file: Path) -> None:
    with pytest.raises(CalibrationError, match="made at 640x480 px, the camera now delivers 1280x720"):
        converter_from_file(handeye_file, width=1280, height=720, K=K, cell="sorting_cell")
    with pytest.raises(CalibrationError, match="other camera intrinsics"):
        converter_from_file(handeye_file, width=640, height=480, K=K * [[1.1], [1.1], [1]], cell="sorting_cell")
    with pytest.raises(CalibrationError, match="belongs to cell 'sorting_cell'"):
        converter_from_file(handeye_file, width=640, height=480, K=K, cell="other_cell")


def test_ninepoint_file_and_converter(tmp_path: Path) -> None:
    path = tmp_path / "plane.json"
    summary_path = tmp_path / "s.json"
    assert main(["calibrate", "ninepoint", "--out", str(path), "--board-yaw", "20", "--json", str(summary_path)]) == 0
    summary = json.loads(summary_path.read_text())
    assert summary["max_error_vs_truth_mm"] < 0.1
    converter = converter_from_file(path, width=640, height=480, K=K, cell="sorting_cell")
    assert isinstance(converter, PlaneConverter)
    assert converter.to_base([[314.0, 238.0]]).shape == (1, 3)


def test_bad_arguments_and_missing_file(tmp_path: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "twin.cli",
            "calibrate",
            "handeye",
            "--method",
            "magic",
            "--out",
            str(tmp_path / "c.json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 2 and "valid: TSAI, PARK" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "c.json").exists()
    with pytest.raises(CalibrationError, match="does not exist; create it with `twin calibrate handeye"):
        load_calibration(tmp_path / "none.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="unreadable"):
        load_calibration(tmp_path / "junk.json")
