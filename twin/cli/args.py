"""Argument types shared by the ``twin`` commands (argparse ``type=`` callables with clear messages)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path


def add_parts_dir_flag(p: argparse.ArgumentParser) -> None:
    """``--parts-dir DIR``: the user parts folder (``twin parts add`` writes there) whose parts join the six
    shipped classes; main() makes it the process's before the command runs (twin.scene.catalog.use_parts_dir)."""
    p.add_argument(
        "--parts-dir",
        type=Path,
        metavar="DIR",
        help="user parts folder (default: $TWIN_PARTS_DIR, else ~/.local/share/twin/parts)",
    )


def check_class_names(names: list[str] | None) -> list[str] | None:
    """``--classes`` checked against the active catalog (after --parts-dir): SceneError listing the valid ones."""
    from twin.scene.catalog import check_class

    return None if names is None else [check_class(n) for n in names]


def add_executor_flags(p: argparse.ArgumentParser, what: str) -> None:
    """``--executor local|ray`` and ``--ray-address``: where the command's independent tasks run (twin.executor)."""
    from twin.executor import EXECUTORS

    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help=f"where the {what} run: local (a process pool of --workers, the default) or ray (pip install 'twin[ray]')",
    )
    p.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="with --executor ray: the cluster (auto, or ray://HOST:PORT); default: a Ray started on this machine "
        "with --workers CPUs",
    )


def executor_from_args(args: argparse.Namespace, workers: int):
    """The twin.executor.Executor the flags of :func:`add_executor_flags` ask for."""
    from twin.executor import make_executor

    return make_executor(args.executor, workers, args.ray_address)


CLASSES_HELP = "part classes (default: every class of the catalog, see 'twin parts list')"


def add_progress_flag(p: argparse.ArgumentParser) -> None:
    """``--progress`` / ``--no-progress``: progress on stderr; by default only when stderr is a terminal, so
    that a log file or a pipe gets no bar updates."""
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show progress on stderr (default: when stderr is a terminal)",
    )


def show_progress(args: argparse.Namespace) -> bool:
    """Whether a command shows progress (see :func:`add_progress_flag`)."""
    chosen = getattr(args, "progress", None)
    return sys.stderr.isatty() if chosen is None else bool(chosen)


def whole_number(text: str) -> int:
    """An integer, or an argparse error naming the bad text."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type for integers >= ``minimum``."""

    def parse(text: str) -> int:
        value = whole_number(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a number >= {minimum}, got {value}")
        return value

    parse.__name__ = f"int_at_least_{minimum}"  # argparse names the type in some messages
    return parse


def fraction(text: str) -> float:
    """A number in [0, 1], or an argparse error naming the bad text."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {value}")
    return value


#: Largest seed a command accepts: numpy's SeedSequence / default_rng, the legacy RandomState and
#: torch.manual_seed all take every seed in [0, SEED_MAX], so one seed type serves every command.
SEED_MAX = 2**32 - 1


def random_seed(text: str) -> int:
    """The ``--seed`` type of every ``twin`` command: a whole number in [0, SEED_MAX] (= 2**32 - 1)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"the seed must be an integer in [0, {SEED_MAX}], got {text!r}") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"the seed must be an integer in [0, {SEED_MAX}], got {value}")
    return value
