"""``twin parts check``: does a part class behave in the cell? Drops, grasp-and-hold trials and a picture.

* **Drops**: the part alone, dropped at random poses above the table (the dataset's drop rule, seeded), must
  come to rest (twin.sim.cell.SimCell.settle), stay put for a further second of plain physics (jitter: the
  largest displacement then) and not sink into the table (penetration of its contacts).
* **Grasp and hold** (twin.parts.grasp_trial) from several positions and yaws at the catalog grasp: the part
  must rise with the gripper and slip less than SLIP_LIMIT in the TCP frame over a 2 s hold. A part the
  catalog marks ungraspable (too wide or too flat for the 0-90 mm gripper) is reported as such, untried.
* **Picture**: the camera's view of the table with a few of the part settled on it.

The report is JSON (``--json``) and a one-page Markdown file with the picture (``--out``). Units: mm, s, deg.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from twin.errors import SceneError
from twin.scene.catalog import part_info

#: Limits a part must stay within to pass.
SLIP_LIMIT = 0.002  # [m] in the TCP frame over the hold
LIFT_SHARE = 0.95  # of the commanded lift the part must rise
JITTER_LIMIT = 0.0005  # [m] over a second at rest
PENETRATION_LIMIT = 0.002  # [m]
#: A drop ends in the catalog's kind of rest pose when its frame's height is within this of rest_height [m].
REST_POSE_TOLERANCE = 0.002
LIMITS: dict[str, float] = {
    "slip_mm": SLIP_LIMIT * 1000,
    "lift_share": LIFT_SHARE,
    "jitter_mm": JITTER_LIMIT * 1000,
    "penetration_mm": PENETRATION_LIMIT * 1000,
}
#: Where the grasp trials put the part (x, y [m], yaw [rad]): middle, corners of the pick region, turned.
TRIAL_POSES: tuple[tuple[float, float, float], ...] = (
    (0.50, 0.00, 0.0),
    (0.62, -0.12, 0.8),
    (0.42, 0.14, -1.2),
    (0.58, 0.16, 2.0),
)


@dataclass
class CheckReport:
    """Figures of one ``twin parts check``."""

    name: str
    drops: list[dict] = field(default_factory=list)
    grasps: list[dict] = field(default_factory=list)
    graspable: bool = True
    grasp_note: str = ""
    picture: str | None = None

    @property
    def settled(self) -> int:
        return sum(d["at_rest"] for d in self.drops)

    @property
    def passed(self) -> bool:
        drops_ok = all(
            d["at_rest"] and d["jitter_mm"] <= JITTER_LIMIT * 1000 and d["penetration_mm"] <= PENETRATION_LIMIT * 1000
            for d in self.drops
        )
        grasps_ok = self.graspable and all(g["held"] for g in self.grasps)
        return drops_ok and grasps_ok

    def to_dict(self) -> dict[str, Any]:
        drops, grasps = self.drops, self.grasps
        rest = [d for d in drops if d["at_rest"]]
        return {
            "name": self.name,
            "passed": self.passed,
            "drops": {
                "trials": len(drops),
                "at_rest": self.settled,
                "settle_time_s_max": max((d["settle_time_s"] for d in rest), default=None),
                "jitter_mm_max": max((d["jitter_mm"] for d in rest), default=None),
                "penetration_mm_max": max((d["penetration_mm"] for d in rest), default=None),
                "rest_pose_share": round(float(np.mean([d["rest_pose"] for d in rest])), 3) if rest else None,
                "per_drop": drops,
            },
            "grasp": {
                "graspable": self.graspable,
                "note": self.grasp_note,
                "trials": len(grasps),
                "held": sum(g["held"] for g in grasps),
                "slip_mm_max": max((g["slip_mm"] for g in grasps), default=None),
                "per_trial": grasps,
            },
            "limits": LIMITS,
            "picture": self.picture,
        }


def drop_trials(name: str, drops: int, seed: int) -> list[dict]:
    """Drop the part alone ``drops`` times (seeds seed, seed+1, ...) and measure how it comes to rest."""
    from twin.sim.cell import SimCell

    info = part_info(name)
    out: list[dict[str, Any]] = []
    for k in range(drops):
        try:
            sim = SimCell.build([name], seed=seed + k)
        except SceneError:  # did not come to rest within the settle budget
            out.append({"seed": seed + k, "at_rest": False, "settle_time_s": None, "jitter_mm": None})
            continue
        settle_time = float(sim.data.time)
        T0 = sim.part_pose(0)
        penetration = sim.max_part_penetration()
        sim.step(round(1.0 / sim.model.opt.timestep))
        T1 = sim.part_pose(0)
        jitter = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        penetration = max(penetration, sim.max_part_penetration())
        out.append(
            {
                "seed": seed + k,
                "at_rest": True,
                "settle_time_s": round(settle_time, 3),
                "jitter_mm": round(jitter * 1000, 4),
                "penetration_mm": round(penetration * 1000, 4),
                # the kind of pose the catalog's rest pose is: the same height of the part frame (its bounding
                # box centre) above the table, whichever of the alike faces it lies on
                "rest_pose": bool(abs(T1[2, 3] - info.rest_height) < REST_POSE_TOLERANCE),
            }
        )
    return out


def grasp_trials(name: str, poses: tuple[tuple[float, float, float], ...] = TRIAL_POSES) -> list[dict]:
    """The grasp-and-hold trial (20 cm lift, 2 s hold) at each (x, y, yaw)."""
    from twin.control.ik import ArmIK
    from twin.parts.grasp_trial import grasp_and_hold

    ik = ArmIK()
    out: list[dict[str, Any]] = []
    for x, y, yaw in poses:
        try:
            r = grasp_and_hold(name, position=(x, y), yaw=yaw, lift=0.20, hold=2.0, ik=ik)
        except SceneError as exc:
            out.append({"x": x, "y": y, "yaw_deg": round(np.rad2deg(yaw), 1), "held": False, "error": str(exc)})
            continue
        held = r.lifted >= LIFT_SHARE * 0.20 and r.slip < SLIP_LIMIT and r.grip_width > 0.002
        out.append(
            {
                "x": x,
                "y": y,
                "yaw_deg": round(float(np.rad2deg(yaw)), 1),
                "held": bool(held),
                "lifted_mm": round(r.lifted * 1000, 2),
                "slip_mm": round(r.slip * 1000, 3),
                "slip_deg": round(float(np.rad2deg(r.slip_rotation)), 3),
                "grip_width_mm": round(r.grip_width * 1000, 2),
            }
        )
    return out


def render_picture(name: str, count: int, seed: int) -> np.ndarray:
    """The camera's RGB view (H, W, 3) of the table with ``count`` of the part settled on it, beside one of
    each shipped class for scale."""
    from twin.scene.catalog import SHIPPED_CLASSES
    from twin.sim.camera import SimCamera
    from twin.sim.cell import SimCell

    classes = [name] * count + list(SHIPPED_CLASSES[:3])
    sim = SimCell.build(classes, seed=seed)
    with SimCamera(sim) as cam:
        return cam.render_rgb()


def check_part(name: str, *, seed: int, drops: int = 20, out: Path | None = None) -> CheckReport:
    """Run the checks of the module docstring for part class ``name``; with ``out``, write ``report.md`` and
    ``picture.png`` there (replacing those two files)."""
    info = part_info(name)
    report = CheckReport(name=name)
    report.drops = drop_trials(name, drops, seed)
    report.graspable, report.grasp_note = info.graspable, info.grasp_note
    if info.graspable:
        report.grasps = grasp_trials(name)
    if out is not None:
        from twin.fileio import encode_png, write_bytes_atomic

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        image = render_picture(name, 3, seed)
        write_bytes_atomic(out / "picture.png", encode_png(image))
        report.picture = str(out / "picture.png")
        write_bytes_atomic(out / "report.md", markdown(report, info.label).encode())
    return report


def markdown(report: CheckReport, label: str) -> str:
    """The one-page report."""
    d = report.to_dict()
    drops, grasp = d["drops"], d["grasp"]
    info = part_info(report.name)
    size = " x ".join(f"{s * 1000:.0f}" for s in info.size)
    lines = [
        f"# Part check: {label} (`{report.name}`)",
        "",
        f"**{'PASSED' if report.passed else 'FAILED'}**. {info.mass * 1000:.0f} g, {size} mm, grasp width "
        f"{info.grasp_width * 1000:.0f} mm.",
        "",
        "![the part in the cell](picture.png)",
        "",
        "## Drops",
        "",
        f"{drops['at_rest']} of {drops['trials']} drops came to rest; the slowest in {drops['settle_time_s_max']} s "
        f"of simulated time. Over a further second at rest the part moved at most {drops['jitter_mm_max']} mm "
        f"(limit {JITTER_LIMIT * 1000} mm); deepest contact penetration {drops['penetration_mm_max']} mm "
        f"(limit {PENETRATION_LIMIT * 1000} mm); {drops['rest_pose_share'] or 0:.0%} ended in the catalog's kind of "
        "rest pose.",
        "",
        "## Grasp and hold (20 cm lift, 2 s hold)",
        "",
    ]
    if not report.graspable:
        lines += [f"Not graspable with the 0-90 mm gripper: {report.grasp_note}.", ""]
    else:
        lines += [
            "| x [m] | y [m] | yaw [deg] | held | lifted [mm] | slip [mm] | grip width [mm] |",
            "|---|---|---|---|---|---|---|",
        ]
        for g in grasp["per_trial"]:
            lines.append(
                f"| {g['x']} | {g['y']} | {g['yaw_deg']} | {'yes' if g['held'] else 'no'} | {g.get('lifted_mm', '-')} "
                f"| {g.get('slip_mm', '-')} | {g.get('grip_width_mm', '-')} |"
            )
        lines += ["", f"Slip limit {SLIP_LIMIT * 1000} mm in the TCP frame; lift at least {LIFT_SHARE:.0%}.", ""]
    return "\n".join(lines)
