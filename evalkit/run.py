"""The run folder: where each stage reads the previous stage's files and writes its own.

```
runs/<name>/config.toml   manifest.json
  layouts/<source>/<floor_plan_id>.jsonl     one file per floor plan, one layout per variation
  sets.csv                                   every set, kept or discarded with the reason
  scores.csv   renders/<source>/<stem>.{mp4,webp,gif,png}   study/   results/   report/
```

Layout ids are ``<floor_plan_id>/<source>/<variation:02d>``; a set is one floor plan and one
variation index (``set_id = <floor_plan_id>/<variation:02d>``) with one layout per source, ground
truth included. This module holds the names and the few shared rules (e.g. which sets the study
uses), so every stage agrees on them.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evalkit.errors import EvalkitError

GROUND_TRUTH = "ground-truth"


def layout_id(floor_plan_id: str, source: str, variation: int) -> str:
    return f"{floor_plan_id}/{source}/{variation:02d}"


def set_id(floor_plan_id: str, variation: int) -> str:
    return f"{floor_plan_id}/{variation:02d}"


def safe_name(text: str) -> str:
    """A file-name-safe form of an id: ``bedroom-0012/full/07`` -> ``bedroom-0012__full__07``; it
    follows :data:`NAME` (so never ``.`` or ``..``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text.replace("/", "__")).strip("_").lstrip(".-_") or "item"


# Names of runs and sources, and every file name made from an id: a letter or digit first (so never
# "." or ".." or a hidden file), then letters, digits, ".", "_" or "-"; never a path.
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,199}")


def check_name(name: object, what: str = "name") -> str:
    """``name`` if it follows :data:`NAME`, else an :class:`EvalkitError` saying so."""
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise EvalkitError(f"{what} {name!r}: use a letter or digit first, then letters, digits, '.', '_' "
                           "or '-' (at most 200 characters)")  # fmt: skip
    return name


def within(parent: str | Path, *names: str, what: str = "name") -> Path:
    """``parent/names[0]/names[1]...``, the one way every stage builds a path from a name: each part
    must follow :data:`NAME`, and the path (symbolic links followed) must lie inside ``parent``, so
    nothing is ever written or deleted outside it."""
    parent = Path(parent)
    path = parent.joinpath(*(check_name(n, what) for n in names))
    base = parent.resolve()
    target = path.resolve()
    if target == base or not target.is_relative_to(base):
        raise EvalkitError(f"{path}: lies outside {parent}; nothing is written or deleted there")
    return path


def file_names(ids: list[str], what: str = "floor plan ids") -> dict[str, str]:
    """``id -> safe_name(id)``; two ids that give one file name (``room 1``, ``room_1``) would
    overwrite each other, so they are an :class:`EvalkitError` naming both."""
    seen: dict[str, str] = {}
    out: dict[str, str] = {}
    for i in ids:
        name = safe_name(i)
        if name in seen and seen[name] != i:
            raise EvalkitError(f"{what} {seen[name]!r} and {i!r} give the same file name {name!r}; rename one")
        seen[name] = i
        out[i] = name
    return out


@dataclass(frozen=True)
class RunFolder:
    root: Path

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", Path(root))

    # files and folders
    @property
    def config_path(self) -> Path:
        return self.root / "config.toml"

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def layouts_dir(self) -> Path:
        return self.root / "layouts"

    @property
    def sets_csv(self) -> Path:
        return self.root / "sets.csv"

    @property
    def scores_csv(self) -> Path:
        return self.root / "scores.csv"

    @property
    def renders_dir(self) -> Path:
        return self.root / "renders"

    @property
    def study_dir(self) -> Path:
        return self.root / "study"

    @property
    def results_dir(self) -> Path:
        return self.root / "results"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    def source_dir(self, source: str) -> Path:
        """``layouts/<source>``, checked by :func:`within` (the folder a changed source deletes)."""
        return within(self.layouts_dir, source, what="source name")

    def layouts_path(self, source: str, floor_plan_id: str) -> Path:
        return within(self.layouts_dir, source, f"{safe_name(floor_plan_id)}.jsonl", what="source name")

    def render_stem(self, source: str, layout_id: str) -> Path:
        """``renders/<source>/<safe layout id>``; add ``.mp4``, ``.png`` ... for each output."""
        return within(self.renders_dir, source, safe_name(layout_id), what="source name")

    def sources(self) -> list[str]:
        """Sources that have layouts, ground truth first."""
        if not self.layouts_dir.is_dir():
            return []
        names = sorted(p.name for p in self.layouts_dir.iterdir() if p.is_dir())
        return sorted(names, key=lambda n: n != GROUND_TRUTH)

    def config(self) -> dict[str, Any]:
        """The run's configuration (``config.toml``)."""
        return load_toml(self.config_path)

    def require(self, path: Path, stage: str) -> Path:
        if not path.exists():
            raise EvalkitError(f"{path} is missing: run `evalkit {stage} {self.root}` first")
        return path


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing file, bytes that are not UTF-8 text (a leading byte-order mark is
    dropped, as by every reader) or a syntax error is one line naming the file (and line)."""
    from evalkit.io import read_text

    path = Path(path)
    text = read_text(path)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise EvalkitError(f"{path}: {exc}") from None
    except RecursionError:
        raise EvalkitError(f"{path}: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python reads
        from evalkit.io import _short

        raise EvalkitError(f"{path}: {_short(exc)}") from None


def choose_study_sets(kept_set_ids: list[str], n: int, seed: int) -> list[str]:
    """The ``n`` kept sets the study uses (seeded, independent of the order given); rendering and
    study building both call this, so they agree without either reading the other's output."""
    import numpy as np

    ids = sorted(kept_set_ids)
    if n >= len(ids):
        return ids
    rng = np.random.default_rng(seed)
    picked = rng.choice(len(ids), size=n, replace=False)
    return [ids[i] for i in sorted(picked)]
