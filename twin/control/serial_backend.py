"""The serial backend: a Controller that drives a real (or emulated) control cabinet over pyserial.

``SerialController(port="/dev/ttyUSB0")`` talks to a cabinet on any pyserial URL: a device, a pty,
``socket://127.0.0.1:PORT`` (the `twin emulator`). The safety layer of :class:`twin.control.controller.Controller`
checks every command before it gets here; this module carries validated commands over the wire as the
protocol's declared capabilities (:class:`twin.control.protocol.base.WireProtocol`) say, never by its name:

- ``streams_waypoints`` (twin): a trajectory goes out as timed waypoints, every sample, kept inside the
  flow-control window over the cabinet's queue by the pump thread, which also heartbeats (``has_heartbeat``):
  twin.control.waypoint_stream. A stream that fails half way is abandoned cleanly (STOP; error on the next call).
- otherwise (myCobot): the end point goes out as one MOVE_JOINTS at the trajectory's peak joint speed. That
  firmware runs the straight joint path from where the arm is, so that path - not the checked trajectory -
  is checked against the joint limits and the workspace box before anything is sent (twin.control.end_point).
- ``reports_status``: joints, gripper, motion and faults from one STATUS reply; latched faults checked on
  connect, session faults (WATCHDOG, HOST_DISCONNECTED) cleared before a new command.

Every request/response holds the link's lock. Errors name the port and what to check (twin.control.serial_port).
A move that takes far longer than planned is flagged (:attr:`SerialController.slow_moves`; twin.control.slow_moves).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import serial

from twin.control.controller import Controller, SimCellDrive
from twin.control.end_point import check_straight_path
from twin.control.protocol import get_protocol
from twin.control.protocol.link import REPLY_BUDGET, CabinetLink
from twin.control.protocol.messages import (
    CabinetStatus,
    ClearFault,
    ErrorCode,
    Gripper,
    GripperWidth,
    Joints,
    MoveJoints,
    Ping,
    ReadGripper,
    ReadJoints,
    ReadStatus,
    Reply,
    Request,
    Stop,
    VersionInfo,
    describe_error,
)
from twin.control.safety import N_JOINTS, MotionLimits
from twin.control.serial_port import HostLink, close_quietly, handshake_lost_message, open_port
from twin.control.slow_moves import CabinetClock, MoveTiming
from twin.control.trajectory import JointTrajectory
from twin.control.waypoint_stream import StreamPump, WaypointStream, stream_batches
from twin.errors import CabinetFaultError, ConfigError, ProtocolError, SafetyLimitError, SerialLinkError

if TYPE_CHECKING:
    from twin.sim.cell import SimCell

#: Faults a new connection (or a new motion in this session) clears by itself: they only say that a
#: host went silent or away, and the host that clears them is talking again.
SESSION_FAULTS = (ErrorCode.WATCHDOG, ErrorCode.HOST_DISCONNECTED)
#: Period [s] of STATUS polls in wait_until_reached while a stream is still being sent (a fault then
#: surfaces during a long move, not only after its last batch); leaves the link to the pump.
STREAM_POLL_PERIOD = 0.05
#: An episode on the simulated cell (:meth:`SerialController.on_sim_cell`): the emulated cabinet's watchdog
#: [s] and the host's reply allowance [s], calm because a shared CI machine can stall the host for a few
#: hundred ms.
SIM_CELL_WATCHDOG = 2.0
SIM_CELL_ALLOWANCE = 0.2
#: ... and the reply budget [s] of its requests: the emulator runs in a thread of the host's process, which a
#: loaded 2-core machine can keep from answering a Ping for a second.
SIM_CELL_REPLY_BUDGET = 2.0
#: A wait on the cabinet's clock also ends after ``WAIT_WALL_FACTOR x timeout`` (at least ``timeout +
#: WAIT_WALL_MIN``) [s] of the host's clock: a cabinet whose clock stands or crawls must not hang the host.
WAIT_WALL_FACTOR = 20.0
WAIT_WALL_MIN = 5.0


class SerialController(Controller):
    """Controller backend for a cabinet on a serial port.

    Args:
        port: pyserial port or URL: ``/dev/ttyUSB0``, ``/dev/pts/3``, ``socket://127.0.0.1:5000``.
        baudrate: Baud rate [bit/s] (timeouts are derived from it).
        protocol: A registered protocol name (twin.control.protocol.PROTOCOLS): "twin" (docs/PROTOCOL.md),
            "mycobot", or one registered since; driven by the capabilities it declares.
        limits: The safety layer's limits (UR5e defaults).
        retries: Extra tries after a lost or corrupt reply (at least; see ``reply_budget``).
        allowance: Time [s] added to each try's timeout for processing and USB latency.
        poll_period: Period [s] of status polling while waiting for a motion to end.
        session_log: Optional twin.control.session_log.SessionLog recording the wire traffic.
        clear_faults: On connect, also clear latched faults other than watchdog / host disconnect.
        reply_budget: Shortest time [s] a request keeps trying before it fails (0.6 s: a reply stall of
            0.3 s costs time, not the move); 0 gives exactly ``1 + retries`` tries.

    The backend's clock (``status().time``, the timeouts of the waits) is the cabinet's where the protocol
    reports status (its uptime, twin.control.slow_moves.CabinetClock), else the host's monotonic clock.

    Attributes:
        slow_moves: One line per move of this session that took far longer than planned (also in
            ``status().errors``); the rule is twin.control.slow_moves.SLOW_MOVE_FACTOR x planned +
            SLOW_MOVE_MARGIN (2 x planned + 0.5 s).
        cleared_on_connect: Latched faults the last connect found and cleared.
        cleared_in_session: Session faults (WATCHDOG) this session cleared before a new command.
    """

    name = "serial"
    connects_by_port = True  # `twin run --camera realsense --port DEV`

    @classmethod
    def on_sim_cell(
        cls,
        sim: SimCell,
        stack: contextlib.ExitStack,
        *,
        seed: np.random.SeedSequence | int | None = None,
        time_scale: float = 1.0,
        faults: Sequence = (),
    ) -> SimCellDrive:
        """This backend on the simulated cell: a cabinet emulator (twin.control.emulator) drives ``sim`` on a
        loopback socket, ``time_scale`` simulated seconds per wall second, with ``faults`` on its link drawn
        from ``seed``; the controller talks to it over the twin protocol. The camera takes the emulator's lock.
        The emulator stands in for a real-time cabinet: its clock waits for a host that cannot stream at
        ``time_scale`` x real time (``wait_for_host``)."""
        from twin.control.emulator import CabinetConfig, CabinetEmulator

        emulator = stack.enter_context(
            CabinetEmulator(
                sim,
                time_scale=time_scale,
                config=CabinetConfig(watchdog_timeout=SIM_CELL_WATCHDOG),
                faults=tuple(faults),
                seed=seed,
                wait_for_host=True,
            )
        )
        controller = cls(emulator.url, allowance=SIM_CELL_ALLOWANCE, reply_budget=SIM_CELL_REPLY_BUDGET)
        return SimCellDrive(controller, emulator.lock)

    def __init__(
        self,
        port: str = "/dev/ttyUSB0",
        *,
        baudrate: int = 115200,
        protocol: str = "twin",
        limits: MotionLimits | None = None,
        retries: int = 3,
        allowance: float = 0.04,
        poll_period: float = 0.01,
        session_log: object | None = None,
        clear_faults: bool = False,
        reply_budget: float = REPLY_BUDGET,
    ):
        super().__init__(limits)
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ConfigError(f"baudrate must be a positive integer, got {baudrate!r}")
        if not isinstance(retries, int) or retries < 0:
            raise ConfigError(f"retries must be a whole number >= 0, got {retries!r}")
        if not (allowance >= 0 and poll_period > 0):
            raise ConfigError(f"allowance must be >= 0 s and poll_period > 0 s, got {allowance!r}, {poll_period!r}")
        if not (isinstance(reply_budget, (int, float)) and 0 <= reply_budget < float("inf")):
            raise ConfigError(f"reply_budget must be a finite number of seconds >= 0, got {reply_budget!r}")
        self.port_name = port
        self.baudrate = baudrate
        self.protocol = get_protocol(protocol)
        self.retries = retries
        self.allowance = allowance
        self.poll_period = poll_period
        self.session_log = session_log
        self.clear_faults = clear_faults
        self.reply_budget = float(reply_budget)
        self.version: VersionInfo | None = None
        self.cleared_on_connect: tuple[str, ...] = ()
        self.cleared_in_session: list[str] = []
        self.slow_moves: list[str] = []
        self.last_status: CabinetStatus | None = None
        self._port: serial.SerialBase | None = None
        self._link: CabinetLink | None = None
        self._host: HostLink | None = None
        self._t0 = time.monotonic()
        self._cabinet_clock = CabinetClock()
        self._pump: StreamPump | None = None  # one per session (started when it has work: streams, heartbeats)
        self._pump_stop = threading.Event()
        self._target: np.ndarray | None = None
        self._move: MoveTiming | None = None

    # ---- connection ---------------------------------------------------------------------------

    def _connect(self) -> None:
        port = open_port(self.port_name, self.baudrate)
        self._port = port
        self._pump = None
        self._move = None
        self._target = None
        self.slow_moves = []
        self.cleared_in_session = []
        self._cabinet_clock = CabinetClock(start=self._cabinet_clock.now)  # runs on across a reconnect
        self._link = CabinetLink(
            port,
            self.protocol,
            baudrate=self.baudrate,
            retries=self.retries,
            allowance=self.allowance,
            session_log=self.session_log,
            name=self.port_name,
            reply_budget=self.reply_budget,
            n_joints=N_JOINTS,
        )
        self._host = HostLink(self._link, self.port_name)
        try:
            self._handshake()
        except SerialLinkError as exc:
            lost = self._link is not None and self._link.lost
            self._close_port()
            if lost:
                raise SerialLinkError(handshake_lost_message(self.port_name, exc)) from None
            raise
        except BaseException:
            self._close_port()
            raise
        self._pump_stop.clear()
        watchdog = self.version.watchdog_timeout if self.version else 0.0
        self._pump = StreamPump(
            self._host,
            self._pump_stop,
            heartbeat=self.protocol.has_heartbeat,
            heartbeat_period=max(0.01, (watchdog if watchdog > 0 else 0.5) / 5),
        )
        if self.protocol.has_heartbeat or self.protocol.streams_waypoints:
            self._pump.start()

    def _handshake(self) -> None:
        self.cleared_on_connect = ()
        info = self._link_request(Ping())
        assert isinstance(info, VersionInfo)
        expected = self.protocol.version
        if expected is not None and info.protocol_version != expected:
            raise ProtocolError(
                f"the cabinet on {self.port_name} speaks protocol version {info.protocol_version}, this host "
                f"speaks {expected}: update the cabinet firmware or the host software"
            )
        if info.n_joints != N_JOINTS:
            raise ProtocolError(f"the cabinet reports {info.n_joints} joints; this controller drives {N_JOINTS}")
        self.version = info
        if not self.protocol.reports_status:
            return  # no latched faults to read
        status = self._status()
        if status.fault != ErrorCode.NONE:
            if ErrorCode(status.fault) in SESSION_FAULTS or self.clear_faults:
                self.cleared_on_connect = (describe_error(status.fault, status.fault_detail),)
                self._link_request(ClearFault())
            else:
                raise CabinetFaultError(
                    f"the cabinet on {self.port_name} has a latched fault: "
                    f"{describe_error(status.fault, status.fault_detail)}; fix its cause, then connect with "
                    "clear_faults=True"
                )

    def _close_port(self) -> None:
        close_quietly(self._port)
        self._port = None
        self._link = None
        self._host = None

    def _disconnect(self) -> None:
        self._pump_stop.set()
        if self._pump is not None:
            self._pump.close(timeout=2.0)
        self._move = None
        self._close_port()

    # ---- the link -----------------------------------------------------------------------------

    @property
    def _broken(self) -> bool:
        """The port failed in this session: nothing more goes over this link."""
        return self._host is not None and self._host.broken

    def _link_lock(self) -> contextlib.AbstractContextManager:
        """The link's (re-entrant) lock: held around every change of the stream and the batch sends."""
        link = self._link
        return link.lock if link is not None else contextlib.nullcontext()

    def _link_request(self, request: Request) -> Reply:
        """One request over the link, from either thread (no pending pump error is raised here)."""
        if self._link is None or self._host is None:
            raise SerialLinkError(f"the link to {self.port_name} is closed; connect again")
        return self._host.request(request)

    def _raise_pump_error(self) -> None:
        """Raise (once) the error that ended the last stream in the pump thread."""
        if self._pump is not None:
            self._pump.raise_error()

    def _request(self, request: Request) -> Reply:
        """A request of the caller's thread: first reports what went wrong in the pump meanwhile."""
        self._raise_pump_error()
        return self._link_request(request)

    def _status(self) -> CabinetStatus:
        status = self._link_request(ReadStatus())
        assert isinstance(status, CabinetStatus)
        self.last_status = status
        self._cabinet_clock.see(status.uptime)
        return status

    def _moving_flag(self) -> bool:
        """STATUS of a protocol that reports only whether the arm moves (no full status)."""
        status = self._link_request(ReadStatus())
        assert isinstance(status, CabinetStatus)
        return bool(status.moving)

    def _set_stream(self, stream: WaypointStream | None, *, stop_pending: bool = False) -> None:
        """Replace the pump's stream (call with the link's lock held) and whether a STOP is still owed."""
        if self._pump is not None:
            self._pump.stream = stream
            self._pump.stop_pending = stop_pending

    # ---- Controller backend -------------------------------------------------------------------

    def _read_joints(self) -> np.ndarray:
        reply = self._request(ReadJoints())
        assert isinstance(reply, Joints)
        return np.asarray(reply.q, dtype=float)

    def _clear_session_fault(self, status: CabinetStatus) -> None:
        """Clear a WATCHDOG latched in this session (the host went quiet, e.g. a stalled link), as a
        reconnect would: the host is talking again and the arm stopped where it is."""
        if status.fault == ErrorCode.NONE or ErrorCode(status.fault) not in SESSION_FAULTS:
            return
        note = (
            f"cleared a fault latched in this session on {self.port_name} before the next command: "
            f"{describe_error(status.fault, status.fault_detail)}"
        )
        self._link_request(ClearFault())
        self.cleared_in_session.append(note)
        self._errors.append(note)
        del self._errors[: -self.MAX_ERRORS]

    def _quantize(self, times: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Waypoints as a streaming protocol carries them (twin: times in whole ms, angles in whole urad).

        The safety layer checks the arm's limits on these (a protocol that sends only the end point leaves
        them as they are; the path its firmware runs is checked in :meth:`_execute`).
        """
        if not self.protocol.streams_waypoints:
            return times, positions
        return self.protocol.quantize_waypoints(times, positions)

    def _execute(self, trajectory: JointTrajectory) -> None:
        self._raise_pump_error()
        if not self.protocol.streams_waypoints:
            self._execute_end_point(trajectory)
            return
        batches = stream_batches(trajectory, self.protocol.max_waypoints_per_frame)
        stream = WaypointStream(batches, trajectory.times, self.protocol.waypoint_queue_capacity)
        with self._link_lock():
            status = self._status()
            self._clear_session_fault(status)
            self._set_stream(None)  # a new START replaces whatever trajectory the cabinet holds (no STOP owed)
            # the first batch synchronously: a refusal (limits, fault) surfaces here as an exception
            reply = self._link_request(batches[0])
            stream.acked(reply, time.monotonic())
            self._set_stream(None if stream.done else stream)
            self._target = trajectory.end.copy()
            self._move = MoveTiming(float(trajectory.duration), float(status.uptime), stream)

    def _execute_end_point(self, trajectory: JointTrajectory) -> None:
        """Send the end point; the firmware runs the straight joint path to it, checked first."""
        q_from = self._read_joints()
        self._check_straight_path(q_from, trajectory.end)
        peak = float(np.abs(trajectory.velocities).max()) if len(trajectory.times) > 1 else 0.0
        speed = max(peak, 1e-3)
        self._target = trajectory.end.copy()
        self._move = None
        self._request(MoveJoints(tuple(float(v) for v in trajectory.end), speed))

    def _check_straight_path(self, q_from: np.ndarray, q_to: np.ndarray) -> None:
        """Refuse (SafetyLimitError, nothing sent) an end point whose straight joint path from ``q_from``
        (6,) [rad] leaves the joint limits or the workspace box (twin.control.end_point)."""
        try:
            check_straight_path(q_from, q_to, self.limits, self.protocol.name)
        except SafetyLimitError as exc:
            raise self._refuse(exc) from None

    def _streaming(self) -> bool:
        return self._pump is not None and self._pump.stream is not None

    def _is_moving(self) -> bool:
        if self._broken:
            return False  # the link is gone; nothing more can be said (the cabinet's watchdog stops the arm)
        if self._streaming():
            return True
        try:
            if self.protocol.reports_status:
                return self._status().moving
            return self._moving_flag()
        except SerialLinkError:
            return False  # no answer: it cannot be told (the caller's next request reports the link)

    def _check_fault(self, status: CabinetStatus) -> None:
        if status.fault != ErrorCode.NONE:
            with self._link_lock():
                self._set_stream(None)  # the cabinet stopped the arm: the rest of the stream would be refused
                if self._pump is not None:
                    self._pump.error = None  # a batch refused for this fault: the fault is the news
            self._move = None
            message = f"cabinet fault on {self.port_name}: {describe_error(status.fault, status.fault_detail)}"
            self._errors.append(message)
            raise CabinetFaultError(message)

    def _wait_until_reached(self, timeout: float, tolerance: float, settled: bool) -> bool:
        self._raise_pump_error()
        # ``timeout`` on the cabinet's clock where STATUS reports it (from the first poll, at once), with a
        # backstop on the host's; the host's clock alone otherwise
        reports = self.protocol.reports_status
        start = time.monotonic()
        deadline = start + (max(timeout * WAIT_WALL_FACTOR, timeout + WAIT_WALL_MIN) if reports else timeout)
        cabinet_deadline: float | None = None
        next_stream_poll = 0.0
        while True:
            streaming = self._streaming()
            now = time.monotonic()
            if reports and (not streaming or now >= next_stream_poll):
                next_stream_poll = now + STREAM_POLL_PERIOD
                status = self._status()
                if cabinet_deadline is None:
                    cabinet_deadline = self._cabinet_clock.now + timeout
                self._check_fault(status)
                q = np.asarray(status.q)
                target = self._target if self._target is not None else q
                still = status.at_rest if settled else not status.moving  # SETTLING counts where it may
                reached = not streaming and still and np.abs(q - target).max() <= tolerance
                if reached:
                    self._finish_move(status)
                    return True
                if self._move is not None:
                    self._move.last_short = float(status.uptime)
            elif not streaming and not self.protocol.reports_status:
                moving = self._moving_flag()
                q = self._read_joints()
                target = self._target if self._target is not None else q
                if not moving and np.abs(q - target).max() <= tolerance:
                    return True
            self._raise_pump_error()  # the stream failed meanwhile: say so now, not at the deadline
            if time.monotonic() >= deadline:
                return False
            if cabinet_deadline is not None and self._cabinet_clock.now >= cabinet_deadline:
                return False
            time.sleep(self.poll_period)

    def _finish_move(self, status: CabinetStatus) -> None:
        """The move just reached its target: flag it when it took far longer than planned."""
        move, self._move = self._move, None
        note = move.slow_note(self.port_name) if move is not None else None
        if note is None:
            return
        self.slow_moves.append(note)
        self._errors.append(note)
        del self._errors[: -self.MAX_ERRORS]

    def _stop(self) -> None:
        with self._link_lock():
            self._set_stream(None)
        self._move = None
        if self._broken:
            raise SerialLinkError(
                f"cannot send STOP: the link to {self.port_name} is lost (the cabinet watchdog stops)"
            )
        self._link_request(Stop())
        self._target = None

    def _set_gripper(self, opening: float, force: float) -> None:
        self._raise_pump_error()
        if self.protocol.reports_status:
            self._clear_session_fault(self._status())
        self._request(Gripper(opening, force))

    def _read_gripper(self) -> float:
        self._raise_pump_error()
        if self.protocol.reports_status:
            return float(self._status().gripper_width)
        reply = self._request(ReadGripper())
        assert isinstance(reply, GripperWidth)
        return float(reply.width)

    def _clock(self) -> float:
        """The cabinet's clock [s] (a STATUS; the last reading when the link fails) where the protocol reports
        status, else the host's monotonic clock since this controller was made."""
        if not self.protocol.reports_status:
            return time.monotonic() - self._t0
        if self._link is not None and not self._broken:
            with contextlib.suppress(SerialLinkError):
                self._status()
        return self._cabinet_clock.now

    def _faults(self) -> tuple[str, ...]:
        status = self.last_status
        if status is None or status.fault == ErrorCode.NONE:
            return ()
        return (describe_error(status.fault, status.fault_detail),)

    # ---- extras -------------------------------------------------------------------------------

    def cabinet_status(self) -> CabinetStatus:
        """The cabinet's full STATUS reply (protocols that report status)."""
        self._require_connected("cabinet_status")
        self._raise_pump_error()
        return self._status()

    def clear_fault(self) -> None:
        """Clear a latched cabinet fault (after fixing its cause)."""
        self._require_connected("clear_fault")
        self._request(ClearFault())

    @property
    def link(self) -> CabinetLink | None:
        """The open link (its ``stats`` count tries, retries and bytes)."""
        return self._link
