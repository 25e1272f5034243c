"""Generated textures of the cell: the ArUco marker carried by the gripper's marker plate.

Run ``python -m twin.scene.texgen [--out DIR]`` to (re)write them under ``assets/mjcf/textures``.
The output is deterministic; a test regenerates it and compares bytes with the committed files.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from twin.fileio import write_bytes_atomic

#: ArUco dictionary and id of the marker on the gripper plate.
MARKER_DICTIONARY = "DICT_4X4_50"
MARKER_ID = 0
#: Pixels per marker cell in the texture; the marker is 4x4 data cells + 1 black border cell on
#: each side (6 cells), and the texture adds one white quiet-zone cell all round (8 cells).
CELL_PX = 32
MARKER_TEXTURE = f"aruco_{MARKER_DICTIONARY.lower()}_{MARKER_ID}.png"


def marker_texture() -> np.ndarray:
    """The marker texture: (8*CELL_PX, 8*CELL_PX, 3) uint8 RGB, black marker on a white quiet zone."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, MARKER_DICTIONARY))
    marker = cv2.aruco.generateImageMarker(dictionary, MARKER_ID, 6 * CELL_PX)
    tile = np.full((8 * CELL_PX, 8 * CELL_PX), 255, np.uint8)
    tile[CELL_PX:-CELL_PX, CELL_PX:-CELL_PX] = marker
    return np.repeat(tile[:, :, None], 3, axis=2)


def write_textures(out_dir: Path) -> list[Path]:
    """Write every generated texture into ``out_dir``; returns the written paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", marker_texture(), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 image
        raise RuntimeError("PNG encoding failed")
    path = out_dir / MARKER_TEXTURE
    write_bytes_atomic(path, png.tobytes())
    return [path]


def main(argv: list[str] | None = None) -> None:
    from twin.assets import mjcf_dir

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, help="output folder (default: the package's assets/mjcf/textures)")
    args = parser.parse_args(argv)
    for path in write_textures(args.out or mjcf_dir() / "textures"):
        print(path)


if __name__ == "__main__":
    main()
