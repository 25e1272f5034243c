"""The cabinet emulator: a virtual cabinet on a wire link, a socket or a pty, that moves the MuJoCo arm.

The cabinet side of the link, backed by the simulated cell (twin.sim.cell.SimCell): serial commands
move the simulated arm, so the serial backend can be tested end to end in CI and the twin can mirror a
real run. The firmware, protocol-independent, is twin.control.cabinet.VirtualCabinet (state machine,
setpoint interpolator, the cabinet's limits, following-error monitor, physics stepping);
:class:`CabinetEmulator` is the link around it: a ``socket://127.0.0.1:PORT`` listener or a pty, a stream
decoder that resynchronises after garbage, the reply cache that answers a retransmitted request (same
sequence number) without executing it again, the heartbeat watchdog (the arm stops when the host goes
silent), optional pacing at a baud rate, and fault injection (:class:`Fault`).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from twin.control.cabinet import CabinetConfig, VirtualCabinet
from twin.control.protocol import WireFrame, WireProtocol, get_protocol
from twin.control.protocol.faults import Fault, FaultKind, damage, parse_fault
from twin.control.protocol.messages import MOTION_REQUESTS, CabinetState, ErrorCode, Nak, Reply, Request
from twin.control.protocol.transports import CONNECTED, PtyTransport, SocketTransport
from twin.errors import ConfigError
from twin.seeds import rng_for
from twin.sim.cell import SimCell

__all__ = [
    "CabinetConfig",
    "CabinetEmulator",
    "EmulatorStats",
    "ExecutedCommand",
    "Fault",
    "FaultKind",
    "VirtualCabinet",
    "parse_fault",
]

#: Line silence [s] after which a partial frame in the receiver is given up (resynchronisation).
QUIET_RESYNC = 0.02
#: Bits per byte on the wire (8N1: start + 8 data + stop).
BITS_PER_BYTE = 10


@dataclass(frozen=True)
class ExecutedCommand:
    """A motion command the cabinet executed: its sequence number, the request and the cabinet time [s]."""

    seq: int | None
    request: Request
    time: float


@dataclass
class EmulatorStats:
    """Counters of one emulator run."""

    requests: int = 0
    replies: int = 0
    retransmissions: int = 0
    naks: int = 0
    faults_injected: dict[str, int] = field(default_factory=dict)
    watchdog_trips: int = 0
    sessions: int = 0
    #: With ``wait_for_host``: times the cabinet's clock stood for an unfed trajectory, and the wall time [s]
    #: it stood (the host could not stream at the time scale asked).
    waits_for_host: int = 0
    waited_for_host: float = 0.0


class CabinetEmulator:
    """The virtual cabinet on a link, run in a background thread. Use as a context manager.

    Args:
        sim: The simulated cell to drive (a fresh SimCell.build([]) when None).
        protocol: A registered protocol name (twin.control.protocol.PROTOCOLS: "twin", "mycobot", ...).
        transport: "socket" (``socket://127.0.0.1:PORT``) or "pty".
        port: TCP port for "socket" (0 = any free one).
        faults: Faults to inject.
        config: Cabinet settings.
        time_scale: Cabinet time per wall-clock time (> 1 runs the physics faster than real time).
        baudrate: Pace the bytes as a UART at this rate would (None: as fast as the link goes).
        seed: Seed of the fault generator (twin.seeds: its root stream, or the stream a SeedSequence names);
            None: fresh entropy, so faults with a rate strike differently on every run.
        session_log: Optional twin.control.session_log.SessionLog that records the wire traffic.
        wait_for_host: While a trajectory has run out of waypoints before its END, let the cabinet's clock
            (and its physics) stand until the host sends more, instead of holding the arm on a running
            clock as a real cabinet does. For an emulator run faster than real time as a stand-in for a
            real-time cabinet, which a host keeps fed with 1.5 s of motion to spare: a host that cannot
            stream at ``time_scale`` x real time (a loaded machine) then costs wall time, not the motion.
            Counted in ``stats.waits_for_host`` / ``stats.waited_for_host``.
    """

    def __init__(
        self,
        sim: SimCell | None = None,
        *,
        protocol: str = "twin",
        transport: str = "socket",
        port: int = 0,
        faults: Sequence[Fault] = (),
        config: CabinetConfig | None = None,
        time_scale: float = 1.0,
        baudrate: int | None = None,
        seed: int | np.random.SeedSequence | None = None,
        session_log: object | None = None,
        wait_for_host: bool = False,
    ):
        if transport not in ("socket", "pty"):
            raise ConfigError(f"unknown emulator transport {transport!r}; choose 'socket' or 'pty'")
        if not 0 < time_scale < math.inf:
            raise ConfigError(f"time_scale must be a finite number > 0, got {time_scale}")
        if baudrate is not None and baudrate <= 0:
            raise ConfigError(f"baudrate must be > 0, got {baudrate}")
        if not 0 <= port <= 65535:
            raise ConfigError(f"TCP port must be 0 (any free one) .. 65535, got {port}")
        if isinstance(seed, (int, np.integer)) and not 0 <= seed < 2**32:
            raise ConfigError(f"seed must be >= 0 and < 2**32, got {seed}")
        self.protocol: WireProtocol = get_protocol(protocol)
        self.sim = sim if sim is not None else SimCell.build([])
        cfg = config or CabinetConfig()
        if not self.protocol.has_heartbeat:
            cfg = dataclasses.replace(cfg, watchdog_timeout=0.0)
        self.cabinet = VirtualCabinet(self.sim, cfg)
        self.faults = tuple(faults)
        self.time_scale = time_scale
        self.byte_time = BITS_PER_BYTE / baudrate if baudrate else 0.0
        self.rng = rng_for(seed)
        self.session_log = session_log
        self.wait_for_host = bool(wait_for_host)
        self._pace = (0.0, 0.0)  # (wall, cabinet) time [s] the cabinet's clock is paced from
        self._stood_since: float | None = None  # wall time [s] the clock began to stand for the host
        self.transport = SocketTransport("127.0.0.1", port) if transport == "socket" else PtyTransport()
        self.url = self.transport.url
        self.stats = EmulatorStats()
        self.executed: list[ExecutedCommand] = []
        self.lock = threading.RLock()
        self._decoder = self.protocol.new_decoder()
        self._outbox: list[tuple[float, bytes]] = []
        self._inbox: list[tuple[float, WireFrame]] = []
        self._last_request: tuple[bytes, bytes] | None = None
        self._last_heard = 0.0
        self._session_open = False
        self._line_free_at = 0.0
        self._request_chunks = 0
        self._quiet_since = 0.0
        self._reply_frames = 0
        self._pending_disconnect = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    # ---- lifecycle ----------------------------------------------------------------------------

    def start(self) -> CabinetEmulator:
        """Start serving in a daemon thread; returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="twin-emulator", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close the link (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.transport.close()

    def __enter__(self) -> CabinetEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve_forever(self, duration: float | None = None) -> None:
        """Serve in the calling thread until ``duration`` [s] passes (forever when None) or close()."""
        self.start()
        deadline = None if duration is None else time.monotonic() + duration
        while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
            if self._error is not None:
                raise self._error
            time.sleep(0.05)

    @property
    def error(self) -> BaseException | None:
        """An exception that ended the emulator thread, if any."""
        return self._error

    def snapshot(self) -> dict:
        """Arm joints [rad], setpoint, gripper opening [m], state, fault and cabinet time [s] (thread safe)."""
        with self.lock:
            c = self.cabinet
            return {
                "q": self.sim.arm_qpos,
                "q_setpoint": c.q_sp.copy(),
                "gripper_width": c.gripper_width(),
                "state": CabinetState(c.state).name,
                "fault": ErrorCode(c.fault).name,
                "fault_detail": c.fault_detail,
                "time": float(self.sim.data.time),
                "moving": c.trajectory_active,
            }

    # ---- the loop -----------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._pace = (time.monotonic(), float(self.sim.data.time))
            while not self._stop.is_set():
                now = time.monotonic()
                due = [t for t, _ in self._outbox] + [t for t, _ in self._inbox]
                wait = min([0.002] + [t - now for t in due])
                data = self.transport.read(wait)
                while self.transport.events:
                    self._on_link_event(self.transport.events.pop(0))
                if data:
                    self._receive(data, time.monotonic())
                    self._quiet_since = time.monotonic()
                elif self._decoder.buffer and time.monotonic() - self._quiet_since > QUIET_RESYNC:
                    self._queue_frames(self._decoder.drain(), time.monotonic())
                now = time.monotonic()
                with self.lock:
                    self._process_inbox(now)
                    self._flush_outbox(now)
                    self._advance(now)
                    self._watchdog(now)
        except BaseException as exc:  # surfaced by serve_forever / error; a test sees it
            self._error = exc
            raise

    def _on_link_event(self, event: str) -> None:
        """A host connected (fresh session) or went away (stop a moving arm, latch HOST_DISCONNECTED)."""
        with self.lock:
            self._decoder.reset()
            self._last_request = None
            self._outbox.clear()
            self._inbox.clear()
            if event == CONNECTED:
                self.stats.sessions += 1
                self._session_open = True
                self._last_heard = time.monotonic()
                return
            self._session_open = False
            if self.cabinet.trajectory_active and self.cabinet.fault == ErrorCode.NONE:
                self.cabinet.trip(ErrorCode.HOST_DISCONNECTED)

    def _receive(self, data: bytes, now: float) -> None:
        self._request_chunks += 1
        for fault in self.faults:
            if fault.direction == "request" and fault.hits(self._request_chunks, self.rng):
                data = self._damage(fault, data)
        if self.session_log is not None:
            self.session_log.wire("host->cabinet", data)  # type: ignore[attr-defined]
        self._queue_frames(self._decoder.feed(data), now)

    def _queue_frames(self, frames: list[WireFrame], now: float) -> None:
        for frame in frames:
            # the frame's last byte arrives len * byte_time after the chunk started on the wire
            self._inbox.append((now + len(frame.raw) * self.byte_time, frame))

    def _process_inbox(self, now: float) -> None:
        while self._inbox and self._inbox[0][0] <= now:
            _, frame = self._inbox.pop(0)
            self._last_heard = now
            self._session_open = True
            self.stats.requests += 1
            cached = self._last_request
            if self.protocol.sequenced and cached is not None and cached[0] == frame.raw:
                self.stats.retransmissions += 1
                self._send(cached[1], now)
                continue
            request = self.protocol.decode_request(frame)
            if isinstance(request, Nak):
                reply: Reply = request
                request_obj = None
            else:
                request_obj = request
                reply = self.cabinet.handle(request)
                if isinstance(request, MOTION_REQUESTS) and not isinstance(reply, Nak):
                    self.executed.append(ExecutedCommand(frame.seq, request, float(self.sim.data.time)))
            if isinstance(reply, Nak):
                self.stats.naks += 1
            out = self.protocol.encode_reply(reply, request_obj, frame)
            if self.protocol.sequenced:
                self._last_request = (frame.raw, out)
            if out:
                self._send(out, now)

    def _send(self, frame: bytes, now: float) -> None:
        """Queue a reply frame through the reply-side faults and the baud pacing."""
        self._reply_frames += 1
        n = self._reply_frames
        pieces = [frame]
        delay = 0.0
        for fault in self.faults:
            if fault.direction != "reply" or fault.kind in (FaultKind.STUCK_JOINT, FaultKind.DISCONNECT):
                continue
            if fault.kind is FaultKind.WRONG_BAUD or fault.hits(n, self.rng):
                if fault.kind is FaultKind.MISSING_REPLY:
                    self._count(fault.kind)
                    return
                if fault.kind is FaultKind.DELAY:
                    self._count(fault.kind)
                    delay += fault.delay
                elif fault.kind is FaultKind.SPLIT_WRITES:
                    self._count(fault.kind)
                    whole = b"".join(pieces)
                    cuts = sorted(set(int(c) for c in self.rng.integers(1, max(2, len(whole)), size=3)))
                    pieces = [whole[a:b] for a, b in zip([0, *cuts], [*cuts, len(whole)], strict=True) if whole[a:b]]
                else:
                    pieces = [self._damage(fault, b"".join(pieces))]
        start = max(now + delay, self._line_free_at)
        for i, piece in enumerate(pieces):
            done = start + len(piece) * self.byte_time + i * 0.002
            self._outbox.append((done, piece))
            start = done
        self._line_free_at = start
        self._outbox.sort(key=lambda item: item[0])

    def _damage(self, fault: Fault, data: bytes) -> bytes:
        self._count(fault.kind)
        return damage(fault.kind, data, self.rng)

    def _count(self, kind: FaultKind) -> None:
        self.stats.faults_injected[kind.value] = self.stats.faults_injected.get(kind.value, 0) + 1

    def _flush_outbox(self, now: float) -> None:
        while self._outbox and self._outbox[0][0] <= now:
            _, data = self._outbox.pop(0)
            self.transport.write(data)
            self.stats.replies += 1
            if self.session_log is not None:
                self.session_log.wire("cabinet->host", data)  # type: ignore[attr-defined]

    def _advance(self, now: float) -> None:
        """Step the cabinet to where its clock should be at wall time ``now`` [s] (at most 500 steps a turn)."""
        if self._stood_since is not None:
            if self.cabinet.waiting_for_waypoints:
                return
            self.stats.waited_for_host += now - self._stood_since
            self._stood_since = None
            self._pace = (now, float(self.sim.data.time))  # pace on from here: the time it stood is not made up
        wall0, sim0 = self._pace
        target = sim0 + (now - wall0) * self.time_scale
        n = int((target - self.sim.data.time) / self.cabinet.dt)
        if n <= 0:
            return
        n = min(n, 500)  # never spiral: a slow machine just runs the cabinet slower than asked
        for _ in range(n):
            if self.wait_for_host and self.cabinet.waiting_for_waypoints:
                self.stats.waits_for_host += 1
                self._stood_since = now
                return
            self._motion_faults()
            self.cabinet.step()

    def _motion_faults(self) -> None:
        c = self.cabinet
        for fault in self.faults:
            if c.motion_time < fault.after or not c.trajectory_active:
                continue
            if fault.kind is FaultKind.STUCK_JOINT and c.stuck_joint < 0:
                self._count(fault.kind)
                c.block_joint(fault.joint)
            elif fault.kind is FaultKind.DISCONNECT and not self._pending_disconnect:
                self._pending_disconnect = True
                self._count(fault.kind)
                self.transport.drop_client()
                while self.transport.events:  # at once: the arm must not run on for a loop turn
                    self._on_link_event(self.transport.events.pop(0))

    def _watchdog(self, now: float) -> None:
        timeout = self.cabinet.config.watchdog_timeout
        c = self.cabinet
        if timeout <= 0 or not self._session_open or c.fault != ErrorCode.NONE:
            return
        if c.trajectory_active and now - self._last_heard > timeout:
            self.stats.watchdog_trips += 1
            c.trip(ErrorCode.WATCHDOG)
