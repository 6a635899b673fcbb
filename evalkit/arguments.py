"""Argument types and the parser class that every command-line module shares.

They live apart from :mod:`evalkit.cli` so that a stage or a package registering its own
subcommands (``register(subparsers)``) depends on these helpers, never on the top-level CLI.
"""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


class Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line and exit status 2 (give it as ``parser_class``)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")
