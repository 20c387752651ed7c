"""MkDocs hooks: the command reference made from the command line's own parser, and the
benchmarks' figures as the scripts wrote them.

A page holding ``<!-- options: NAME -->`` gets, in its place, the usage line of
``bpe-mav NAME`` and a table of its arguments (flag, value, default, help) as
``bpe_mav.cli.build_parser`` defines them, so the manual cannot fall behind the
command line. ``<!-- figures: NAME -->`` becomes docs/figures/NAME.md, which a benchmark
script writes with ``--figures`` (tools/figures.py); one not written yet is a build
error. Named in mkdocs.yml (``hooks:``).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from mkdocs.exceptions import PluginError

from bpe_mav.cli import build_parser

MARKER = re.compile(r"<!-- options: ([a-z]+) -->")
FIGURES = re.compile(r"<!-- figures: ([A-Za-z0-9_.-]+) -->")
FIGURES_DIR = Path(__file__).resolve().parent.parent / "docs" / "figures"


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise RuntimeError("bpe-mav has no subcommands")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def options_table(name: str, sub: argparse.ArgumentParser) -> str:
    """The usage line and the arguments of one subcommand, as Markdown."""
    usage = " ".join(sub.format_usage().split())
    usage = usage.removeprefix("usage: ")
    rows = ["| argument | value | default | what it does |", "| --- | --- | --- | --- |"]
    for action in sub._actions:
        if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
            continue
        flags = ", ".join(f"`{f}`" for f in action.option_strings) or f"`{action.metavar or action.dest}`"
        if action.nargs == 0:
            value = ""
        else:
            value = f"`{action.metavar or action.dest.upper()}`" if action.option_strings else ""
            if action.choices is not None:
                value = " \\| ".join(f"`{c}`" for c in action.choices)
        default = action.default
        shown = "" if default in (None, False, argparse.SUPPRESS) or action.nargs == 0 else f"`{default}`"
        text = sub._get_formatter()._expand_help(action) if action.help else ""
        rows.append(f"| {flags} | {value} | {_cell(shown)} | {_cell(text)} |")
    return f"```\n{usage}\n```\n\n" + "\n".join(rows) + "\n"


def _figures(match: re.Match) -> str:
    path = FIGURES_DIR / f"{match.group(1)}.md"
    if not path.is_file():
        raise PluginError(f"{path}: not written yet (run the benchmark with --figures)")
    return path.read_text()


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ARG001 - MkDocs' hook signature
    markdown = FIGURES.sub(_figures, markdown)
    if "<!-- options:" not in markdown:
        return markdown
    subs = _subcommands()

    def replace(match: re.Match) -> str:
        name = match.group(1)
        if name not in subs:
            raise PluginError(f"{page.file.src_path}: no subcommand {name!r} (have {', '.join(sorted(subs))})")
        return options_table(name, subs[name])

    return MARKER.sub(replace, markdown)
