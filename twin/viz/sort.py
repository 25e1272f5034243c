"""Rerun logging of a sorting episode: camera frames, detections, grasp poses, arm motion, bins filling.

:class:`SortLogger` is an :class:`~twin.cell.episode.EpisodeObserver`. It logs what the loop sees and
decides (works for a real cell too); given the simulated cell it also logs the 3D scene after every
motion segment (the arm moving, parts going into the bins). Timeline ``sim_time`` is the backend's clock.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from twin.camera import Frame
from twin.cell.episode import PLACED, EpisodeObserver, EpisodeRecord, PickRecord
from twin.cell.perception import PartView
from twin.control.controller import Controller
from twin.viz.cell import CellLogger

#: Colours of the outcome of a pick (RGB).
OUTCOME_COLOURS = {
    "placed": (40, 200, 80),
    "set_aside": (240, 200, 40),
    "missed": (230, 60, 40),
    "dropped": (200, 40, 200),
}


class SortLogger(EpisodeObserver):
    """Logs an episode into ``rec``.

    Args:
        rec: The rerun recording.
        T_base_camera: Calibrated camera pose (4x4) for the 3D view of the camera.
        sim: The simulated cell (optional): the 3D state is logged after every motion segment.
    """

    def __init__(self, rec: rr.RecordingStream, T_base_camera: np.ndarray, sim=None):
        self.rec = rec
        self.T_base_camera = np.asarray(T_base_camera, dtype=float)
        self.cell = CellLogger(sim, rec) if sim is not None else None
        self.tcp_trail: list[np.ndarray] = []
        self.bins: dict[str, int] = {}

    def _time(self, t: float) -> None:
        self.rec.set_time("sim_time", duration=float(t))

    def on_frame(self, index: int, frame: Frame, views: list[PartView]) -> None:
        self._time(frame.timestamp)
        self.rec.set_time("frame", sequence=index)
        if self.cell is not None:
            self.cell.log_frame(frame, self.T_base_camera)
        else:
            self.rec.log("cell/camera/rgb", rr.Image(frame.rgb))
            self.rec.log("cell/camera/depth", rr.DepthImage(frame.depth, meter=1.0))
        boxes = np.array([v.detection.box for v in views], dtype=float).reshape(-1, 4)
        self.rec.log(
            "cell/camera/rgb/detections",
            rr.Boxes2D(
                array=boxes,
                array_format=rr.Box2DFormat.XYXY,
                labels=[f"{v.detection.class_name} {v.detection.score:.2f}" for v in views],
            ),
        )
        points = np.array([v.position for v in views], dtype=float).reshape(-1, 3)
        self.rec.log(
            "cell/localised",
            rr.Points3D(points, radii=0.006, labels=[v.detection.class_name for v in views]),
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
        for j, v in enumerate(q):
            self.rec.log(f"arm/joints/q{j}", rr.Scalars(float(v)))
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
        self.rec.log("episode/log", rr.TextLog(f"pick {record.index}: {record.cls} {record.outcome} ({record.stage})"))
        if record.outcome == PLACED:
            self.bins[record.cls] = self.bins.get(record.cls, 0) + 1
            self.rec.log(f"episode/bins/{record.cls}", rr.Scalars(float(self.bins[record.cls])))

    def on_end(self, record: EpisodeRecord) -> None:
        self.rec.log("episode/log", rr.TextLog(f"end: {record.stop_reason}"))
        self.rec.flush()
