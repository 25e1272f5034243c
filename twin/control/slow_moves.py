"""The serial backend's time on the cabinet's clock: the clock itself (:class:`CabinetClock`) and the moves that
take far longer than planned (:class:`MoveTiming`).

The host waits on the cabinet's clock, not its own: on a real cabinet the two run together, and an emulated
cabinet that runs faster or slower than real time (its time scale, a loaded host) is then waited for by its
own time, so a motion is never taken for blocked because the emulator fell behind the host's clock.

A seized or blocked joint that still crawls to its target (too little travel to trip the cabinet's
following-error monitor) is reached in the end, only far too late; the host flags such a move so that its
timing is not trusted (:attr:`twin.control.serial_backend.SerialController.slow_moves`).
"""

from __future__ import annotations

from dataclasses import dataclass

from twin.control.waypoint_stream import WaypointStream

#: A move is flagged slow when the cabinet was still seen short of its target later than
#: ``SLOW_MOVE_FACTOR x planned + SLOW_MOVE_MARGIN`` [s] after the start, on the cabinet's clock (so an
#: emulator's time scale and host scheduling stalls do not count). The margin covers settling into the
#: reach tolerance; a seized joint that still crawls to its target takes several times its planned duration.
SLOW_MOVE_FACTOR = 2.0
SLOW_MOVE_MARGIN = 0.5
#: The cabinet's uptime in STATUS is uint32 milliseconds: it wraps after this many seconds.
UPTIME_WRAP = 2**32 / 1000.0


class CabinetClock:
    """The cabinet's clock [s] of a session: its STATUS uptime unwrapped (uint32 ms wraps every
    :data:`UPTIME_WRAP` s), counted from ``start`` at the first STATUS seen (a reconnect passes the last
    session's reading, so the clock runs on)."""

    def __init__(self, start: float = 0.0):
        self.start = float(start)
        self._first: float | None = None
        self._last = 0.0
        self._wraps = 0

    def see(self, uptime: float) -> float:
        """Take a STATUS reply's ``uptime`` [s]; returns :attr:`now`."""
        uptime = float(uptime)
        if self._first is None:
            self._first = uptime
        elif uptime < self._last:  # the cabinet's uptime only goes forward: it wrapped
            self._wraps += 1
        self._last = uptime
        return self.now

    @property
    def now(self) -> float:
        """The clock [s] at the last STATUS seen (``start`` before the first)."""
        if self._first is None:
            return self.start
        return self.start + self._last + self._wraps * UPTIME_WRAP - self._first


@dataclass
class MoveTiming:
    """How long the current move is planned to take and when it started, on the cabinet's clock [s].

    Attributes:
        planned: Planned duration [s].
        start: The cabinet's uptime [s] when the move started.
        stream: The move's waypoint stream (its underruns say whether the host fell behind).
        last_short: Cabinet uptime [s] of the last STATUS that found the arm short of its target.
    """

    planned: float
    start: float
    stream: WaypointStream | None = None
    last_short: float | None = None

    def slow_note(self, port: str) -> str | None:
        """The note on a move that reached its target far later than planned (None: in time), for ``port``."""
        if self.last_short is None:
            return None
        # a lower bound of the time it took: the last moment the cabinet still reported it short of the target
        took = (self.last_short - self.start) % UPTIME_WRAP
        if took <= SLOW_MOVE_FACTOR * self.planned + SLOW_MOVE_MARGIN:
            return None
        ratio = f"{took / self.planned:.1f}x" if self.planned > 0 else "far beyond"
        host = ""
        if self.stream is not None and self.stream.underruns:
            host = f"; the waypoint stream ran dry {self.stream.underruns} times (the host fell behind)"
        return (
            f"slow move on {port}: still short of its target {took:.2f} s after the start (cabinet "
            f"clock), {ratio} the planned {self.planned:.2f} s (flagged above {SLOW_MOVE_FACTOR:g} x planned + "
            f"{SLOW_MOVE_MARGIN:g} s){host}: a joint may be dragging (seized or blocked, brake not released) "
            "without tripping the cabinet's following-error monitor; check the arm before trusting its timing"
        )
