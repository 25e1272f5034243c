"""twin: a simulation-first digital twin of a vision-guided robotic sorting cell."""

from __future__ import annotations

import os

# Headless rendering by default; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
