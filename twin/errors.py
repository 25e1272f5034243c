"""The exceptions of twin. Every message says what was wrong and what would be valid."""

from __future__ import annotations


class TwinError(Exception):
    """Base class of every error twin raises on purpose; the CLI turns it into exit status 2."""


class AssetError(TwinError):
    """A model file is missing, unreadable or does not compile."""


class ConfigError(TwinError):
    """A setting or argument has an invalid value."""


class SceneError(TwinError):
    """A scene cannot be built as asked (unknown class, too many parts, placement failed)."""


class OutputError(TwinError):
    """An output file or folder cannot be written."""


class MotionError(TwinError):
    """A motion command cannot be carried out (base of the controller errors)."""


class SafetyLimitError(MotionError):
    """A command violates a safety limit; the arm did not move.

    Attributes:
        quantity: What was out of range ("joint 2 position [rad]", "gripper force [N]", ...).
        value: The offending value.
        allowed: The allowed range (low, high) of that quantity.
    """

    def __init__(self, quantity: str, value: object, allowed: tuple[float, float], detail: str = ""):
        self.quantity = quantity
        self.value = value
        self.allowed = allowed
        low, high = allowed
        extra = f"; {detail}" if detail else ""
        super().__init__(f"{quantity} = {value} is outside the allowed range [{low:g}, {high:g}]{extra}")


class NotConnectedError(MotionError):
    """A controller command was given while the controller is not connected."""


class UnreachableError(MotionError):
    """A TCP target cannot be reached by the arm (the message says how close the IK got and why)."""


class CalibrationError(TwinError):
    """Calibration data are insufficient or degenerate, or a calibration file does not fit the cell."""


class ProtocolError(TwinError):
    """Bytes on the wire do not form a valid frame of the expected protocol (or version)."""


class SerialLinkError(MotionError):
    """The serial link to a controller cabinet failed: port missing, permission, busy, no reply, disconnected."""


class CabinetFaultError(MotionError):
    """The controller cabinet refused a command or reported a fault (joint limit, stuck joint, watchdog)."""


class CheckpointError(TwinError):
    """A detector checkpoint is missing, corrupt, or does not fit the data (class count, names)."""


class CameraError(TwinError):
    """The camera returned no frame, an empty frame, or a frame of another size than it announced."""
