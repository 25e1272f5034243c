"""The virtual cabinet: its state machine on the simulated arm, and the link behaviour on raw sockets."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

import twin  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from twin.control.cabinet import CabinetConfig, VirtualCabinet
from twin.control.emulator import CabinetEmulator, Fault, FaultKind, parse_fault
from twin.control.protocol.messages import (
    CabinetState,
    ClearFault,
    ErrorCode,
    Gripper,
    MoveJoints,
    Nak,
    ReadStatus,
    Stop,
    StreamWaypoints,
)
from twin.control.protocol.transports import SocketTransport
from twin.control.protocol.twin_cabinet import TwinCabinetProtocol, encode_frame
from twin.errors import ConfigError
from twin.sim.cell import SimCell


@pytest.fixture(scope="module")
def cell() -> SimCell:
    return SimCell.build([])


@pytest.fixture
def cabinet(cell):
    cell.reset()
    cabinet = VirtualCabinet(cell)
    yield cabinet
    cabinet.unblock_joint()


def run(cabinet: VirtualCabinet, seconds: float) -> None:
    cabinet.step(round(seconds / cabinet.dt))


def test_move_reaches_target_and_goes_idle(cabinet):
    q0 = cabinet.sim.arm_qpos
    target = q0 + np.array([0.3, -0.2, 0.2, 0.1, -0.1, 0.4])
    reply = cabinet.handle(MoveJoints(tuple(target), 1.0))
    assert reply.duration > 0.3
    assert cabinet.state == CabinetState.MOVING
    run(cabinet, reply.duration + 0.6)
    assert cabinet.status().state == CabinetState.IDLE
    np.testing.assert_allclose(cabinet.sim.arm_qpos, target, atol=2e-3)


def test_cabinet_limits_refuse_without_moving(cabinet):
    q0 = cabinet.sim.arm_qpos
    bad = q0.copy()
    bad[2] = 4.0  # the elbow is limited to +-pi
    assert cabinet.handle(MoveJoints(tuple(bad), 1.0)) == Nak(ErrorCode.JOINT_LIMIT, 2)
    assert cabinet.handle(MoveJoints(tuple(q0), 50.0)) == Nak(ErrorCode.SPEED_LIMIT, 0)
    jump = q0 + 0.2  # a stream must start at the current setpoint
    assert cabinet.handle(StreamWaypoints((0.0,), (tuple(jump),), start=True)) == Nak(ErrorCode.BAD_TRAJECTORY, 3)
    fast = StreamWaypoints((0.0, 0.008), (tuple(q0), tuple(q0 + 0.1)), start=True)  # 12.5 rad/s
    assert cabinet.handle(fast).code == ErrorCode.SPEED_LIMIT
    assert cabinet.handle(Gripper(0.2, 10.0)) == Nak(ErrorCode.GRIPPER_LIMIT, 0)
    run(cabinet, 0.2)
    np.testing.assert_allclose(cabinet.sim.arm_qpos, q0, atol=1e-3)
    assert cabinet.state == CabinetState.IDLE


def test_stream_underrun_holds_then_continues(cabinet):
    q0 = cabinet.sim.arm_qpos
    t = np.arange(0, 17) * 0.008
    pts = [tuple(q0 + np.array([0.1, 0, 0, 0, 0, 0]) * k / 16) for k in range(17)]
    cabinet.handle(StreamWaypoints(tuple(t[:9]), tuple(pts[:9]), start=True))
    run(cabinet, 0.3)  # the host is late: the setpoint waits at the last waypoint, no jump later
    assert cabinet.state == CabinetState.MOVING
    np.testing.assert_allclose(cabinet.q_sp, pts[8], atol=1e-9)
    cabinet.handle(StreamWaypoints(tuple(t[9:]), tuple(pts[9:]), end=True))
    run(cabinet, 0.5)
    assert cabinet.state == CabinetState.IDLE
    np.testing.assert_allclose(cabinet.sim.arm_qpos, pts[-1], atol=2e-3)


def test_underrun_is_flagged_and_status_targets_the_last_queued_waypoint(cabinet):
    q0 = cabinet.sim.arm_qpos
    t = np.arange(0, 17) * 0.008
    pts = [tuple(q0 + np.array([0.1, 0, 0, 0, 0, 0]) * k / 16) for k in range(17)]
    cabinet.handle(StreamWaypoints(tuple(t[:9]), tuple(pts[:9]), start=True))
    assert not cabinet.waiting_for_waypoints
    run(cabinet, 0.2)
    assert cabinet.waiting_for_waypoints
    cabinet.handle(StreamWaypoints(tuple(t[9:]), tuple(pts[9:]), end=True))
    assert not cabinet.waiting_for_waypoints
    np.testing.assert_allclose(cabinet.status().q_target, pts[-1], atol=1e-9)
    run(cabinet, 0.5)
    assert not cabinet.waiting_for_waypoints  # an ended trajectory never waits


def _starved_emulator(cell, wait_for_host: bool) -> tuple[CabinetEmulator, list]:
    """An emulator (not serving: its loop's steps are driven by hand, wall time 0 now; close() it) whose
    cabinet holds the first half of a 0.128 s trajectory without its END."""
    cell.reset()
    emu = CabinetEmulator(cell, time_scale=4.0, wait_for_host=wait_for_host)
    q0 = cell.arm_qpos
    t = np.arange(0, 17) * 0.008
    pts = [tuple(q0 + np.array([0.1, 0, 0, 0, 0, 0]) * k / 16) for k in range(17)]
    emu.cabinet.handle(StreamWaypoints(tuple(t[:9]), tuple(pts[:9]), start=True))
    emu._pace = (0.0, float(cell.data.time))
    return emu, [StreamWaypoints(tuple(t[9:]), tuple(pts[9:]), end=True), pts[-1]]


def test_an_emulator_that_waits_for_its_host_stands_its_clock_while_starved(cell):
    emu, (rest, q_end) = _starved_emulator(cell, wait_for_host=True)
    emu.close()  # only its link: the loop's steps are driven here
    t0 = float(cell.data.time)
    emu._advance(0.1)  # 0.4 s of cabinet time asked for; the queue runs dry after 0.064 s
    t_dry = float(cell.data.time)
    assert t_dry - t0 == pytest.approx(0.064, abs=2 * emu.cabinet.dt)
    emu._advance(0.3)  # the host is late: the clock stands
    assert float(cell.data.time) == t_dry and emu.stats.waits_for_host == 1
    emu.cabinet.handle(rest)
    emu._advance(0.35)  # fed again at wall 0.35: paced on from there, the 0.25 s it stood not made up
    assert float(cell.data.time) == t_dry
    emu._advance(0.45)
    assert float(cell.data.time) - t_dry == pytest.approx(0.4, abs=2 * emu.cabinet.dt)
    assert emu.stats.waited_for_host == pytest.approx(0.25)
    np.testing.assert_allclose(cell.arm_qpos, q_end, atol=2e-3)


def test_an_emulator_that_does_not_wait_holds_the_arm_on_a_running_clock(cell):
    emu, _ = _starved_emulator(cell, wait_for_host=False)
    emu.close()
    t0 = float(cell.data.time)
    emu._advance(0.1)
    assert float(cell.data.time) - t0 == pytest.approx(0.4, abs=2 * emu.cabinet.dt)
    assert emu.cabinet.waiting_for_waypoints and emu.stats.waits_for_host == 0


def test_cabinet_clock_unwraps_the_uptime_and_runs_on_across_sessions():
    from twin.control.slow_moves import UPTIME_WRAP, CabinetClock

    clock = CabinetClock()
    assert clock.now == 0.0
    assert clock.see(UPTIME_WRAP - 1.0) == 0.0  # counted from the first STATUS
    assert clock.see(UPTIME_WRAP - 0.5) == pytest.approx(0.5)
    assert clock.see(0.25) == pytest.approx(1.25)  # the uint32 ms wrapped
    assert clock.see(2.0) == pytest.approx(3.0)
    again = CabinetClock(start=clock.now)  # a reconnect
    assert again.now == pytest.approx(3.0) and again.see(77.0) == pytest.approx(3.0)
    assert again.see(78.5) == pytest.approx(4.5)


def test_stop_brakes_within_the_acceleration_limits(cabinet):
    q0 = cabinet.sim.arm_qpos
    cabinet.handle(MoveJoints(tuple(q0 + np.array([3.0, 0, 0, 0, 0, 0])), 3.0))
    run(cabinet, 0.6)
    v = cabinet.qd_sp[0]
    assert v > 1.0
    cabinet.handle(Stop())
    run(cabinet, v / cabinet.config.qdd_max[0] + 0.5)  # braking, then the servos settle (0.37 s measured)
    assert cabinet.status().state == CabinetState.IDLE
    travelled = cabinet.sim.arm_qpos[0] - q0[0]
    assert 0.5 < travelled < 2.9  # stopped short of the 3 rad target


def test_move_longer_than_the_cabinet_plans_is_refused_before_sampling(cabinet):
    q0 = cabinet.sim.arm_qpos
    target = tuple(q0 + np.array([0.3, 0, 0, 0, 0, 0]))
    # 0.3 rad at 0.3 mrad/s is 1000 s: 500k setpoints at 2 ms (the audit's 1 urad/s asked for GiBs)
    reply = cabinet.handle(MoveJoints(target, 3e-4))
    assert isinstance(reply, Nak), reply
    from twin.control.cabinet import MAX_MOVE_DURATION

    assert reply == Nak(ErrorCode.DURATION_LIMIT, round(MAX_MOVE_DURATION / 10))
    assert "longest 600 s" in reply.describe()
    assert cabinet.handle(MoveJoints(target, 1e-6)) == reply  # the audit's case: refused without planning
    assert cabinet.state == CabinetState.IDLE and not cabinet.trajectory_active
    # just inside the bound: accepted, and stepping along 250k setpoints stays cheap
    ok = cabinet.handle(MoveJoints(target, 6e-4))
    assert 500.0 < ok.duration < MAX_MOVE_DURATION
    t = time.perf_counter()
    run(cabinet, 0.1)
    assert time.perf_counter() - t < 5.0  # generous: a busy 2-core machine; np.interp per joint copied 14 MB/step
    assert cabinet.state == CabinetState.MOVING
    cabinet.handle(Stop())


def test_new_move_while_moving_blends_from_the_setpoint_velocity(cabinet):
    q0 = cabinet.sim.arm_qpos
    qdd_max, dt = cabinet.config.qdd_max, cabinet.dt
    history = [cabinet.q_sp.copy(), cabinet.q_sp.copy()]  # at rest before the first move

    def record(seconds: float) -> None:
        for _ in range(round(seconds / dt)):
            cabinet.step()
            history.append(cabinet.q_sp.copy())

    cabinet.handle(MoveJoints(tuple(q0 + np.array([2.0, 0.5, 0, 0, 0, 0])), 3.0))
    record(0.6)
    v_before = cabinet.qd_sp.copy()
    assert v_before[0] > 1.0  # well under way
    # a new target behind the arm: the setpoint must brake first, not restart from rest
    target = q0 + np.array([0.3, -0.4, 0.3, 0, 0, 0.5])
    reply = cabinet.handle(MoveJoints(tuple(target), 3.0))
    assert reply.duration > v_before[0] / qdd_max[0]  # the brake is part of the move
    cabinet.step()
    history.append(cabinet.q_sp.copy())
    assert np.all(np.abs(cabinet.qd_sp - v_before) <= qdd_max * dt * (1 + 1e-6))  # velocity carried on
    record(reply.duration + 0.5)
    assert cabinet.status().state == CabinetState.IDLE
    np.testing.assert_allclose(cabinet.q_sp, target, atol=1e-9)
    q = np.array(history)
    accel = np.abs(np.diff(q, 2, axis=0)) / dt**2  # setpoint acceleration [rad/s^2], every step
    assert (accel <= qdd_max * (1 + 1e-6) + 1e-6).all(), accel.max(axis=0)
    speed = np.abs(np.diff(q, axis=0)) / dt
    assert (speed <= cabinet.config.qd_max * (1 + 1e-6)).all()


def test_bad_trajectory_detail_names_the_rule(cabinet):
    from twin.control.cabinet import QUEUE_CAPACITY
    from twin.control.protocol.messages import TrajectoryError

    q0 = tuple(cabinet.sim.arm_qpos)
    append = StreamWaypoints((0.1,), (q0,))
    assert cabinet.handle(append) == Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.NOT_STARTED)
    assert cabinet.handle(StreamWaypoints((0.0,), (q0,), start=True)).queued == 0
    backwards = StreamWaypoints((0.008, 0.008), (q0, q0))
    nak = cabinet.handle(backwards)
    assert nak == Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.TIMES_NOT_INCREASING)
    assert "times not increasing" in nak.describe()
    t = 0.0
    for _ in range(QUEUE_CAPACITY // 16):
        times = tuple(t + 0.008 * (k + 1) for k in range(16))
        t = times[-1]
        assert cabinet.handle(StreamWaypoints(times, (q0,) * 16)).queued <= QUEUE_CAPACITY
    nak = cabinet.handle(StreamWaypoints((t + 0.008,), (q0,)))
    assert nak == Nak(ErrorCode.BAD_TRAJECTORY, TrajectoryError.QUEUE_FULL)
    assert "queue is full" in nak.describe()


def test_a_long_stream_keeps_only_the_queue(cabinet):
    q0 = cabinet.sim.arm_qpos
    step = np.array([0.002, 0, 0, 0, 0, 0])  # 0.25 rad/s at 8 ms
    cabinet.handle(StreamWaypoints((0.0,), (tuple(q0),), start=True))
    k = 0
    for batch in range(60):  # 960 waypoints, 7.7 s of motion, fed 4 batches ahead of the clock
        times = tuple(0.008 * (k + i + 1) for i in range(16))
        points = tuple(tuple(q0 + step * (k + i + 1)) for i in range(16))
        k += 16
        assert not isinstance(cabinet.handle(StreamWaypoints(times, points, end=batch == 59)), Nak)
        if batch >= 4:
            run(cabinet, 16 * 0.008)
        assert len(cabinet._wp_t) <= 5 * 16 + 2  # the passed waypoints are forgotten
    run(cabinet, 1.5)
    assert cabinet.status().state == CabinetState.IDLE
    np.testing.assert_allclose(cabinet.q_sp, q0 + step * k, atol=1e-9)


def test_stuck_joint_latches_fault_and_refuses_motion(cabinet):
    q0 = cabinet.sim.arm_qpos
    cabinet.block_joint(1)
    cabinet.handle(MoveJoints(tuple(q0 + np.array([0, 0.6, 0, 0, 0, 0])), 1.0))
    run(cabinet, 0.8)
    status = cabinet.status()
    assert status.fault == ErrorCode.JOINT_STUCK and status.fault_detail == 1
    assert status.state == CabinetState.FAULT
    assert cabinet.handle(MoveJoints(tuple(q0), 1.0)) == Nak(ErrorCode.FAULT_ACTIVE, ErrorCode.JOINT_STUCK)
    cabinet.unblock_joint()
    cabinet.handle(ClearFault())
    assert cabinet.status().fault == 0


def test_parse_fault_and_bad_specs():
    f = parse_fault("missing-reply:frames=3+5,rate=0.1")
    assert f.kind is FaultKind.MISSING_REPLY and f.frames == (3, 5) and f.rate == 0.1
    assert parse_fault("stuck-joint:joint=4,after=0.2").joint == 4
    with pytest.raises(ConfigError, match="choose one of"):
        parse_fault("gremlins")
    with pytest.raises(ConfigError, match="unknown fault setting"):
        parse_fault("delay:seconds=3")
    with pytest.raises(ConfigError, match="cannot hit requests"):
        Fault(FaultKind.DELAY, direction="request")


@pytest.mark.parametrize(
    "spec",
    ["delay:delay=-1", "delay:delay=nan", "delay:delay=inf", "stuck-joint:after=-0.1", "disconnect:after=nan"],
)
def test_fault_times_must_be_finite_and_not_negative(spec):
    with pytest.raises(ConfigError, match=r"must be a finite number of seconds >= 0"):
        parse_fault(spec)


def test_fault_frames_are_numbered_from_one():
    with pytest.raises(ConfigError, match="numbered from 1"):
        parse_fault("missing-reply:frames=0+3")
    with pytest.raises(ConfigError, match="loopback"):
        SocketTransport("0.0.0.0", 0)


class RawHost:
    """A minimal host on a raw socket, for link-level checks."""

    def __init__(self, url: str):
        host, port = url.removeprefix("socket://").split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=2.0)
        self.proto = TwinCabinetProtocol()
        self.decoder = self.proto.new_decoder()

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def frames(self, n: int, timeout: float = 1.0):
        out, deadline = [], time.monotonic() + timeout
        while len(out) < n and time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data = self.sock.recv(4096)
            except OSError:  # timeout, or reset by a cabinet that refuses a second host
                break
            if not data:
                break
            out += self.decoder.feed(data)
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def emulator(cell):
    cell.reset()
    with CabinetEmulator(cell, time_scale=2.0) as emu:
        yield emu


def test_retransmission_is_answered_from_the_cache_not_executed_twice(emulator):
    host = RawHost(emulator.url)
    try:
        q = emulator.snapshot()["q"] + np.array([0.05, 0, 0, 0, 0, 0])
        frame = host.proto.encode_request(MoveJoints(tuple(q), 1.0), seq=42)
        host.send(frame)
        host.send(frame)  # the same sequence number: a retry after a lost reply
        replies = host.frames(2)
        assert len(replies) == 2 and replies[0].raw == replies[1].raw
        assert len(emulator.executed) == 1 and emulator.stats.retransmissions == 1
    finally:
        host.close()


def test_garbage_before_frames_is_skipped(emulator):
    host = RawHost(emulator.url)
    try:
        frame = host.proto.encode_request(ReadStatus(), seq=1)
        host.send(b"\x00\xa5\x5a\x01\x07\xff\xff\x13" + bytes(range(200)) + frame)
        replies = host.frames(1, timeout=2.0)
        assert len(replies) == 1 and replies[0].seq == 1
    finally:
        host.close()


def test_version_mismatch_gets_a_nak(emulator):
    host = RawHost(emulator.url)
    try:
        host.send(encode_frame(7, 0x01, version=3))
        (reply,) = host.frames(1)
        assert reply.command == 0xFF and reply.payload[1] == ErrorCode.VERSION_MISMATCH and reply.payload[2] == 1
    finally:
        host.close()


def test_watchdog_stops_the_arm_when_the_host_goes_silent(cell):
    cell.reset()
    config = CabinetConfig(watchdog_timeout=0.2)
    with CabinetEmulator(cell, config=config, time_scale=1.0) as emu:
        host = RawHost(emu.url)
        try:
            q0 = emu.snapshot()["q"]
            target = q0 + np.array([1.5, 0, 0, 0, 0, 0])
            host.send(host.proto.encode_request(MoveJoints(tuple(target), 1.0), seq=1))
            (accepted,) = host.frames(1)
            deadline = time.monotonic() + 3.0
            while emu.snapshot()["fault"] != "WATCHDOG" and time.monotonic() < deadline:
                time.sleep(0.02)
            tripped = emu.snapshot()
            assert tripped["fault"] == "WATCHDOG"
            time.sleep(0.6)  # braking takes at most qd / qdd_max = 0.25 s
            stopped = emu.snapshot()
            assert stopped["state"] == "FAULT" and not stopped["moving"]
            assert abs(stopped["q"][0] - target[0]) > 0.5  # it did not finish the 1.5 s move
            assert emu.stats.watchdog_trips == 1
        finally:
            host.close()


def test_second_host_is_refused_while_one_is_connected(emulator):
    first = RawHost(emulator.url)
    try:
        second = RawHost(emulator.url)
        second.send(second.proto.encode_request(ReadStatus(), seq=1))
        assert second.frames(1, timeout=0.3) == []
        second.close()
        first.send(first.proto.encode_request(ReadStatus(), seq=1))
        assert len(first.frames(1)) == 1
    finally:
        first.close()


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _emulator_parser():
    """The `twin emulator` parser alone (the full CLI also imports the detector and its torch)."""
    import argparse

    from twin.cli import emulator as emulator_cli

    parser = argparse.ArgumentParser(prog="twin")
    emulator_cli.register(parser.add_subparsers(dest="command", required=True))
    return parser


def test_cli_registers_the_emulator_command():
    from twin.cli import COMMAND_MODULES

    assert "twin.cli.emulator" in COMMAND_MODULES


def test_cli_emulator_serves_a_host_and_reports(tmp_path):
    import threading

    from twin.control.serial_backend import SerialController

    port = _free_port()
    # 3 s of service: time to connect on a busy machine
    argv = ["emulator", "--port", str(port), "--duration", "3", "--fault", "corrupt-crc:frames=2"]
    args = _emulator_parser().parse_args(argv)
    result: list[dict] = []
    thread = threading.Thread(target=lambda: result.append(args.func(args)), daemon=True)
    thread.start()
    deadline = time.monotonic() + 20.0  # building the cell takes a moment on a busy machine
    q = None
    while q is None and time.monotonic() < deadline:
        try:
            with SerialController(f"socket://127.0.0.1:{port}") as ctrl:
                q = ctrl.read_joints()
        except Exception:
            time.sleep(0.1)
    thread.join(timeout=30.0)
    np.testing.assert_allclose(q, [-np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0], atol=1e-3)
    (summary,) = result
    assert summary["sessions"] >= 1 and summary["faults_injected"] == {"corrupt-crc": 1}
    assert summary["url"] == f"socket://127.0.0.1:{port}"
    assert summary["final"]["state"] == "IDLE"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--fault", "gremlins"], "unknown fault 'gremlins'"),
        (["--fault", "delay:delay=-1"], "delay must be a finite number of seconds >= 0"),
        (["--watchdog", "-1"], "argument --watchdog: expected 0 (off) or a number of seconds in 0.001 .. 65.535"),
        (["--watchdog", "100"], "argument --watchdog: expected 0 (off) or a number of seconds in 0.001 .. 65.535"),
        (["--watchdog", "nan"], "argument --watchdog: expected 0 (off)"),
        (["--time-scale", "inf"], "argument --time-scale: expected a finite number > 0, got 'inf'"),
        (["--time-scale", "0"], "argument --time-scale: expected a finite number > 0"),
        (["--port", "99999"], "argument --port: expected a TCP port 0 (any free one) .. 65535, got 99999"),
        (["--port", "-5"], "argument --port: expected a TCP port 0 (any free one) .. 65535, got -5"),
        (["--seed", "-1"], "argument --seed: the seed must be an integer in [0, 4294967295], got -1"),
        (["--baud", "0"], "argument --baud: expected a number >= 1"),
        (["--duration", "nan"], "argument --duration: expected a finite number > 0"),
    ],
)
def test_cli_emulator_bad_flags(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        _emulator_parser().parse_args(["emulator", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("twin emulator: error: ")  # one line after the usage


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"port": 99999}, "TCP port must be 0"),
        ({"port": -5}, "TCP port must be 0"),
        ({"time_scale": float("inf")}, "time_scale must be a finite number > 0"),
        ({"time_scale": float("nan")}, "time_scale must be a finite number > 0"),
        ({"seed": -1}, "seed must be >= 0"),
    ],
)
def test_emulator_refuses_bad_settings_before_serving(cell, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        CabinetEmulator(cell, **kwargs)


@pytest.mark.parametrize("timeout", [100.0, float("nan"), -1.0, 1e-4])
def test_cabinet_watchdog_must_fit_the_ping_field(timeout):
    with pytest.raises(ConfigError, match=r"watchdog timeout must be 0 \(off\) or 0.001 .. 65.535 s"):
        CabinetConfig(watchdog_timeout=timeout)
