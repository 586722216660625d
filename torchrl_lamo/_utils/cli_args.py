"""What every command line of the package shares: an ``argparse`` parser that never accepts an
abbreviated flag (``--rat`` is not ``--ratio``) and reports a parse error as one ``error: ...``
line (exit 2, no usage block), and ``type=`` checkers that refuse out-of-range, NaN and inf
values while parsing, naming the flag."""

from __future__ import annotations

import argparse
import difflib
import math
import re
import sys

__all__ = ["OneLineErrors", "ArgumentParser", "one_line_error", "positive_int", "nonneg_int", "seed_int",
           "finite_float", "nonneg_float", "positive_float", "unit_ratio", "MAX_SEED"]

MAX_SEED = 2**32 - 1


def one_line_error(parser: argparse.ArgumentParser, message: str):
    """argparse's error as one ``error: ...`` line on stderr and exit 2; an unknown flag that starts
    a known one (an abbreviation) or resembles one says which."""
    hints = []
    # argparse's parse_args reports flags no action took as "unrecognized arguments: ..." (through
    # gettext: under a translated locale the match fails and the line comes without a hint)
    m = re.match(r"unrecognized arguments: (.*)", message)
    if m:
        known = sorted({o for a in _all_actions(parser) for o in a.option_strings
                        if o.startswith("--") and "_" not in o})
        for tok in m.group(1).split():
            flag = tok.split("=", 1)[0]
            if not flag.startswith("--"):
                continue
            near = [o for o in known if o.startswith(flag)] or difflib.get_close_matches(flag, known, n=1, cutoff=0.75)
            if near:
                hints.append(f"{flag} is not a flag (never abbreviated): did you mean {' or '.join(near[:3])}?")
    message = message.rstrip(".")
    print(f"error: {message}; {' '.join(hints)}" if hints else f"error: {message} (see --help).", file=sys.stderr)
    sys.exit(2)


def _all_actions(parser: argparse.ArgumentParser):
    """Every action of ``parser`` and of its sub-commands' parsers, for the hint only.

    argparse has no public way to list a parser's options, so this reads ``parser._actions``
    (every action, those of argument groups too: HfArgumentParser puts a dataclass with an
    ``_argument_group_name`` in a group) and recognises a sub-command action by
    ``argparse._SubParsersAction``, whose public ``choices`` maps each name to its parser. Both
    have been argparse's since Python 3.2 (argcomplete reads them the same way). Should they
    change, there is no hint; the error line itself does not depend on them."""
    actions = getattr(parser, "_actions", ())
    yield from actions
    subcommands = getattr(argparse, "_SubParsersAction", ())
    for action in actions:  # a sub-command's own flags
        if subcommands and isinstance(action, subcommands):
            for sub in action.choices.values():
                yield from _all_actions(sub)


class OneLineErrors:
    """Mixin for an ``argparse.ArgumentParser`` (sub)class: no abbreviations, one-line errors.
    Sub-command parsers are made of the same class, so they inherit both."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):  # argparse's hook
        one_line_error(self, message)


class ArgumentParser(OneLineErrors, argparse.ArgumentParser):
    pass


def _number(text: str, kind):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
    return value


def _ranged(kind, ok, rule: str, name: str):
    def parse(text: str):
        value = _number(text, kind)
        if not ok(value):
            raise argparse.ArgumentTypeError(f"{text}: must be {rule}")
        return value

    parse.__name__ = name
    return parse


positive_int = _ranged(int, lambda v: v >= 1, ">= 1", "positive_int")
nonneg_int = _ranged(int, lambda v: v >= 0, ">= 0", "nonneg_int")
seed_int = _ranged(int, lambda v: 0 <= v <= MAX_SEED, f"in [0, {MAX_SEED}]", "seed_int")
finite_float = _ranged(float, lambda v: True, "finite", "finite_float")
nonneg_float = _ranged(float, lambda v: v >= 0, ">= 0", "nonneg_float")
positive_float = _ranged(float, lambda v: v > 0, "> 0", "positive_float")
unit_ratio = _ranged(float, lambda v: 0 < v <= 1, "in (0, 1]", "unit_ratio")
