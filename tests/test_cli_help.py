"""The command line explains itself: every option and argument of every command has help text,
and the top-level help reads as plain text (no reStructuredText quoting)."""

from __future__ import annotations

import argparse

from skynav import cli


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    top = cli.build_parser()
    out = [("skynav", top)]
    for action in top._actions:  # argparse offers no public walk over subcommands
        if isinstance(action, argparse._SubParsersAction):
            out += [(f"skynav {name}", parser) for name, parser in action.choices.items()]
    return out


def test_every_option_has_help() -> None:
    missing = [f"{name}: {'/'.join(a.option_strings) or a.dest}"
               for name, parser in _parsers() for a in parser._actions
               if not a.help and not isinstance(a, argparse._SubParsersAction)]
    assert missing == []


def test_the_top_level_help_shows_no_markup() -> None:
    text = cli.build_parser().format_help()
    assert "``" not in text
    assert "skynav run [--config FILE]" in text
