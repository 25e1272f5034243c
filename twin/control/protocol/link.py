"""The host end of a cabinet link: one request/response at a time, with timeouts and retries.

Timeouts come from the baud rate: a try waits for the request's and the longest reply's
transmission time (10 bits per byte, 8N1) plus a fixed allowance for the cabinet's processing and
the USB-serial adapter's latency timer (16 ms by default on FTDI chips). A lost or corrupt reply
is retried with the same sequence number, which a sequenced cabinet answers from its reply cache
without executing the command twice. A protocol without sequence numbers (myCobot) never retries
a motion command.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

from twin.control.protocol.base import WireProtocol
from twin.control.protocol.messages import MOTION_REQUESTS, Nak, Reply, Request
from twin.errors import CabinetFaultError, ConfigError, ProtocolError, SerialLinkError

#: Bits on the wire per byte (start + 8 data + stop).
BITS_PER_BYTE = 10


@dataclass
class LinkStats:
    """Counters of a link: requests, tries, replies, retries, frames dropped, bytes sent/received."""

    requests: int = 0
    tries: int = 0
    replies: int = 0
    retries: int = 0
    stale_frames: int = 0
    bytes_out: int = 0
    bytes_in: int = 0


def transmission_time(n_bytes: int, baudrate: int) -> float:
    """Time [s] that ``n_bytes`` take on a UART at ``baudrate`` (8N1)."""
    return n_bytes * BITS_PER_BYTE / baudrate


class CabinetLink:
    """Request/response over an open pyserial port.

    Args:
        port: An open pyserial port (``serial.serial_for_url(...)``).
        protocol: The wire protocol.
        baudrate: Baud rate the timeouts are derived from [bit/s].
        retries: Extra tries after a lost or corrupt reply.
        allowance: Time [s] added to each try for cabinet processing and adapter latency.
        session_log: Optional recorder with a ``wire(direction, data)`` method.
        name: Port name used in messages.
    """

    def __init__(
        self,
        port: Any,
        protocol: WireProtocol,
        *,
        baudrate: int = 115200,
        retries: int = 3,
        allowance: float = 0.04,
        session_log: Any | None = None,
        name: str = "",
    ):
        if baudrate <= 0 or retries < 0 or allowance < 0:
            raise ConfigError(
                f"baudrate > 0, retries >= 0, allowance >= 0 expected; got {baudrate}, {retries}, {allowance}"
            )
        self.port = port
        self.protocol = protocol
        self.baudrate = baudrate
        self.retries = retries
        self.allowance = allowance
        self.session_log = session_log
        self.name = name or getattr(port, "name", "") or "the serial port"
        self.decoder = protocol.new_decoder()
        self.lock = threading.Lock()
        self.stats = LinkStats()
        self._seq = 0
        self._timeout_set: float | None = None

    def timeout_for(self, request: Request, frame_size: int) -> float:
        """Reply timeout [s] of one try of ``request`` (encoded size ``frame_size`` bytes)."""
        wire = transmission_time(frame_size + self.protocol.max_reply_size(request), self.baudrate)
        return wire + self.allowance

    def request(self, request: Request) -> Reply:
        """Send ``request`` and return the cabinet's reply (NO_REPLY when the protocol sends none).

        Raises:
            SerialLinkError: No valid reply after every try, or the port failed (disconnected).
            CabinetFaultError: The cabinet refused the command (NAK), with its error code explained.
            ProtocolError: A reply with a valid checksum but an impossible layout or another version.
        """
        with self.lock:
            return self._request(request)

    def _request(self, request: Request) -> Reply:
        if not self.protocol.supports(request):
            raise ProtocolError(f"the {self.protocol.name} protocol cannot carry {type(request).__name__}")
        self._seq = (self._seq + 1) & 0xFF
        seq = self._seq
        frame = self.protocol.encode_request(request, seq)
        self.stats.requests += 1
        if not self.protocol.expects_reply(request):
            self._write(frame, request)
            return _NO_REPLY
        may_retry = self.protocol.sequenced or not isinstance(request, MOTION_REQUESTS)
        tries = 1 + (self.retries if may_retry else 0)
        timeout = self.timeout_for(request, len(frame))
        received = 0
        corrupt_before = self.decoder.stats.bad_checksum + self.decoder.stats.bad_length
        discarded_before = self.decoder.stats.discarded_bytes
        for attempt in range(tries):
            if attempt:
                self.stats.retries += 1
            self.stats.tries += 1
            self._write(frame, request)
            deadline = time.monotonic() + timeout
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                data = self._read_some(remaining, request)
                received += len(data)
                frames = self.decoder.feed(data)
                if not data and self.decoder.buffer:
                    frames += self.decoder.drain()  # the line went quiet on a partial frame
                for reply_frame in frames:
                    if not self.protocol.reply_matches(reply_frame, request, seq):
                        self.stats.stale_frames += 1
                        continue
                    reply = self.protocol.decode_reply(reply_frame, request)
                    self.stats.replies += 1
                    if isinstance(reply, Nak):
                        raise CabinetFaultError(f"the cabinet refused {type(request).__name__}: {reply.describe()}")
                    return reply
        corrupt = self.decoder.stats.bad_checksum + self.decoder.stats.bad_length - corrupt_before
        garbage = self.decoder.stats.discarded_bytes - discarded_before
        if received == 0:
            hint = "nothing came back: is the cabinet powered and connected, and is this the right port?"
        else:
            hint = (
                f"{received} bytes came back but no valid reply ({corrupt} corrupt frames, {garbage} bytes of "
                f"garbage): check the baud rate ({self.baudrate}) and the protocol ({self.protocol.name})"
            )
        raise SerialLinkError(
            f"no reply from the cabinet on {self.name} to {type(request).__name__} after {tries} "
            f"{'try' if tries == 1 else 'tries'} of {timeout * 1000:.0f} ms; {hint}"
        )

    def _write(self, frame: bytes, request: Request) -> None:
        try:
            self.port.write(frame)
            self.port.flush()
        except Exception as exc:  # pyserial raises SerialException / OSError / socket errors
            raise self._lost(exc, request) from None
        self.stats.bytes_out += len(frame)
        if self.session_log is not None:
            self.session_log.wire("host->cabinet", frame)

    def _read_some(self, timeout: float, request: Request) -> bytes:
        """Bytes that arrive within ``timeout`` [s]: waits for the first, then takes what is buffered."""
        port = self.port
        try:
            if self._timeout_set is None or abs(self._timeout_set - timeout) > 0.002:
                port.timeout = timeout
                self._timeout_set = timeout
            data = bytearray(port.read(1))
            while data:
                n = port.in_waiting
                if not n:
                    break
                data += port.read(n)
        except Exception as exc:
            raise self._lost(exc, request) from None
        if data:
            self.stats.bytes_in += len(data)
            if self.session_log is not None:
                self.session_log.wire("cabinet->host", bytes(data))
        return bytes(data)

    def _lost(self, exc: Exception, request: Request) -> SerialLinkError:
        return SerialLinkError(
            f"lost the connection to the cabinet on {self.name} during {type(request).__name__} ({exc}); "
            "check the cable or USB adapter (unplugged?). The cabinet stops the arm when the host goes silent; "
            "reconnect and read its status before moving again"
        )


class _NoReply:
    """Marker reply of a request the protocol does not answer."""

    def __repr__(self) -> str:
        return "NO_REPLY"


_NO_REPLY: Any = _NoReply()
NO_REPLY = _NO_REPLY
