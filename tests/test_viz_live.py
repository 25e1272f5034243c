"""The rerun operator view: recordings that rerun's own `rerun rrd verify` accepts, read back with rerun's
chunk reader (rerun.chunk.RrdReader): class ids and label tables, the arm as a transform tree, the blueprint,
the dataset's instance-mask label table, and the live viewer set-up (web viewer on free ports, never a
window; nothing here waits on a viewer)."""

from __future__ import annotations

import os
import subprocess
import sys
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from twin.camera import CameraIntrinsics, Frame  # noqa: E402
from twin.cell.perception import PartView  # noqa: E402
from twin.cell.records import PickRecord  # noqa: E402
from twin.detect.infer import Detection  # noqa: E402
from twin.errors import ConfigError  # noqa: E402
from twin.scene.catalog import PART_CLASSES, part_label  # noqa: E402
from twin.sim.cell import SimCell  # noqa: E402
from twin.viz import recording, start_live, start_recording  # noqa: E402
from twin.viz.sort import SortLogger  # noqa: E402

RERUN = Path(sys.executable).parent / "rerun"
FINGER = (
    "/cell/base/shoulder_link/upper_arm_link/forearm_link/wrist_1_link/wrist_2_link/wrist_3_link/gripper_gripper"
    "/gripper_left_finger"
)


def verify(path: Path) -> None:
    """`rerun rrd verify FILE` (the CLI shipped with rerun-sdk) accepts the file."""
    assert RERUN.is_file(), f"rerun-sdk ships no {RERUN}"
    done = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "verified without error" in done.stdout + done.stderr


def columns(path: Path, blueprint: bool = False) -> dict[str, dict[str, list]]:
    """entity path -> component column -> its rows in the order they were logged (static and temporal
    together; chunks need not lie in that order in the file, their row ids do)."""
    reader = RrdReader(path)
    store = reader.blueprints()[0] if blueprint else None
    rows: dict[str, dict[str, list]] = {}
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        ids = batch.column("rerun.controls.RowId").to_pylist()  # TUIDs: they sort by time of logging
        entity = rows.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" in name:  # Archetype:component (index and control columns have no colon)
                entity.setdefault(name, []).extend(zip(ids, batch.column(name).to_pylist(), strict=True))
    return {e: {c: [v for _, v in sorted(col, key=lambda r: r[0])] for c, col in cs.items()} for e, cs in rows.items()}


def context(rows: list) -> dict[int, str]:
    """The last AnnotationContext of an entity as id -> label."""
    return {c["class_id"]: c["class_description"]["info"]["label"] for c in rows[-1][0]}


@dataclass
class _Status:
    time: float


class FakeController:
    """What SortLogger.on_motion reads from a Controller, straight from the simulated cell."""

    def __init__(self, sim: SimCell):
        self.sim = sim

    def status(self) -> _Status:
        return _Status(float(self.sim.data.time))

    def read_joints(self) -> np.ndarray:
        return self.sim.arm_qpos

    def read_tcp_pose(self) -> np.ndarray:
        return self.sim.tcp_pose()


@pytest.fixture(scope="module")
def sim() -> SimCell:
    return SimCell.build(["tee_valve", "valve"], seed=3)


def _frame(sim: SimCell) -> Frame:
    h, w = 48, 64
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    seg = np.zeros((h, w), np.uint16)
    seg[10:20, 10:20], seg[30:40, 40:50] = 1, 2
    return Frame(
        np.full((h, w, 3), 90, np.uint8),
        np.full((h, w), 0.8, np.float32),
        CameraIntrinsics(K=K, width=w, height=h),
        float(sim.data.time),
        seg,
    )


def _views() -> list[PartView]:
    boxes = [(10.0, 10.0, 20.0, 20.0), (40.0, 30.0, 50.0, 40.0)]
    names = ["tee_valve", "flange_coupling"]
    return [
        PartView(Detection(PART_CLASSES.index(n), n, 0.9, b), np.array([0.5, 0.0, 0.02]), 100, 0.0, None)
        for n, b in zip(names, boxes, strict=True)
    ]


def _episode(rec, sim: SimCell) -> None:
    """A short episode: one frame with two detections, one motion segment after an arm move, one pick."""
    logger = SortLogger(rec, np.eye(4), sim)
    logger.on_frame(0, _frame(sim), _views())
    sim.data.qpos[sim.arm_qpos_adr] += 0.3  # the arm somewhere else: the tree must follow
    sim.data.time += 1.0
    mujoco.mj_forward(sim.model, sim.data)
    logger.on_motion("approach", FakeController(sim))
    logger.on_pick(PickRecord(0, 0, "tee_valve", 0.9, np.array([0.5, 0.0, 0.02]), grasp=None))
    logger.on_end(type("Record", (), {"stop_reason": "table clear"})())


def _compose(rows: dict[str, dict[str, list]], path: str) -> np.ndarray:
    """World pose of an entity from the last local transforms logged along its path."""
    T = np.eye(4)
    parts = path.strip("/").split("/")
    for i in range(2, len(parts) + 1):
        entity = rows.get("/" + "/".join(parts[:i]), {})
        # each row holds one batch of one transform
        t = next(v for v in reversed(entity.get("Transform3D:translation", [])) if v)[0]
        x, y, z, w = next(v for v in reversed(entity.get("Transform3D:quaternion", [])) if v)[0]
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, np.array([w, x, y, z], float))
        local = np.eye(4)
        local[:3, :3], local[:3, 3] = R.reshape(3, 3), t
        T = T @ local
    return T


def test_sort_recording_verifies_with_tree_class_ids_contexts_and_blueprint(sim: SimCell, tmp_path: Path) -> None:
    path = tmp_path / "sort.rrd"
    rec = start_recording("twin_test", path=path)
    _episode(rec, sim)
    rec.disconnect()
    verify(path)
    rows = columns(path)
    # class ids on every box, named by the class table of the camera image
    boxes = rows["/cell/camera/rgb/detections"]
    assert boxes["Boxes2D:class_ids"][-1] == [PART_CLASSES.index("tee_valve"), PART_CLASSES.index("flange_coupling")]
    assert context(rows["/cell/camera/rgb"]["AnnotationContext:context"]) == {
        i: part_label(c) for i, c in enumerate(PART_CLASSES)
    }
    # the simulator's segmentation has its own table: instance index + 1 -> that instance and its class
    seg = context(rows["/cell/camera/segmentation"]["AnnotationContext:context"])
    assert seg == {0: "background", 1: "#0 tee valve", 2: "#1 valve"}
    # the arm is a transform tree: each link under its parent, with its pose relative to the parent
    assert FINGER in rows and "/cell/gripper_left_finger" not in rows
    assert any(p.startswith("/cell/part00_tee_valve") for p in rows) and "/cell/bin_valve" in rows
    finger = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, "gripper/left_finger")
    np.testing.assert_allclose(_compose(rows, FINGER)[:3, 3], sim.data.xpos[finger], atol=1e-5)
    assert len(rows["/cell/base/shoulder_link"]["Transform3D:translation"]) == 3  # start, frame, motion
    assert len(rows["/cell/base"]["Transform3D:translation"]) == 1  # no joint: one static transform
    # joint plots, bin counts
    assert len(rows["/arm/joints/shoulder_pan_joint"]["Scalars:scalars"]) == 1
    assert rows["/episode/bins/tee_valve"]["Scalars:scalars"][-1] == [1.0]
    assert "| tee valve | 1 |" in rows["/episode/bin_table"]["TextDocument:text"][-1][0]
    # the blueprint: camera with detections, the 3D cell, joint plots, bin counts
    views = columns(path, blueprint=True)
    kinds = {
        (e["ViewBlueprint:class_identifier"][-1][0], e["ViewBlueprint:space_origin"][-1][0])
        for e in views.values()
        if "ViewBlueprint:class_identifier" in e
    }
    assert {("2D", "cell/camera"), ("3D", "cell"), ("TimeSeries", "arm/joints")} <= kinds
    assert {("TextDocument", "episode/bin_table"), ("TimeSeries", "episode/bins")} <= kinds


def test_a_class_outside_the_catalog_gets_its_own_id(tmp_path: Path) -> None:
    path = tmp_path / "real.rrd"
    rec = start_recording("twin_test", path=path)
    logger = SortLogger(rec, np.eye(4))  # a real cell: no simulated scene
    frame = Frame(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), np.float32), None)
    view = PartView(Detection(0, "gasket", 0.8, (1.0, 1.0, 4.0, 4.0)), np.zeros(3), 9, 0.0, None)
    logger.on_frame(0, frame, [view])
    rec.disconnect()
    verify(path)
    rows = columns(path)
    assert rows["/cell/camera/rgb/detections"]["Boxes2D:class_ids"][-1] == [len(PART_CLASSES)]
    assert context(rows["/cell/camera/rgb"]["AnnotationContext:context"])[len(PART_CLASSES)] == "gasket"


def test_dataset_instance_masks_have_their_own_label_table(tmp_path: Path) -> None:
    from twin.data.layout import gt_path, mask_path
    from twin.viz.dataset import log_dataset_sample

    root = tmp_path / "ds"
    (root / "images" / "train").mkdir(parents=True)
    cv2.imwrite(str(root / "images" / "train" / "000000.png"), np.zeros((32, 32, 3), np.uint8))
    mask = np.zeros((32, 32), np.uint16)
    mask[2:8, 2:8], mask[20:30, 20:30] = 1, 2  # instance 0 (a flange coupling), instance 1 (a screwdriver)
    mask_path(root, "train", 0).parent.mkdir(parents=True)
    cv2.imwrite(str(mask_path(root, "train", 0)), mask)
    instances = [
        {"instance": 0, "class": "flange_coupling", "class_id": 5, "bbox_xywh": [2, 2, 6, 6], "labelled": True},
        {"instance": 1, "class": "screwdriver", "class_id": 0, "bbox_xywh": [20, 20, 10, 10], "labelled": True},
    ]
    for i in instances:
        i["visible_fraction"] = 1.0
    gt_path(root, 0).parent.mkdir(parents=True)
    gt_path(root, 0).write_text(
        __import__("json").dumps({"image": "images/train/000000.png", "split": "train", "instances": instances})
    )
    rrd = tmp_path / "sample.rrd"
    log_dataset_sample(root, rrd, count=1, seed=0)
    verify(rrd)
    rows = columns(rrd)
    # mask id k + 1 is instance k (not class k + 1: id 1 was "valve", id 2 "tee valve" in the class table)
    assert context(rows["/dataset/image/mask"]["AnnotationContext:context"]) == {
        0: "background",
        1: "#0 flange coupling",
        2: "#1 screwdriver",
    }
    assert context(rows["/dataset/image/boxes"]["AnnotationContext:context"])[1] == "valve"
    assert rows["/dataset/image/boxes"]["Boxes2D:class_ids"][-1] == [5, 0]
    # no class table above the mask (the nearest table up the path is the one a viewer uses)
    assert "AnnotationContext:context" not in rows.get("/dataset/image", {})
    assert "AnnotationContext:context" not in rows.get("/dataset", {})


def test_web_viewer_serves_the_live_recording_and_saves_it(sim: SimCell, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    path = tmp_path / "live.rrd"
    live = start_live("twin_test", path=path, grpc_port=0, web_port=0)  # free ports: never a fixed one in tests
    assert live.kind == "web" and live.url.startswith("http://127.0.0.1:") and "url=rerun%2Bhttp" in live.url
    assert live.describe() == f"live view: open {live.url} in a browser" and live.path == path
    page = urllib.request.urlopen(live.url.split("?")[0], timeout=30).read()
    assert b"<html" in page.lower()  # the web viewer itself, served by this process
    _episode(live.rec, sim)
    live.rec.disconnect()
    verify(path)
    assert "/cell/camera/rgb/detections" in columns(path)


def test_an_unwritable_recording_is_an_output_error(tmp_path: Path) -> None:
    from twin.errors import OutputError

    (tmp_path / "file").write_text("not a folder")
    for live in (False, True):
        with pytest.raises(OutputError, match="cannot write rerun recording .*file/x.rrd"):
            if live:
                start_live("twin_test", path=tmp_path / "file" / "x.rrd", native=False, grpc_port=0, web_port=0)
            else:
                start_recording("twin_test", path=tmp_path / "file" / "x.rrd")


def test_the_viewer_kind_follows_the_display(monkeypatch) -> None:
    assert not recording.has_display({})
    assert recording.has_display({"DISPLAY": ":0"}) and recording.has_display({"WAYLAND_DISPLAY": "wayland-0"})
    monkeypatch.setattr(recording, "_viewer_executable", lambda: None)
    with pytest.raises(ConfigError, match="no `rerun` viewer executable"):
        start_live("twin_test", native=True, grpc_port=recording._port(0))


def test_a_viewer_that_cannot_open_its_window_is_an_error_with_its_reason(tmp_path: Path, monkeypatch) -> None:
    fake = tmp_path / "rerun"
    fake.write_text("#!/bin/sh\necho 'Error: Failed to open connection to X server' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(recording, "_viewer_executable", lambda: str(fake))
    monkeypatch.setattr(recording, "VIEWER_SETTLE_S", 0.1)
    monkeypatch.setenv("DISPLAY", ":99")
    with pytest.raises(ConfigError, match=r"window on display ':99': Error: Failed to open .*X server"):
        start_live("twin_test", grpc_port=recording._port(0))  # the display decides: native


def test_twin_run_view_serves_the_web_viewer_and_prints_its_url(sim, tmp_path: Path, capsys, monkeypatch) -> None:
    import twin.cell.simulated as simulated
    import twin.detect.infer as infer
    from twin.cell.records import EpisodeRecord
    from twin.cell.simulated import SimEpisode
    from twin.cell.truth import EpisodeTruth
    from twin.cli import main

    def episode(classes, *, observers=(), make_observers=None, **kwargs):
        perception = type("P", (), {"converter": type("C", (), {"T_base_camera": np.eye(4)})()})()
        extra = list(make_observers(sim, perception))
        record = EpisodeRecord(stop_reason="table clear", frames=1)
        for o in [*observers, *extra]:
            o.on_frame(0, _frame(sim), _views())
            o.on_end(record)
        return SimEpisode(0, list(classes), record, EpisodeTruth(list(classes), ["table"] * len(classes)))

    monkeypatch.setattr(infer, "load_detector", lambda weights=None, **kwargs: None)
    monkeypatch.setattr(simulated, "run_sim_episode", episode)
    monkeypatch.setattr(recording, "GRPC_PORT", 0)
    monkeypatch.setattr(recording, "WEB_PORT", 0)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rrd = tmp_path / "run.rrd"
    argv = ["run", "--classes", "valve", "--out", str(tmp_path / "run"), "--view", "--rerun", str(rrd)]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "twin: live view: open http://127.0.0.1:" in err and f"(also saved to {rrd})" in err
    verify(rrd)
    assert columns(rrd)["/cell/camera/rgb/detections"]["Boxes2D:class_ids"][-1] == [2, 5]
