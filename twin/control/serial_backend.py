"""The serial backend: a Controller that drives a real (or emulated) control cabinet over pyserial.

``SerialController(port="/dev/ttyUSB0")`` talks to a cabinet with any pyserial URL: a device, a pty,
``socket://127.0.0.1:PORT`` (the `twin emulator`). The safety layer of
:class:`twin.control.controller.Controller` checks every command before it gets here; this module
only carries validated commands over the wire:

- twin protocol: a trajectory goes out as a timed waypoint stream (every sample, 16 per frame),
  kept ahead of the cabinet's clock by a pump thread, which also sends heartbeats so that the
  cabinet's watchdog stays quiet while the host is alive;
- myCobot protocol: the final target of a trajectory goes out as SEND_ANGLES with the speed byte
  of the trajectory's peak joint speed (the myCobot firmware interpolates by itself).

Every request/response holds the link's lock. Errors name the port and what to check: port
missing, permission denied (dialout), busy, no reply, corrupt reply, a cabinet-reported fault.
"""

from __future__ import annotations

import contextlib
import errno
import socket
import threading
import time

import numpy as np
import serial

from twin.control.controller import Controller
from twin.control.protocol import get_protocol
from twin.control.protocol.link import CabinetLink
from twin.control.protocol.messages import (
    CabinetStatus,
    ClearFault,
    ErrorCode,
    Gripper,
    GripperWidth,
    Heartbeat,
    Joints,
    MoveJoints,
    Ping,
    QueueState,
    ReadGripper,
    ReadJoints,
    ReadStatus,
    Reply,
    Request,
    Stop,
    StreamWaypoints,
    VersionInfo,
    describe_error,
)
from twin.control.protocol.twin_cabinet import MAX_WAYPOINTS_PER_FRAME, VERSION
from twin.control.safety import MotionLimits
from twin.control.trajectory import JointTrajectory
from twin.errors import CabinetFaultError, ConfigError, ProtocolError, SerialLinkError, TwinError

#: Waypoints the host keeps queued in the cabinet ahead of its clock (the cabinet holds >= 512).
STREAM_HIGH_WATER = 192
#: Faults a new connection clears by itself: they only say that the last host went away.
SESSION_FAULTS = (ErrorCode.WATCHDOG, ErrorCode.HOST_DISCONNECTED)


class SerialController(Controller):
    """Controller backend for a cabinet on a serial port.

    Args:
        port: pyserial port or URL: ``/dev/ttyUSB0``, ``/dev/pts/3``, ``socket://127.0.0.1:5000``.
        baudrate: Baud rate [bit/s] (timeouts are derived from it).
        protocol: "twin" (docs/PROTOCOL.md) or "mycobot".
        limits: The safety layer's limits (UR5e defaults).
        retries: Extra tries after a lost or corrupt reply.
        allowance: Time [s] added to each try's timeout for processing and USB latency.
        poll_period: Period [s] of status polling while waiting for a motion to end.
        session_log: Optional twin.control.session_log.SessionLog recording the wire traffic.
        clear_faults: On connect, also clear latched faults other than watchdog / host disconnect.
    """

    name = "serial"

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
    ):
        super().__init__(limits)
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ConfigError(f"baudrate must be a positive integer, got {baudrate!r}")
        if not isinstance(retries, int) or retries < 0:
            raise ConfigError(f"retries must be a whole number >= 0, got {retries!r}")
        if not (allowance >= 0 and poll_period > 0):
            raise ConfigError(f"allowance must be >= 0 s and poll_period > 0 s, got {allowance!r}, {poll_period!r}")
        self.port_name = port
        self.baudrate = baudrate
        self.protocol = get_protocol(protocol)
        self.retries = retries
        self.allowance = allowance
        self.poll_period = poll_period
        self.session_log = session_log
        self.clear_faults = clear_faults
        self.version: VersionInfo | None = None
        #: Latched faults the last connect found and cleared (watchdog / host disconnect of a previous session).
        self.cleared_on_connect: tuple[str, ...] = ()
        self.last_status: CabinetStatus | None = None
        self._port: serial.SerialBase | None = None
        self._link: CabinetLink | None = None
        self._t0 = time.monotonic()
        self._pump: threading.Thread | None = None
        self._pump_stop = threading.Event()
        self._pump_error: BaseException | None = None
        self._stream_lock = threading.Lock()
        self._stream: list[StreamWaypoints] = []
        self._last_traffic = 0.0
        self._target: np.ndarray | None = None
        self._broken = False

    # ---- connection ---------------------------------------------------------------------------

    def _open_port(self) -> serial.SerialBase:
        is_device = "://" not in self.port_name
        try:
            port = serial.serial_for_url(
                self.port_name, baudrate=self.baudrate, timeout=0.05, write_timeout=2.0, do_not_open=True
            )
            if is_device:
                port.exclusive = True
            port.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SerialLinkError(self._open_error(exc)) from None
        sock = getattr(port, "_socket", None)
        if sock is not None:  # pyserial's socket:// leaves Nagle on; small frames need it off
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return port

    def _open_error(self, exc: BaseException) -> str:
        code = getattr(exc, "errno", None)
        text = str(exc)
        p = self.port_name
        if code == errno.ENOENT or "No such file" in text or "could not open port" in text and "[Errno 2]" in text:
            return (
                f"serial port {p} does not exist: check the cable and the name "
                "(ls /dev/ttyUSB* /dev/ttyACM*; use a pyserial URL such as socket://127.0.0.1:PORT for the emulator)"
            )
        if code == errno.EACCES or "Permission denied" in text or "[Errno 13]" in text:
            return (
                f"permission denied on {p}: add your user to the dialout group "
                "(sudo usermod -aG dialout $USER, then log in again)"
            )
        if code == errno.EBUSY or "exclusively lock" in text or "[Errno 16]" in text or "busy" in text.lower():
            return f"serial port {p} is busy: another program (or an earlier twin run) has it open; close it first"
        if "Connection refused" in text or "[Errno 111]" in text:
            return f"nothing listens at {p}: start the cabinet emulator (twin emulator) or check the address"
        return f"cannot open serial port {p}: {text}"

    def _connect(self) -> None:
        port = self._open_port()
        self._port = port
        self._broken = False
        self._link = CabinetLink(
            port,
            self.protocol,
            baudrate=self.baudrate,
            retries=self.retries,
            allowance=self.allowance,
            session_log=self.session_log,
            name=self.port_name,
        )
        try:
            self._handshake()
        except SerialLinkError as exc:
            self._close_port()
            if "lost the connection" in str(exc):
                raise SerialLinkError(
                    f"the cabinet at {self.port_name} dropped the connection during the handshake: it is busy with "
                    "another host (a cabinet serves one host at a time) or it was switched off"
                ) from None
            raise
        except BaseException:
            self._close_port()
            raise
        self._pump_stop.clear()
        self._pump_error = None
        if self.protocol.has_heartbeat:
            self._pump = threading.Thread(target=self._pump_loop, name="twin-serial-pump", daemon=True)
            self._pump.start()

    def _handshake(self) -> None:
        self.cleared_on_connect = ()
        info = self._request(Ping())
        assert isinstance(info, VersionInfo)
        if self.protocol.sequenced and info.protocol_version != VERSION:
            raise ProtocolError(
                f"the cabinet on {self.port_name} speaks protocol version {info.protocol_version}, this host "
                f"speaks {VERSION}: update the cabinet firmware or the host software"
            )
        if info.n_joints != 6:
            raise ProtocolError(f"the cabinet reports {info.n_joints} joints; this controller drives 6")
        self.version = info
        if self.protocol.name != "twin":
            return
        status = self._status()
        if status.fault != ErrorCode.NONE:
            if ErrorCode(status.fault) in SESSION_FAULTS or self.clear_faults:
                self.cleared_on_connect = (describe_error(status.fault, status.fault_detail),)
                self._request(ClearFault())
            else:
                raise CabinetFaultError(
                    f"the cabinet on {self.port_name} has a latched fault: "
                    f"{describe_error(status.fault, status.fault_detail)}; fix its cause, then connect with "
                    "clear_faults=True"
                )

    def _close_port(self) -> None:
        if self._port is not None:
            with contextlib.suppress(Exception):  # closing a port that is already gone
                self._port.close()
        self._port = None
        self._link = None

    def _disconnect(self) -> None:
        self._pump_stop.set()
        if self._pump is not None:
            self._pump.join(timeout=2.0)
            self._pump = None
        with self._stream_lock:
            self._stream.clear()
        self._close_port()

    # ---- the link -----------------------------------------------------------------------------

    def _request(self, request: Request) -> Reply:
        if self._pump_error is not None:
            error, self._pump_error = self._pump_error, None
            raise error
        if self._link is None:
            raise SerialLinkError(f"the link to {self.port_name} is closed; connect again")
        try:
            reply = self._link.request(request)
        except SerialLinkError:
            self._broken = True
            raise
        self._last_traffic = time.monotonic()
        return reply

    def _status(self) -> CabinetStatus:
        status = self._request(ReadStatus())
        assert isinstance(status, CabinetStatus)
        self.last_status = status
        return status

    def _pump_loop(self) -> None:
        """Keep the waypoint stream ahead of the cabinet and send heartbeats when the link is quiet."""
        period = max(0.01, (self.version.watchdog_timeout if self.version else 0.5) / 5)
        while not self._pump_stop.wait(0.004):
            try:
                self._pump_stream()
                if time.monotonic() - self._last_traffic > period:
                    self._request(Heartbeat())
            except TwinError as exc:  # surfaced by the next call of the caller's thread
                with self._stream_lock:
                    self._stream.clear()
                self._pump_error = exc
                return

    def _pump_stream(self) -> None:
        while True:
            with self._stream_lock:
                if not self._stream:
                    return
                batch = self._stream[0]
            reply = self._request(batch)
            with self._stream_lock:
                if self._stream and self._stream[0] is batch:
                    self._stream.pop(0)
            if isinstance(reply, QueueState) and reply.queued >= STREAM_HIGH_WATER:
                return

    # ---- Controller backend -------------------------------------------------------------------

    def _read_joints(self) -> np.ndarray:
        reply = self._request(ReadJoints())
        assert isinstance(reply, Joints)
        return np.asarray(reply.q, dtype=float)

    def _execute(self, trajectory: JointTrajectory) -> None:
        self._target = trajectory.end.copy()
        if self.protocol.name != "twin":
            peak = float(np.abs(trajectory.velocities).max()) if len(trajectory.times) > 1 else 0.0
            speed = max(peak, 1e-3)
            self._request(MoveJoints(tuple(float(v) for v in trajectory.end), speed))
            return
        n = len(trajectory.times)
        batches = []
        for start in range(0, n, MAX_WAYPOINTS_PER_FRAME):
            stop = min(n, start + MAX_WAYPOINTS_PER_FRAME)
            batches.append(
                StreamWaypoints(
                    tuple(float(t) for t in trajectory.times[start:stop]),
                    tuple(tuple(float(v) for v in q) for q in trajectory.positions[start:stop]),
                    start=start == 0,
                    end=stop == n,
                )
            )
        # the first batch synchronously: a refusal (limits, fault) surfaces here as an exception
        self._request(batches[0])
        with self._stream_lock:
            self._stream = batches[1:]

    def _streaming(self) -> bool:
        with self._stream_lock:
            return bool(self._stream)

    def _is_moving(self) -> bool:
        if self._broken:
            return False  # the link is gone; nothing more can be said (the cabinet's watchdog stops the arm)
        if self._streaming():
            return True
        if self.protocol.name == "twin":
            return self._status().moving
        status = self._request(ReadStatus())
        return bool(status.moving)

    def _check_fault(self, status: CabinetStatus) -> None:
        if status.fault != ErrorCode.NONE:
            message = f"cabinet fault on {self.port_name}: {describe_error(status.fault, status.fault_detail)}"
            self._errors.append(message)
            raise CabinetFaultError(message)

    def _wait_until_reached(self, timeout: float, tolerance: float) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            if not self._streaming():
                if self.protocol.name == "twin":
                    status = self._status()
                    self._check_fault(status)
                    moving = not status.at_rest
                    q = np.asarray(status.q)
                else:
                    moving = bool(self._request(ReadStatus()).moving)
                    q = self._read_joints()
                target = self._target if self._target is not None else q
                if not moving and np.abs(q - target).max() <= tolerance:
                    return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(self.poll_period)

    def _stop(self) -> None:
        with self._stream_lock:
            self._stream.clear()
        if self._broken:
            raise SerialLinkError(
                f"cannot send STOP: the link to {self.port_name} is lost (the cabinet watchdog stops)"
            )
        self._request(Stop())
        self._target = None

    def _set_gripper(self, opening: float, force: float) -> None:
        self._request(Gripper(opening, force))

    def _read_gripper(self) -> float:
        if self.protocol.name == "twin":
            return float(self._status().gripper_width)
        reply = self._request(ReadGripper())
        assert isinstance(reply, GripperWidth)
        return float(reply.width)

    def _clock(self) -> float:
        return time.monotonic() - self._t0

    def _faults(self) -> tuple[str, ...]:
        status = self.last_status
        if status is None or status.fault == ErrorCode.NONE:
            return ()
        return (describe_error(status.fault, status.fault_detail),)

    # ---- extras -------------------------------------------------------------------------------

    def cabinet_status(self) -> CabinetStatus:
        """The cabinet's full STATUS reply (twin protocol)."""
        self._require_connected("cabinet_status")
        return self._status()

    def clear_fault(self) -> None:
        """Clear a latched cabinet fault (after fixing its cause)."""
        self._require_connected("clear_fault")
        self._request(ClearFault())

    @property
    def link(self) -> CabinetLink | None:
        """The open link (its ``stats`` count tries, retries and bytes)."""
        return self._link
