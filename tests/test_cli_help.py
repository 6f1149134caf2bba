"""Every `mlvq` subcommand and every option says what it is for in --help."""

from __future__ import annotations

import argparse
import re

from mlvq.cli import build_parser


def parsers(parser: argparse.ArgumentParser, path: str = "mlvq"):
    """(command path, parser, the help of each subcommand) for the whole tree."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            described = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                assert described.get(name), f"{path} {name}: no help line in {path} --help"
                yield from parsers(sub, f"{path} {name}")


def test_every_option_has_a_description():
    missing = [f"{path} {'/'.join(a.option_strings) or a.dest}"
               for path, parser in parsers(build_parser()) for a in parser._actions
               if not isinstance(a, argparse._SubParsersAction)
               and a.help != argparse.SUPPRESS and not (a.help or "").strip()]
    assert not missing, "options without a --help description: " + ", ".join(missing)


def test_every_subcommand_shows_its_own_usage():
    for path, parser in parsers(build_parser()):
        assert parser.format_usage().startswith(f"usage: {path}"), (path, parser.format_usage())


def test_help_texts_give_values_not_constant_names():
    """`mlvq render --help` said "more than PROGRESS_ROWS rows" and never gave the value. Names
    of environment variables (MLVQ_PORT...) are what a user types, and stay."""
    named, render_help = {}, ""
    for path, parser in parsers(build_parser()):
        text = " ".join([parser.description or "", parser.epilog or "",
                         *(a.help or "" for a in parser._actions)])
        render_help = text if path == "mlvq render" else render_help
        for word in re.findall(r"\b[A-Z][A-Z0-9]*_[A-Z0-9_]+\b", text):
            if not word.startswith(("MLVQ_", "PYOPENCL_", "POCL_", "OCL_", "XDG_")):
                named.setdefault(path, set()).add(word)
    assert not named, named
    assert "more than 1,048,576 rows report their progress" in " ".join(render_help.split())
