"""Settings of a synthetic dataset. Everything that changes the images or labels is part of the
dataset's identity (:meth:`DatasetConfig.identity`); how it is computed (workers, shards) is not."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

from twin.errors import ConfigError
from twin.scene.catalog import SHIPPED_CLASSES, check_class, part_classes
from twin.scene.randomize import RandomizationConfig

#: Version of the file layout and of the generator; a folder of another version is a different dataset.
#: 3: visible_fraction counts the part of a silhouette outside the image as hidden (in_frame_fraction).
FORMAT_VERSION = 3
SPLITS: tuple[str, ...] = ("train", "val", "test")
IMAGE_FORMATS: tuple[str, ...] = ("png", "jpg")
#: JPEG quality of jpg datasets.
JPEG_QUALITY = 95


@dataclass(frozen=True)
class DatasetConfig:
    """What to generate.

    Attributes:
        num: Number of images (>= 1).
        seed: Seed of everything random.
        split: Ratio train : val : test (non-negative, positive sum; default 4 : 1 : 1 as in the paper).
        classes: Part classes that may appear (default all of ``names``; class ids are their index in ``names``).
        names: Class names by class id: the active part catalog's (twin.scene.catalog); given, they must be it.
        views_per_scene: Images rendered of one settled pile, each under its own lights, textures,
            materials, camera jitter and sensor effects (physics runs once per scene).
        min_visible_fraction: Instances less visible than this (the share of the whole silhouette that
            shows: neither hidden by others nor outside the image; twin.data.labels) are not labelled.
        min_pixels: Instances with fewer visible pixels are not labelled.
        min_box_side: Instances whose visible box is narrower or lower than this [px] are not labelled.
        depth: Also write 16-bit depth PNGs [mm].
        masks: Also write 16-bit instance masks (instance index + 1, 0 = no part).
        image_format: "png" (lossless, default) or "jpg" (quality 95: ten times faster to encode, 1/8 the size).
        randomization: The domain randomisation.
    """

    num: int
    seed: int = 0
    split: tuple[float, float, float] = (4.0, 1.0, 1.0)
    classes: tuple[str, ...] = ()
    names: tuple[str, ...] = ()
    views_per_scene: int = 4
    min_visible_fraction: float = 0.15
    min_pixels: int = 20
    min_box_side: int = 3
    depth: bool = False
    masks: bool = False
    image_format: str = "png"
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)

    def __post_init__(self) -> None:
        if isinstance(self.num, bool) or not isinstance(self.num, int) or self.num < 1:
            raise ConfigError(f"the number of images must be a whole number >= 1, got {self.num!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"the seed must be a whole number >= 0, got {self.seed!r}")
        split = tuple(float(v) for v in self.split)
        if len(split) != 3 or any(v < 0 for v in split) or sum(split) <= 0:
            raise ConfigError(
                f"the split must be three non-negative ratios train:val:test with a positive sum "
                f"(e.g. 4:1:1), got {':'.join(f'{v:g}' for v in split)}"
            )
        object.__setattr__(self, "split", split)
        catalog = part_classes()
        names = tuple(self.names) or catalog
        if names != catalog:
            raise ConfigError(
                f"the dataset's classes are {', '.join(names)} but the active part catalog holds {', '.join(catalog)}; "
                "give the parts folder it was made with (--parts-dir or TWIN_PARTS_DIR)"
            )
        object.__setattr__(self, "names", names)
        classes = tuple(check_class(c) for c in self.classes) if self.classes else names
        if len(set(classes)) != len(classes):
            raise ConfigError(f"part classes are listed twice: {list(classes)}")
        object.__setattr__(self, "classes", tuple(c for c in names if c in classes))
        if not 1 <= self.views_per_scene <= 64:
            raise ConfigError(f"views_per_scene must lie in 1..64, got {self.views_per_scene}")
        if not 0.0 <= self.min_visible_fraction <= 1.0:
            raise ConfigError(f"min_visible_fraction must lie in [0, 1], got {self.min_visible_fraction}")
        if self.image_format not in IMAGE_FORMATS:
            raise ConfigError(f"unknown image format {self.image_format!r}; valid formats: {', '.join(IMAGE_FORMATS)}")
        if self.min_pixels < 1 or self.min_box_side < 1:
            raise ConfigError(f"min_pixels and min_box_side must be >= 1, got {self.min_pixels}, {self.min_box_side}")

    @property
    def num_scenes(self) -> int:
        """Number of settled piles: ceil(num / views_per_scene)."""
        return -(-self.num // self.views_per_scene)

    def identity(self) -> dict:
        """JSON-ready settings that determine the dataset's content (compared when resuming)."""
        return {
            "format_version": FORMAT_VERSION,
            "num": self.num,
            "seed": self.seed,
            "split": list(self.split),
            "classes": list(self.classes),
            # Only beside user parts: a dataset of the shipped six keeps the identity it always had.
            **({"names": list(self.names)} if self.names != SHIPPED_CLASSES else {}),
            "views_per_scene": self.views_per_scene,
            "min_visible_fraction": self.min_visible_fraction,
            "min_pixels": self.min_pixels,
            "min_box_side": self.min_box_side,
            "depth": self.depth,
            "masks": self.masks,
            "image_format": self.image_format,
            "randomization": self.randomization.to_json(),
        }

    @classmethod
    def from_identity(cls, data: dict) -> DatasetConfig:
        """Inverse of :meth:`identity`."""
        data = dict(data)
        version = data.pop("format_version", None)
        if version != FORMAT_VERSION:
            raise ConfigError(f"dataset format version {version} is not supported; this twin writes {FORMAT_VERSION}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown dataset settings {unknown}; valid: {sorted(known)}")
        data["split"] = tuple(data["split"])
        data["classes"] = tuple(data["classes"])
        data["names"] = tuple(data.get("names", SHIPPED_CLASSES))
        data["randomization"] = RandomizationConfig.from_json(data["randomization"])
        return cls(**data)


def parse_split(text: str) -> tuple[float, float, float]:
    """'4:1:1' (or '4,1,1') -> (4.0, 1.0, 1.0); raises ConfigError naming the bad text."""
    parts = text.replace(",", ":").split(":")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"the split must look like TRAIN:VAL:TEST, e.g. 4:1:1; got {text!r}") from None
    if len(values) != 3:
        raise ConfigError(f"the split needs three ratios TRAIN:VAL:TEST, e.g. 4:1:1; got {text!r}")
    return values


def parse_shard(text: str) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n; raises ConfigError naming the bad text."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ConfigError(f"a shard must look like I/N with whole numbers, e.g. 0/4; got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ConfigError(f"shard {text!r}: need N >= 1 and 0 <= I < N")
    return i, n


def check_classes(names: Sequence[str]) -> tuple[str, ...]:
    """Validate class names (raises SceneError listing the valid classes)."""
    return tuple(check_class(n) for n in names)
