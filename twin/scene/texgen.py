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

#: Nine-point calibration board: a 3 x 3 grid of black circles on a white square board.
BOARD_SIZE = 0.26  # board side [m]
BOARD_PITCH = 0.09  # distance between circle centres [m]
BOARD_CIRCLE_DIAMETER = 0.024  # [m]
BOARD_TEXTURE_PX = 1040  # texture side [px] (4 px per mm)
BOARD_TEXTURE = "circle_board_3x3.png"


def marker_texture() -> np.ndarray:
    """The marker texture: (8*CELL_PX, 8*CELL_PX, 3) uint8 RGB, black marker on a white quiet zone."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, MARKER_DICTIONARY))
    marker = cv2.aruco.generateImageMarker(dictionary, MARKER_ID, 6 * CELL_PX)
    tile = np.full((8 * CELL_PX, 8 * CELL_PX), 255, np.uint8)
    tile[CELL_PX:-CELL_PX, CELL_PX:-CELL_PX] = marker
    return np.repeat(tile[:, :, None], 3, axis=2)


def board_texture() -> np.ndarray:
    """The circle board texture: (BOARD_TEXTURE_PX, BOARD_TEXTURE_PX, 3) uint8, row 0 = board +y edge."""
    px_per_m = BOARD_TEXTURE_PX / BOARD_SIZE
    tile = np.full((BOARD_TEXTURE_PX, BOARD_TEXTURE_PX), 255, np.uint8)
    radius = BOARD_CIRCLE_DIAMETER / 2 * px_per_m
    centre = (BOARD_TEXTURE_PX - 1) / 2
    yy, xx = np.mgrid[0:BOARD_TEXTURE_PX, 0:BOARD_TEXTURE_PX].astype(np.float64)
    for gy in (-1, 0, 1):
        for gx in (-1, 0, 1):
            cx, cy = centre + gx * BOARD_PITCH * px_per_m, centre + gy * BOARD_PITCH * px_per_m
            # 4x4 supersampled coverage for smooth edges that still hash identically everywhere
            cover = np.zeros_like(xx)
            for oy in (-0.375, -0.125, 0.125, 0.375):
                for ox in (-0.375, -0.125, 0.125, 0.375):
                    cover += ((xx + ox - cx) ** 2 + (yy + oy - cy) ** 2 <= radius**2) / 16.0
            tile = np.minimum(tile, np.round(255 * (1 - cover)).astype(np.uint8))
    return np.repeat(tile[:, :, None], 3, axis=2)


def _png(image: np.ndarray) -> bytes:
    ok, png = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 image
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def write_textures(out_dir: Path) -> list[Path]:
    """Write every generated texture into ``out_dir``; returns the written paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, image in ((MARKER_TEXTURE, marker_texture()), (BOARD_TEXTURE, board_texture())):
        path = out_dir / name
        write_bytes_atomic(path, _png(image))
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> None:
    from twin.assets import mjcf_dir

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, help="output folder (default: the package's assets/mjcf/textures)")
    args = parser.parse_args(argv)
    for path in write_textures(args.out or mjcf_dir() / "textures"):
        print(path)


if __name__ == "__main__":
    main()
