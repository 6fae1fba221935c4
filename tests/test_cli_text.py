"""The CLI's text: help paragraphs wrapped once (by the terminal, not also by the
source), plain tables whose columns line up whatever their cells."""

from __future__ import annotations

import re

from stackarena.platform.cli.common import aligned, unwrap
from stackarena.platform.cli.main import _register, app


def test_a_paragraph_becomes_one_line_and_list_items_and_examples_keep_theirs() -> None:
    text = """First line
    goes on.

    A paragraph
    over lines:
    - an item
    - another
    Example: platform demo"""
    assert unwrap(text) == (
        "First line goes on.\n\nA paragraph over lines:\n- an item\n- another\n"
        "Example: platform demo"
    )


def commands(group=app, prefix="platform"):
    for command in group.registered_commands:
        yield f"{prefix} {command.name or command.callback.__name__}", command
    for sub in group.registered_groups:
        yield from commands(sub.typer_instance, f"{prefix} {sub.name}")


def test_no_command_help_breaks_a_sentence_where_the_source_did() -> None:
    _register()
    seen = list(commands())
    assert len(seen) > 15
    for name, command in seen:
        assert command.help, name
        broken = re.search(r"[a-z,]\n[a-z(]", command.help)  # a sentence cut mid-way
        assert broken is None, f"{name}: {command.help[broken.start() - 30 : broken.end() + 30]!r}"


def test_a_plain_table_lines_its_columns_up_for_long_cells() -> None:
    lines = aligned(
        ["id", "sweep", "games", "settings"],
        [["1", "a-very-long-sweep-name", "2560/2560", "x, y"], ["12", "b", "0/40", "z"]],
        right=frozenset({0, 2}),
    )
    assert lines == [
        "id  sweep                       games  settings",
        " 1  a-very-long-sweep-name  2560/2560  x, y",
        "12  b                            0/40  z",
    ]
