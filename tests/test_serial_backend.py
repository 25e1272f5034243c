"""The serial backend end to end against the emulator, over socket:// and a pty, with every fault."""

from __future__ import annotations

import os
import re
import socket
import threading
import time

import numpy as np
import pytest

import twin  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from twin.control.controller import BACKENDS, backend_class, make_controller
from twin.control.emulator import CabinetConfig, CabinetEmulator, Fault, FaultKind, VirtualCabinet
from twin.control.protocol.messages import Gripper as GripperRequest
from twin.control.protocol.messages import StreamWaypoints
from twin.control.safety import UR5E_QD_MAX, UR5E_QDD_MAX
from twin.control.serial_backend import SerialController
from twin.control.session_log import SessionLog, load_session, replay_into
from twin.control.sim_backend import SimController
from twin.control.trajectory import plan_joint_move
from twin.errors import CabinetFaultError, ConfigError, ProtocolError, SafetyLimitError, SerialLinkError
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell

READY = np.array([-np.pi, -1.2, 1.5, -1.9, -np.pi / 2, 0.0])
PICK = READY + np.array([0.0, 0.15, 0.1, -0.25, 0.0, 0.0])
PLACE = READY + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
TIME_SCALE = 3.0
#: CI machines are shared and busy: outside the watchdog and fault tests, the watchdog and the reply
#: allowance leave room for scheduling stalls of a few hundred milliseconds.
CALM = CabinetConfig(watchdog_timeout=2.0)
HOST_ALLOWANCE = 0.2


def emulator(**settings) -> CabinetEmulator:
    """An emulator on a fresh cell (calm watchdog, TIME_SCALE unless given)."""
    settings.setdefault("config", CALM)
    settings.setdefault("time_scale", TIME_SCALE)
    return CabinetEmulator(SimCell.build([]), **settings)


def host(url: str, **settings) -> SerialController:
    """A serial controller for ``url`` with the CI reply allowance unless given."""
    settings.setdefault("allowance", HOST_ALLOWANCE)
    return SerialController(url, **settings)


def sorting_motion(ctrl) -> None:
    """Home -> above the part -> down -> grip -> up -> over the bin -> release -> home."""
    ctrl.open_gripper()
    for target in (READY, PICK):
        ctrl.move_joints(target)
        assert ctrl.wait_until_reached(20.0)
    ctrl.close_gripper(20.0)
    assert ctrl.wait_until_reached(20.0)
    for target in (READY, PLACE):
        ctrl.move_joints(target)
        assert ctrl.wait_until_reached(20.0)
    ctrl.open_gripper(0.06)
    assert ctrl.wait_until_reached(20.0)
    ctrl.home()
    assert ctrl.wait_until_reached(20.0)


@pytest.fixture(scope="module")
def sim_final_state():
    with SimController(SimCell.build([])) as sim:
        sorting_motion(sim)
        return sim.read_joints(), sim.read_gripper()


def test_registry_maps_serial_to_this_backend():
    assert BACKENDS["serial"] == "twin.control.serial_backend:SerialController"
    assert backend_class("serial") is SerialController
    # what `--backend serial --port URL` gives: settings by keyword, validated by the registry
    with (
        emulator() as emu,
        make_controller("serial", port=emu.url, baudrate=115200, protocol="twin") as ctrl,
    ):
        np.testing.assert_allclose(ctrl.read_joints(), ctrl.limits.home, atol=1e-3)
    with pytest.raises(ConfigError, match="unknown setting.*baud"):
        make_controller("serial", port="/dev/ttyUSB0", baud=9600)
    with pytest.raises(ConfigError, match="unknown protocol 'modbus'"):
        make_controller("serial", protocol="modbus")
    with pytest.raises(ConfigError, match="retries must be"):
        make_controller("serial", retries=-1)


@pytest.mark.parametrize("transport", ["socket", "pty"])
def test_sorting_motion_matches_the_simulated_backend(transport, sim_final_state):
    q_sim, grip_sim = sim_final_state
    with emulator(transport=transport) as emu:
        with host(emu.url) as ctrl:
            sorting_motion(ctrl)
            q, grip = ctrl.read_joints(), ctrl.read_gripper()
            assert ctrl.status().errors == ()
        np.testing.assert_allclose(q, q_sim, atol=2e-3)
        np.testing.assert_allclose(q, ctrl.limits.home, atol=2e-3)
        assert abs(grip - grip_sim) < 1e-3
        seqs = [c.seq for c in emu.executed]
        assert len(emu.executed) > 20 and emu.stats.naks == 0
        # stop-and-wait with 8-bit sequence numbers: consecutive executed commands never share one
        assert all(a != b for a, b in zip(seqs, seqs[1:], strict=False))


def _two_moves(ctrl):
    q0 = ctrl.read_joints()
    sent = []
    for target in (q0 + np.array([0.25, -0.1, 0.1, 0.0, 0.1, 0.2]), q0):
        sent.append(ctrl.move_joints(target))
        assert ctrl.wait_until_reached(20.0)
    ctrl.close_gripper(10.0)
    assert ctrl.wait_until_reached(20.0)
    return sent


def _executed_points(emu):
    batches = [c.request for c in emu.executed if isinstance(c.request, StreamWaypoints)]
    return np.array([p for b in batches for p in b.points]), batches


# Rates of 15 %: every run sees dozens of faults; six tries fail together with odds of ~1e-5 per request.
FAULTS = [
    Fault(FaultKind.DROP_BYTES, rate=0.15),
    Fault(FaultKind.GARBAGE, rate=0.15),
    Fault(FaultKind.CORRUPT_CRC, rate=0.15),
    Fault(FaultKind.DELAY, rate=0.15, delay=0.08),
    Fault(FaultKind.MISSING_REPLY, rate=0.15),
    Fault(FaultKind.SPLIT_WRITES, rate=0.5),
    Fault(FaultKind.DROP_BYTES, rate=0.15, direction="request"),
    Fault(FaultKind.GARBAGE, rate=0.15, direction="request"),
    Fault(FaultKind.CORRUPT_CRC, rate=0.15, direction="request"),
]


@pytest.mark.parametrize("fault", FAULTS, ids=lambda f: f"{f.kind.value}-{f.direction}")
def test_link_faults_are_retried_never_duplicated_or_corrupted(fault):
    with emulator(faults=[fault], seed=1) as emu:
        with host(emu.url, retries=8, allowance=0.04) as ctrl:
            sent = _two_moves(ctrl)
            stats = ctrl.link.stats
        assert emu.stats.faults_injected.get(fault.kind.value, 0) > 0
        if fault.kind is not FaultKind.SPLIT_WRITES and fault.kind is not FaultKind.GARBAGE:
            assert stats.retries > 0
        # exactly the sampled trajectories were executed: no lost, repeated or altered waypoint
        points, batches = _executed_points(emu)
        expected = np.vstack([s.trajectory.positions for s in sent])
        assert points.shape == expected.shape
        np.testing.assert_allclose(points, expected, atol=1e-6)
        assert sum(b.start for b in batches) == 2 and sum(b.end for b in batches) == 2
        np.testing.assert_allclose(emu.snapshot()["q"], sent[-1].target, atol=2e-3)


def test_stuck_joint_gives_a_clear_cabinet_fault():
    fault = Fault(FaultKind.STUCK_JOINT, joint=0, after=0.15)
    with emulator(faults=[fault]) as emu:
        with host(emu.url) as ctrl:
            ctrl.move_joints(READY)
            with pytest.raises(CabinetFaultError, match=r"JOINT_STUCK \(joint 0\)"):
                ctrl.wait_until_reached(20.0)
            assert any("JOINT_STUCK" in e for e in ctrl.status().errors)
            with pytest.raises(CabinetFaultError, match="FAULT_ACTIVE"):
                ctrl.move_joints(ctrl.read_joints())
        snap = emu.snapshot()
        assert snap["fault"] == "JOINT_STUCK" and not snap["moving"]


def test_disconnect_mid_motion_stops_the_arm_and_says_what_happened():
    fault = Fault(FaultKind.DISCONNECT, after=0.3)
    with emulator(faults=[fault]) as emu:
        ctrl = host(emu.url)
        ctrl.connect()
        try:
            ctrl.move_joints(READY)
            with pytest.raises(SerialLinkError, match="lost the connection.*check the cable"):
                ctrl.wait_until_reached(20.0)
        finally:
            ctrl.disconnect()
        deadline = time.monotonic() + 3.0
        while emu.snapshot()["moving"] and time.monotonic() < deadline:
            time.sleep(0.02)
        snap = emu.snapshot()
        assert snap["fault"] == "HOST_DISCONNECTED" and not snap["moving"]
        assert np.abs(snap["q"] - READY).max() > 0.1  # it did not run on to the target
        # a new host clears the session fault on connect and the arm holds still
        with host(emu.url) as again:
            assert any("HOST_DISCONNECTED" in e for e in again.cleared_on_connect)
            np.testing.assert_allclose(again.read_joints(), snap["q"], atol=2e-3)


def test_disconnect_on_a_pty_is_a_clear_error():
    fault = Fault(FaultKind.DISCONNECT, after=0.3)
    with emulator(transport="pty", faults=[fault]) as emu:
        ctrl = host(emu.url)
        ctrl.connect()
        try:
            ctrl.move_joints(READY)
            with pytest.raises(SerialLinkError, match="lost the connection|no reply"):
                ctrl.wait_until_reached(20.0)
        finally:
            ctrl.disconnect()
        deadline = time.monotonic() + 3.0
        while emu.snapshot()["moving"] and time.monotonic() < deadline:
            time.sleep(0.02)
        snap = emu.snapshot()
        assert snap["fault"] == "HOST_DISCONNECTED" and not snap["moving"]


def test_watchdog_stops_the_arm_when_the_host_process_goes_silent():
    config = CabinetConfig(watchdog_timeout=0.3)
    with emulator(config=config, time_scale=1.0) as emu:
        ctrl = host(emu.url)
        ctrl.connect()
        try:
            ctrl.move_joints(READY)  # 1.25 s of motion; the host streams 192 waypoints (1.5 s) ahead at most
            ctrl._pump_stop.set()  # the host freezes: no more waypoints, no heartbeats
            ctrl._pump.join(timeout=2.0)
            deadline = time.monotonic() + 4.0
            while emu.snapshot()["fault"] != "WATCHDOG" and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.5)
            snap = emu.snapshot()
            assert snap["fault"] == "WATCHDOG" and not snap["moving"]
            assert np.abs(snap["q"] - READY).max() > 0.1
            assert emu.stats.watchdog_trips == 1
        finally:
            ctrl._pump_stop.set()
            ctrl.disconnect()


def test_mycobot_protocol_through_the_emulator():
    with emulator(protocol="mycobot") as emu:
        with host(emu.url, protocol="mycobot") as ctrl:
            assert ctrl.version.name.startswith("myCobot")
            ctrl.move_joints(READY)
            assert ctrl.wait_until_reached(20.0, tolerance=2e-3)
            np.testing.assert_allclose(ctrl.read_joints(), READY, atol=2e-3)
            ctrl.open_gripper(0.045)
            assert ctrl.wait_until_reached(20.0, tolerance=2e-3)
            assert abs(ctrl.read_gripper() - 0.045) < 1e-3
        # myCobot has no ACKs and no retries: each command went over once and was executed once
        assert [type(c.request).__name__ for c in emu.executed] == ["MoveJoints", "Gripper"]
        assert all(c.seq is None for c in emu.executed)


def test_safety_layer_refuses_before_anything_goes_on_the_wire():
    with emulator(time_scale=TIME_SCALE) as emu, host(emu.url) as ctrl:
        out_before = ctrl.link.stats.bytes_out
        bad = READY.copy()
        bad[2] = 3.5
        with pytest.raises(SafetyLimitError):
            ctrl.move_joints(bad)
        with pytest.raises(SafetyLimitError):
            ctrl.close_gripper(500.0)
        assert emu.executed == []
        # only the motion check's status/joint reads went out, no motion command
        assert ctrl.link.stats.bytes_out - out_before < 200


# ---- clear errors -------------------------------------------------------------------------------


def test_missing_port():
    with pytest.raises(SerialLinkError, match="does not exist.*ls /dev/ttyUSB"):
        SerialController("/dev/ttyDOESNOTEXIST0").connect()


def test_nothing_listening():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(SerialLinkError, match="nothing listens.*twin emulator"):
        SerialController(f"socket://127.0.0.1:{port}").connect()


def _drop_file_permission_override() -> None:
    """In a child before exec: remove CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH from the capability
    bounding set, so that even root is bound by file modes after the exec."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    pr_capbset_drop, cap_dac_override, cap_dac_read_search = 24, 1, 2
    for cap in (cap_dac_override, cap_dac_read_search):
        if libc.prctl(pr_capbset_drop, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) failed")


def test_permission_denied():
    """An unreadable port names the dialout group. Root ignores file modes, so as root the check runs
    in a child process whose capability bounding set lacks the file-permission overrides."""
    import subprocess
    import sys
    import tempfile

    folder = tempfile.mkdtemp(prefix="twin-perm-", dir="/tmp")
    try:
        os.chmod(folder, 0o755)
        path = os.path.join(folder, "ttyFAKE")
        with open(path, "wb"):
            pass
        os.chmod(path, 0)
        code = (
            "from twin.control.serial_backend import SerialController\n"
            "from twin.errors import SerialLinkError\n"
            "try:\n"
            f"    SerialController({path!r}).connect()\n"
            "except SerialLinkError as exc:\n"
            "    print(exc)\n"
        )
        drop = _drop_file_permission_override if os.geteuid() == 0 else None
        result = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, preexec_fn=drop, cwd=folder
        )
        assert re.search("permission denied.*dialout", result.stdout), result.stdout + result.stderr
    finally:
        os.chmod(path, 0o600)
        os.remove(path)
        os.rmdir(folder)


@pytest.mark.parametrize("transport", ["pty", "socket"])
def test_busy_port_then_free_again(transport):
    with emulator(transport=transport) as emu:
        with host(emu.url), pytest.raises(SerialLinkError, match="busy"):
            host(emu.url).connect()
        # once the first host has let go, the next one gets the port
        with host(emu.url) as ctrl:
            np.testing.assert_allclose(ctrl.read_joints(), ctrl.limits.home, atol=1e-3)


def test_no_reply():
    with emulator(faults=[Fault(FaultKind.MISSING_REPLY, rate=1.0)]) as emu:
        ctrl = host(emu.url, retries=2)
        with pytest.raises(SerialLinkError, match="after 3 tries.*nothing came back"):
            ctrl.connect()
        assert not ctrl.is_connected


def test_wrong_baud_rate_is_named():
    with (
        emulator(faults=[Fault(FaultKind.WRONG_BAUD)]) as emu,
        pytest.raises(SerialLinkError, match=r"no valid reply.*check the baud rate \(115200\)"),
    ):
        host(emu.url, retries=1).connect()


def test_other_protocol_version_is_named():
    with emulator() as emu:
        from twin.control.protocol import twin_cabinet

        original = emu.protocol.encode_reply

        def version_two(reply, request, frame):
            out = original(reply, request, frame)
            body = bytes([2]) + out[3:-2]
            return out[:2] + body + twin_cabinet.crc16_modbus(body).to_bytes(2, "little")

        emu.protocol.encode_reply = version_two
        with pytest.raises(ProtocolError, match="version 2.*update the cabinet firmware"):
            host(emu.url).connect()


def test_pump_threads_and_ports_are_closed_after_disconnect():
    before = threading.active_count()
    with emulator() as emu:
        with host(emu.url) as ctrl:
            assert ctrl._pump.is_alive()
        assert ctrl.link is None
    time.sleep(0.05)
    assert threading.active_count() <= before


def test_session_is_recorded_and_replays_into_the_twin(tmp_path):
    log = SessionLog(meta={"protocol": "twin", "port": "emulator"})
    with emulator(time_scale=TIME_SCALE) as emu:
        with host(emu.url, session_log=log) as ctrl:
            ctrl.move_joints(READY, speed=0.5)  # long enough to go out in many batches
            assert ctrl.wait_until_reached(20.0)
            ctrl.close_gripper(15.0)
            assert ctrl.wait_until_reached(20.0)
        final = emu.snapshot()
    with SimCamera(SimCell.build([])) as cam:
        frame = cam.capture()
    log.frame(frame)
    path = log.save(tmp_path / "run.npz")

    session = load_session(path)
    assert session.meta == {"protocol": "twin", "port": "emulator"}
    assert session.stream("host->cabinet") == b"".join(c[2] for c in log.wire_chunks if c[1] == 0)
    requests = session.requests()
    assert sum(isinstance(r, StreamWaypoints) for r in requests) >= 10
    assert sum(isinstance(r, GripperRequest) for r in requests) == 1
    np.testing.assert_array_equal(session.frames[0].rgb, frame.rgb)
    np.testing.assert_array_equal(session.frames[0].depth, frame.depth)
    np.testing.assert_allclose(session.frames[0].intrinsics.K, frame.intrinsics.K)

    twin_cabinet = VirtualCabinet(SimCell.build([]))
    assert replay_into(session, twin_cabinet, settle=1.0, time_scale=TIME_SCALE) == len(requests)
    np.testing.assert_allclose(twin_cabinet.sim.arm_qpos, final["q"], atol=2e-3)
    assert abs(twin_cabinet.gripper_width() - final["gripper_width"]) < 1e-3


def test_unreadable_session_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "junk.npz"
    bad.write_bytes(b"not a session")
    with pytest.raises(ConfigError, match="not a readable twin session file"):
        load_session(bad)


def test_stop_mid_motion_brakes_short_of_the_target():
    with emulator(time_scale=TIME_SCALE) as emu, host(emu.url) as ctrl:
        ctrl.move_joints(READY, speed=0.5)
        time.sleep(0.15)  # 0.45 s of cabinet time into the 1.9 s move
        ctrl.stop()
        # after a stop there is no target: "reached" means at rest (0.1 rad: the largest tolerance allowed)
        assert ctrl.wait_until_reached(20.0, tolerance=0.1)
        assert not ctrl.status().moving
        q = ctrl.read_joints()
        assert np.abs(q - READY).max() > 0.2
        assert emu.snapshot()["fault"] == "NONE"
        # after the stop the arm takes new commands again
        ctrl.move_joints(READY)
        assert ctrl.wait_until_reached(20.0)


def test_the_clock_and_the_waits_are_the_cabinets():
    """On a cabinet at a quarter of real time, status().time is its clock and a wait's timeout runs on it:
    a move waited for its planned duration + 0.3 s is reached, though that takes 4x as long on the wall."""
    with emulator(time_scale=0.25) as emu, host(emu.url) as ctrl:
        t0, sim0, wall0 = ctrl.status().time, emu.snapshot()["time"], time.monotonic()
        sent = ctrl.move_joints(ctrl.read_joints() + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.3]))
        assert 0.2 < sent.duration < 1.0
        assert ctrl.wait_until_reached(sent.duration + 0.3)
        t1, sim1, wall1 = ctrl.status().time, emu.snapshot()["time"], time.monotonic()
        assert t1 - t0 == pytest.approx(sim1 - sim0, abs=0.05)  # the cabinet's time, not the host's
        assert wall1 - wall0 > 3.0 * sent.duration
        # a wait that cannot be met ends on the cabinet's clock: 0.1 s of it is 0.4 s of the host's
        ctrl.move_joints(READY, speed=0.3)
        t_wait = time.monotonic()
        assert not ctrl.wait_until_reached(0.1)
        assert 0.3 < time.monotonic() - t_wait < 2.0
        ctrl.stop()


# ---- the audit of the serial path ---------------------------------------------------------------


def _record_queue_levels(emu) -> list[int]:
    """Waypoints the cabinet holds after each STREAM_WAYPOINTS it handles (read in the emulator's thread)."""
    levels: list[int] = []
    handle = emu.cabinet.handle

    def counting(request):
        reply = handle(request)
        if isinstance(request, StreamWaypoints):
            levels.append(emu.cabinet.queued)
        return reply

    emu.cabinet.handle = counting
    return levels


@pytest.mark.parametrize("transport", ["socket", "pty"])
def test_long_move_streams_within_the_window(transport):
    """A 31 s trajectory (3900 waypoints, 7x the cabinet's 512-slot queue) streams through without a NAK:
    the pump sends a batch only while the cabinet's predicted queue leaves room under the high water.
    The cabinet runs 5x faster than real time (at 10x it outran the host's pump on a loaded 2-core machine),
    so the 30 s take about 6 s of wall time."""
    from twin.control.waypoint_stream import STREAM_HIGH_WATER, STREAM_PREDICTION_LEAD

    with emulator(transport=transport, time_scale=5.0) as emu:
        levels = _record_queue_levels(emu)
        with host(emu.url) as ctrl:
            q0 = ctrl.read_joints()
            # shoulder pan and wrist 3 at 3.8 % of the speed limits: the audit's `--speed 0.3` move, 7x longer
            sent = ctrl.move_joints(q0 + np.array([-0.5, 0.0, 0.0, 0.0, 0.0, 2.8]), speed=0.038)
            assert 30.0 <= sent.duration <= 32.0 and len(sent.trajectory.times) > 3 * 512
            assert ctrl.wait_until_reached(90.0)
            np.testing.assert_allclose(ctrl.read_joints(), sent.target, atol=1e-3)
            assert ctrl.status().errors == () and ctrl.slow_moves == []
        assert emu.stats.naks == 0
        # every waypoint executed once, in order
        points, batches = _executed_points(emu)
        np.testing.assert_allclose(points, sent.trajectory.positions, atol=1e-6)
        assert sum(b.start for b in batches) == 1 and sum(b.end for b in batches) == 1
        # the documented bound (high water, plus the lead credited to a cabinet faster than real time)
        assert max(levels) <= STREAM_HIGH_WATER + STREAM_PREDICTION_LEAD < 512
        assert np.median(levels) <= STREAM_HIGH_WATER


class _FakeQueue:
    """A cabinet's waypoint queue on a fake clock: its trajectory clock runs ``speed`` x real time
    (holding at the last waypoint when the queue runs dry) and stops during ``stall`` (host seconds)."""

    def __init__(self, times: np.ndarray, speed: float, stall: tuple[float, float] = (0.0, 0.0)):
        self.times, self.speed, self.stall = times, speed, stall
        self.clock, self.sent = 0.0, 0

    def advance(self, now: float, dt: float) -> None:
        if not self.stall[0] <= now < self.stall[1]:
            self.clock = min(self.clock + self.speed * dt, float(self.times[self.sent - 1]))

    def receive(self, k: int):
        from twin.control.protocol.messages import QueueState

        self.sent += k
        queued = int(np.count_nonzero(self.times[: self.sent] > self.clock))
        assert queued <= 512, "the queue overflowed"
        return QueueState(min(queued, 255), float(self.times[self.sent - 1]))


@pytest.mark.parametrize(
    ("speed", "stall", "bound"),
    [
        (1.0, None, "high water"),
        (10.0, None, "high water + lead"),
        (20.0, (3.0, 4.0), "high water + lead"),
        (1.0, (3.0, 4.0), "capacity"),
        (1.0, (3.0, 9.0), "capacity"),
        (0.1, None, "capacity"),
    ],
    ids=["real-time", "10x", "20x-with-a-stall", "real-time-with-a-stall", "frozen-for-6-s", "10-times-slower"],
)
def test_stream_window_bounds_the_queue_whatever_the_cabinet_speed(speed, stall, bound):
    """The pump's flow control on a fake clock (1 ms steps, 0.5 ms per round trip): the cabinet's queue
    stays under the documented bounds - the high water at real time, high water + lead when faster
    (an emulator's time scale, even with a stall), and the 512-slot capacity, never overflowed, when
    a cabinet's clock stalls for seconds or runs at 1/10 of real time - and the stream always ends."""
    from twin.control.waypoint_stream import STREAM_HIGH_WATER, STREAM_PREDICTION_LEAD, WaypointStream

    times = np.arange(2000) * 0.008  # 16 s of trajectory
    batches = [
        StreamWaypoints(tuple(times[i : i + 16]), ((0.0,) * 6,) * len(times[i : i + 16]), i == 0, i + 16 >= 2000)
        for i in range(0, 2000, 16)
    ]
    stream, cabinet = WaypointStream(batches, times), _FakeQueue(times, speed, stall or (0.0, 0.0))
    now, most = 0.0, 0
    while not stream.done and now < 200.0:
        while not stream.done and stream.window_open(now):
            now += 0.0005
            reply = cabinet.receive(len(batches[stream.next].times))
            stream.acked(reply, now)
            most = max(most, cabinet.sent - int(np.searchsorted(times[: cabinet.sent], cabinet.clock, "right")))
        cabinet.advance(now, 0.001)
        now += 0.001
    assert stream.done
    limit = {"high water": STREAM_HIGH_WATER, "high water + lead": STREAM_HIGH_WATER + STREAM_PREDICTION_LEAD}
    assert most <= limit.get(bound, 512)
    if speed >= 1.0 and stall is None:  # a healthy cabinet never ran dry: the host kept ahead of it
        assert stream.underruns == 0


@pytest.mark.parametrize("cause", ["nak", "no-reply"])
def test_stream_error_stops_the_arm_and_keeps_the_session(cause):
    """A batch that fails half way through a stream (refused, or no reply for longer than the retry
    budget) ends that stream: the host tells the cabinet to STOP, keeps its heartbeats going - no
    WATCHDOG latches - reports the error on the next call, and the next move in the session works."""
    from twin.control.protocol.messages import ErrorCode, Nak, TrajectoryError

    config = CabinetConfig(watchdog_timeout=0.5)
    with emulator(config=config, time_scale=1.0) as emu:  # real time: the stream is still open at 0.3 s
        appends = []
        if cause == "nak":
            handle = emu.cabinet.handle

            def refuse_the_third_append(request):
                if isinstance(request, StreamWaypoints) and not request.start:
                    appends.append(request)
                    if len(appends) == 3:
                        return Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.QUEUE_FULL)
                return handle(request)

            emu.cabinet.handle = refuse_the_third_append
        with host(emu.url, retries=1) as ctrl:
            q0 = ctrl.read_joints()
            sent = ctrl.move_joints(q0 + np.array([-1.2, 0.0, 0.0, 0.0, 0.0, 1.5]), speed=0.3)  # 3.6 s: 29 batches
            if cause == "no-reply":
                time.sleep(0.3)
                emu.faults = (Fault(FaultKind.MISSING_REPLY, rate=1.0),)  # longer than the 0.6 s budget
                time.sleep(1.2)
                emu.faults = ()
            time.sleep(1.0)  # two watchdog timeouts without a call of the caller's thread
            snap = emu.snapshot()
            assert emu.stats.watchdog_trips == 0 and snap["fault"] == "NONE"
            assert not snap["moving"] and np.abs(snap["q"] - sent.target).max() > 0.3  # stopped on the way
            expected = "queue is full" if cause == "nak" else "no reply"
            with pytest.raises((CabinetFaultError, SerialLinkError), match=f"streaming the trajectory.*{expected}"):
                ctrl.wait_until_reached(20.0)
            assert ctrl._pump.is_alive()
            # the session goes on: the next move is accepted and runs to its end
            ctrl.move_joints(READY)
            assert ctrl.wait_until_reached(20.0)
            np.testing.assert_allclose(ctrl.read_joints(), READY, atol=1e-3)


def test_watchdog_latched_in_the_session_is_cleared_by_the_next_move():
    """The host stalls (its link held for 1 s, two watchdog timeouts) mid-stream: the cabinet latches
    WATCHDOG and the wait reports it once. The next move clears that session fault, as a reconnect
    would, and runs; the clearing is reported."""
    config = CabinetConfig(watchdog_timeout=0.5)
    with emulator(config=config, time_scale=1.0) as emu, host(emu.url) as ctrl:
        q0 = ctrl.read_joints()
        ctrl.move_joints(q0 + np.array([-1.2, 0.0, 0.0, 0.0, 0.0, 1.5]), speed=0.3)
        time.sleep(0.2)
        with ctrl.link.lock:  # neither the pump nor the caller's thread gets a frame out
            time.sleep(1.0)
        assert emu.snapshot()["fault"] == "WATCHDOG"
        with pytest.raises(CabinetFaultError, match="WATCHDOG"):
            ctrl.wait_until_reached(20.0)
        ctrl.move_joints(READY)
        assert ctrl.wait_until_reached(20.0)
        assert emu.stats.watchdog_trips == 1 and emu.snapshot()["fault"] == "NONE"
        assert any("WATCHDOG" in note for note in ctrl.cleared_in_session)
        assert any("cleared a fault latched in this session" in e for e in ctrl.status().errors)


def test_mycobot_straight_path_is_checked_before_sending():
    """A checked detour (elbow folded while the shoulder pans past -x) whose end point the myCobot
    firmware would reach straight in joint space, through x = -0.51 m against the box's -0.45 m: refused
    before anything is sent. A target whose straight path stays in the box still goes."""
    from twin.control.trajectory import concatenate, plan_joint_move

    with emulator(protocol="mycobot") as emu, host(emu.url, protocol="mycobot") as ctrl:
        lim = ctrl.limits
        q0 = ctrl.read_joints()
        folded = q0 + np.array([0.0, 0.0, 0.6, 0.0, 0.0, 0.0])
        turned = folded.copy()
        turned[0] = np.pi / 2
        end = q0.copy()
        end[0] = np.pi / 2
        legs = [(q0, folded), (folded, turned), (turned, end)]
        detour = concatenate([plan_joint_move(a, b, lim.qd_max, lim.qdd_max, speed=0.5) for a, b in legs])
        outside = r"TCP x \[m\].*straight joint path.*= -0\.45\d* is outside.*\[-0.45, 0.95\]"
        with pytest.raises(SafetyLimitError, match=outside):
            ctrl.move_joints(detour)
        assert emu.executed == []
        assert any("straight joint path" in e for e in ctrl.status().errors)
        ctrl.move_joints(folded)  # its straight path is the checked one
        assert ctrl.wait_until_reached(20.0, tolerance=2e-3)
        assert [type(c.request).__name__ for c in emu.executed] == ["MoveJoints"]


def test_joint_replies_with_another_joint_count_are_refused():
    """A reply with 7 joint angles (valid frame, wrong arm) is refused where it arrives, with a
    ProtocolError that names the count, instead of a numpy ValueError somewhere later."""
    import dataclasses

    from twin.control.protocol.messages import CabinetStatus, Joints, ReadJoints, ReadStatus

    with emulator() as emu, host(emu.url) as ctrl:
        handle = emu.cabinet.handle

        def seven_joints(request):
            reply = handle(request)
            if isinstance(request, ReadJoints):
                return Joints(reply.q + (0.0,))
            if isinstance(request, ReadStatus) and isinstance(reply, CabinetStatus):
                return dataclasses.replace(reply, q=reply.q + (0.0,), q_target=reply.q_target + (0.0,))
            return reply

        emu.cabinet.handle = seven_joints
        try:
            with pytest.raises(ProtocolError, match=r"ReadJoints with 7 joint angles.*drives 6 joints"):
                ctrl.read_joints()
            with pytest.raises(ProtocolError, match=r"ReadStatus with 7 measured joint angles.*drives 6"):
                ctrl.wait_until_reached(5.0)
        finally:
            emu.cabinet.handle = handle
        np.testing.assert_allclose(ctrl.read_joints(), ctrl.limits.home, atol=1e-3)


def test_replies_stopping_in_a_working_session_are_named_as_such():
    """After good replies, a cabinet that stops answering is reported as replies that stopped (how many
    came, how long ago), not as "is the cabinet powered / the right port?"."""
    with emulator() as emu, host(emu.url, retries=1) as ctrl:
        for _ in range(3):
            ctrl.read_joints()
        emu.faults = (Fault(FaultKind.MISSING_REPLY, rate=1.0),)
        try:
            with pytest.raises(SerialLinkError) as info:
                ctrl.read_joints()
        finally:
            emu.faults = ()
        message = str(info.value)
        assert re.search(r"replies stopped after \d+ good ones in this session \(the last \d+\.\d s ago\)", message)
        assert "powered" not in message and "right port" not in message
        ctrl.read_joints()  # the cabinet answers again: the session is usable


def test_cabinet_gone_during_the_handshake_is_not_called_busy():
    """An emulator that dies as a host connects (its sockets close) is reported as stopped or crashed;
    only one that still accepts connections is called busy."""
    emu = emulator().start()
    try:

        def crash(event):
            emu._stop.set()
            emu.transport.close()  # what the process's exit does to its sockets

        emu._on_link_event = crash
        with pytest.raises(SerialLinkError) as info:
            host(emu.url).connect()
        message = str(info.value)
        assert "stopped or crashed" in message and "busy with another host" not in message
    finally:
        emu.close()


def test_a_reply_stall_of_0_3_s_does_not_abort_a_move():
    """Three replies held back 0.3 s each (the audit's `--fault delay`), with the default reply
    allowance (40 ms a try, four tries: 0.2 s): the 0.6 s retry budget waits them out; every waypoint
    still arrives exactly once."""
    fault = Fault(FaultKind.DELAY, frames=(6, 20, 40), delay=0.3)
    with emulator(faults=[fault]) as emu:
        with SerialController(emu.url) as ctrl:  # default allowance and retries
            sent = _two_moves(ctrl)
            assert ctrl.link.stats.retries > 0  # the stalls were retried, not waited out in one try
        assert emu.stats.faults_injected["delay"] == 3
        points, _ = _executed_points(emu)
        np.testing.assert_allclose(points, np.vstack([s.trajectory.positions for s in sent]), atol=1e-6)


def test_seized_joint_with_little_travel_is_flagged_as_a_slow_move():
    """The elbow seizes half way through a move in which it travels only 0.07 rad: its lag stays under the
    cabinet's 0.1 rad following-error trip, and it creeps to the target. The move is still reported
    reached, but flagged: the cabinet saw it short of the target beyond 2 x planned + 0.5 s."""
    step = np.array([0.6, 0.0, 0.07, 0.0, 0.0, 0.0])
    # the fault counts motion time: the first move runs healthy, the second seizes 60 % of the way in
    planned = plan_joint_move(np.zeros(6), step, UR5E_QD_MAX, UR5E_QDD_MAX).duration
    fault = Fault(FaultKind.STUCK_JOINT, joint=2, after=1.6 * planned)
    # the cabinet's clock stands while the host has not fed it: a host stall of ~0.1 s (a GC pause in a long
    # test session) would otherwise hold the healthy move at its last waypoint long enough, on a clock 3x
    # real time, for the fault to strike in that move
    with emulator(faults=[fault], wait_for_host=True) as emu, host(emu.url) as ctrl:
        q0 = ctrl.read_joints()
        healthy = ctrl.move_joints(q0 + step)
        assert ctrl.wait_until_reached(20.0)
        assert ctrl.status().errors == ()  # a healthy move of the same length is not flagged
        assert emu.stats.faults_injected == {}  # the fault strikes in the second move, not in this one
        seized = ctrl.move_joints(q0)
        # the same travel back: the same plan but for the wire's rounding of the measured start, which may
        # stretch it by a command period to respect the limits
        assert abs(seized.duration - healthy.duration) <= 2 * ctrl.limits.command_period + 1e-9
        assert ctrl.wait_until_reached(30.0)
        assert emu.stats.faults_injected == {"stuck-joint": 1} and emu.snapshot()["fault"] == "NONE"
        (note,) = [e for e in ctrl.status().errors if e.startswith("slow move")]
        assert re.search(r"slow move .* still short of its target \d+\.\d+ s after the start", note)
        assert ctrl.slow_moves == [note]
        assert "2 x planned + 0.5 s" in note


# ---- protocols are driven by what they declare, not by their names ---------------------------------------


def test_a_protocol_registered_under_a_new_name_is_driven_by_its_capabilities(monkeypatch):
    """A copy of the twin protocol under another name streams waypoints and heartbeats (it declares so): it
    is not mistaken for a protocol without streaming. One that declares no streaming and no heartbeat (same
    codec) sends the end point as one MOVE_JOINTS and starts no pump thread."""
    from twin.control.protocol import PROTOCOLS, TwinCabinetProtocol

    class Twin2(TwinCabinetProtocol):
        name = "twin2"

    class EndPointOnly(TwinCabinetProtocol):
        name = "end-point-only"
        has_heartbeat = False
        streams_waypoints = False

    monkeypatch.setitem(PROTOCOLS, "twin2", Twin2)
    monkeypatch.setitem(PROTOCOLS, "end-point-only", EndPointOnly)
    with emulator(protocol="twin2") as emu, host(emu.url, protocol="twin2") as ctrl:
        assert type(ctrl.protocol) is Twin2 and ctrl._pump.is_alive()
        sent = ctrl.move_joints(READY)
        assert ctrl.wait_until_reached(20.0)
        points, batches = _executed_points(emu)
        np.testing.assert_allclose(points, sent.trajectory.positions, atol=1e-6)
        assert batches[0].start and batches[-1].end
    with emulator(protocol="end-point-only") as emu, host(emu.url, protocol="end-point-only") as ctrl:
        assert not ctrl._pump.is_alive()  # nothing to stream, no heartbeat
        ctrl.move_joints(READY)
        assert ctrl.wait_until_reached(20.0, tolerance=2e-3)
        ctrl.open_gripper(0.04)
        assert ctrl.wait_until_reached(20.0, tolerance=2e-3)
        assert abs(ctrl.read_gripper() - 0.04) < 1e-3
        assert [type(c.request).__name__ for c in emu.executed] == ["MoveJoints", "Gripper"]
        np.testing.assert_allclose(ctrl.read_joints(), READY, atol=2e-3)
