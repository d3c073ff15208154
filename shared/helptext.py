"""Help for every subcommand of the three programs: a one-line help, positional help, examples.

Each program keeps its own :class:`HelpTables` (``groundstation.helptext``,
``relay.cli``, ``onboard.helptext``) and calls :func:`document` on its finished parser,
which fills in what the parser's definition left out, so that the definition stays short
and a new command only needs a table entry. The tests (``tests/groundstation/test_cli_help.py``,
``tests/test_cli_help.py``) fail for a command or positional argument without one.

Examples end the ``--help`` output, one per line, as written (not re-wrapped); any
other epilog text stays above them, wrapped as argparse wraps it.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    _SubParsersAction = argparse._SubParsersAction[argparse.ArgumentParser]
else:
    _SubParsersAction = argparse._SubParsersAction

EXAMPLES_HEADING = "examples:\n"


@dataclass(frozen=True)
class HelpTables:
    """What :func:`document` fills in; keys are full subcommand names ("param set").

    The program itself is the name ``""`` (its own examples, for a program whose main
    use takes no subcommand, as ``relay`` and ``quad-sim``).
    """

    help: Mapping[str, str] = field(default_factory=dict)
    """One-line help for subcommands whose parser gives no ``help=`` of its own."""
    positionals: Mapping[tuple[str, str], str] = field(default_factory=dict)
    """``(subcommand, dest)`` -> help of a positional argument without ``help=``."""
    examples: Mapping[str, Sequence[str]] = field(default_factory=dict)
    """Runnable command lines shown last in the subcommand's ``--help``."""


class ExamplesHelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, except that an ``examples:`` block is printed as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        head, sep, examples = text.partition(EXAMPLES_HEADING)
        if not sep:
            return super()._fill_text(text, width, indent)
        out = super()._fill_text(head, width, indent) + "\n\n" if head.strip() else ""
        lines = (sep + examples).splitlines()
        return out + "\n".join(indent + line for line in lines)


class FirstWordOnly(_SubParsersAction):
    """Subcommands that ``main`` dispatches itself, before parsing, as the first word only.

    They stay in the parser's tree, so ``--help`` lists them and :func:`document` fills in
    their help; a subcommand typed after the program's own options is a usage error
    (``add_subparsers(action=FirstWordOnly)``), never parsed into the program's options.
    """

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        name = values[0] if isinstance(values, list) and values else str(values)
        parser.error(f"{name} must be the first word: {parser.prog} {name} ...")


def _subparsers(p: argparse.ArgumentParser) -> argparse._SubParsersAction[argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a
    raise LookupError("no subcommands")


def commands(
    p: argparse.ArgumentParser, prefix: str = ""
) -> list[tuple[str, argparse.ArgumentParser, str | None]]:
    """(name, parser, one-line help) for every subcommand, nested ones as "param set"."""
    out: list[tuple[str, argparse.ArgumentParser, str | None]] = []
    try:
        sub = _subparsers(p)
    except LookupError:
        return out
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, sp in sub.choices.items():
        full = f"{prefix}{name}"
        out.append((full, sp, helps.get(name)))
        out += commands(sp, full + " ")
    return out


def subcommand(p: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    """The parser of subcommand ``name`` ("param set") in ``p``'s tree."""
    for full, sp, _ in commands(p):
        if full == name:
            return sp
    raise LookupError(name)


def document_one(p: argparse.ArgumentParser, tables: HelpTables, name: str) -> None:
    """Positional help and examples on the single parser ``p``, known as ``name`` in ``tables``."""
    for a in p._actions:
        if not a.option_strings and a.help is None and (name, a.dest) in tables.positionals:
            a.help = tables.positionals[(name, a.dest)]
    examples = tables.examples.get(name)
    if examples and EXAMPLES_HEADING not in (p.epilog or ""):
        block = EXAMPLES_HEADING + "\n".join(f"  {e}" for e in examples)
        p.epilog = f"{p.epilog}\n\n{block}" if p.epilog else block
        p.formatter_class = ExamplesHelpFormatter


def document(p: argparse.ArgumentParser, tables: HelpTables, prefix: str = "") -> None:
    """Fill in help lines, positional help and example epilogs on ``p`` and its subcommands."""
    if not prefix:
        document_one(p, tables, "")
    try:
        sub = _subparsers(p)
    except LookupError:
        return
    listed = {a.dest for a in sub._choices_actions}
    for name in sub.choices:  # a subcommand added without help= is not listed: list it
        if name not in listed and f"{prefix}{name}" in tables.help:
            pseudo = sub._ChoicesPseudoAction(name, (), tables.help[f"{prefix}{name}"])
            sub._choices_actions.append(pseudo)
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, sp in sub.choices.items():
        full = f"{prefix}{name}"
        if sp.description is None and helps.get(name):
            sp.description = helps[name]
        document_one(sp, tables, full)
        document(sp, tables, full + " ")
