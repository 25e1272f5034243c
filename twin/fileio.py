"""Atomic file writes: write to a temporary name in the same folder, then rename.

An interrupted run therefore never leaves a half-written file behind.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from twin.errors import OutputError


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + os.replace)."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write into folder {path.parent}: {exc.strerror}") from exc
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON (sorted keys, trailing newline) atomically."""
    text = json.dumps(obj, indent=2, sort_keys=True) + "\n"
    write_bytes_atomic(path, text.encode())


def encode_png(image: np.ndarray) -> bytes:
    """Encode a uint8 (H, W) / (H, W, 3) RGB or uint16 (H, W) image as PNG bytes."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OutputError(f"PNG encoding failed for an image of shape {image.shape} and dtype {image.dtype}")
    return buf.tobytes()


def write_png_atomic(path: Path, image: np.ndarray) -> None:
    """Write an image (see :func:`encode_png`) as PNG atomically."""
    write_bytes_atomic(path, encode_png(image))


class StagedFolder:
    """Write a set of files into a folder so that it is never left half-written.

    Files are written into a hidden staging folder beside ``target``; :meth:`commit` then renames
    the staging folder to ``target`` (when it does not exist yet) or moves each file into it with
    an atomic rename. On an exception inside the ``with`` block the staging folder is removed and
    ``target`` is untouched.
    """

    def __init__(self, target: Path):
        self.target = Path(target)
        parent = self.target.absolute().parent
        if self.target.exists() and not self.target.is_dir():
            raise OutputError(f"output path {self.target} exists and is not a folder; give a folder path")
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.staging = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.", suffix=".staging", dir=parent))
        except OSError as exc:
            raise OutputError(f"cannot write output folder {self.target}: {exc.strerror} ({parent})") from exc

    def path(self, name: str) -> Path:
        """Path of file ``name`` inside the staging folder."""
        return self.staging / name

    def commit(self) -> None:
        """Publish the staged files into ``target``."""
        os.chmod(self.staging, 0o755)
        if not self.target.exists():
            os.rename(self.staging, self.target)
            return
        for f in sorted(self.staging.iterdir()):
            os.replace(f, self.target / f.name)
        self.staging.rmdir()

    def discard(self) -> None:
        """Remove the staging folder and everything in it."""
        if self.staging.exists():
            for f in self.staging.iterdir():
                f.unlink()
            self.staging.rmdir()

    def __enter__(self) -> StagedFolder:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()
