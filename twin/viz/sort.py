"""Rerun logging of a sorting episode: camera frames, detections, grasp poses, arm motion, bins filling.

:class:`SortLogger` is an :class:`~twin.cell.episode.EpisodeObserver`. It logs what the loop sees and
decides (works for a real cell too); given the simulated cell it also logs the 3D scene (the arm's
transform tree, parts going into the bins) at every frame and after every motion segment. It sends the
operator's layout (:func:`twin.viz.blueprint.sort_blueprint`) first. Timeline ``sim_time`` is the backend's
clock [s], ``frame`` the frame index.

Entity layout (besides :mod:`twin.viz.cell`'s):
- ``cell/camera/rgb/detections``: the detector's boxes (Boxes2D, XYXY [px]) with class ids, under the
  class label table logged at ``cell/camera/rgb``;
- ``cell/localised``, ``cell/grasp``, ``cell/tcp_path``, ``cell/picks``: base-frame points [m], the grasp
  axes, the TCP path and each pick's outcome;
- ``arm/joints/<joint>``: joint angles [rad]; ``arm/segment``: the motion segment just finished;
- ``episode/bins/<class>``: parts in each bin over time; ``episode/bin_table``: the same as a Markdown
  table; ``episode/log``: one line per pick.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from twin.camera import Frame
from twin.cell.episode import PLACED, EpisodeObserver, EpisodeRecord, PickRecord
from twin.cell.perception import PartView
from twin.control.controller import Controller
from twin.scene.catalog import part_classes, part_label
from twin.scene.compose import ARM_JOINTS
from twin.viz import blueprint as layout
from twin.viz.cell import CellLogger
from twin.viz.labels import class_colour, class_context

#: Colours of the outcome of a pick (RGB).
OUTCOME_COLOURS = {
    "placed": (40, 200, 80),
    "set_aside": (240, 200, 40),
    "missed": (230, 60, 40),
    "dropped": (200, 40, 200),
}
#: Joint plot colours (one per arm joint).
JOINT_COLOURS = [(230, 80, 60), (240, 170, 40), (120, 190, 60), (50, 170, 200), (90, 100, 220), (190, 90, 200)]


class SortLogger(EpisodeObserver):
    """Logs an episode into ``rec``.

    Args:
        rec: The rerun recording.
        T_base_camera: Calibrated camera pose (4x4) for the 3D view of the camera.
        sim: The simulated cell (optional): the 3D state is logged at every frame and motion segment.
        blueprint: Send the operator's layout (:func:`~twin.viz.blueprint.sort_blueprint`) to the viewer.
    """

    def __init__(self, rec: rr.RecordingStream, T_base_camera: np.ndarray, sim=None, *, blueprint: bool = True):
        self.rec = rec
        self.T_base_camera = np.asarray(T_base_camera, dtype=float)
        if blueprint:
            rec.send_blueprint(layout.sort_blueprint())
        self.cell = CellLogger(sim, rec) if sim is not None else None
        self.tcp_trail: list[np.ndarray] = []
        self.bins: dict[str, int] = dict.fromkeys(part_classes(), 0)
        # class ids of the boxes: the catalog's, then any other class a custom detector names, in order seen
        self.classes: list[str] = list(part_classes())
        self._log_classes()
        for j, name in enumerate(ARM_JOINTS):
            rec.log(f"{layout.JOINTS}/{name}", rr.SeriesLines(colors=[JOINT_COLOURS[j]], names=[name]), static=True)
        for cls in part_classes():
            rec.log(
                f"{layout.BIN_SERIES}/{cls}",
                rr.SeriesLines(colors=[class_colour(cls)], names=[part_label(cls)]),
                static=True,
            )
        self._time(0.0)  # empty bins from the start of the clock
        self._log_bins()

    def _time(self, t: float) -> None:
        self.rec.set_time("sim_time", duration=float(t))

    def _class_id(self, name: str) -> int:
        if name not in self.classes:
            self.classes.append(name)
            self._log_classes()
        return self.classes.index(name)

    def _log_classes(self) -> None:
        """The class label table above the boxes and the localised points (one table for both)."""
        for path in (f"{layout.CAMERA}/rgb", "cell/localised"):
            self.rec.log(path, class_context(self.classes), static=True)

    def on_frame(self, index: int, frame: Frame, views: list[PartView]) -> None:
        self._time(frame.timestamp)
        self.rec.set_time("frame", sequence=index)
        if self.cell is not None:
            self.cell.log_frame(frame, self.T_base_camera)
            self.cell.log_state()
        else:
            self.rec.log(f"{layout.CAMERA}/rgb", rr.Image(frame.rgb))
            self.rec.log(f"{layout.CAMERA}/depth", rr.DepthImage(frame.depth, meter=1.0))
        boxes = np.array([v.detection.box for v in views], dtype=float).reshape(-1, 4)
        self.rec.log(
            f"{layout.CAMERA}/rgb/detections",
            rr.Boxes2D(
                array=boxes,
                array_format=rr.Box2DFormat.XYXY,
                class_ids=[self._class_id(v.detection.class_name) for v in views],
                labels=[f"{v.detection.class_name} {v.detection.score:.2f}" for v in views],
            ),
        )
        points = np.array([v.position for v in views], dtype=float).reshape(-1, 3)
        self.rec.log(
            "cell/localised",
            rr.Points3D(
                points,
                radii=0.006,
                class_ids=[self._class_id(v.detection.class_name) for v in views],
                labels=[v.detection.class_name for v in views],
                show_labels=False,  # the camera view names them; here the class colours do (names on hover)
            ),
        )

    def on_plan(self, record: PickRecord) -> None:
        T = record.grasp.T_base_tcp
        axes = T[:3, :3] * 0.05
        self.rec.log(
            "cell/grasp",
            rr.Arrows3D(
                origins=[T[:3, 3]] * 3,
                vectors=axes.T,
                colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)],
                labels=[f"{record.cls}: close {record.grasp.width * 1000:.0f} mm", "", ""],
            ),
        )

    def on_motion(self, name: str, controller: Controller) -> None:
        self._time(controller.status().time)
        q = controller.read_joints()
        for joint, v in zip(ARM_JOINTS, q, strict=False):
            self.rec.log(f"{layout.JOINTS}/{joint}", rr.Scalars(float(v)))
        self.tcp_trail.append(controller.read_tcp_pose()[:3, 3])
        self.rec.log("cell/tcp_path", rr.LineStrips3D([np.array(self.tcp_trail[-200:])], radii=0.002))
        self.rec.log("arm/segment", rr.TextLog(name))
        if self.cell is not None:
            self.cell.log_state()

    def on_pick(self, record: PickRecord) -> None:
        colour = OUTCOME_COLOURS.get(record.outcome, (200, 200, 200))
        self.rec.log(
            "cell/picks",
            rr.Points3D([record.position], radii=0.01, colors=[colour], labels=[f"{record.cls}: {record.outcome}"]),
        )
        self.rec.log(
            layout.LOG, rr.TextLog(f"pick {record.index}: {record.cls} {record.outcome} ({record.stage or 'ok'})")
        )
        if record.outcome == PLACED:
            # the check over the bins may have sent the part to the bin of the class it turned out to be
            self.bins[record.held_class or record.cls] = self.bins.get(record.held_class or record.cls, 0) + 1
            self._log_bins()

    def _log_bins(self) -> None:
        for cls, n in self.bins.items():
            self.rec.log(f"{layout.BIN_SERIES}/{cls}", rr.Scalars(float(n)))
        rows = "\n".join(f"| {part_label(c)} | {n} |" for c, n in self.bins.items())
        table = f"| bin | parts |\n|---|---:|\n{rows}\n| **all** | **{sum(self.bins.values())}** |"
        self.rec.log(layout.BIN_TABLE, rr.TextDocument(table, media_type="text/markdown"))

    def on_end(self, record: EpisodeRecord) -> None:
        self.rec.log(layout.LOG, rr.TextLog(f"end: {record.stop_reason}"))
        self.rec.flush()
