"""The operator's layout of a sorting episode in the rerun viewer (a blueprint).

Left: the camera image with the detector's boxes (class ids, names, scores) and the joint angles [rad];
right: the 3D cell (the arm as a transform tree, parts, bins, the camera frustum, grasp and TCP path), and
below it the bin counts (a table and their course over time) and the episode log. Entity paths are those
of :mod:`twin.viz.sort` and :mod:`twin.viz.cell`.
"""

from __future__ import annotations

import rerun.blueprint as rrb

#: Entities the blueprint shows (kept here so the loggers and the layout agree).
CAMERA = "cell/camera"
JOINTS = "arm/joints"
BIN_TABLE = "episode/bin_table"
BIN_SERIES = "episode/bins"
LOG = "episode/log"
TIMELINE = "sim_time"


def sort_blueprint() -> rrb.Blueprint:
    """The blueprint of a sorting episode, live or replayed (timeline ``sim_time``)."""
    camera = rrb.Spatial2DView(
        name="camera: detections", origin=CAMERA, contents=["$origin/rgb", "$origin/rgb/detections"]
    )
    cell = rrb.Spatial3DView(
        name="cell",
        origin="cell",
        # depth and segmentation would be drawn into the camera frustum over the colour image
        contents=["+ $origin/**", "- $origin/camera/depth", "- $origin/camera/segmentation"],
        eye_controls=rrb.EyeControls3D(position=[1.35, -1.05, 0.95], look_target=[0.42, 0.0, 0.1], eye_up=[0, 0, 1]),
    )
    joints = rrb.TimeSeriesView(name="joint angles [rad]", origin=JOINTS)
    bins = rrb.TextDocumentView(name="bins", origin=BIN_TABLE)
    filling = rrb.TimeSeriesView(name="parts per bin", origin=BIN_SERIES)
    log = rrb.TextLogView(name="episode", origin="/", contents=[LOG, "arm/segment"])
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(camera, joints, row_shares=[3, 2]),
            rrb.Vertical(cell, rrb.Horizontal(bins, filling, log, column_shares=[2, 3, 3]), row_shares=[3, 2]),
            column_shares=[2, 3],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
    )
