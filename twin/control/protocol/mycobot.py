"""Adapter for the Elephant Robotics myCobot serial protocol (as spoken by pymycobot).

Frame: ``FE FE LEN CMD DATA FA`` with LEN = len(DATA) + 2; no checksum, no sequence number.
Angles are int16 big-endian in 0.01 degree; speed is 1..100 (percent of the arm's top speed);
115200 baud. Example: send_angles([0, -45.5, 90, 0, 12.34, 180], 50) ->
``fe fe 0f 22 00 00 ee 3a 23 28 00 00 04 d2 46 50 32 fa``.

The protocol has no ACK for motion commands, no heartbeat and no checksum, so this adapter
never retries a motion command (a lost SEND_ANGLES is seen by reading the angles back) and the
cabinet cannot reject a corrupted command whose footer survived. Mapping of the twin requests:

=================  ==========================================  =====================
twin request       myCobot command                              reply
=================  ==========================================  =====================
Ping               IS_POWER_ON 0x12                             1 byte (1 = powered)
ReadJoints         GET_ANGLES 0x20                              6 x int16 BE 0.01 deg
MoveJoints         SEND_ANGLES 0x22 (6 x int16, speed 1..100)   none
Gripper            SET_GRIPPER_VALUE 0x67 (0..100 open, speed)  none
Stop               STOP 0x29                                    none
ReadStatus         IS_MOVING 0x2B                               1 byte (1 = moving)
ReadGripper        GET_GRIPPER_VALUE 0x65                       1 byte 0..100
=================  ==========================================  =====================
"""

from __future__ import annotations

import enum
import math
import struct

from twin.control.protocol.base import StreamDecoder, WireFrame, WireProtocol
from twin.control.protocol.messages import (
    Ack,
    CabinetState,
    CabinetStatus,
    Gripper,
    GripperWidth,
    Joints,
    MoveJoints,
    Nak,
    Ping,
    ReadGripper,
    ReadJoints,
    ReadStatus,
    Reply,
    Request,
    Stop,
    VersionInfo,
)
from twin.errors import ConfigError, ProtocolError

HEADER = b"\xfe\xfe"
FOOTER = 0xFA
MAX_LEN = 64
N_JOINTS = 6
#: Joint speed [rad/s] at myCobot speed 100 (the firmware's top joint speed, about 160 deg/s on a myCobot 280).
DEFAULT_FULL_SPEED = math.radians(160.0)
#: Finger opening [m] at gripper value 100 (fully open).
DEFAULT_GRIPPER_OPENING = 0.09
#: Speed byte of gripper commands (1..100).
GRIPPER_SPEED = 50


class Command(enum.IntEnum):
    """myCobot command bytes used by the adapter (pymycobot ProtocolCode values)."""

    IS_POWER_ON = 0x12
    GET_ANGLES = 0x20
    SEND_ANGLES = 0x22
    STOP = 0x29
    IS_MOVING = 0x2B
    GET_GRIPPER_VALUE = 0x65
    SET_GRIPPER_VALUE = 0x67


def encode_frame(command: int, data: bytes = b"") -> bytes:
    """``FE FE LEN CMD DATA FA``."""
    return HEADER + bytes([len(data) + 2, command]) + data + bytes([FOOTER])


def angles_to_data(degrees: list[float] | tuple[float, ...]) -> bytes:
    """Angles [deg] as int16 big-endian in 0.01 degree."""
    out = bytearray()
    for i, a in enumerate(degrees):
        if not math.isfinite(a) or not -327.67 <= a <= 327.67:
            raise ConfigError(f"joint {i} angle {a} deg does not fit the myCobot field (-327.67 .. 327.67 deg)")
        out += struct.pack(">h", round(a * 100))
    return bytes(out)


class MyCobotFrameDecoder(StreamDecoder):
    """Finds FE FE, checks LEN and the FA footer; on failure drops one byte and rescans."""

    start_marker = HEADER

    def _next_frame(self) -> WireFrame | None:
        buf = self.buffer
        while True:
            start = buf.find(HEADER)
            if start < 0:
                keep = 1 if buf[-1:] == HEADER[:1] else 0
                self._discard(len(buf) - keep)
                return None
            if start:
                self._discard(start)
            if len(buf) < 4:
                return None
            length = buf[2]
            if not 2 <= length <= MAX_LEN:
                self.stats.bad_length += 1
                self._discard(1)
                continue
            total = 3 + length
            if len(buf) < total:
                return None
            if buf[total - 1] != FOOTER:
                self.stats.bad_checksum += 1
                self._discard(1)
                continue
            raw = bytes(buf[:total])
            del buf[:total]
            return WireFrame(raw[3], raw[4 : total - 1], raw=raw)


class MyCobotProtocol(WireProtocol):
    """The myCobot serial protocol.

    Args:
        full_speed: Joint speed [rad/s] that speed byte 100 stands for.
        gripper_opening: Finger opening [m] that gripper value 100 stands for.
    """

    name = "mycobot"
    sequenced = False
    has_heartbeat = False

    def __init__(self, full_speed: float = DEFAULT_FULL_SPEED, gripper_opening: float = DEFAULT_GRIPPER_OPENING):
        if not full_speed > 0 or not gripper_opening > 0:
            raise ConfigError(f"full_speed and gripper_opening must be > 0, got {full_speed}, {gripper_opening}")
        self.full_speed = full_speed
        self.gripper_opening = gripper_opening

    def new_decoder(self) -> MyCobotFrameDecoder:
        return MyCobotFrameDecoder()

    def supports(self, request: Request) -> bool:
        return isinstance(request, (Ping, ReadJoints, MoveJoints, Gripper, Stop, ReadStatus, ReadGripper))

    # ---- host side ----------------------------------------------------------------------------

    def speed_byte(self, speed: float) -> int:
        """myCobot speed 1..100 for a joint speed [rad/s] (rounded, clamped to the range)."""
        return int(min(100, max(1, round(speed / self.full_speed * 100))))

    def encode_request(self, request: Request, seq: int = 0) -> bytes:
        if isinstance(request, MoveJoints):
            if len(request.q) != N_JOINTS:
                raise ConfigError(f"myCobot takes {N_JOINTS} joint angles, got {len(request.q)}")
            if not request.speed > 0:
                raise ConfigError(f"joint speed must be > 0 rad/s, got {request.speed}")
            data = angles_to_data([math.degrees(a) for a in request.q]) + bytes([self.speed_byte(request.speed)])
            return encode_frame(Command.SEND_ANGLES, data)
        if isinstance(request, Gripper):
            value = round(request.width / self.gripper_opening * 100)
            if not 0 <= value <= 100:
                raise ConfigError(
                    f"gripper opening {request.width} m is outside the myCobot range 0 .. {self.gripper_opening} m"
                )
            return encode_frame(Command.SET_GRIPPER_VALUE, bytes([value, GRIPPER_SPEED]))
        simple = {Ping: Command.IS_POWER_ON, ReadJoints: Command.GET_ANGLES, Stop: Command.STOP}
        simple[ReadStatus] = Command.IS_MOVING
        simple[ReadGripper] = Command.GET_GRIPPER_VALUE
        command = simple.get(type(request))
        if command is None:
            raise ProtocolError(
                f"the myCobot protocol has no command for {type(request).__name__}; "
                "it supports ping, read joints, move joints, gripper, stop and status"
            )
        return encode_frame(command)

    def expects_reply(self, request: Request) -> bool:
        return isinstance(request, (Ping, ReadJoints, ReadStatus, ReadGripper))

    def max_reply_size(self, request: Request) -> int:
        return 5 + 2 * N_JOINTS if isinstance(request, ReadJoints) else 6

    def _command_of(self, request: Request) -> int:
        commands = {Ping: Command.IS_POWER_ON, ReadJoints: Command.GET_ANGLES, ReadStatus: Command.IS_MOVING}
        commands[ReadGripper] = Command.GET_GRIPPER_VALUE
        return commands.get(type(request), -1)

    def reply_matches(self, frame: WireFrame, request: Request, seq: int) -> bool:
        return frame.command == self._command_of(request)

    def decode_reply(self, frame: WireFrame, request: Request) -> Reply:
        p = frame.payload
        if isinstance(request, ReadJoints) and len(p) == 2 * N_JOINTS:
            return Joints(tuple(math.radians(v / 100.0) for v in struct.unpack(f">{N_JOINTS}h", p)))
        if isinstance(request, Ping) and len(p) == 1:
            return VersionInfo(0, (0, 0), N_JOINTS, 0.0, "myCobot" + (" (powered)" if p[0] == 1 else " (power off)"))
        if isinstance(request, ReadGripper) and len(p) == 1:
            return GripperWidth(min(p[0], 100) / 100.0 * self.gripper_opening)
        if isinstance(request, ReadStatus) and len(p) == 1:
            return CabinetStatus(CabinetState.MOVING if p[0] == 1 else CabinetState.IDLE)
        raise ProtocolError(
            f"myCobot reply 0x{frame.command:02x} to {type(request).__name__} has an unexpected payload "
            f"({len(p)} bytes: {p.hex(' ')})"
        )

    # ---- cabinet side -------------------------------------------------------------------------

    def decode_request(self, frame: WireFrame) -> Request | Nak:
        p = frame.payload
        if frame.command == Command.SEND_ANGLES and len(p) == 2 * N_JOINTS + 1:
            q = tuple(math.radians(v / 100.0) for v in struct.unpack(f">{N_JOINTS}h", p[:-1]))
            speed = p[-1]
            if not 1 <= speed <= 100:
                return Nak(0x04, 0)
            return MoveJoints(q, speed / 100.0 * self.full_speed)
        if frame.command == Command.SET_GRIPPER_VALUE and len(p) >= 1 and p[0] <= 100:
            # force is not part of the myCobot command: the gripper keeps its configured force
            return Gripper(p[0] / 100.0 * self.gripper_opening, float("nan"))
        simple = {
            Command.IS_POWER_ON: Ping,
            Command.GET_ANGLES: ReadJoints,
            Command.STOP: Stop,
            Command.IS_MOVING: ReadStatus,
            Command.GET_GRIPPER_VALUE: ReadGripper,
        }
        if frame.command in simple and not p:
            return simple[Command(frame.command)]()
        return Nak(0x02, frame.command)

    def encode_reply(self, reply: Reply, request: Request | None, frame: WireFrame) -> bytes:
        if isinstance(reply, Joints):
            return encode_frame(Command.GET_ANGLES, angles_to_data([math.degrees(a) for a in reply.q]))
        if isinstance(reply, VersionInfo):
            return encode_frame(Command.IS_POWER_ON, b"\x01")
        if isinstance(reply, CabinetStatus):
            return encode_frame(Command.IS_MOVING, bytes([0 if reply.at_rest else 1]))
        if isinstance(reply, GripperWidth):
            value = round(min(max(reply.width / self.gripper_opening, 0.0), 1.0) * 100)
            return encode_frame(Command.GET_GRIPPER_VALUE, bytes([value]))
        if isinstance(reply, (Ack, Nak)):
            return b""  # myCobot firmware answers no motion command and ignores bad ones
        return b""
