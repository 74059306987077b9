"""The ``cvptools`` command line: a thin dispatcher over the library.

Each subcommand lives in ``cvptools/commands/<name>.py`` and defines ``register(subparsers)``
which adds its parser and sets ``func`` (called with the parsed namespace, returns an exit
code). User errors (``CLIError``, ``ValueError``) and errors of the environment (every
``OSError``: a missing or unreadable file, a folder where a file belongs, a full disk) print
one line on stderr and exit with status 2; nothing else is caught, so real bugs keep their
traceback.

The library names its own arguments in its messages (``crop must be one of ...``,
``legacy=True needs weights= ...``); a command wraps its library calls in
:func:`flag_errors`, which rewrites those names into the command's flags
(``--crop must be one of ...``, ``--legacy needs --weights ...``).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import re
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager

__all__ = ["main", "build_parser", "CLIError", "COMMANDS", "flag_errors", "name_flags",
           "check_output_file", "describe_error", "add_threads_argument",
           "GOVERNED_COMMANDS"]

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
    "export",
    "convert",
    "adapt",
    "mvs2colmap",
)


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def name_flags(message: str, flags: Mapping[str, str]) -> str:
    """``message`` with the library argument names of ``flags`` replaced by their flags.

    Two forms are rewritten, for each ``name -> flag`` of ``flags``: the name opening the
    message (``"crop must be ..."`` -> ``"--crop must be ..."``) and ``name=value`` anywhere
    (``"legacy=True"`` -> ``"--legacy"``, ``"weights="`` -> ``"--weights"``,
    ``"min_views=4"`` -> ``"--min-views 4"``, ``"device='cpu'"`` -> ``"--device cpu"``).
    Other occurrences of the words are left alone.

    Args:
        message: a library error message.
        flags: library argument name -> command-line flag.
    """
    for name, flag in flags.items():
        word = re.escape(name)
        message = re.sub(rf"^{word}(?![\w=])", flag, message)

        def keyword(m: re.Match, flag: str = flag) -> str:
            value = m.group(1).strip("'\"")
            return flag if value in ("", "True") else f"{flag} {value}"

        message = re.sub(rf"(?<![\w./\-]){word}=('[^']*'|\"[^\"]*\"|[^\s,;:)]*)", keyword,
                         message)
    return message


@contextmanager
def flag_errors(flags: Mapping[str, str]) -> Iterator[None]:
    """Within the block, a ``ValueError`` or ``FileNotFoundError`` whose message names an
    argument of ``flags`` (see :func:`name_flags`) becomes a :class:`CLIError` naming the
    flag instead; other errors pass unchanged.

    Args:
        flags: library argument name -> command-line flag.
    """
    try:
        yield
    except (ValueError, FileNotFoundError) as exc:
        text = str(exc)
        new = name_flags(text, flags)
        if new == text:
            raise
        raise CLIError(new) from None


def check_output_file(path: str | os.PathLike | None, flag: str) -> None:
    """Refuse, before any work, an output file that is an existing folder.

    Args:
        path: the value of ``flag`` (None: not given, nothing to check).
        flag: the command-line flag, named in the message.

    Raises:
        CLIError: ``path`` is a folder.
    """
    if path is not None and os.path.isdir(path):
        raise CLIError(f"{flag} {path}: is a folder; give a file name")


def describe_error(exc: BaseException) -> str:
    """The one line the CLI prints for a user or environment error.

    An ``OSError`` names its file and says what happened (``PATH: No space left on device
    (the disk is full)``); other errors give their message.
    """
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
        if exc.filename is not None and str(exc.filename) not in text:
            text = f"{exc.filename}: {text}"
            if exc.filename2 is not None:
                text += f" (-> {exc.filename2})"
        if exc.errno in (errno.ENOSPC, errno.EDQUOT) and "disk is full" not in text:
            text += " (the disk is full)"
        return text
    text = str(exc) or type(exc).__name__
    return " ".join(text.splitlines())  # one line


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
    for sub_parser in sub.choices.values():
        add_threads_argument(sub_parser)
    return parser


def _threads(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an int >= 1 or 'auto', got {text!r}")
    return value


#: Subcommands whose per-view loop takes ``--threads auto``'s governor (their default).
GOVERNED_COMMANDS = ("infer", "reconstruct")


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--threads N|auto`` (CPU threads for torch's operators) to a subcommand's parser;
    :func:`main` applies it with :func:`cvptools.runtime.set_cpu_threads` before the command
    runs (``auto``: the cores available, and for :data:`GOVERNED_COMMANDS` a
    :class:`~cvptools.runtime.ThreadGovernor` in ``args.thread_governor`` that adapts the
    count between views). Without the option, :data:`GOVERNED_COMMANDS` run ``auto`` unless
    ``OMP_NUM_THREADS`` fixes the count; the others use the cores available. Every subcommand
    gets it from :func:`build_parser`."""
    from cvptools.runtime import available_cores

    parser.add_argument(
        "--threads", type=_threads, default=None, metavar="N",
        help=f"CPU threads for the computation: N, or 'auto' (the cores available to this "
             f"process, {available_cores()} here; infer and reconstruct start there and use "
             f"one thread less while other processes hold the cores, measured per view and "
             f"tried again every 8 views). Default: auto, or OMP_NUM_THREADS where it is set",
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 1
    from cvptools.runtime import set_cpu_threads, tune_cpu_allocator

    tune_cpu_allocator()  # fewer page faults, bounded resident memory (see runtime)
    threads = getattr(args, "threads", None)
    if threads is None and not os.environ.get("OMP_NUM_THREADS"):
        threads = "auto"  # on a quiet machine the governor keeps every core
    count = set_cpu_threads(None if threads == "auto" else threads)
    governor = None
    if threads == "auto" and args.command in GOVERNED_COMMANDS:
        from cvptools.runtime import ThreadGovernor

        governor = args.thread_governor = ThreadGovernor(max_threads=count)
    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, OSError) as exc:
        print(f"cvptools {args.command}: error: {describe_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cvptools {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:  # a caller of main() in its own process gets the count main() set
        if governor is not None and governor.threads != count:
            set_cpu_threads(count)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
