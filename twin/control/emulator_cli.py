"""``twin emulator``: run the virtual control cabinet on a socket:// address or a pty."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from twin.errors import ConfigError


def _fault(text: str):  # noqa: ANN202 - argparse type
    from twin.control.protocol.faults import parse_fault

    try:
        return parse_fault(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``emulator`` subcommand."""
    p = subparsers.add_parser(
        "emulator",
        help="a virtual controller cabinet on a socket or pty, for the serial backend",
        description="Serve the simulated arm as a control cabinet: the serial backend (or any program speaking "
        "the protocol) connects to the printed address (socket://127.0.0.1:PORT for pyserial, or a /dev/pts path) "
        "and moves the MuJoCo arm. Faults can be injected: KIND[:key=value,...] with kinds drop-bytes, garbage, "
        "corrupt-crc, delay, missing-reply, split-writes, disconnect, stuck-joint, wrong-baud and keys rate, "
        "frames (1+2+...), direction (reply|request), delay, joint, after.",
    )
    p.add_argument("--protocol", choices=("twin", "mycobot"), default="twin", help="wire protocol (default twin)")
    p.add_argument("--transport", choices=("socket", "pty"), default="socket", help="link (default socket)")
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: any free one)")
    p.add_argument("--baud", type=int, default=None, help="pace the bytes as a UART at this baud rate would")
    p.add_argument("--watchdog", type=float, default=0.5, help="heartbeat watchdog timeout [s] (0 = off)")
    p.add_argument("--time-scale", type=float, default=1.0, help="cabinet seconds per wall second (default 1)")
    p.add_argument("--fault", type=_fault, action="append", default=[], metavar="SPEC", help="inject a fault")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault generator")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here")
    p.set_defaults(func=cmd_emulator)


def cmd_emulator(args: argparse.Namespace) -> dict:
    """Serve until --duration passes or Ctrl-C; return the counters."""
    from twin.control.emulator import CabinetConfig, CabinetEmulator

    if args.watchdog < 0:
        raise ConfigError(f"--watchdog must be >= 0 s, got {args.watchdog}")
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
