"""Errors a user can cause, reported as one line naming where the problem is.

The CLI turns every :class:`EvalkitError` into a single line on stderr and exit status 2; anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations


class EvalkitError(Exception):
    """A problem with the user's input, configuration or environment (exit status 2)."""


class OptionError(EvalkitError):
    """A bad value of one option of a config section, found by the section's owner; ``where`` names
    the file (and section). The run-config checker turns it into an :class:`InputError` that names
    the line of the key as well."""

    def __init__(self, where: object, key: str, message: str, section: str | None = None):
        self.where, self.key, self.message, self.section = str(where), key, message, section
        super().__init__(f"{where}: [{section}] {key}: {message}" if section else f"{where}: {key}: {message}")

    def __reduce__(self):
        return (type(self), (self.where, self.key, self.message, self.section))


class InputError(EvalkitError):
    """Bad content in an input file, located by file, line and field.

    ``str(err)`` is the one line the CLI prints, e.g.
    ``rooms.jsonl:12: objects[3].w: must be >= 0, got -0.5``.
    """

    def __init__(self, path: object, line: int | None, field: str | None, message: str):
        self.path = str(path)
        self.line = line
        self.field = field
        self.message = message
        where = self.path if line is None else f"{self.path}:{line}"
        text = f"{where}: {field}: {message}" if field else f"{where}: {message}"
        super().__init__(text)

    def __reduce__(self):  # so the error crosses process boundaries (worker pools, Dask) intact
        return (type(self), (self.path, self.line, self.field, self.message))
