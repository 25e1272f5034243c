"""``twin calibrate handeye|ninepoint``: calibrate the simulated cell (twin.calib.simulated) and store the result."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from twin.cli.args import add_progress_flag, random_seed, show_progress


def _noise(args: argparse.Namespace):
    from twin.calib.procedure import CalibrationNoise

    return CalibrationNoise(
        corner_px=args.corner_noise,
        robot_translation=args.robot_noise_mm / 1000.0,
        robot_rotation=np.deg2rad(args.robot_noise_deg),
        focal_error=args.focal_error,
        principal_error=args.principal_error,
    )


def _check_out(args: argparse.Namespace) -> None:
    """Before the calibration runs: --out must be writable as a file (not a folder)."""
    from twin.fileio import check_output_file

    check_output_file(args.out, "--out")


def cmd_handeye(args: argparse.Namespace) -> dict:
    from twin.calib.simulated import calibrate_handeye_sim
    from twin.calib.store import save_calibration

    _check_out(args)
    record, samples, results, T_truth = calibrate_handeye_sim(
        poses=args.poses, method=args.method, seed=args.seed, noise=_noise(args), progress=show_progress(args)
    )
    save_calibration(args.out, record, force=args.force)
    if args.rerun:
        from twin.viz.calib import log_handeye

        log_handeye(args.rerun, samples, results, T_truth)
    per_method = record.extra["methods"]
    return {
        "command": "calibrate handeye",
        "out": str(args.out),
        "method": record.method,
        "samples": len(samples.T_base_flange),
        "rejected": [f"pose {i}: {why}" for i, why in samples.rejected],
        "methods": {
            k: {kk: round(vv, 4) for kk, vv in v.items() if kk != "T_base_camera"} for k, v in per_method.items()
        },
    }


def cmd_ninepoint(args: argparse.Namespace) -> dict:
    from twin.calib.simulated import calibrate_ninepoint_sim
    from twin.calib.store import save_calibration

    _check_out(args)
    result = calibrate_ninepoint_sim(
        model=args.model,
        board_x=args.board_x,
        board_y=args.board_y,
        board_yaw=np.deg2rad(args.board_yaw),
        seed=args.seed,
        noise=_noise(args),
    )
    save_calibration(args.out, result.record, force=args.force)
    return {
        "command": "calibrate ninepoint",
        "out": str(args.out),
        "model": args.model,
        "rms_residual_mm": round(result.rms_residual * 1000, 4),
        "max_error_vs_truth_mm": round(float(result.error_vs_truth.max()) * 1000, 4),
    }


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=random_seed, default=0, help="random seed (integer in [0, 2**32-1], default 0)")
    p.add_argument("--out", type=Path, default=Path("calibration.json"), help="calibration file to write")
    p.add_argument("--force", action="store_true", help="replace an existing file even when it holds a better result")
    p.add_argument("--corner-noise", type=float, default=0.0, metavar="PX", help="marker corner / circle noise [px]")
    p.add_argument("--robot-noise-mm", type=float, default=0.0, help="robot repeatability, position [mm]")
    p.add_argument("--robot-noise-deg", type=float, default=0.0, help="robot repeatability, rotation [deg]")
    p.add_argument("--focal-error", type=float, default=0.0, help="relative focal length error of the intrinsics")
    p.add_argument("--principal-error", type=float, default=0.0, metavar="PX", help="principal point error [px]")
    p.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    add_progress_flag(p)


def register(sub: argparse._SubParsersAction) -> None:
    from twin.calib.handeye import ALL_METHODS, REFINED
    from twin.calib.plane import PLANE_MODELS

    p = sub.add_parser(
        "calibrate",
        help="hand-eye (eye-to-hand) and nine-point plane calibration of the cell",
        description="Calibrate the simulated cell and write a calibration file that `twin run` reads.",
    )
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    h = kinds.add_parser(
        "handeye",
        help="ArUco marker on the gripper seen in planned poses; all OpenCV methods",
        description="Plan marker poses, move the arm there through the Controller, detect the marker, "
        f"solve with {', '.join(ALL_METHODS)}, and store the chosen method's camera pose.",
    )
    h.add_argument("--poses", type=int, default=12, help="number of robot poses (default 12, at least 3)")
    h.add_argument(
        "--method", default=REFINED, help=f"method to keep (default {REFINED}): {', '.join(ALL_METHODS + (REFINED,))}"
    )
    h.add_argument("--rerun", type=Path, metavar="FILE", help="log marker poses and camera estimates to this .rrd file")
    _common(h)
    h.set_defaults(func=cmd_handeye)
    n = kinds.add_parser(
        "ninepoint",
        help="3x3 circle board on the work plane, touched by the TCP; SVD/affine/homography fit",
        description="Detect the nine board circles, pair them with the TCP touching each, fit pixel -> plane.",
    )
    n.add_argument("--model", choices=PLANE_MODELS, default="homography", help="plane model (default homography)")
    n.add_argument("--board-x", type=float, default=0.52, help="board centre x [m]")
    n.add_argument("--board-y", type=float, default=0.0, help="board centre y [m]")
    n.add_argument("--board-yaw", type=float, default=0.0, help="board rotation [deg]")
    _common(n)
    n.set_defaults(func=cmd_ninepoint)
