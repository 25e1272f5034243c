"""Episodes on the simulated cell: a random table, the loop on the sim or serial backend, the truth.

Used by ``twin demo`` / ``twin run --backend sim``, the tests and ``benchmarks/bench_sort.py``. The
loop itself (:class:`~twin.cell.episode.SortingCell`) is the same one that runs a real cell; here it is
handed a simulated camera and a controller of any registered backend set up on the simulated cell as that
backend declares (:meth:`twin.control.controller.Controller.on_sim_cell`: the simulated controller itself, or
the serial controller talking to the cabinet emulator, which drives the same simulated arm), and
:class:`~twin.cell.truth.SimTruth` scores it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from twin.calib.convert import DepthConverter
from twin.calib.store import CELL_NAME
from twin.cell.config import CellConfig
from twin.cell.episode import SortingCell
from twin.cell.layout import sim_layout
from twin.cell.perception import Perception
from twin.cell.records import EpisodeObserver, EpisodeRecord
from twin.cell.truth import EpisodeTruth, SimTruth
from twin.control.backends import BACKENDS
from twin.control.controller import Controller, backend_class
from twin.errors import CalibrationError, ConfigError
from twin.scene.catalog import part_classes
from twin.seeds import TABLE_CLASSES_WORD, sequence, words_rng
from twin.sim.camera import SimCamera
from twin.sim.cell import SimCell

#: The registry an episode's backend is taken from (any registered backend whose class can drive the
#: simulated cell: sim, serial, and whatever else is registered; read when the episode starts).
EPISODE_BACKENDS = BACKENDS
#: Spawn key of an episode's link faults under its seed (twin.seeds).
FAULTS_STREAM = "episode-faults"


def random_classes(
    seed: int, min_parts: int = 6, max_parts: int = 12, classes: Sequence[str] | None = None
) -> list[str]:
    """Classes of a random table: ``min_parts``..``max_parts`` parts drawn uniformly from ``classes``.

    Drawn from the episode seed's table-classes stream (twin.seeds: ``words_rng(seed, TABLE_CLASSES_WORD)``,
    the frozen scheme the benchmark episodes were made with; the drop poses use the seed's root stream).
    """
    if not 1 <= min_parts <= max_parts:
        raise ConfigError(f"need 1 <= min_parts <= max_parts, got {min_parts} and {max_parts}")
    rng = words_rng(seed, TABLE_CLASSES_WORD)
    n = int(rng.integers(min_parts, max_parts + 1))
    pool = part_classes() if classes is None else classes
    return [str(c) for c in rng.choice(list(pool), size=n)]


def load_perception(calibration: Path, camera, table_height: float) -> Perception:
    """Perception from a hand-eye calibration file checked against ``camera`` and this cell."""
    from twin.calib.store import converter_from_file

    path = Path(calibration)
    if not path.exists():
        raise CalibrationError(
            f"no calibration file at {path}: run `twin calibrate handeye --out {path}` first "
            "(or `twin demo`, which calibrates the simulated cell itself)"
        )
    intr = camera.intrinsics
    converter = converter_from_file(path, width=intr.width, height=intr.height, K=intr.K, cell=CELL_NAME)
    if not isinstance(converter, DepthConverter):
        raise CalibrationError(
            f"{path} is a nine-point plane calibration; the sorting loop localises parts in 3D with the "
            "hand-eye calibration: run `twin calibrate handeye`"
        )
    return Perception(converter, table_height)


@dataclass
class SimEpisode:
    """One simulated episode: the loop's record and the ground-truth score."""

    seed: int
    classes: list[str]
    record: EpisodeRecord
    truth: EpisodeTruth

    def to_dict(self) -> dict:
        return {"seed": self.seed, "classes": self.classes, **self.record.to_dict(), "truth": self.truth.to_dict()}


def run_sim_episode(
    classes: Sequence[str],
    *,
    seed: int,
    detector,
    calibration: Path,
    config: CellConfig | None = None,
    backend: str = "sim",
    observers: Sequence[EpisodeObserver] = (),
    make_observers: Callable[[SimCell, Perception], Sequence[EpisodeObserver]] | None = None,
    time_scale: float = 8.0,
    faults: Sequence = (),
    on_ready: Callable[[SortingCell], None] | None = None,
    piled: bool = False,
) -> SimEpisode:
    """Lay out ``classes`` at random (``seed``), sort them, and score the result against the truth.

    Args:
        detector: Detector with ``detect(rgb)``.
        calibration: Hand-eye calibration file of the cell.
        backend: A registered controller backend (twin.control.backends.BACKENDS), set up on the simulated
            cell as its class declares: "sim" (SimController) or "serial" (SerialController against an
            in-process cabinet emulator on a loopback socket, running ``time_scale`` times faster than
            real time, with ``faults`` drawn from the episode seed's "episode-faults" stream).
        observers: More observers (rerun logger, progress), called after the truth.
        make_observers: Builds more observers once the cell and the perception exist (e.g. a rerun
            logger that shows the simulated cell and the calibrated camera pose).
        on_ready: Called with the SortingCell before it runs (e.g. to hook a signal handler to stop()).
        piled: A dense table whose parts rest on each other (SimCell.build).
    """
    backend_cls = backend_class(backend)  # ConfigError listing the registered names
    config = config or CellConfig()
    layout = sim_layout()
    sim = SimCell.build(list(classes), seed=seed, piled=piled)
    truth = SimTruth(sim, layout, config.pick_confidence)
    with contextlib.ExitStack() as stack:
        drive = backend_cls.on_sim_cell(
            sim, stack, seed=sequence(seed, FAULTS_STREAM), time_scale=time_scale, faults=tuple(faults)
        )
        controller: Controller = drive.controller
        camera = stack.enter_context(SimCamera(sim, segmentation=True, lock=drive.lock))
        stack.enter_context(controller)
        perception = load_perception(calibration, camera, layout.table_height)
        extra = list(make_observers(sim, perception)) if make_observers is not None else []
        cell = SortingCell(
            controller, camera, detector, perception, layout, config, observers=[truth, *observers, *extra]
        )
        if on_ready is not None:
            on_ready(cell)
        record = cell.run()
    return SimEpisode(seed, list(classes), record, truth.truth)
