"""Flags and checks that several subcommands share (the output they write, its overwriting,
the ``--size`` syntax).

Used by the command modules of this package only; the conventions of every command (error
types, :func:`cvptools.cli.flag_errors`) are in :mod:`cvptools.cli`.
"""

from __future__ import annotations

import argparse
import os

__all__ = [
    "add_force_argument", "refuse_existing_output", "add_overwrite_and_quiet", "parse_size",
]


def add_force_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--force`` (overwrite an existing output file) to a command writing one file.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--force", action="store_true", help="overwrite an existing output file")


def refuse_existing_output(path: str | os.PathLike, force: bool) -> None:
    """Refuse, before any work, to replace the output file ``path`` without ``--force``.

    Args:
        path: the output file.
        force: the value of ``--force`` (:func:`add_force_argument`).

    Raises:
        cvptools.cli.CLIError: ``path`` exists and ``force`` is False.
    """
    from cvptools.cli import CLIError

    if os.path.exists(path) and not force:
        raise CLIError(f"{path} exists; pass --force to overwrite it")


def add_overwrite_and_quiet(parser: argparse.ArgumentParser, existing: str) -> None:
    """Add ``--overwrite`` and ``--quiet`` to a command writing a folder with a progress bar.

    Args:
        parser: the subcommand's parser.
        existing: what ``--overwrite`` replaces, for its help: ``"scene in OUT"`` gives
            "replace an existing scene in OUT".
    """
    parser.add_argument("--overwrite", action="store_true",
                        help=f"replace an existing {existing}")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` (e.g. ``"640x480"``) -> ``(width, height)`` in px.

    Raises:
        ValueError: naming ``--size``, for anything but two integers >= 1 joined by ``x``.
    """
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must look like 640x480 (WxH in pixels), got {text!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"--size must be positive, got {text!r}")
    return w, h
