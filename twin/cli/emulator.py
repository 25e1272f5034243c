"""``twin emulator``: run the virtual control cabinet on a socket:// address or a pty."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from twin.cli.args import int_at_least, random_seed, whole_number
from twin.errors import ConfigError

#: Longest watchdog timeout [s]: PING reports it as uint16 milliseconds (twin.control.emulator.MAX_WATCHDOG_TIMEOUT).
_MAX_WATCHDOG = 65.535


def _seconds(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def _watchdog(text: str) -> float:
    """0 (off) or a timeout in 0.001 .. 65.535 s (the PING field is uint16 ms)."""
    what = f"0 (off) or a number of seconds in 0.001 .. {_MAX_WATCHDOG}"
    value = _seconds(text, what)
    if not (value == 0 or 1e-3 <= value <= _MAX_WATCHDOG):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def _positive_number(text: str) -> float:
    """A finite number > 0 (a duration [s], a time scale)."""
    value = _seconds(text, "a finite number > 0")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _port(text: str) -> int:
    """A TCP port 0 .. 65535 (0: any free one)."""
    value = whole_number(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 0 (any free one) .. 65535, got {value}")
    return value


def _fault(text: str):  # noqa: ANN202 - argparse type
    from twin.control.protocol.faults import parse_fault

    try:
        return parse_fault(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``emulator`` subcommand."""
    from twin.control.backends import PROTOCOLS  # the registry's names (light: keeps `twin --help` fast)

    p = subparsers.add_parser(
        "emulator",
        help="a virtual controller cabinet on a socket or pty, for the serial backend",
        description="Serve the simulated arm as a control cabinet: the serial backend (or any program speaking "
        "the protocol) connects to the printed address (socket://127.0.0.1:PORT for pyserial, or a /dev/pts path) "
        "and moves the MuJoCo arm. Faults can be injected: KIND[:key=value,...] with kinds drop-bytes, garbage, "
        "corrupt-crc, delay, missing-reply, split-writes, disconnect, stuck-joint, wrong-baud and keys rate, "
        "frames (1+2+...), direction (reply|request), delay, joint, after.",
    )
    p.add_argument("--protocol", choices=tuple(PROTOCOLS), default="twin", help="wire protocol (default twin)")
    p.add_argument("--transport", choices=("socket", "pty"), default="socket", help="link (default socket)")
    p.add_argument("--port", type=_port, default=0, help="TCP port on 127.0.0.1, 0..65535 (default 0: any free one)")
    p.add_argument(
        "--baud", type=int_at_least(1), default=None, help="pace the bytes as a UART at this baud rate would"
    )
    p.add_argument(
        "--watchdog", type=_watchdog, default=0.5, help="heartbeat watchdog timeout [s], 0.001..65.535 (0 = off)"
    )
    p.add_argument(
        "--time-scale", type=_positive_number, default=1.0, help="cabinet seconds per wall second, > 0 (default 1)"
    )
    p.add_argument("--fault", type=_fault, action="append", default=[], metavar="SPEC", help="inject a fault")
    p.add_argument("--seed", type=random_seed, default=0, help="seed of the fault generator, 0..2**32-1 (default 0)")
    p.add_argument(
        "--duration", type=_positive_number, default=None, help="stop after this many seconds (default: Ctrl-C)"
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    p.set_defaults(func=cmd_emulator)


def cmd_emulator(args: argparse.Namespace) -> dict:
    """Serve until --duration passes or Ctrl-C; return the counters."""
    from twin.control.emulator import CabinetConfig, CabinetEmulator

    emu = CabinetEmulator(
        protocol=args.protocol,
        transport=args.transport,
        port=args.port,
        faults=args.fault,
        config=CabinetConfig(watchdog_timeout=args.watchdog),
        time_scale=args.time_scale,
        baudrate=args.baud,
        seed=args.seed,
    )
    print(f"twin emulator: {args.protocol} cabinet listening on {emu.url}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    try:
        emu.serve_forever(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    s = emu.stats
    return {
        "command": "emulator",
        "url": emu.url,
        "protocol": args.protocol,
        "served_s": round(time.monotonic() - t0, 3),
        "sessions": s.sessions,
        "requests": s.requests,
        "retransmissions": s.retransmissions,
        "naks": s.naks,
        "watchdog_trips": s.watchdog_trips,
        "faults_injected": s.faults_injected,
        "executed_motions": len(emu.executed),
        "final": {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in emu.snapshot().items()},
    }
