"""The ``twin`` command. Thin: parses flags, calls the library, prints; errors exit with status 2.

One module per command or command group, each with ``register(subparsers)`` (see COMMAND_MODULES);
``args`` holds the argument types they share. Library code never imports this package
(tests/test_structure.py checks it).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Sequence

from twin._version import __version__
from twin.errors import TwinError

#: Modules that add subcommands, in the order ``twin --help`` lists them: each has ``register(subparsers)``
#: that adds its parsers and sets ``func`` (called with the parsed args; returns a JSON-ready summary dict)
#: and optionally ``summary_text`` (the readable summary printed instead of the JSON) as defaults.
COMMAND_MODULES: tuple[str, ...] = (
    "twin.cli.scene",
    "twin.cli.parts",
    "twin.cli.calibrate",
    "twin.cli.dataset",
    "twin.cli.detect",
    "twin.cli.emulator",
    "twin.cli.motion",
    "twin.cli.run",
)


#: ``--json -``: the summary document goes to stdout (and the readable summary is left out).
STDOUT = "-"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="twin", description="Digital twin of a vision-guided robotic sorting cell.")
    parser.add_argument("--version", action="version", version=f"twin {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from twin.fileio import check_output_file, write_output_json  # here: cv2 would slow `twin --help`

    to_stdout = str(getattr(args, "json", None)) == STDOUT
    try:
        if getattr(args, "parts_dir", None) is not None:
            from twin.scene.catalog import use_parts_dir

            use_parts_dir(args.parts_dir)
        if getattr(args, "json", None) is not None and not to_stdout:
            check_output_file(args.json)  # before the work, not after it (every command has --json)
        summary = args.func(args)
        if args.json and not to_stdout:
            write_output_json(args.json, summary)
    except TwinError as exc:
        print(f"twin {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # the tasks not started were cancelled (twin.executor); every file written so far is whole
        print(
            f"twin {args.command}: interrupted; what finished is kept (the same command resumes a dataset)",
            file=sys.stderr,
        )
        return 130
    text = getattr(args, "summary_text", None)  # commands with a readable summary; --json has the figures
    if to_stdout or not text:  # one JSON document on stdout, nothing else there
        print(json.dumps(summary, indent=2))
    else:
        print(text(summary))
    return 0
