"""Where the MJCF assets live, for a source checkout, an editable install and a built wheel.

A wheel carries ``assets/mjcf`` inside the package as ``twin/_assets/mjcf`` (see pyproject.toml);
a source checkout or editable install uses the repository's top-level ``assets/mjcf``.
``TWIN_ASSETS`` overrides both (a folder that holds ``mjcf/``).
"""

from __future__ import annotations

import os
from pathlib import Path

from twin.errors import AssetError

_PACKAGE_DIR = Path(__file__).resolve().parent


def mjcf_dir() -> Path:
    """The folder holding ``scene.xml``, ``ur5e.xml``, ``gripper.xml`` and ``parts/``."""
    candidates = []
    if env := os.environ.get("TWIN_ASSETS"):
        candidates.append(Path(env) / "mjcf")
    candidates += [_PACKAGE_DIR / "_assets" / "mjcf", _PACKAGE_DIR.parent / "assets" / "mjcf"]
    for path in candidates:
        if (path / "scene.xml").is_file():
            return path
    tried = ", ".join(str(p) for p in candidates)
    raise AssetError(f"the cell's MJCF assets were not found (looked in: {tried}); reinstall twin or set TWIN_ASSETS")


def asset_path(relative: str) -> Path:
    """Path of one asset file below the MJCF folder, checked to exist."""
    path = mjcf_dir() / relative
    if not path.is_file():
        raise AssetError(f"asset file {path} is missing; reinstall twin or regenerate the assets")
    return path
