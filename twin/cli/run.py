"""`twin run` (the sorting cell on any backend and camera) and `twin demo` (the whole simulated cell)."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from pathlib import Path

from twin.cli.args import (
    add_executor_flags,
    add_parts_dir_flag,
    add_progress_flag,
    check_class_names,
    executor_from_args,
    fraction,
    int_at_least,
    random_seed,
    show_progress,
)

#: Camera choices of `twin run`.
CAMERAS = ("sim", "realsense")
#: Every file `twin run` / `twin demo` may write into --out (besides a --rerun or --json file put there):
#: the folder is replaced whole, so one holding anything else is refused rather than deleted.
RUN_FILES = ("report.md", "first.png", "last.png")
DEMO_FILES = (*RUN_FILES, "calibration.json", "demo.rrd")


@contextlib.contextmanager
def _stop_on_interrupt():
    """First Ctrl-C asks the loop to stop after the current pick; the episode is then saved."""
    cells = []

    def handler(signum, frame):
        if not cells:
            raise KeyboardInterrupt
        print("\ntwin: stopping after the current pick (Ctrl-C again to abort)", file=sys.stderr)
        for c in cells:
            c.stop()
        signal.signal(signal.SIGINT, signal.default_int_handler)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield cells.append
    finally:
        signal.signal(signal.SIGINT, previous)


def _config(args: argparse.Namespace):
    """The cell's settings: ``--cell-config FILE`` (or the defaults), then the flags given on the command line."""
    import dataclasses

    from twin.cell.config import CellConfig

    config = CellConfig.load(args.cell_config) if args.cell_config is not None else CellConfig()
    flags = {"pick_confidence": args.pick_confidence, "max_picks": args.max_picks, "grip_force": args.grip_force}
    return dataclasses.replace(config, **{k: v for k, v in flags.items() if v is not None})


class _Output:
    """The --out folder of one run, staged beside it (twin.fileio.StagedFolder) and swapped in at the end.

    Created before the work, so an --out that cannot be replaced fails first. :meth:`close` commits the
    new folder when the run succeeded or saved the episode so far (``partial``), and otherwise discards
    it: the previous run's folder then stays exactly as it was. Without --out, nothing is staged.
    """

    def __init__(self, args, names: tuple[str, ...]):
        from twin.fileio import StagedFolder, output_names

        self.partial = False
        self.staged = None
        if args.out is not None:
            expected = output_names(args.out, names, getattr(args, "rerun", None), getattr(args, "json", None))
            self.staged = StagedFolder(args.out, expected=expected)

    def path(self, path: Path) -> Path:
        """Where to write ``path`` now (its staging place if it lies inside --out)."""
        return self.staged.staged(path) if self.staged is not None else Path(path)

    def close(self, ok: bool) -> None:
        if self.staged is None:
            return
        if ok or self.partial:
            self.staged.commit()
        else:
            self.staged.discard()


@contextlib.contextmanager
def _output(args, names: tuple[str, ...]):
    """An :class:`_Output` for the run inside the ``with`` block (committed or discarded as it ends)."""
    out = _Output(args, names)
    try:
        yield out
    except BaseException:
        out.close(ok=False)
        raise
    out.close(ok=True)


def _finish(args, summary: dict, keeper, files: list[Path], title: str, output: _Output | None = None) -> dict:
    """Write the report into --out (staged) and list the files as they will be once committed."""
    from twin.cell.report import write_report

    if args.out is not None:
        if output is None:  # called on its own (no run around it): a folder of its own
            with _output(args, RUN_FILES) as own:
                return _finish(args, summary, keeper, files, title, own)
        staged = output.staged
        assert staged is not None  # an _Output made with --out always stages
        written = write_report(staged.staging, summary, keeper, title=title)
        files += [staged.published(f) for f in written]
    summary["files"] = [str(f) for f in files]
    return summary


def _save_partial(args, keeper, files: list[Path], title: str, output: _Output | None = None) -> None:
    """After an error: the episode so far into the report and --json (the error is in the record)."""
    from twin.cell.report import summarise
    from twin.fileio import write_output_json

    if keeper.record is None:
        return
    summary = _finish(args, summarise([keeper.record]), keeper, files, title, output)
    summary["episode"] = keeper.record.to_dict()
    if args.json:
        write_output_json(output.path(args.json) if output is not None else args.json, summary)
    if output is not None:
        output.partial = True  # commit the folder although the run fails
    print(f"twin: the episode so far is saved ({', '.join(summary['files']) or 'no files'})", file=sys.stderr)


def _summary_text(summary: dict) -> str:
    """What `twin run` / `twin demo` print on success (the full figures go to --json)."""
    from twin.cell.report import format_summary

    files = "\n".join(f"  {f}" for f in summary.get("files", []))
    head = ""
    if "per_episode" in summary:  # a campaign (--episodes N)
        head = (
            f"Campaign: {summary['episodes_finished']} of {summary['episodes']} episodes finished on "
            f"{summary['executor']}" + (" (interrupted)" if summary["interrupted"] else "") + "\n"
        )
        head += "".join(f"  crashed twice: seed {c['seed']}: {c['error']}\n" for c in summary["crashed"])
    return head + format_summary(summary) + (f"\nWritten:\n{files}" if files else "")


def _recording(args, app_id: str, output: _Output, files: list[Path]):
    """The episode's rerun recording: to the --rerun file, shown live with --view (None: neither)."""
    if not (args.rerun or args.view):
        return None
    path = output.path(args.rerun) if args.rerun else None
    if args.rerun:
        files.append(Path(args.rerun))
    if not args.view:
        from twin.viz import start_recording

        return start_recording(app_id, path=path)
    from twin.viz import start_live

    live = start_live(app_id, path=path)  # native viewer with a display, else a web viewer served here
    saved = f" (also saved to {args.rerun})" if args.rerun else ""
    print(f"twin: {live.describe()}{saved}", file=sys.stderr)
    return live.rec


def _sim_episode(args, detector, calibration: Path, backend: str, title: str, output: _Output) -> dict:
    """One episode on the simulated table, on any backend that can drive it (sim; serial against the emulator)."""
    from twin.cell.report import FrameKeeper, ProgressPrinter, summarise
    from twin.cell.simulated import random_classes, run_sim_episode
    from twin.errors import TwinError

    classes = check_class_names(args.classes) or random_classes(args.seed, args.parts or 6, args.parts or 12)
    keeper = FrameKeeper()
    files: list[Path] = []
    rec = _recording(args, f"twin_{title.split()[1]}", output, files)

    def make_observers(sim, perception):
        if rec is None:
            return []
        from twin.viz.sort import SortLogger

        return [SortLogger(rec, perception.converter.T_base_camera, sim)]

    print(f"twin: sorting {len(classes)} parts ({', '.join(classes)}) on the {backend} backend", file=sys.stderr)
    with _stop_on_interrupt() as register:
        try:
            episode = run_sim_episode(
                classes,
                seed=args.seed,
                detector=detector,
                calibration=calibration,
                config=_config(args),
                backend=backend,
                time_scale=getattr(args, "time_scale", 1.0),  # `twin demo` has no emulator
                observers=[keeper, *([ProgressPrinter()] if show_progress(args) else [])],
                make_observers=make_observers,
                on_ready=register,
                piled=args.piled,
            )
        except TwinError:
            _save_partial(args, keeper, files, title, output)  # what the episode did before it failed
            raise
        finally:
            if rec is not None:
                rec.flush()  # the whole recording on disk before its folder is swapped in
    summary = summarise([episode.record], [episode.truth])
    summary = {"command": title.split()[1], "seed": args.seed, **summary, "episode": episode.to_dict()}
    return _finish(args, summary, keeper, files, title, output)


def _one_detector(args: argparse.Namespace) -> None:
    """--weights and --onnx name two detectors: refuse both at once (ConfigError)."""
    from twin.errors import ConfigError

    if args.weights is not None and args.onnx is not None:
        raise ConfigError("--weights and --onnx each name the detector: give one (an ONNX file is `twin export`'s)")


def _detector(args: argparse.Namespace):
    """The detector of --weights (default: the shipped YOLOv5s-I) or --onnx, on --runtime."""
    from twin.detect.infer import load_detector

    _one_detector(args)
    return load_detector(args.weights, onnx=args.onnx, runtime=args.runtime)


def cmd_demo(args: argparse.Namespace) -> dict:
    """Calibrate the simulated cell, clear a random table with the shipped detector, report."""
    from twin.calib.simulated import calibrate_handeye_sim
    from twin.calib.store import save_calibration

    _one_detector(args)  # before the calibration, not after it
    out = Path(args.out)
    args.rerun = args.rerun if args.rerun is not None else out / "demo.rrd"
    with _output(args, DEMO_FILES) as output:  # everything into a staged copy of OUT, swapped in at the end
        calibration = out / "calibration.json"
        print("twin: hand-eye calibration of the simulated cell ...", file=sys.stderr)
        record, samples, _, _ = calibrate_handeye_sim(seed=args.seed)
        save_calibration(output.path(calibration), record, force=True)  # the demo's own file, fresh each run
        print(
            f"  {record.method}: {len(samples.T_base_flange)} poses, "
            f"residual {record.score * 1000:.2f} mm -> {calibration}",
            file=sys.stderr,
        )
        detector = _detector(args)
        summary = _sim_episode(args, detector, output.path(calibration), "sim", "twin demo", output)
    summary["calibration"] = {"file": str(calibration), "method": record.method, "residual_mm": record.score * 1000}
    return summary


def cmd_run(args: argparse.Namespace) -> dict:
    """The sorting loop on the chosen backend and camera."""
    _check_backend(args)
    _one_detector(args)
    layout = None
    if args.layout is not None:  # checked before anything starts, whichever camera
        from twin.cell.layout import CellLayout

        layout = CellLayout.load(args.layout)
    if args.episodes > 1:
        return _campaign(args)
    with _output(args, RUN_FILES) as output:
        detector = _detector(args)
        if args.camera == "sim":
            return _sim_episode(args, detector, args.calibration, args.backend, "twin run", output)
        return _real_episode(args, detector, layout, output)


def _campaign(args: argparse.Namespace) -> dict:
    """``--episodes N``: seeds SEED..SEED+N-1 on the simulated cell, one task each on --executor (a local pool
    of --workers by default, or Ray), one summary; --out gets report.md, --json the figures."""
    from twin.cell.campaign import EpisodeJob, campaign_summary, run_campaign
    from twin.errors import ConfigError
    from twin.executor import TaskDone

    if args.camera != "sim" or args.backend != "sim":
        raise ConfigError(
            "--episodes runs campaigns on the simulated cell: --backend sim --camera sim (a real cell sorts one table "
            "at a time; the serial backend's emulator runs in real time)"
        )
    for flag in ("rerun", "view"):
        if getattr(args, flag):
            raise ConfigError(f"--{flag} records one episode: leave it out with --episodes {args.episodes}")
    if not Path(args.calibration).is_file():
        raise ConfigError(f"no hand-eye calibration file {args.calibration} (make one with `twin calibrate handeye`)")
    classes = check_class_names(args.classes)
    parts = (args.parts, args.parts) if args.parts else (6, 12)
    settings = _config(args).to_json()
    calibration = str(Path(args.calibration).resolve())  # one path for every worker
    seeds = range(args.seed, args.seed + args.episodes)
    jobs = [EpisodeJob(s, calibration, parts, args.piled, settings, tuple(classes) if classes else None) for s in seeds]
    from tqdm import tqdm

    with _output(args, ("report.md",)) as output, executor_from_args(args, args.workers) as executor:
        print(f"twin: {args.episodes} episodes on {executor.describe()}", file=sys.stderr)
        bar = tqdm(total=len(jobs), unit="episode", desc="twin run", disable=not show_progress(args))

        def progress(outcome) -> None:
            bar.update(1)
            if isinstance(outcome, TaskDone):
                e = outcome.result.episode
                bar.set_postfix_str(f"seed {e.seed}: {e.truth.correct}/{len(e.classes)} sorted")
            else:
                bar.write(f"twin: seed {outcome.key} crashed twice: {outcome.error}", file=sys.stderr)

        try:
            campaign = run_campaign(
                jobs, executor, weights=args.weights, runtime=args.runtime, onnx=args.onnx, on_result=progress
            )
        finally:
            bar.close()
        summary = {
            "command": "run",
            "episodes": args.episodes,
            "seeds": [args.seed, args.seed + args.episodes - 1],
            "executor": executor.describe(),
            "workers": args.workers,
            **campaign_summary(campaign),
        }
        if args.out is not None:
            from twin.cell.report import FrameKeeper, write_report

            assert output.staged is not None
            title = f"twin run: {args.episodes} episodes"
            written = write_report(output.staged.staging, summary, FrameKeeper(), title=title)
            summary["files"] = [str(output.staged.published(f)) for f in written]
    return summary


def _check_backend(args: argparse.Namespace) -> None:
    """Refuse a backend, camera and port that do not go together (before anything starts), by what the
    backend class declares: a real cell needs one that connects by port, the simulated cell one that can
    drive it (Controller.connects_by_port, Controller.on_sim_cell)."""
    from twin.control.backends import BACKENDS
    from twin.control.controller import backend_class
    from twin.errors import ConfigError

    cls = backend_class(args.backend)
    if args.camera != "sim" and not cls.connects_by_port:
        real = sorted(n for n in BACKENDS if backend_class(n).connects_by_port)
        raise ConfigError(
            f"the {args.backend} backend moves the simulated arm: use it with --camera sim (a real cell needs a "
            f"backend that drives a cabinet through --port: {', '.join(real) or 'none registered'})"
        )
    if args.camera == "sim" and args.port:
        raise ConfigError(
            "--port is for a real cabinet (--camera realsense); with --camera sim the backend drives the simulated "
            "cell started here (the serial backend through an emulator of it)"
        )


def _real_episode(args, detector, layout, output: _Output) -> dict:
    """A real cell: the backend's cabinet on --port + RealSense; nothing simulated, no truth."""
    from twin.cell.episode import SortingCell
    from twin.cell.layout import sim_layout
    from twin.cell.report import FrameKeeper, ProgressPrinter, summarise
    from twin.cell.simulated import load_perception
    from twin.control.controller import make_controller
    from twin.errors import ConfigError, TwinError
    from twin.realsense import RealSenseCamera

    if not args.port:
        raise ConfigError("a real cell needs the cabinet's serial port: --port /dev/ttyUSB0 (or a pyserial URL)")
    layout = layout if layout is not None else sim_layout()
    keeper = FrameKeeper()
    files: list[Path] = []
    observers = [keeper, *([ProgressPrinter()] if show_progress(args) else [])]
    rec = None
    controller = make_controller(args.backend, port=args.port)
    with RealSenseCamera() as camera, controller, _stop_on_interrupt() as register:
        perception = load_perception(args.calibration, camera, layout.table_height)
        rec = _recording(args, "twin_run", output, files)
        if rec is not None:
            from twin.viz.sort import SortLogger

            observers.append(SortLogger(rec, perception.converter.T_base_camera))
        cell = SortingCell(controller, camera, detector, perception, layout, _config(args), observers=observers)
        register(cell)
        try:
            record = cell.run()
        except TwinError:
            _save_partial(args, keeper, files, "twin run", output)
            raise
        finally:
            if rec is not None:
                rec.flush()  # the whole recording on disk before its folder is swapped in
    summary = {"command": "run", **summarise([record]), "episode": record.to_dict()}
    return _finish(args, summary, keeper, files, "twin run", output)


def _common(p: argparse.ArgumentParser, out_default: Path | None) -> None:
    from twin.cell.config import CELL_RUNTIME, CellConfig
    from twin.detect.config import RUNTIMES

    p.add_argument("--seed", type=random_seed, default=0, help="seed of the random table (simulated cell; 0..2**32-1)")
    p.add_argument(
        "--parts", type=int_at_least(1), help="number of parts on the simulated table (default: random 6..12)"
    )
    p.add_argument("--classes", nargs="+", metavar="CLASS", help="exact parts to lay out (catalog classes)")
    add_parts_dir_flag(p)
    p.add_argument(
        "--piled", action="store_true", help="a dense table: parts may rest on each other (more than lie side by side)"
    )
    add_progress_flag(p)  # one line per pick attempt
    p.add_argument("--weights", type=Path, help="detector checkpoint (default: the shipped YOLOv5s-I)")
    p.add_argument(
        "--runtime",
        choices=RUNTIMES,
        default=CELL_RUNTIME,
        help=f"what the detector runs on (default {CELL_RUNTIME}: the checkpoint exported to ONNX once, to "
        "$TWIN_CACHE_DIR or ~/.cache/twin)",
    )
    p.add_argument(
        "--onnx",
        type=Path,
        help="run this ONNX model instead of a checkpoint (`twin export`, fp32 or --int8; the int8 file is fastest "
        "with --runtime openvino)",
    )
    defaults = CellConfig()  # the help quotes the code's own defaults
    higher = ", ".join(f"{c.replace('_', ' ')} {v:g}" for c, v in sorted(defaults.class_confidence.items()))
    p.add_argument(
        "--pick-confidence",
        type=fraction,
        help=f"lowest detection score sorted by its class (default {defaults.pick_confidence:g}"
        + (f"; higher for the {higher}" if higher else "")
        + "; below, parts are set aside and looked at again)",
    )
    p.add_argument("--grip-force", type=float, help=f"squeeze force per finger [N] (default {defaults.grip_force:g})")
    p.add_argument(
        "--max-picks", type=int_at_least(1), help=f"pick attempts before stopping (default {defaults.max_picks})"
    )
    p.add_argument(
        "--cell-config",
        type=Path,
        metavar="FILE",
        help="JSON file setting any of the cell's tuning fields (twin.cell.config.CellConfig.to_json() writes "
        "one with every field); the flags above override it",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=out_default,
        help=f"folder for report.md, first.png, last.png (default {out_default})",
    )
    p.add_argument("--rerun", type=Path, metavar="FILE", help="rerun recording of the episode (.rrd)")
    p.add_argument(
        "--view",
        action="store_true",
        help="watch the cell live in a rerun viewer: a viewer window when DISPLAY/WAYLAND_DISPLAY is set, else "
        "a web viewer served from here (its URL is printed); with --rerun the recording is also saved",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write the machine-readable summary here (- : stdout)")


def register(sub: argparse._SubParsersAction) -> None:
    from twin.control.backends import BACKENDS  # light: keeps `twin --help` fast
    from twin.executor import default_workers

    r = sub.add_parser(
        "run",
        help="the sorting cell: detect, localise, grasp and sort until the table is clear",
        description="Run the sorting loop. --backend sim --camera sim: the simulated cell. --backend serial "
        "--camera sim: the same through the serial protocol against an emulated cabinet. --backend serial --port "
        "DEV --camera realsense: a real cell. Any registered backend works as its class declares (whether it "
        "drives the simulated cell, whether it takes a --port). Needs a hand-eye calibration file "
        "(`twin calibrate handeye`).",
    )
    r.add_argument("--backend", choices=tuple(BACKENDS), default="sim", help="controller backend (default sim)")
    r.add_argument("--camera", choices=CAMERAS, default="sim", help="camera (default sim)")
    r.add_argument("--port", help="serial port or pyserial URL of a real cabinet (with --camera realsense)")
    r.add_argument(
        "--calibration",
        type=Path,
        default=Path("calibration.json"),
        help="hand-eye calibration file (default calibration.json)",
    )
    r.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="--backend serial --camera sim: the emulated cabinet's time per wall second (default 1: real "
        "time; the loop's cell time is the cabinet's clock, as on a real cell, so above 1 the host's computing "
        "takes that many times longer in cell time)",
    )
    r.add_argument(
        "--layout", type=Path, help="cell layout JSON of a real cell (pick region, bins; default: the sim's)"
    )
    r.add_argument(
        "--episodes",
        type=int_at_least(1),
        default=1,
        help="simulated episodes, seeds SEED..SEED+N-1, run in parallel on --executor; one summary (default 1)",
    )
    r.add_argument(
        "--workers", type=int_at_least(1), default=default_workers(), help="with --episodes: worker processes"
    )
    add_executor_flags(r, "episodes (with --episodes)")
    _common(r, Path("out/run"))
    r.set_defaults(func=cmd_run, summary_text=_summary_text)
    d = sub.add_parser(
        "demo",
        help="the whole simulated cell: calibrate, clear a random table, report",
        description="Calibrate the simulated cell (hand-eye), lay out a random table, sort it with the shipped "
        "detector, print a summary, write OUT/report.md, OUT/first.png, OUT/last.png, OUT/demo.rrd.",
    )
    _common(d, Path("out/demo"))
    d.set_defaults(func=cmd_demo, summary_text=_summary_text)
