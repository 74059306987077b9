"""The ``cvptools`` command line: a thin dispatcher over the library.

Each subcommand lives in ``cvptools/commands/<name>.py`` and defines ``register(subparsers)``
which adds its parser and sets ``func`` (called with the parsed namespace, returns an exit
code). User errors (``CLIError``, ``ValueError``, ``FileNotFoundError``) print one line on
stderr and exit with status 2; nothing else is caught, so real bugs keep their traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["main", "build_parser", "CLIError", "COMMANDS"]

#: Subcommand modules under ``cvptools.commands``, in the order ``--help`` lists them.
COMMANDS = (
    "plan",
    "synth",
    "colmap2mvs",
    "train",
    "infer",
    "fuse",
    "evaluate",
    "reconstruct",
    "demo",
    "convert_checkpoint",
)


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every available subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="cvptools",
        description="Differentiable multi-view geometry and CVP-MVSNet depth inference.",
    )
    from cvptools import __version__

    parser.add_argument("--version", action="version", version=f"cvptools {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"cvptools.commands.{name}")
        except ModuleNotFoundError as exc:  # a command not built yet
            if exc.name == f"cvptools.commands.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 1
    from cvptools.runtime import tune_cpu_allocator

    tune_cpu_allocator()  # fewer page faults, bounded resident memory (see runtime)
    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
        print(f"cvptools {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cvptools {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
