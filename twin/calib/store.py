"""Calibration files: one JSON document with the result, its method, residuals, samples and date.

A file records the camera it belongs to (resolution and intrinsics) and the cell (a name plus the
camera's mount in the model), so that `twin run` refuses a file made for another camera or cell.
Saving never replaces an existing file by a worse one unless asked to (``force``).
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from twin.errors import CalibrationError
from twin.fileio import write_json_atomic

FORMAT_VERSION = 1
KINDS = ("handeye", "ninepoint")


@dataclass
class CalibrationRecord:
    """A calibration result as stored on disk.

    Attributes:
        kind: "handeye" (T_base_camera) or "ninepoint" (pixel -> plane matrix H).
        method: Solver name (e.g. TSAI) or plane model (e.g. homography).
        camera: {"width", "height", "K"} of the camera it was made with.
        cell: Name of the cell the camera is mounted in.
        result: "T_base_camera" (4x4) and "T_flange_marker" for hand-eye; "H" (3x3) and "plane_height" for nine-point.
        residuals: {"rms_translation_m", "rms_rotation_rad"} or {"rms_m", "per_point_m"}.
        samples: The data it was computed from (robot and marker poses, or pixels and plane points).
        created: ISO date.
        extra: Anything else worth keeping (all methods' results, errors against truth in simulation).
    """

    kind: str
    method: str
    camera: dict[str, Any]
    cell: str
    result: dict[str, Any]
    residuals: dict[str, Any]
    samples: dict[str, Any] = field(default_factory=dict)
    created: str = field(default_factory=lambda: dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"))
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def score(self) -> float:
        """The figure by which two results of one kind compare (smaller is better) [m]."""
        return float(self.residuals.get("rms_translation_m", self.residuals.get("rms_m", np.inf)))

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT_VERSION, **_jsonable(self.__dict__)}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def load_calibration(path: Path) -> CalibrationRecord:
    """Read a calibration file, with a clear message when it is missing or malformed."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(
            f"calibration file {path} does not exist; create it with `twin calibrate handeye --out {path}`"
        ) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"calibration file {path} is unreadable: {exc}") from exc
    if doc.get("format") != FORMAT_VERSION or doc.get("kind") not in KINDS:
        raise CalibrationError(
            f"{path} is not a twin calibration file (format {doc.get('format')!r}, kind {doc.get('kind')!r})"
        )
    doc.pop("format")
    try:
        return CalibrationRecord(**doc)
    except TypeError as exc:
        raise CalibrationError(f"calibration file {path} is malformed: {exc}") from exc


def check_matches(
    record: CalibrationRecord,
    *,
    width: int,
    height: int,
    K: np.ndarray,
    cell: str,
    kind: str | None = None,
    path: Path | None = None,
) -> None:
    """Refuse a calibration made for another camera resolution, intrinsics, cell or kind."""
    where = f" in {path}" if path else ""
    if kind is not None and record.kind != kind:
        raise CalibrationError(f"the calibration{where} is a {record.kind} calibration; a {kind} calibration is needed")
    if (record.camera.get("width"), record.camera.get("height")) != (width, height):
        raise CalibrationError(
            f"the calibration{where} was made at {record.camera.get('width')}x{record.camera.get('height')} px, "
            f"the camera now delivers {width}x{height}: recalibrate"
        )
    if not np.allclose(np.asarray(record.camera.get("K")), K, atol=0.5):
        raise CalibrationError(
            f"the calibration{where} was made with other camera intrinsics {record.camera.get('K')}: recalibrate"
        )
    if record.cell != cell:
        raise CalibrationError(f"the calibration{where} belongs to cell {record.cell!r}, not {cell!r}: recalibrate")


def save_calibration(path: Path, record: CalibrationRecord, *, force: bool = False) -> None:
    """Write atomically; refuse to replace an existing file of the same kind that scores better."""
    path = Path(path)
    if path.exists() and not force:
        try:
            old = load_calibration(path)
        except CalibrationError:
            old = None
        if old is not None and old.kind == record.kind and old.score < record.score:
            raise CalibrationError(
                f"{path} holds a better {old.kind} calibration (residual {old.score * 1000:.3f} mm vs "
                f"{record.score * 1000:.3f} mm); keep it, write elsewhere, or pass --force"
            )
    write_json_atomic(path, record.to_json())


def converter_from_file(path: Path, *, width: int, height: int, K: np.ndarray, cell: str):
    """The pixel -> base converter a calibration file describes, after checking it fits this camera and cell."""
    from twin.calib.convert import DepthConverter, PlaneConverter
    from twin.calib.plane import PlaneFit

    record = load_calibration(path)
    check_matches(record, width=width, height=height, K=K, cell=cell, path=Path(path))
    if record.kind == "handeye":
        return DepthConverter(K, np.asarray(record.result["T_base_camera"], dtype=float))
    fit = PlaneFit(
        record.method, np.asarray(record.result["H"], dtype=float), np.asarray(record.residuals["per_point_m"])
    )
    return PlaneConverter(fit, float(record.result["plane_height"]))
