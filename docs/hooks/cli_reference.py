"""MkDocs hook: generate ``cli.md`` from ``cvptools.cli.build_parser()`` at build time.

The page is never written to disk, so the CLI reference cannot drift from the parser: every
subcommand registered in :data:`cvptools.cli.COMMANDS` appears with its usage, description
and a table of its arguments (the help texts state units).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]


def _escape(text: str) -> str:
    """One table cell: no newlines, and nothing Markdown or HTML would interpret."""
    text = " ".join(text.split())
    for ch in "\\|[]*_`":
        text = text.replace(ch, "\\" + ch)
    return text.replace("<", "&lt;").replace(">", "&gt;")


def _flags(action: argparse.Action) -> str:
    if action.option_strings:
        names = ", ".join(f"`{s}`" for s in action.option_strings)
        if action.nargs != 0:
            metavar = action.metavar or action.dest.upper()
            if isinstance(metavar, tuple):
                metavar = " ".join(metavar)
            names += f" `{metavar}`"
        return names
    return f"`{action.metavar or action.dest}`"


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS):
        return ""
    if action.default == "" or action.default == []:
        return ""
    return f"`{action.default}`"


def _arguments_table(parser: argparse.ArgumentParser) -> list[str]:
    formatter = parser._get_formatter()
    rows = ["| argument | default | description |", "|---|---|---|"]
    for action in parser._actions:  # argparse keeps no public list of its actions
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if action.help == argparse.SUPPRESS:
            continue
        # As --help prints it: %(default)s and friends expanded, %% unescaped.
        desc = _escape(formatter._expand_help(action) if action.help else "")
        if action.choices is not None and not isinstance(action.choices, dict):
            desc += " Choices: " + ", ".join(f"`{c}`" for c in action.choices) + "."
        if action.required:
            desc = "**required.** " + desc
        rows.append(f"| {_flags(action)} | {_default(action)} | {desc} |")
    return rows if len(rows) > 2 else []


def cli_markdown() -> str:
    """The CLI reference page as Markdown."""
    sys.path.insert(0, str(ROOT))
    from cvptools.cli import build_parser

    # argparse wraps usage to the terminal width: fix it so the page does not depend on it.
    old_columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        return _render(build_parser())
    finally:
        if old_columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old_columns


def _render(parser: argparse.ArgumentParser) -> str:
    parser.prog = "cvptools"
    lines = [
        "<!-- Generated at build time from cvptools.cli.build_parser() "
        "(docs/hooks/cli_reference.py). -->",
        "# Command-line reference",
        "",
        "Every command is `cvptools COMMAND [options]` (also `python -m cvptools`). User errors "
        "print one line and exit with status 2. This page is generated from the argument "
        "parser itself, so it lists exactly what the installed version accepts.",
        "",
        "```text",
        parser.format_usage().strip(),
        "```",
        "",
    ]
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, p in sub.choices.items():
        lines += [f"## `{name}`", ""]
        if helps.get(name):
            lines += [_escape(helps[name][0].upper() + helps[name][1:]) + ".", ""]
        lines += ["```text", p.format_usage().strip()]
        if p.description:
            # Wrapped the way the parser's own formatter class wraps it for --help.
            lines += ["", p._get_formatter()._format_text(p.description).strip("\n")]
        lines += ["```", ""]
        lines += _arguments_table(p) + [""]
    return "\n".join(lines)


def on_files(files, config):
    """Add the generated ``cli.md`` to the documentation files."""
    files.append(File.generated(config, "cli.md", content=cli_markdown()))
    return files
