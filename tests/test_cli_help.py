"""Every option of every ``navapp`` command says what it is in ``--help``, and sizes are
given in millimetres, named in the option."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

from navapp.cli import build_parser


def commands(
    parser: argparse.ArgumentParser, name: str = "navapp"
) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """``(command line, parser)`` of the parser and of every sub-command below it."""
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, p in action.choices.items():
                yield from commands(p, f"{name} {sub}")


def options(parser: argparse.ArgumentParser) -> Iterator[argparse.Action]:
    for action in parser._actions:
        if not isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            yield action


def test_every_option_of_every_command_has_a_help_line() -> None:
    walked = list(commands(build_parser()))
    assert len(walked) > 10 and any(c == "navapp calibrate intrinsics" for c, _ in walked)
    missing = [
        f"{cmd} {'/'.join(a.option_strings) or a.dest}"
        for cmd, p in walked
        for a in options(p)
        if not a.help or a.help == argparse.SUPPRESS
    ]
    assert not missing, "options without a --help line:\n" + "\n".join(missing)


def test_sizes_on_the_command_line_are_millimetres() -> None:
    """A size option ends in -mm; the metres spellings left are deprecated aliases."""
    metres = [
        (cmd, opt, a.help)
        for cmd, p in commands(build_parser())
        for a in options(p)
        for opt in a.option_strings
        if opt.endswith("-m")
    ]
    assert metres and all(h.startswith("deprecated") for _, _, h in metres), metres
