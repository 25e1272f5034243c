"""Annotation contexts: the label tables rerun uses to name and colour class ids, one per image kind.

- :func:`class_context`: detector / dataset boxes, ids = class ids (the part catalog's order);
- :func:`instance_context`: instance masks and the simulator's segmentation, ids = instance index + 1
  (0 = background), each named by its instance and class and drawn in a shade of its class colour.

An AnnotationContext applies to the entity it is logged at and everything below it, so each kind is logged
at (or above) only the entities of its own kind: a class table above an instance mask would name
instance k after class k + 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import rerun as rr

from twin.scene.catalog import part_classes, part_label

#: Colour of each class id (RGB), in catalog order (the shipped six, then user parts, colours in turn).
CLASS_COLOURS: tuple[tuple[int, int, int], ...] = (
    (230, 60, 50),
    (245, 155, 25),
    (230, 215, 40),
    (65, 180, 75),
    (50, 115, 215),
    (155, 75, 190),
    (40, 190, 190),
    (225, 110, 160),
    (140, 100, 50),
)
#: Colour of a class the catalog does not know (a custom detector's extra class).
OTHER_COLOUR = (200, 200, 200)
BACKGROUND = rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0))


def class_colour(name: str) -> tuple[int, int, int]:
    """The RGB colour of a class by name (grey for a class outside the catalog)."""
    names = part_classes()
    return CLASS_COLOURS[names.index(name) % len(CLASS_COLOURS)] if name in names else OTHER_COLOUR


def class_context(names: Sequence[str] | None = None) -> rr.AnnotationContext:
    """Label table of class ids (default: the catalog's): id ``i`` is ``names[i]`` (its readable label) in its
    class colour."""
    names = part_classes() if names is None else names
    return rr.AnnotationContext(
        [rr.AnnotationInfo(id=i, label=part_label(n), color=class_colour(n)) for i, n in enumerate(names)]
    )


def instance_context(instances: Iterable[tuple[int, str]]) -> rr.AnnotationContext:
    """Label table of an instance mask: id ``index + 1`` is "#index class" for each (index, class name).

    Instances of one class get different shades of the class colour (golden-ratio steps of brightness),
    so neighbouring parts of the same class stay apart in the mask.
    """
    infos = [BACKGROUND]
    for index, cls in instances:
        shade = 0.55 + 0.45 * ((index * 0.618034) % 1.0)
        colour = tuple(int(round(c * shade)) for c in class_colour(cls))
        infos.append(rr.AnnotationInfo(id=index + 1, label=f"#{index} {part_label(cls)}", color=colour))
    return rr.AnnotationContext(infos)
