"""``twin move``: move the TCP of any backend's arm to a pose, through the Controller and its safety layer."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from twin.errors import ConfigError, UnreachableError


def _setting(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` -> (key, value), the value read as bool, int, float or left a string."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    value: object = raw
    if raw.lower() in ("true", "false"):
        value = raw.lower() == "true"
    else:
        for kind in (int, float):
            try:
                value = kind(raw)
                break
            except ValueError:
                continue
    return key.strip(), value


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``move`` subcommand."""
    from twin.control.backends import BACKENDS

    p = subparsers.add_parser(
        "move",
        help="move the arm's TCP to a pose (IK + safe trajectory) on any backend",
        description="Solve the IK of a top-down TCP pose (or take the home pose), plan a joint-space move or a "
        "straight TCP line with velocity and acceleration limits, send it through the Controller's safety "
        "layer and wait until the arm is there. The backend is picked by name; nothing else changes.",
    )
    p.add_argument("--backend", default="sim", help=f"controller backend (default sim): {', '.join(sorted(BACKENDS))}")
    p.add_argument(
        "--set",
        type=_setting,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a backend setting, e.g. realtime=true for sim or port=socket://127.0.0.1:5000 for serial",
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--to", type=float, nargs=3, metavar=("X", "Y", "Z"), help="TCP position [mm], tool down")
    where.add_argument("--home", action="store_true", help="go to the home joint angles")
    p.add_argument("--yaw", type=float, default=None, help="tool yaw about the vertical [deg] (default: free)")
    p.add_argument("--line", action="store_true", help="move the TCP along a straight line (default joint space)")
    p.add_argument("--speed", type=float, default=1.0, help="fraction of the joint speed limits (default 1)")
    p.add_argument("--timeout", type=float, default=20.0, help="longest wait for the arm [s] (default 20)")
    p.add_argument("--rerun", type=Path, metavar="FILE", help="log target, planned and executed motion to this .rrd")
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    p.set_defaults(func=cmd_move)


def cmd_move(args: argparse.Namespace) -> dict:
    """Run one move and report what was sent and where the arm ended up."""
    import numpy as np

    from twin.control.controller import backend_class, make_controller
    from twin.control.kinematics import tcp_pose, tcp_positions
    from twin.control.motions import move_tool_to

    # what this backend wants for a one-off command (the sim's execution log), unless --set says otherwise
    settings = {**backend_class(args.backend).command_defaults, **dict(args.set)}
    controller = make_controller(args.backend, **settings)
    with controller:
        target_T = None
        if args.home:
            sent = controller.home(speed=args.speed)
        else:
            yaw = None if args.yaw is None else np.radians(args.yaw)
            try:
                sent, target_T = move_tool_to(
                    controller, np.asarray(args.to, dtype=float) / 1000.0, yaw=yaw, line=args.line, speed=args.speed
                )
            except UnreachableError as exc:
                raise ConfigError(f"--to {args.to} mm: {exc}") from None
        wall0 = time.perf_counter()
        clock0 = controller.status().time
        reached = controller.wait_until_reached(args.timeout)
        wall = time.perf_counter() - wall0
        elapsed = controller.status().time - clock0
        q_end = controller.read_joints()
        summary = {
            "command": "move",
            "backend": args.backend,
            "reached": reached,
            "planned_duration_s": round(sent.duration, 4),
            "speed": sent.speed,
            "clamped": list(sent.clamped),
            "target_joints_rad": [round(float(v), 6) for v in sent.target],
            "final_joints_rad": [round(float(v), 6) for v in q_end],
            "final_tcp_m": [round(float(v), 5) for v in tcp_pose(q_end)[:3, 3]],
            "final_tcp_error_mm": round(
                float(np.linalg.norm(tcp_pose(q_end)[:3, 3] - tcp_pose(sent.target)[:3, 3])) * 1000, 4
            ),
            "backend_time_s": round(float(elapsed), 4),
            "wall_s": round(wall, 4),
            "errors": list(controller.status().errors),  # refusals, slow moves, cleared faults of the session
        }
        log = controller.execution_log() if hasattr(controller, "execution_log") else None
        if log is not None and len(log.times):
            error = np.linalg.norm(tcp_positions(log.q_measured) - tcp_positions(log.q_desired), axis=1)
            summary["max_tracking_error_mm"] = round(float(error.max()) * 1000, 4)
        if args.rerun:
            from twin.viz import start_recording
            from twin.viz.motion import MotionLogger

            rec = start_recording("twin_move", path=args.rerun)
            logger = MotionLogger(rec)
            if target_T is not None:
                logger.log_target("goal", target_T)
            start = float(log.times[0]) if log is not None and len(log.times) else 0.0
            logger.log_planned(sent.trajectory, start_time=start)
            if log is not None:
                logger.log_executed(log.times, log.q_measured, log.q_desired)
            rec.flush()
            summary["rerun"] = str(args.rerun)
    return summary
