"""Materials a user part can be made of (``twin parts add --material``): density, friction and looks."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PartMaterial:
    """One material.

    Attributes:
        density: [kg/m^3].
        friction: Sliding friction coefficient against the gripper pads and the table (MuJoCo takes the larger
            of two geoms'; the shipped parts use 1.0, the pads 1.0).
        rgba: Colour (0..1).
        specular, shininess, reflectance: MuJoCo material shine (0..1).
    """

    density: float
    friction: float
    rgba: tuple[float, float, float, float]
    specular: float
    shininess: float
    reflectance: float


#: The material table (densities: handbook values of the usual grades).
PART_MATERIALS: dict[str, PartMaterial] = {
    "steel": PartMaterial(7850.0, 0.8, (0.70, 0.71, 0.73, 1.0), 0.9, 0.85, 0.2),
    "stainless": PartMaterial(7950.0, 0.8, (0.78, 0.79, 0.81, 1.0), 1.0, 0.95, 0.3),
    "cast_iron": PartMaterial(7200.0, 0.9, (0.25, 0.25, 0.26, 1.0), 0.3, 0.3, 0.05),
    "aluminium": PartMaterial(2700.0, 0.8, (0.80, 0.81, 0.83, 1.0), 0.8, 0.7, 0.15),
    "brass": PartMaterial(8500.0, 0.8, (0.80, 0.62, 0.26, 1.0), 0.8, 0.75, 0.2),
    "abs": PartMaterial(1050.0, 0.9, (0.85, 0.85, 0.82, 1.0), 0.3, 0.4, 0.0),
    "nylon": PartMaterial(1150.0, 0.9, (0.93, 0.92, 0.86, 1.0), 0.2, 0.3, 0.0),
    "pom": PartMaterial(1410.0, 0.8, (0.12, 0.12, 0.13, 1.0), 0.35, 0.4, 0.0),
    "rubber": PartMaterial(1100.0, 1.2, (0.08, 0.08, 0.08, 1.0), 0.05, 0.1, 0.0),
    "wood": PartMaterial(700.0, 1.0, (0.62, 0.45, 0.28, 1.0), 0.1, 0.2, 0.0),
}
DEFAULT_MATERIAL = "steel"


def parse_colour(text: str) -> tuple[float, float, float, float]:
    """``#RRGGBB``, ``RRGGBB`` or ``R,G,B[,A]`` (0..1 each) -> RGBA; ValueError naming the forms it reads."""
    t = text.strip()
    hexpart = t[1:] if t.startswith("#") else t
    if len(hexpart) == 6 and all(c in "0123456789abcdefABCDEF" for c in hexpart):
        r, g, b = (int(hexpart[i : i + 2], 16) / 255.0 for i in (0, 2, 4))
        return (r, g, b, 1.0)
    try:
        values = [float(v) for v in t.split(",")]
    except ValueError:
        values = []
    if len(values) in (3, 4) and all(0.0 <= v <= 1.0 for v in values):
        return (values[0], values[1], values[2], values[3] if len(values) == 4 else 1.0)
    raise ValueError(f"colour {text!r} must be #RRGGBB or R,G,B[,A] with values in 0..1")
