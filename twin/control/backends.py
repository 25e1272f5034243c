"""The controller backend registry: name -> "module:ClassName", imported only when that backend is made.

Kept apart from twin.control.controller (which pulls in trajectories and scipy) so that building the
CLI's argument parser stays cheap.
"""

from __future__ import annotations

BACKENDS: dict[str, str] = {
    "sim": "twin.control.sim_backend:SimController",
    "serial": "twin.control.serial_backend:SerialController",
}
