"""The pluggable wire-protocol interface behind the serial backend and the emulator.

A protocol turns protocol-independent messages (twin.control.protocol.messages) into bytes and
back, for both sides of the link: the host encodes requests and decodes replies, the cabinet
decodes requests and encodes replies. Receivers are stream decoders: bytes go in as they
arrive, whole valid frames come out, and garbage is skipped (resynchronisation).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

from twin.control.protocol.messages import Reply, Request


@dataclass
class DecoderStats:
    """Counters of a stream decoder.

    Attributes:
        frames: Valid frames delivered.
        discarded_bytes: Bytes skipped while looking for a frame start (garbage, lost sync).
        bad_checksum: Candidate frames rejected by their CRC (or footer, for protocols without CRC).
        bad_length: Candidate frames rejected for an impossible length field.
    """

    frames: int = 0
    discarded_bytes: int = 0
    bad_checksum: int = 0
    bad_length: int = 0


@dataclass(frozen=True)
class WireFrame:
    """One frame as cut from the byte stream, before its payload is interpreted.

    Attributes:
        command: Command byte.
        payload: Payload bytes.
        seq: Sequence number (None for protocols without one).
        version: Protocol version byte of the frame (None for protocols without one).
        raw: The frame's bytes as received.
    """

    command: int
    payload: bytes
    seq: int | None = None
    version: int | None = None
    raw: bytes = field(default=b"", repr=False)


class StreamDecoder(abc.ABC):
    """Cuts frames out of a byte stream. ``feed`` never raises on any input."""

    def __init__(self) -> None:
        self.buffer = bytearray()
        self.stats = DecoderStats()

    def feed(self, data: bytes) -> list[WireFrame]:
        """Add received bytes; return the complete valid frames found, in order."""
        self.buffer += data
        frames = []
        while True:
            frame = self._next_frame()
            if frame is None:
                return frames
            self.stats.frames += 1
            frames.append(frame)

    def drain(self) -> list[WireFrame]:
        """Give up the partial frame at the head of the buffer and recover any whole frames behind it.

        Call when the line has gone quiet: a false start marker in garbage, whose length field
        claims more bytes than ever come, would otherwise hold back the frames that follow it.
        """
        frames = []
        while self.buffer:
            if self._starts_frame():
                self.stats.bad_length += 1  # a frame cut short (lost bytes) or a false start marker
            self._discard(1)
            while (frame := self._next_frame()) is not None:
                self.stats.frames += 1
                frames.append(frame)
        return frames

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect)."""
        self.buffer.clear()

    def _discard(self, n: int) -> None:
        del self.buffer[:n]
        self.stats.discarded_bytes += n

    #: The bytes that begin a frame.
    start_marker: bytes = b""

    def _starts_frame(self) -> bool:
        return bool(self.start_marker) and self.buffer[: len(self.start_marker)] == self.start_marker

    @abc.abstractmethod
    def _next_frame(self) -> WireFrame | None:
        """Remove and return the next valid frame of the buffer, or None when more bytes are needed."""


class WireProtocol(abc.ABC):
    """A host <-> cabinet wire protocol.

    Attributes:
        name: Registry name (the ``--protocol`` flag value).
        sequenced: Frames carry sequence numbers and the cabinet answers a retransmitted request
            from its reply cache instead of executing it twice, so any request may be retried.
        has_heartbeat: The protocol has a heartbeat and the cabinet a watchdog.
    """

    name: str = ""
    sequenced: bool = False
    has_heartbeat: bool = False

    @abc.abstractmethod
    def new_decoder(self) -> StreamDecoder:
        """A fresh stream decoder for this protocol's frames."""

    @abc.abstractmethod
    def supports(self, request: Request) -> bool:
        """Whether this protocol can carry ``request``."""

    # ---- host side ----------------------------------------------------------------------------

    @abc.abstractmethod
    def encode_request(self, request: Request, seq: int = 0) -> bytes:
        """The frame of ``request`` (raises ProtocolError or ConfigError when it cannot be encoded)."""

    @abc.abstractmethod
    def expects_reply(self, request: Request) -> bool:
        """Whether the cabinet answers ``request``."""

    @abc.abstractmethod
    def max_reply_size(self, request: Request) -> int:
        """Largest reply frame to ``request`` [bytes], for timeouts derived from the baud rate."""

    @abc.abstractmethod
    def decode_reply(self, frame: WireFrame, request: Request) -> Reply:
        """The reply carried by ``frame`` to ``request`` (raises ProtocolError when it does not fit)."""

    def reply_matches(self, frame: WireFrame, request: Request, seq: int) -> bool:
        """Whether ``frame`` answers the request sent with ``seq`` (False: a stale or foreign frame)."""
        return True

    # ---- cabinet side -------------------------------------------------------------------------

    @abc.abstractmethod
    def decode_request(self, frame: WireFrame) -> Request:
        """The request carried by ``frame`` (raises ProtocolError when malformed)."""

    @abc.abstractmethod
    def encode_reply(self, reply: Reply, request: Request | None, frame: WireFrame) -> bytes:
        """The reply frame to the request in ``frame`` (b"" when this protocol sends no reply)."""
