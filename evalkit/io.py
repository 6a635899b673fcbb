"""Atomic file output: a stage writes to a temporary name and renames, so a killed run never
leaves a half-written file where a finished one is expected."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def temp_beside(path: str | os.PathLike, suffix: str = ".tmp") -> Path:
    """A new empty temporary file next to ``path`` (hidden name, so it is never mistaken for a
    finished output), with the permissions a plain ``open()`` would give; rename it over ``path``
    when it is complete. mkstemp alone makes it private (0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, _default_mode())
    return Path(tmp)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **kwargs) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on clean exit it replaces ``path``, on error it goes.

    ``mode`` is ``"w"`` (text, UTF-8 unless ``encoding`` is given) or ``"wb"``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    tmp = temp_beside(path)
    if mode == "w":
        kwargs.setdefault("encoding", "utf-8")
        kwargs.setdefault("newline", "")
    try:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------------------------
# Reading a stage's CSV back


def read_table(path: str | os.PathLike, columns: dict[str, str], *, hint: str = ""):
    """A CSV a stage wrote, checked column by column; returns a pandas DataFrame.

    ``columns`` maps each required column to its kind: ``"text"`` (a non-empty string, never taken
    for a number or NaN, so a source named ``NA`` or ``1`` stays that name), ``"int"``, ``"float"``,
    and the same with ``"?"`` where a cell may be empty (NaN for numbers, ``""`` for text). Other
    columns are kept, as numbers where every cell is one. A problem is an
    :class:`~evalkit.errors.InputError` naming the file, the line and the column; ``hint`` (say,
    which command writes the file) ends its message.
    """
    import pandas as pd

    from evalkit.errors import EvalkitError, InputError

    path = Path(path)
    tail = f" ({hint})" if hint else ""
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except FileNotFoundError:
        raise EvalkitError(f"{path}: no such file{tail}") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(path, None, None, f"not a CSV table: {str(exc).strip().splitlines()[0]}{tail}") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(path, 1, None, f"missing columns {', '.join(missing)}{tail}")
    for col in df.columns:
        kind = columns.get(col)
        cells = df[col].str.strip()
        empty = cells.eq("") | cells.str.lower().eq("nan")
        if kind is None:
            numbers = pd.to_numeric(cells.where(~empty), errors="coerce")
            if len(df) and not (numbers.isna() & ~empty).any():
                df[col] = numbers
            continue
        optional = kind.endswith("?")
        kind = kind.rstrip("?")
        if not optional and empty.any():
            line = int(empty.to_numpy().argmax()) + 2  # line 1 is the header
            raise InputError(path, line, col, f"empty{tail}")
        if kind == "text":
            continue
        numbers = pd.to_numeric(cells.where(~empty), errors="coerce")
        bad = numbers.isna() & ~empty
        if kind == "int":
            bad |= numbers.notna() & (numbers != numbers.round())
        if bad.any():
            i = int(bad.to_numpy().argmax())
            word = "a whole number" if kind == "int" else "a number"
            raise InputError(path, i + 2, col, f"expected {word}, got {df[col].iloc[i]!r}{tail}")
        df[col] = numbers.astype("Int64" if optional else "int64") if kind == "int" else numbers.astype(float)
    return df
