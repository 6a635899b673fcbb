"""Argument types and the parser class that every command-line module shares.

They live apart from :mod:`evalkit.cli` so that a stage or a package registering its own
subcommands (``register(subparsers)``) depends on these helpers, never on the top-level CLI.
"""

from __future__ import annotations

import argparse

MAX_COUNT = 10_000_000  # no count on evalkit's command line means more; a larger one is a typo


def positive_int(text: str, maximum: int = MAX_COUNT) -> int:
    """A count within 1..``maximum``."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text[:40]!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    if value > maximum:
        raise argparse.ArgumentTypeError(f"must be at most {maximum:,}, got {text[:40]}")
    return value


def count_up_to(maximum: int):
    """An argument type: a count within 1..``maximum`` (for counts with a tighter sane bound)."""

    def parse(text: str) -> int:
        return positive_int(text, maximum)

    parse.__name__ = "count"
    return parse


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text[:40]!r}") from None


def share(text: str) -> float:
    """A share within (0, 1], such as an overlap threshold."""
    value = _number(text)
    if not 0 < value <= 1:  # NaN fails this too
        raise argparse.ArgumentTypeError(f"must be within (0, 1], got {text}")
    return value


def fraction(text: str) -> float:
    """A share within [0, 1], where none at all is allowed (e.g. simulated careless workers)."""
    value = _number(text)
    if not 0 <= value <= 1:  # NaN fails this too
        raise argparse.ArgumentTypeError(f"must be within [0, 1], got {text}")
    return value


def port(text: str) -> int:
    """A TCP port number, 1..65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be within 1..65535, got {text}")
    return value


class Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line and exit status 2 (give it as ``parser_class``)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")
