"""``python -m cvptools.train`` / ``torchrun --nproc_per_node N -m cvptools.train``.

Accepts exactly the flags of ``cvptools train`` (see :mod:`cvptools.commands.train`). Under
torchrun every rank runs this module; rank 0 logs and writes checkpoints.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (the same flags as ``cvptools train``)."""
    from cvptools.cli import add_threads_argument
    from cvptools.commands.train import DESCRIPTION, add_arguments

    p = argparse.ArgumentParser(prog="python -m cvptools.train", description=DESCRIPTION)
    add_arguments(p)
    add_threads_argument(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and train; returns the exit status (2 on user errors)."""
    from cvptools.cli import CLIError
    from cvptools.commands.train import run
    from cvptools.runtime import set_cpu_threads

    args = build_parser().parse_args(argv)
    set_cpu_threads(args.threads)
    try:
        return run(args)
    except (CLIError, ValueError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
        print(f"cvptools train: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cvptools train: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
