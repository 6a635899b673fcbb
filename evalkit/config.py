"""Run configuration: one TOML file per run, checked completely before any work starts.

```toml
[run]                      # name, folder (default runs/<name>), seed
[data]                     # kind = "synthetic" | "jsonl" | "threedfront", room_type, split, ...
[generate]                 # variations (20), workers, batch (conditions per work item)
[sources.<name>]           # sampler = "<registered name>", and that sampler's options
[filter]  [render]  [study]  ...  # sections of later stages, read by those stages
```

Errors name the file, the line of the offending key (found in the text, since tomllib does not
report value positions) and the key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evalkit.errors import InputError
from evalkit.run import GROUND_TRUTH, load_toml

DATA_KINDS = ("synthetic", "jsonl", "threedfront")


def _line_of(text: str, section: str, key: str | None) -> int | None:
    """Line number of ``key`` inside ``[section]`` (or of the section header), if found."""
    lines = text.splitlines()
    header = re.compile(r"^\s*\[\s*" + re.escape(section).replace(r"\.", r"\s*\.\s*") + r"\s*\]\s*(#.*)?$")
    start = next((i for i, ln in enumerate(lines) if header.match(ln)), None)
    if start is None:
        return None
    if key is None:
        return start + 1
    pat = re.compile(r"^\s*[\"']?" + re.escape(key) + r"[\"']?\s*=")
    for i in range(start + 1, len(lines)):
        if re.match(r"^\s*\[", lines[i]):
            break
        if pat.match(lines[i]):
            return i + 1
    return start + 1


@dataclass
class Section:
    """A config section that reports problems by file, line and dotted key."""

    path: Path
    text: str
    name: str
    values: dict[str, Any]

    def error(self, key: str | None, message: str) -> InputError:
        fld = f"{self.name}.{key}" if key else self.name
        return InputError(self.path, _line_of(self.text, self.name, key), fld, message)

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = None, *, required: bool = False,
            choices: tuple | None = None, minimum: float | None = None) -> Any:  # fmt: skip
        if key not in self.values:
            if required:
                raise self.error(None, f"missing key {key!r}")
            return default
        value = self.values[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            ok, value = True, float(value)
        if not ok:
            names = " or ".join(k.__name__ for k in kinds)
            raise self.error(key, f"must be {names}, got {type(value).__name__} {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(map(str, choices))}, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"must be >= {minimum}, got {value!r}")
        return value

    def path_value(self, key: str, *, required: bool = False, must_exist: bool = True) -> Path | None:
        """A path relative to the config file's folder."""
        raw = self.get(key, str, required=required)
        if raw is None:
            return None
        p = Path(raw).expanduser()
        if not p.is_absolute():
            p = (self.path.parent / p).resolve()
        if must_exist and not p.exists():
            raise self.error(key, f"no such file or folder: {p}")
        return p


@dataclass
class SourceSpec:
    """One source of layouts: a name in the run, a registered sampler, its options."""

    name: str
    sampler: str
    options: dict[str, Any]
    in_sets: bool = True  # False: its intersections do not discard sets (e.g. the study's sentinel)


@dataclass
class RunConfig:
    path: Path
    raw: dict[str, Any]
    name: str
    folder: Path
    seed: int
    data: dict[str, Any]
    variations: int
    batch: int
    workers: int
    sources: list[SourceSpec] = field(default_factory=list)
    text: str = ""

    def section(self, name: str) -> Section:
        values = self.raw.get(name, {})
        if not isinstance(values, dict):
            raise Section(self.path, self.text, name, {}).error(None, "must be a table")
        return Section(self.path, self.text, name, values)


def load_config(path: str | Path, *, folder: str | Path | None = None) -> RunConfig:
    """Parse and check a run configuration; every problem is an :class:`InputError`."""
    path = Path(path).resolve() if Path(path).exists() else Path(path)
    raw = load_toml(path)
    text = path.read_text(encoding="utf-8")

    def sec(name: str) -> Section:
        values = raw.get(name, {})
        if not isinstance(values, dict):
            raise InputError(path, _line_of(text, name, None), name, "must be a table")
        return Section(path, text, name, values)

    run = sec("run")
    name = run.get("name", str, default=path.stem)
    if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise run.error("name", f"use letters, digits, '.', '_' or '-' only, got {name!r}")
    seed = run.get("seed", int, default=0)
    if folder is not None:
        out = Path(folder)
    elif "folder" in run.values:
        out = run.path_value("folder", must_exist=False)
    else:
        out = Path("runs") / name

    data = sec("data")
    kind = data.get("kind", str, default="synthetic", choices=DATA_KINDS)
    data_cfg: dict[str, Any] = {"kind": kind, "room_type": data.get("room_type", str, default="bedroom")}
    data_cfg["split"] = data.get("split", str, default="val")
    if kind == "synthetic":
        from evalkit.datasets import synthetic

        if data_cfg["room_type"] not in synthetic.ROOM_TYPES:
            raise data.error("room_type", f"must be one of {', '.join(synthetic.ROOM_TYPES)}")
        if data_cfg["split"] not in synthetic.SPLITS:
            raise data.error("split", f"must be one of {', '.join(synthetic.SPLITS)}")
        data_cfg["rooms"] = data.get("rooms", int, default=50, minimum=1)
        data_cfg["train_rooms"] = data.get("train_rooms", int, default=500, minimum=1)
        data_cfg["seed"] = data.get("seed", int, default=seed)
    elif kind == "jsonl":
        data_cfg["path"] = str(data.path_value("path", required=True))
        train = data.path_value("train_path")
        data_cfg["train_path"] = str(train) if train else None
        data_cfg["limit"] = data.get("limit", int, default=None, minimum=1)
    else:
        data_cfg["front"] = str(data.path_value("front", required=True))
        data_cfg["future"] = str(data.path_value("future", required=True))
        splits = data.path_value("splits", required=True)
        data_cfg["splits"] = str(splits)
        data_cfg["limit"] = data.get("limit", int, default=None, minimum=1)
        data_cfg["seed"] = data.get("seed", int, default=seed)
        data_cfg["filter"] = data.get("filter", str, default=None, choices=("atiss",))
        for key in ("invalid_rooms", "blacklist"):
            p = data.path_value(key)
            if p is not None and data_cfg["filter"] is None:
                raise data.error(key, 'needs filter = "atiss"')
            data_cfg[key] = str(p) if p is not None else None

    gen = sec("generate")
    variations = gen.get("variations", int, default=20, minimum=1)
    batch = gen.get("batch", int, default=4, minimum=1)
    workers = gen.get("workers", int, default=1, minimum=1)

    srcs = raw.get("sources", {})
    if not isinstance(srcs, dict) or not srcs:
        raise InputError(path, None, "sources", "needs at least one [sources.<name>] table")
    sources = []
    for sname, spec in srcs.items():
        s = Section(path, text, f"sources.{sname}", spec if isinstance(spec, dict) else {})
        if not isinstance(spec, dict):
            raise s.error(None, "must be a table")
        if not re.fullmatch(r"[A-Za-z0-9._-]+", sname):
            raise s.error(None, f"source names use letters, digits, '.', '_' or '-' only, got {sname!r}")
        sampler = s.get("sampler", str, required=True)
        in_sets = s.get("filter", bool, default=True)
        opts = {k: v for k, v in spec.items() if k not in ("sampler", "filter")}
        sources.append(SourceSpec(sname, sampler, opts, in_sets))
    if GROUND_TRUTH not in {s.name for s in sources}:
        sources.insert(0, SourceSpec(GROUND_TRUTH, "ground-truth", {}))
    cfg = RunConfig(path, raw, name, Path(out), seed, data_cfg, variations, batch, workers, sources, text)
    return cfg
