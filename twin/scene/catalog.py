"""The part catalog: every part class the cell knows, in the order used for class ids everywhere.

A catalog is a folder with ``catalog.json`` (class name -> entry, in class-id order) and each part's MJCF
and meshes. Two catalogs make the active one:

* the shipped catalog ``assets/mjcf/parts/parts.json``: the six parts of the source paper, class ids 0..5;
* the user's parts folder (``twin parts add`` writes there): ``--parts-dir DIR`` on the commands that take
  classes, else the ``TWIN_PARTS_DIR`` environment variable, else ``$XDG_DATA_HOME/twin/parts``
  (``~/.local/share/twin/parts``). Its parts follow the shipped six, class ids 6, 7, ... in the order added.

Both files hold entries of the same format (written by :mod:`twin.scene.partgen` and :mod:`twin.parts.add`):
``mjcf`` (the part's model, relative to the catalog file), ``label``, ``mass`` [kg], ``size`` [m],
``bounding_radius`` [m], ``rest_quat`` (w, x, y, z), ``rest_height`` [m], ``grasp_pos`` [m] / ``grasp_quat``
(the TCP at a top-down grasp, part frame), ``grasp_width`` [m], ``grasp_rule`` (``min_width`` / ``max_width``
[m] the fingers may close on, null for the planner's default), plus provenance fields.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.assets import asset_path
from twin.errors import AssetError, SceneError
from twin.geometry import pose_to_transform

#: The shipped classes (class id = index). Order follows the source paper.
SHIPPED_CLASSES: tuple[str, ...] = (
    "screwdriver",
    "valve",
    "tee_valve",
    "elbow",
    "six_port_valve",
    "flange_coupling",
)
#: The shipped classes under their historical name (what a catalog without user parts holds).
PART_CLASSES = SHIPPED_CLASSES

#: Environment variable naming the user's parts folder.
PARTS_DIR_ENV = "TWIN_PARTS_DIR"
#: The catalog file of a user's parts folder.
CATALOG_FILE = "catalog.json"
#: Keys every catalog entry has.
ENTRY_KEYS = (
    "mjcf",
    "label",
    "mass",
    "size",
    "bounding_radius",
    "rest_quat",
    "rest_height",
    "grasp_pos",
    "grasp_quat",
    "grasp_width",
)


@dataclass(frozen=True)
class PartInfo:
    """Facts about one part class, read from its catalog entry.

    Attributes:
        name: Class name.
        class_id: Index of the class in the active catalog.
        mass: Mass in [kg].
        size: Bounding-box extents (x, y, z) in [m] in the part frame.
        bounding_radius: Largest vertex distance from the part frame origin in [m].
        rest_quat: (w, x, y, z) orientation of the part frame, relative to a table-aligned frame,
            in which the part rests stably on a flat table.
        rest_height: Height [m] of the part frame origin above the table when resting at rest_quat.
        T_part_grasp: 4x4 pose of the gripper TCP at a top-down grasp, in the part frame.
        grasp_width: Width of the part across the fingers at that grasp in [m].
        label: Human-readable name for reports and viewers.
        mjcf: Path of the part's standalone MJCF model.
        grasp_min_width: Narrowest run [m] the grasp planner may close on (None: the planner's default).
        grasp_max_width: Widest run [m] the grasp planner may close on (None: the planner's default).
        shipped: Whether the part is one of the six shipped with twin.
        graspable: Whether the gripper can close on it (False: too wide or too flat; ``grasp_note`` says why).
        grasp_note: Why a part is not graspable ("" when it is).
    """

    name: str
    class_id: int
    mass: float
    size: tuple[float, float, float]
    bounding_radius: float
    rest_quat: tuple[float, float, float, float]
    rest_height: float
    T_part_grasp: np.ndarray
    grasp_width: float
    label: str = ""
    mjcf: Path | None = None
    grasp_min_width: float | None = None
    grasp_max_width: float | None = None
    shipped: bool = True
    graspable: bool = True
    grasp_note: str = ""

    @property
    def footprint_area(self) -> float:
        """Table area [m^2] the part covers at rest: the product of its two largest extents."""
        a, b, _ = sorted(self.size, reverse=True)
        return a * b


def _optional_width(rule: object, key: str, where: str) -> float | None:
    if rule is None:
        return None
    if not isinstance(rule, dict):
        raise AssetError(f"{where}: grasp_rule must be an object with min_width / max_width, got {rule!r}")
    value = rule.get(key)
    return None if value is None else float(value)


def entry_info(name: str, class_id: int, entry: dict, folder: Path, *, shipped: bool, source: str) -> PartInfo:
    """A :class:`PartInfo` from one catalog entry; AssetError naming the file and the bad field."""
    where = f"{source}: part {name!r}"
    missing = [k for k in ENTRY_KEYS if k not in entry]
    if missing:
        raise AssetError(f"{where} lacks {', '.join(missing)}")
    try:
        sx, sy, sz = (float(v) for v in entry["size"])
        qw, qx, qy, qz = (float(v) for v in entry["rest_quat"])
        rule = entry.get("grasp_rule")
        return PartInfo(
            name=name,
            class_id=class_id,
            mass=float(entry["mass"]),
            size=(sx, sy, sz),
            bounding_radius=float(entry["bounding_radius"]),
            rest_quat=(qw, qx, qy, qz),
            rest_height=float(entry["rest_height"]),
            T_part_grasp=pose_to_transform(entry["grasp_pos"], entry["grasp_quat"]),
            grasp_width=float(entry["grasp_width"]),
            label=str(entry["label"]),
            mjcf=folder / str(entry["mjcf"]),
            grasp_min_width=_optional_width(rule, "min_width", where),
            grasp_max_width=_optional_width(rule, "max_width", where),
            shipped=shipped,
            graspable=bool(entry.get("graspable", True)),
            grasp_note=str(entry.get("grasp_note", "")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise AssetError(f"{where} is malformed ({exc!r}); re-add the part or regenerate the assets") from exc


def read_catalog_file(path: Path) -> dict[str, dict]:
    """The entries of one catalog file, in file order; AssetError if it is unreadable or not an object."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise AssetError(f"part catalog {path} is unreadable ({exc})") from exc
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise AssetError(f"part catalog {path} must be a JSON object of class name -> entry object")
    return doc


class Catalog:
    """The part classes of a cell: the shipped six, then the user's parts. Iterates over class names."""

    def __init__(self, parts: dict[str, PartInfo], user_dir: Path | None = None):
        self._parts = parts
        self.user_dir = user_dir

    @classmethod
    def load(cls, user_dir: Path | None = None) -> Catalog:
        """The shipped catalog plus the parts in ``user_dir`` (None: the shipped six only)."""
        shipped_path = asset_path("parts/parts.json")
        shipped = read_catalog_file(shipped_path)
        missing = [n for n in SHIPPED_CLASSES if n not in shipped]
        if missing:
            raise AssetError(
                f"part manifest {shipped_path} lacks classes {missing}; regenerate it with python -m twin.scene.partgen"
            )
        parts = {
            n: entry_info(n, i, shipped[n], shipped_path.parent, shipped=True, source=str(shipped_path))
            for i, n in enumerate(SHIPPED_CLASSES)
        }
        user_file = Path(user_dir) / CATALOG_FILE if user_dir is not None else None
        if user_file is not None and user_file.is_file():
            for name, entry in read_catalog_file(user_file).items():
                if name in parts:
                    raise AssetError(f"part catalog {user_file}: {name!r} is a shipped class; rename the user part")
                source = str(user_file)
                parts[name] = entry_info(name, len(parts), entry, user_file.parent, shipped=False, source=source)
        return cls(parts, Path(user_dir) if user_dir is not None else None)

    @property
    def names(self) -> tuple[str, ...]:
        """Class names in class-id order."""
        return tuple(self._parts)

    @property
    def user_names(self) -> tuple[str, ...]:
        """The user's part classes (after the shipped six)."""
        return tuple(n for n, p in self._parts.items() if not p.shipped)

    def __iter__(self) -> Iterator[str]:
        return iter(self._parts)

    def __len__(self) -> int:
        return len(self._parts)

    def __contains__(self, name: object) -> bool:
        return name in self._parts

    def check(self, name: str) -> str:
        """Return ``name`` if it is a class of this catalog, else raise SceneError listing the valid classes."""
        if name not in self._parts:
            where = f" (user parts from {self.user_dir})" if self.user_dir is not None else ""
            raise SceneError(f"unknown part class {name!r}; valid classes: {', '.join(self._parts)}{where}")
        return name

    def info(self, name: str) -> PartInfo:
        """The :class:`PartInfo` of class ``name`` (SceneError for an unknown class)."""
        return self._parts[self.check(name)]


def default_parts_dir() -> Path:
    """The user's parts folder when neither ``--parts-dir`` nor ``TWIN_PARTS_DIR`` names one."""
    data_home = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data_home) / "twin" / "parts"


def parts_dir() -> Path:
    """The active user parts folder: ``TWIN_PARTS_DIR`` if set (``--parts-dir`` sets it), else the default."""
    env = os.environ.get(PARTS_DIR_ENV)
    return Path(env).expanduser() if env else default_parts_dir()


def use_parts_dir(path: Path | str | None) -> None:
    """Make ``path`` the user parts folder of this process and of the workers it starts (``--parts-dir``).

    None leaves the environment as it is. Setting the variable, not a module global, is what carries the
    choice into spawned worker processes (dataset rendering, episode pools).
    """
    if path is not None:
        os.environ[PARTS_DIR_ENV] = str(Path(path).expanduser().resolve())


_CACHE: dict[tuple[str, float], Catalog] = {}


def active_catalog() -> Catalog:
    """The catalog of this process: the shipped six plus the parts of :func:`parts_dir` (re-read when its
    ``catalog.json`` changes)."""
    folder = parts_dir()
    try:
        stamp = (folder / CATALOG_FILE).stat().st_mtime_ns
    except OSError:
        stamp = -1
    key = (str(folder), float(stamp))
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = Catalog.load(folder)
    return _CACHE[key]


def part_classes() -> tuple[str, ...]:
    """Class names of the active catalog, in class-id order."""
    return active_catalog().names


def part_label(name: str) -> str:
    """Human-readable label of a class (the name itself for a class the catalog does not know)."""
    catalog = active_catalog()
    return catalog.info(name).label if name in catalog else name


def check_class(name: str) -> str:
    """Return ``name`` if it is a class of the active catalog, else raise SceneError listing the valid ones."""
    return active_catalog().check(name)


def part_info(name: str) -> PartInfo:
    """The :class:`PartInfo` of class ``name`` in the active catalog (SceneError for an unknown class)."""
    return active_catalog().info(name)
