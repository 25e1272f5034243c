"""The sorting cell: grasp planning, perception, layout, and whole episodes on the sim and serial backends."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from twin.calib.convert import DepthConverter
from twin.calib.simulated import calibrate_handeye_sim
from twin.calib.store import save_calibration
from twin.cell.choice import SpotCounter
from twin.cell.config import CellConfig
from twin.cell.episode import SortingCell
from twin.cell.grasp import (
    APPROACH_TIP_CLEARANCE,
    MARKER_PLATE_ABOVE_TCP,
    MARKER_PLATE_OFFSET,
    TIP_BELOW_TCP,
    GraspPlanner,
    approach_clearance,
    catalog_rule,
    gripper_yaw,
    half_turned,
    marker_plate_clear,
)
from twin.cell.layout import CellLayout, sim_layout
from twin.cell.motion import CellArm, cell_ik
from twin.cell.perception import CELL, HeightMap, Perception
from twin.cell.placing import free_spot, release_offset
from twin.cell.records import MISSED, PLACED, EpisodeObserver, EpisodeRecord
from twin.cell.report import FrameKeeper, format_summary, summarise
from twin.cell.simulated import load_perception, run_sim_episode
from twin.control.ik import ArmIK, top_down_pose
from twin.detect import SHIPPED_WEIGHTS
from twin.detect.infer import Detector
from twin.errors import CalibrationError, CameraError, ConfigError, UnreachableError
from twin.geometry import make_transform, quat_to_mat, rotation_about_z
from twin.scene.catalog import part_info
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell
from twin.sim.robot_spec import READY_QPOS


@pytest.fixture(scope="module")
def detector() -> Detector:
    return Detector.from_checkpoint(SHIPPED_WEIGHTS)


@pytest.fixture(scope="module")
def calibration(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    record, *_ = calibrate_handeye_sim(seed=0)
    save_calibration(path, record)
    return path


def box_map(size=(60, 60), box=((20, 40), (25, 35)), height=0.03, extra=None) -> HeightMap:
    """A height map with one box part (rows r0..r1, cols c0..c1) of ``height`` [m] and optional obstacles."""
    h = np.zeros(size, np.float32)
    part = np.zeros(size, bool)
    (r0, r1), (c0, c1) = box
    h[r0:r1, c0:c1] = height
    part[r0:r1, c0:c1] = True
    for (a0, a1), (b0, b1), z in extra or ():
        h[a0:a1, b0:b1] = z
    return HeightMap((0.0, 0.0), CELL, h, part)


# ---- grasp planner ------------------------------------------------------------------------------


def test_grasp_closes_across_the_narrow_side_at_the_centre():
    # part 40 mm along y (rows 20..40), 20 mm along x (cols 25..35): fingers must close along x
    g = GraspPlanner().plan(box_map(), "valve")
    assert g is not None
    closing = g.T_base_tcp[:2, 1]
    assert abs(closing[0]) > 0.99  # along x
    assert g.width == pytest.approx(0.020, abs=0.0025)
    centre = np.array([(25 + 34) / 2, (20 + 39) / 2]) * CELL
    assert np.linalg.norm(g.T_base_tcp[:2, 3] - centre) < 0.003
    assert g.T_base_tcp[2, 2] == pytest.approx(-1.0)  # tool down
    assert g.height < 0.03 and g.opening > g.width


def test_grasp_avoids_a_tall_neighbour_where_the_finger_would_land():
    # a 60 mm tall block right beside the part along x: closing along x would put a finger on it
    hm = box_map(extra=[((20, 40), (37, 45), 0.06)])
    g = GraspPlanner().plan(hm, "valve")
    assert g is not None
    assert abs(g.T_base_tcp[:2, 1][1]) > 0.9  # closes along y instead


def test_a_retry_avoids_the_grasp_that_failed_and_falls_back_to_it_alone():
    first = GraspPlanner().plan(box_map(), "valve")
    again = GraspPlanner().plan(box_map(), "valve", avoid=[first])
    assert again is not None
    moved = np.linalg.norm(again.T_base_tcp[:2, 3] - first.T_base_tcp[:2, 3])
    turned = abs(float(np.angle(np.exp(2j * (again.closing_angle - first.closing_angle))))) / 2
    assert moved > 0.015 or turned > np.deg2rad(20)  # another place or another closing direction
    # a grasp elsewhere on the table, or across the part, leaves the choice as it was
    elsewhere = dataclasses.replace(first, T_base_tcp=top_down_pose([0.5, 0.5, first.height], 0.0))
    assert GraspPlanner().plan(box_map(), "valve", avoid=[elsewhere]).T_base_tcp == pytest.approx(first.T_base_tcp)
    # a part with a single valid grasp (a 20 mm cube whose other sides are hemmed in) gets that one again
    walls = [((10, 50), (17, 23), 0.06), ((10, 50), (37, 43), 0.06)]
    hm = box_map(box=((25, 35), (25, 35)), extra=walls)
    only = GraspPlanner().plan(hm, "valve")
    assert only is not None
    assert GraspPlanner().plan(hm, "valve", avoid=[only]).T_base_tcp == pytest.approx(only.T_base_tcp)


def _column(xy, top: float, half: float = 0.006, step: float = 0.002) -> np.ndarray:
    """Points (N, 3) [m] of an upright column of square section about ``xy``, from the table to ``top``."""
    g = np.arange(-half, half + 1e-9, step)
    zs = np.arange(0.01, top + 1e-9, 0.01)
    x, y, z = np.meshgrid(xy[0] + g, xy[1] + g, zs, indexing="ij")
    return np.c_[x.ravel(), y.ravel(), z.ravel()]


def test_the_marker_plate_keeps_clear_of_a_part_standing_beside_the_grasp():
    hm = box_map()
    g = GraspPlanner().plan(hm, "valve")
    arm = CellArm(SimpleNamespace(), cell_ik(), sim_layout(), CellConfig(), [], READY_QPOS)
    T = arm.nearest_yaw(g.T_base_tcp, READY_QPOS)  # the way round the wrist turns least to
    under_plate = T[:2, 3] + MARKER_PLATE_OFFSET * T[:2, 0]  # the plate's centre seen from above
    screwdriver = _column(under_plate, 0.19)  # standing on its handle, 190 mm tall
    assert not marker_plate_clear(T, screwdriver)
    assert marker_plate_clear(half_turned(T), screwdriver)  # the other way round the plate is elsewhere
    # lower than the plate's underside, or beyond its reach, nothing meets it
    assert marker_plate_clear(T, _column(under_plate, g.height + MARKER_PLATE_ABOVE_TCP - 0.02))
    assert marker_plate_clear(T, _column(T[:2, 3] + 0.16 * T[:2, 0], 0.19))
    # one way round is free: the planner keeps its grasp, and the arm goes the way round that is free
    assert GraspPlanner().plan(hm, "valve", scene_points=screwdriver).T_base_tcp == pytest.approx(g.T_base_tcp)
    allowed = arm.nearest_yaw(T, READY_QPOS, lambda Ta: marker_plate_clear(Ta, screwdriver))
    assert allowed == pytest.approx(half_turned(T))
    # standing parts on both sides of that grasp: the fingers close the other way, with the plate clear
    both = np.vstack([screwdriver, _column(T[:2, 3] - MARKER_PLATE_OFFSET * T[:2, 0], 0.19)])
    turned = GraspPlanner().plan(hm, "valve", scene_points=both)
    assert turned is not None
    assert abs(float(np.angle(np.exp(2j * (turned.closing_angle - g.closing_angle))))) / 2 > np.deg2rad(20)
    assert marker_plate_clear(turned.T_base_tcp, both) or marker_plate_clear(half_turned(turned.T_base_tcp), both)
    with pytest.raises(UnreachableError, match="marker plate"):
        arm.nearest_yaw(T, READY_QPOS, lambda Ta: marker_plate_clear(Ta, both))


def test_the_descent_starts_above_a_tall_neighbour():
    # the part alone: the descent starts the configured 8 cm above the grasp
    alone = box_map()
    g = GraspPlanner().plan(alone, "valve")
    assert approach_clearance(alone, g, 0.08) == 0.08
    # a 15 cm pile 3 cm beside it (clear of the fingers and the palm at the grasp, but within the
    # gripper's reach of the approach point): the descent starts with the finger tips 2 cm above the pile
    piled = box_map(size=(80, 80), extra=[((20, 40), (48, 52), 0.15)])
    g = GraspPlanner().plan(piled, "valve")
    assert g is not None
    clearance = approach_clearance(piled, g, 0.08)
    assert g.height + clearance - TIP_BELOW_TCP == pytest.approx(0.15 + APPROACH_TIP_CLEARANCE)
    # a pile beyond the gripper's reach does not raise it
    far = box_map(size=(80, 120), box=((20, 40), (25, 35)), extra=[((20, 40), (100, 110), 0.15)])
    assert approach_clearance(far, GraspPlanner().plan(far, "valve"), 0.08) == 0.08


def test_no_grasp_when_neighbours_hem_the_part_in():
    walls = [
        ((10, 50), (17, 23), 0.06),
        ((10, 50), (37, 43), 0.06),
        ((12, 18), (17, 43), 0.06),
        ((42, 48), (17, 43), 0.06),
    ]
    assert GraspPlanner().plan(box_map(extra=walls), "valve") is None


def test_class_rules_limit_the_width():
    wide = box_map(box=((10, 50), (10, 40)))  # 60 mm wide in x, 80 mm in y
    assert GraspPlanner().plan(wide, "elbow") is None  # the elbow is gripped across the pipe only
    assert catalog_rule("screwdriver").min_width > 0.006
    thin = box_map(box=((10, 50), (28, 31)))  # a 6 mm shaft
    assert GraspPlanner().plan(thin, "screwdriver") is None
    assert GraspPlanner().plan(thin, "valve") is not None


def test_gripper_yaw_points_the_closing_axis():
    for angle in np.deg2rad([0, 30, 90, 135]):
        closing = top_down_pose([0, 0, 0], gripper_yaw(angle))[:2, 1]
        assert abs(closing @ [np.cos(angle), np.sin(angle)]) == pytest.approx(1.0, abs=1e-9)


# ---- perception and layout ----------------------------------------------------------------------


@pytest.mark.parametrize("cls", ["screwdriver", "six_port_valve"])
def test_localise_and_plan_on_a_rendered_part(cls, detector):
    info = part_info(cls)
    T = make_transform(rotation_about_z(0.7) @ quat_to_mat(info.rest_quat), [0.5, 0.05, info.rest_height + 0.001])
    sim = SimCell.build([cls], poses=[T])
    with SimCamera(sim, segmentation=False) as cam:
        frame = cam.capture()
        perception = Perception(DepthConverter(cam.intrinsics.K, cam.T_base_camera))
    views = perception.localise(frame, detector.detect(frame.rgb))
    assert len(views) == 1 and views[0].detection.class_name == cls
    grasp = GraspPlanner().plan(views[0].height_map, cls)
    truth = sim.part_pose(0) @ info.T_part_grasp
    # the vision grasp matches the part's designed grasp: its place, and for the elongated screwdriver the
    # closing axis across the handle (the six-port valve's round cover can be gripped from any side)
    assert np.linalg.norm(grasp.T_base_tcp[:2, 3] - truth[:2, 3]) < 0.01
    if cls == "screwdriver":
        assert abs(grasp.T_base_tcp[:2, 1] @ truth[:2, 1]) > np.cos(np.deg2rad(20))


def test_free_spot_is_clear_of_parts():
    sim = SimCell.build(["flange_coupling", "valve", "six_port_valve"], seed=3)
    with SimCamera(sim, segmentation=False) as cam:
        frame = cam.capture()
        perception = Perception(DepthConverter(cam.intrinsics.K, cam.T_base_camera))
    spot = free_spot(perception.occupied_xy(frame), sim_layout(), CellConfig())
    assert spot is not None and sim_layout().in_pick_region(spot)
    for T in sim.part_poses():
        assert np.linalg.norm(T[:2, 3] - spot[:2]) > 0.07


def test_arm_is_out_of_view_where_the_loop_captures():
    """At the observe pose and above every bin (where frames are taken) no arm or gripper pixel lies over
    the pick region, and CellLayout.camera_clear agrees."""
    layout = sim_layout()
    sim = SimCell.build([])
    ik = cell_ik()
    x0, x1, y0, y1 = layout.pick_region
    with SimCamera(sim) as cam:
        intr = cam.intrinsics
        corners = np.array([[x, y, 0.0] for x in (x0, x1) for y in (y0, y1)])
        T_cb = np.linalg.inv(cam.T_base_camera)
        uv = intr.project(corners @ T_cb[:3, :3].T + T_cb[:3, 3])
        u0, v0 = np.clip(uv.min(axis=0), 0, None).astype(int)
        u1, v1 = np.minimum(uv.max(axis=0), [intr.width - 1, intr.height - 1]).astype(int)
        arm_geoms = np.flatnonzero(sim.model.geom_bodyid > sim.model.body("table").id)
        arm_geoms = [g for g in arm_geoms if "bin" not in sim.model.body(sim.model.geom_bodyid[g]).name]
        targets = [np.array(layout.observe_position)] + [
            b.release_position(0.0) + [0, 0, 0.06] for b in layout.bins.values()
        ]
        for p in targets:
            assert layout.camera_clear(p)
            q = ik.solve(top_down_pose(p), READY_QPOS).q
            sim.data.qpos[sim.arm_qpos_adr] = q
            import mujoco

            mujoco.mj_forward(sim.model, sim.data)
            ids = cam.render_geom_ids()[v0 : v1 + 1, u0 : u1 + 1]
            assert not np.isin(ids, arm_geoms).any(), f"arm seen over the pick region at {p}"
    assert not layout.camera_clear(np.array([0.5, 0.0, 0.3]))


def test_every_bin_release_pose_is_reachable():
    layout, ik = sim_layout(), cell_ik()
    for cls, b in layout.bins.items():
        for k in range(5):
            p = b.release_position(0.05) + release_offset(cls, b, k)
            for yaw in (0.0, np.pi / 4):
                assert ik.solve(top_down_pose(p, yaw), READY_QPOS).converged, (b.cls, k, yaw)


def test_layout_json_round_trip_and_errors():
    layout = sim_layout()
    again = CellLayout.from_json(json.loads(json.dumps(layout.to_json())))
    assert again == layout
    assert layout.bin_at(np.array(layout.bins["valve"].centre[:2])) == "valve"
    assert not layout.in_pick_region(np.array(layout.bins["valve"].centre[:2]))
    with pytest.raises(ConfigError, match="bins"):
        CellLayout.from_json({"table_height": 0})
    with pytest.raises(ConfigError, match="no bin for 'bolt'"):
        layout.bin_for("bolt")


def test_spot_counter():
    c = SpotCounter(0.02)
    c.add(np.array([0.5, 0.0, 0.0]))
    c.add(np.array([0.51, 0.0, 0.0]))
    assert c.count(np.array([0.505, 0.005, 0.0])) == 2
    assert c.count(np.array([0.6, 0.0, 0.0])) == 0


def test_config_is_checked():
    with pytest.raises(ConfigError, match="pick_confidence"):
        CellConfig(pick_confidence=1.5)


# ---- episodes -----------------------------------------------------------------------------------

THREE = ["flange_coupling", "elbow", "screwdriver"]


def test_short_episode_clears_the_table_into_the_right_bins(detector, calibration):
    keeper = FrameKeeper()
    ep = run_sim_episode(THREE, seed=1, detector=detector, calibration=calibration, observers=[keeper])
    assert ep.record.stop_reason == "table clear"
    assert ep.truth.final == THREE  # every part in the bin of its own class
    assert ep.record.placed >= 3
    summary = summarise([ep.record], [ep.truth])
    assert summary["truth"]["correct_bin_rate"] == 1.0 and summary["truth"]["sorted_rate"] == 1.0
    assert "3 of 3 parts in the right bin" in format_summary(summary)
    assert keeper.first is not None and keeper.last is not None
    rec = ep.record
    # the cell's time split into phases, every second counted once
    assert sum(rec.phases.values()) == pytest.approx(rec.sim_time, abs=1e-6)
    for p in rec.picks:
        if p.outcome == PLACED:
            assert {"approach", "grasp", "carry", "place"} <= set(p.phases)
    # the simulated clock stands while the host computes: each frame's detections cost perception_time
    # on it, except where they were found while the arm moved (the check frame taken while carrying):
    # only the frames from the observe pose are waited for; the check frame is also the next pick's look,
    # so a clean pick takes one frame (plus the first look and the last, from the observe pose)
    assert rec.perception_time == CellConfig().perception_time
    assert rec.placed + 1 <= rec.frames <= rec.placed + 3
    assert rec.phases["perception"] <= 2 * rec.perception_time + 1e-9
    assert len(rec.perception_wall) == rec.frames


def test_same_loop_through_the_serial_backend(detector, calibration):
    ep = run_sim_episode(THREE, seed=1, detector=detector, calibration=calibration, backend="serial", time_scale=4.0)
    assert ep.record.stop_reason == "table clear"
    assert ep.truth.final == THREE
    # the cabinet's clock runs by itself: no time is added for the detections, it showed on that clock
    assert ep.record.perception_time == 0.0
    assert sum(ep.record.phases.values()) == pytest.approx(ep.record.sim_time, abs=0.05)


class BumpFirstPart(EpisodeObserver):
    """A disturbance, not a decision: just before the first grasp closes on its part, that part is
    pushed 8 cm aside (as if knocked), so the fingers close on nothing. It moves across the fingers'
    closing axis, the way that is clear of them, towards the middle of the table."""

    def __init__(self, sim_ref):
        self.sim_ref = sim_ref
        self.done = False

    def on_motion(self, name, controller):
        if name == "descend" and not self.done:
            sim = self.sim_ref["sim"]
            T_tcp = sim.tcp_pose()
            tcp = T_tcp[:2, 3]
            i = int(np.argmin([np.linalg.norm(T[:2, 3] - tcp) for T in sim.part_poses()]))
            T = sim.part_pose(i)
            across = T_tcp[:2, 0] / np.linalg.norm(T_tcp[:2, 0])
            middle = np.array([0.52, 0.0]) - T[:2, 3]
            T[:2, 3] += 0.08 * (across if across @ middle >= 0 else -across)
            sim.set_part_pose(i, T)
            self.done = True


def test_a_failed_grasp_is_retried_from_a_new_image(detector, calibration):
    ref = {}

    def observers(sim, perception):
        ref["sim"] = sim
        return [BumpFirstPart(ref)]

    ep = run_sim_episode(
        ["flange_coupling"], seed=2, detector=detector, calibration=calibration, make_observers=observers
    )
    outcomes = [(p.outcome, p.stage) for p in ep.record.picks]
    assert outcomes[0] == (MISSED, "close")
    assert outcomes[-1][0] == PLACED and ep.record.frames >= 2
    assert ep.truth.final == ["flange_coupling"]


class PlaceUnreachableOnce(EpisodeObserver):
    """The first bin place pose cannot be reached (as when a bin's pile is too high for the arm) and the
    table has no free spot: records where the part lies after that attempt."""

    def __init__(self, sim_ref: dict):
        self.sim_ref, self.after_first = sim_ref, None

    def on_pick(self, pick) -> None:
        if self.after_first is None:
            self.after_first = self.sim_ref["sim"].part_pose(0)


def test_a_part_whose_bin_cannot_be_reached_is_let_go_where_it_lay_and_grasped_another_way(
    detector, calibration, monkeypatch
):
    """No bin pose reachable and no free spot to set the part aside: the fingers let go of it where it lay
    (the lift had not started) and the attempt counts as failed; the next one grasps it another way and
    sorts it. Before, the episode ended with a MotionError."""
    from twin.cell import placing
    from twin.cell.motion import CellArm

    plan_over, tries = CellArm.plan_over, []

    def first_place_fails(self, q_start, T_options, *args, **kwargs):
        tries.append(1)
        return (
            (None, "unreachable (a test)") if len(tries) == 1 else plan_over(self, q_start, T_options, *args, **kwargs)
        )

    monkeypatch.setattr(CellArm, "plan_over", first_place_fails)
    monkeypatch.setattr(placing, "free_spot", lambda *args, **kwargs: None)
    ref, watch = {}, []

    def observers(sim, perception):
        ref["sim"], ref["before"] = sim, sim.part_pose(0)
        watch.append(PlaceUnreachableOnce(ref))
        return watch

    ep = run_sim_episode(["elbow"], seed=3, detector=detector, calibration=calibration, make_observers=observers)
    first, *rest = ep.record.picks
    assert ep.record.error is None and ep.record.stop_reason == "table clear"
    assert (first.outcome, first.stage) == (MISSED, "place (unreachable)") and "let go where it lay" in first.note
    moved = np.linalg.norm(watch[0].after_first[:3, 3] - ref["before"][:3, 3])
    assert moved < 0.01  # put back down where it was, not carried off or dropped from a height
    assert rest and rest[-1].outcome == PLACED and ep.truth.final == ["elbow"]
    assert not np.allclose(rest[0].grasp.T_base_tcp, first.grasp.T_base_tcp)  # the failed grasp is avoided


def test_the_bins_count_a_part_where_it_went_not_where_it_was_meant_to_go():
    from twin.cell.placing import BinFill
    from twin.cell.records import DROPPED, SET_ASIDE, PickRecord

    layout, fill = sim_layout(), BinFill().with_part("valve", sim_layout())

    def after(**outcome):
        pick = dataclasses.replace(PickRecord(0, 0, "elbow", 0.9, np.zeros(3), None), **outcome)
        return fill.after(pick, layout).counts

    assert after() == {"valve": 1, "elbow": 1}
    assert after(held_class="tee_valve") == {"valve": 1, "tee_valve": 1}  # rerouted: only where it went
    assert after(outcome=DROPPED, stage="transfer") == {"valve": 1, "elbow": 1}  # it may have fallen in
    assert after(outcome=DROPPED, stage="transfer (blocked)") == {"valve": 1}  # put back down on the table
    assert after(outcome=SET_ASIDE, set_aside_to=np.zeros(3)) == {"valve": 1}
    assert after(outcome=PLACED, set_aside_to=np.zeros(3)) == {"valve": 1}  # reroute: set down on the table
    assert after(outcome=MISSED, stage="place (unreachable)") == {"valve": 1}


def decisions(ep):
    return [(p.cls, p.outcome, np.round(p.grasp.T_base_tcp, 9).tolist()) for p in ep.record.picks]


def test_no_decision_reads_ground_truth(detector, calibration, monkeypatch):
    """The same episode with the simulation's ground truth (part poses, segmentation) falsified for
    everything except the physics: every decision is the same; only the truth's score changes."""
    honest = run_sim_episode(THREE, seed=4, detector=detector, calibration=calibration)

    true_pose = SimCell.part_pose
    monkeypatch.setattr(
        SimCell, "part_pose", lambda self, i: true_pose(self, i) @ make_transform(np.eye(3), [0.3, 0, 0])
    )
    monkeypatch.setattr(SimCell, "part_poses", lambda self: [self.part_pose(i) for i in range(len(self.parts))])
    capture = SimCamera.capture

    def lying_capture(self, rng=None):
        frame = capture(self, rng)
        if frame.segmentation is not None:
            frame.segmentation = np.roll(frame.segmentation, 100, axis=1)
        return frame

    monkeypatch.setattr(SimCamera, "capture", lying_capture)
    fooled = run_sim_episode(THREE, seed=4, detector=detector, calibration=calibration)
    assert decisions(fooled) == decisions(honest)
    assert honest.truth.final == THREE and fooled.truth.final != THREE  # the truth did change


# ---- bad input ----------------------------------------------------------------------------------


def test_missing_or_wrong_calibration_is_refused(tmp_path, calibration):
    sim = SimCell.build([])
    with SimCamera(sim, segmentation=False) as cam:
        with pytest.raises(CalibrationError, match="twin calibrate handeye"):
            load_perception(tmp_path / "none.json", cam, 0.0)
        data = json.loads(calibration.read_text())
        data["cell"] = "another_cell"
        other = tmp_path / "other.json"
        other.write_text(json.dumps(data))
        with pytest.raises(CalibrationError, match="another_cell"):
            load_perception(other, cam, 0.0)


class BlindCamera:
    """A camera that delivers frames without any depth (a broken depth stream)."""

    def __init__(self, camera):
        self.camera = camera
        self.intrinsics = camera.intrinsics

    def capture(self):
        frame = self.camera.capture()
        frame.depth = np.zeros_like(frame.depth)
        return frame


def test_a_camera_without_depth_stops_the_cell_and_keeps_the_record(detector, calibration):
    from twin.control.sim_backend import SimController

    sim = SimCell.build(["valve"], seed=0)
    keeper = FrameKeeper()
    with SimCamera(sim, segmentation=False) as cam, SimController(sim=sim) as ctrl:
        cell = SortingCell(
            ctrl, BlindCamera(cam), detector, load_perception(calibration, cam, 0.0), sim_layout(), observers=[keeper]
        )
        with pytest.raises(CameraError, match="depth"):
            cell.run()
        assert not ctrl.status().moving
    assert keeper.record is not None and keeper.record.stop_reason == "error" and "CameraError" in keeper.record.error


class BoxOver:
    """Stands in for the detector: one confident box around the given pixels."""

    def __init__(self, mask: np.ndarray, cls: str = "elbow"):
        from twin.detect.infer import Detection

        rows, cols = np.nonzero(mask)
        box = (float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1))
        self.detection = Detection(3, cls, 0.95, box)

    def detect(self, rgb):
        return [self.detection]


def test_the_arm_in_view_is_not_taken_for_a_part(calibration):
    """With the forearm over the pick region, a box around it localises half a metre above the table:
    it is ignored as higher than any pile of parts, not planned as a pick."""
    import mujoco

    from twin.control.sim_backend import SimController

    sim = SimCell.build([])
    q = ArmIK().solve(top_down_pose(np.array([0.45, 0.1, 0.45])), READY_QPOS).q
    sim.data.qpos[sim.arm_qpos_adr] = q
    mujoco.mj_forward(sim.model, sim.data)
    with SimCamera(sim) as cam, SimController(sim=sim) as ctrl:
        arm = np.isin(cam.render_geom_ids(), np.flatnonzero(sim.model.geom_bodyid > sim.model.body("table").id))
        assert arm.sum() > 2000  # the arm is in view
        cell = SortingCell(ctrl, cam, BoxOver(arm), load_perception(calibration, cam, 0.0), sim_layout())
        rec = EpisodeRecord()
        views = cell._look(rec).views
    assert views == []
    assert rec.ignored == {"higher than any pile of parts (the arm in view?)": 1}


def test_a_cabinet_that_drops_out_stops_the_episode(detector, calibration):
    from twin.control.emulator import Fault, FaultKind
    from twin.errors import SerialLinkError

    keeper = FrameKeeper()
    with pytest.raises(SerialLinkError, match="lost the connection"):
        run_sim_episode(
            ["valve"],
            seed=0,
            detector=detector,
            calibration=calibration,
            backend="serial",
            observers=[keeper],
            faults=[Fault(FaultKind.DISCONNECT, after=1.0)],
        )
    assert keeper.record is not None and "SerialLinkError" in keeper.record.error


# ---- the commands ------------------------------------------------------------------------------


def test_twin_demo_calibrates_sorts_and_reports(tmp_path, capsys):
    from twin.cli import main

    out = tmp_path / "demo"
    assert (
        main(
            [
                "demo",
                "--classes",
                "valve",
                "elbow",
                "--seed",
                "3",
                "--out",
                str(out),
                "--json",
                str(tmp_path / "d.json"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "parts placed" in text and "2 of 2 parts in the right bin" in text
    for name in ("calibration.json", "demo.rrd", "report.md", "first.png", "last.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((tmp_path / "d.json").read_text())
    assert summary["truth"]["sorted_rate"] == 1.0 and summary["calibration"]["method"] == "REFINED"
    report = (out / "report.md").read_text()
    assert "first.png" in report
    # the timeline: the summary's phase shares add up, and the report has each pick's phases
    shares = summary["timeline"]["phase_share"]
    assert {"approach", "grasp", "carry", "place"} <= set(shares) and sum(shares.values()) == pytest.approx(1, abs=1e-3)
    assert "cell time:" in text and "| approach | grasp | carry | place |" in report


def test_twin_run_bad_input_says_what_to_do(tmp_path, capsys, calibration):
    from twin.cli import main

    assert main(["run", "--calibration", str(tmp_path / "none.json"), "--out", str(tmp_path / "o")]) == 2
    assert "twin calibrate handeye" in capsys.readouterr().err
    assert main(["run", "--camera", "realsense"]) == 2
    assert "--camera sim" in capsys.readouterr().err
    assert main(["run", "--calibration", str(calibration), "--weights", str(tmp_path / "w.pt")]) == 2
    assert "no detector weights" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["run", "--pick-confidence", "2"])
    assert "expected a number in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing written for a run that never started


def test_real_cell_needs_port_and_camera_driver(tmp_path, capsys, calibration):
    from twin.cli import main

    assert main(["run", "--backend", "serial", "--camera", "realsense", "--calibration", str(calibration)]) == 2
    assert "--port /dev/ttyUSB0" in capsys.readouterr().err
    args = ["run", "--backend", "serial", "--camera", "realsense", "--port", "socket://127.0.0.1:1"]
    assert main([*args, "--calibration", str(calibration)]) == 2
    assert "pip install" in capsys.readouterr().err  # no pyrealsense2 here: says how to get it


def test_an_interrupted_episode_is_still_written(tmp_path, detector, calibration):
    import argparse

    from twin.cli.run import _save_partial

    keeper = FrameKeeper()
    with pytest.raises(CameraError):
        from twin.control.sim_backend import SimController

        sim = SimCell.build(["valve"], seed=0)
        with SimCamera(sim, segmentation=False) as cam, SimController(sim=sim) as ctrl:
            SortingCell(
                ctrl,
                BlindCamera(cam),
                detector,
                load_perception(calibration, cam, 0.0),
                sim_layout(),
                observers=[keeper],
            ).run()
    args = argparse.Namespace(out=tmp_path / "out", json=tmp_path / "partial.json")
    _save_partial(args, keeper, [], "twin run")
    saved = json.loads((tmp_path / "partial.json").read_text())
    assert "CameraError" in saved["episode"]["error"] and (tmp_path / "out" / "report.md").exists()


def test_twin_run_on_the_serial_backend(tmp_path, capsys, calibration):
    from twin.cli import main

    args = ["run", "--backend", "serial", "--time-scale", "8", "--classes", "flange_coupling", "--seed", "1"]
    assert (
        main(
            [*args, "--calibration", str(calibration), "--out", str(tmp_path / "o"), "--json", str(tmp_path / "r.json")]
        )
        == 0
    )
    summary = json.loads((tmp_path / "r.json").read_text())
    assert summary["truth"]["correct_bin"] == 1 and summary["episode"]["stop_reason"] == "table clear"
    assert "1 of 1 parts in the right bin" in capsys.readouterr().out


def test_observe_pose_is_over_no_bin_and_reached_inside_the_workspace():
    # a part dropped while the arm waits at the observe pose must not land in a bin; from the boot pose
    # the straight joint path swings the tool behind the base, so the move goes through the ready pose

    from twin.cell.config import CellConfig
    from twin.cell.motion import CellArm
    from twin.control.safety import MotionLimits, check_workspace
    from twin.sim.robot_spec import HOME_QPOS

    layout = sim_layout()
    assert layout.bin_at(np.array(layout.observe_position[:2])) is None
    limits = MotionLimits()
    arm = CellArm(SimpleNamespace(limits=limits), cell_ik(), layout, CellConfig(), [], READY_QPOS)
    starts = [np.asarray(HOME_QPOS, float), np.asarray(READY_QPOS, float)] + [
        cell_ik().solve(top_down_pose(b.release_position(0.0) + [0, 0, 0.06]), READY_QPOS).q
        for b in layout.bins.values()
    ]
    for q0 in starts:
        move = arm.observe_move(q0)
        check_workspace(move.positions, limits)  # raises if the tool leaves the box
        from twin.control.kinematics import tcp_positions

        end = tcp_positions(move.positions[-1:])[0]
        np.testing.assert_allclose(end, layout.observe_position, atol=1e-3)  # ends at the observe pose
