"""Wire protocols between the host and a controller cabinet, behind one interface.

``get_protocol("twin")`` is the twin cabinet protocol (docs/PROTOCOL.md); ``get_protocol("mycobot")``
is the Elephant Robotics myCobot serial protocol. Both turn the messages of
:mod:`twin.control.protocol.messages` into frames and back.
"""

from __future__ import annotations

from twin.control.protocol.base import DecoderStats, StreamDecoder, WireFrame, WireProtocol
from twin.control.protocol.crc import crc16_modbus
from twin.control.protocol.mycobot import MyCobotProtocol
from twin.control.protocol.twin_cabinet import TwinCabinetProtocol
from twin.errors import ConfigError

#: Protocol name -> class (the ``--protocol`` choices).
PROTOCOLS: dict[str, type[WireProtocol]] = {"twin": TwinCabinetProtocol, "mycobot": MyCobotProtocol}


def register_protocol(name: str, cls: type[WireProtocol]) -> None:
    """Make another protocol available to the serial backend and the emulator as ``name``."""
    if not (isinstance(cls, type) and issubclass(cls, WireProtocol)):
        raise ConfigError(f"a protocol must be a WireProtocol subclass, got {cls!r}")
    PROTOCOLS[name] = cls


def get_protocol(name: str) -> WireProtocol:
    """A protocol instance by registry name (raises ConfigError listing the choices)."""
    try:
        return PROTOCOLS[name]()
    except KeyError:
        raise ConfigError(f"unknown protocol {name!r}; choose one of: {', '.join(sorted(PROTOCOLS))}") from None


__all__ = [
    "PROTOCOLS",
    "DecoderStats",
    "MyCobotProtocol",
    "StreamDecoder",
    "TwinCabinetProtocol",
    "WireFrame",
    "WireProtocol",
    "crc16_modbus",
    "get_protocol",
    "register_protocol",
]
