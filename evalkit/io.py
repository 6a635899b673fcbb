"""Atomic file output: a stage writes to a temporary name and renames, so a killed run never
leaves a half-written file where a finished one is expected."""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any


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


def append_log(path: str | os.PathLike, record: Mapping[str, Any]) -> None:
    """Append one JSON line to a log: timings and other facts that differ between runs live there,
    not in the outputs, so the same inputs and seed give the same output bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(dict(record), sort_keys=True) + "\n")


# ---------------------------------------------------------------------------------------------- reading

BOM = b"\xef\xbb\xbf"


def decode_text(data: bytes, path: str | os.PathLike, first_line: int = 1) -> str:
    """UTF-8 text of a file's bytes, under the one policy every reader follows: a UTF-8 byte-order
    mark at the start is dropped, anything else that is not UTF-8 (or holds a NUL byte, the mark of
    a binary file) is an :class:`~evalkit.errors.InputError` naming the file and line."""
    from evalkit.errors import InputError

    if first_line == 1 and data.startswith(BOM):
        data = data[len(BOM) :]
    nul = data.find(b"\x00")
    if nul >= 0:
        raise InputError(path, first_line + data.count(b"\n", 0, nul), None,
                         "not UTF-8 text (a NUL byte: binary data, or UTF-16)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = first_line + data.count(b"\n", 0, exc.start)
        raise InputError(path, line, None, f"not UTF-8 text (byte 0x{data[exc.start]:02x})") from None


def read_text(path: str | os.PathLike) -> str:
    """A text input (config, manifest, CSV) as a string, by :func:`decode_text`'s policy; a missing
    or unreadable file is one line too."""
    from evalkit.errors import InputError

    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(path, None, None, "no such file") from None
    except OSError as exc:
        raise InputError(path, None, None, f"cannot read: {exc.strerror or exc}") from None
    return decode_text(data, path)


def parse_json(text: str, path: str | os.PathLike, line: int | None = None) -> object:
    """JSON from ``text``, strictly: NaN and Infinity are refused, and so is nesting too deep to
    parse (which ends in a RecursionError otherwise); errors name ``path`` and the line."""

    from evalkit.errors import InputError

    def constant(name: str) -> float:
        raise ValueError(f"{name} is not a number JSON allows")

    try:
        return json.loads(text, parse_constant=constant)
    except json.JSONDecodeError as exc:
        where = exc.lineno if line is None else line
        raise InputError(path, where, None, f"malformed JSON: {exc.msg} (column {exc.colno})") from None
    except RecursionError:
        raise InputError(path, line, None, "malformed JSON: nested too deeply") from None
    except ValueError as exc:  # a parse_constant refusal, or an integer of more digits than Python reads
        raise InputError(path, line, None, f"malformed JSON: {_short(exc)}") from None


def _short(exc: ValueError) -> str:
    """A parser's ValueError in a few words (Python's own message on long integers runs on)."""
    text = str(exc)
    return "an integer of more digits than can be read (over 4300)" if "integer string conversion" in text else text


def read_json(path: str | os.PathLike) -> object:
    """A JSON file by :func:`read_text` and :func:`parse_json`."""
    return parse_json(read_text(path), path)


# ---------------------------------------------------------------------------------------------- leftovers

# temp_beside's names: ".<target name>.<8 random characters><suffix starting .tmp>"
_TEMP_NAME = re.compile(r"\..+\.[A-Za-z0-9_]{8}\.tmp(\.[A-Za-z0-9]+)?")


def is_leftover(path: str | os.PathLike) -> bool:
    """Whether ``path`` is named as :func:`temp_beside` names its temporary files."""
    return _TEMP_NAME.fullmatch(Path(path).name) is not None


def remove_leftovers(folder: str | os.PathLike, *, recursive: bool = True, names: tuple[str, ...] = ()) -> int:
    """Delete the temporary files a killed run left in ``folder`` (and below, if ``recursive``);
    with ``names``, only those of these target files. A stage calls this for its own outputs
    before it starts, when no other writer of them runs. Returns how many went."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    found = folder.rglob(".*.tmp*") if recursive else folder.glob(".*.tmp*")
    gone = 0
    for p in found:
        if not is_leftover(p) or not p.is_file() or p.is_symlink():
            continue
        if names and not any(p.name.startswith(f".{n}.") for n in names):
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            gone += 1
    return gone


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
