"""The assets are found from a built wheel as well as from the source tree."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_source_tree_assets_are_found() -> None:
    from twin.assets import mjcf_dir

    assert (mjcf_dir() / "scene.xml").is_file()


def test_wheel_carries_the_assets_and_finds_them(tmp_path: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = tmp_path.glob("twin-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        assert "twin/_assets/mjcf/scene.xml" in names
        assert "twin/_assets/mjcf/parts/parts.json" in names
        zf.extractall(tmp_path / "site")
    # Import the unpacked wheel in a clean interpreter, away from the source tree.
    code = "import twin.assets as a; print(a.mjcf_dir())"
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={"PYTHONPATH": str(tmp_path / "site"), "PATH": ""},
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    assert Path(result.stdout.strip()) == tmp_path / "site" / "twin" / "_assets" / "mjcf"


def test_one_version_everywhere() -> None:
    import tomllib

    import twin
    from twin._version import __version__

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    assert twin.__version__ == __version__ == project["version"]
