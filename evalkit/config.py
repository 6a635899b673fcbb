"""Run configuration: one TOML file per run, checked completely before any work starts.

```toml
[run]                      # name, folder (default runs/<name>), seed
[data]                     # kind = "synthetic" | "jsonl" | "threedfront", room_type, split, ...
[generate]                 # variations (20), workers, batch (conditions per work item, 24)
[sources.<name>]           # sampler = "<registered name>", and that sampler's options
[filter]  [render]  [study]  ...  # sections of later stages, declared by those stages
```

Every section is declared once, by the package that owns it, with :func:`register_section`: its
keys (type, default, bounds) and, where the owner needs more, a check of its own. The modules in
:data:`SECTION_MODULES` declare theirs when imported; a new stage adds its module there. So
:func:`load_config` checks the whole file — unknown sections and keys (with "did you mean" for a
near miss), types, bounds — before any stage runs, and a later stage reading its section gets the
same checked values. A source's options belong to its sampler and stay open here: the sampler
checks them when it is built (``generate`` builds every sampler before any work).

Errors name the file, the line of the offending key (found in the text, since tomllib does not
report value positions) and the key.
"""

from __future__ import annotations

import difflib
import importlib
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evalkit.errors import EvalkitError, InputError, OptionError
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
            choices: tuple | None = None, minimum: float | None = None, maximum: float | None = None,
            above: float | None = None, unit: str = "") -> Any:  # fmt: skip
        """The value of ``key``, checked: its type, ``choices``, and bounds (``minimum``/``maximum``
        inclusive, ``above`` exclusive; floats must be finite; ``unit`` is named in the error)."""
        if key not in self.values:
            if required:
                raise self.error(None, f"missing key {key!r}")
            return default
        value = self.values[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            names = " or ".join(k.__name__ for k in kinds)
            shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
            raise self.error(key, f"must be {names}, got {type(value).__name__} {shown}")
        if choices is not None and value not in choices:
            close = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise self.error(key, f"must be one of {', '.join(map(str, choices))}, got {value!r}{hint}")
        if isinstance(value, float) and not math.isfinite(value):
            raise self.error(key, f"must be a finite number, got {value}")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            # compared before any conversion, so a 400-digit integer is out of range, not an overflow
            if (above is not None and not value > above) or (minimum is not None and value < minimum) or \
                    (maximum is not None and value > maximum):  # fmt: skip
                digits = len(str(value))
                shown = f"{value:g}" if isinstance(value, float) else (str(value) if digits <= 24 else
                                                                       f"a {digits}-digit number")  # fmt: skip
                span = _range_text(minimum, maximum, above)
                raise self.error(key, f"must be {span}{' ' + unit if unit else ''}, got {shown}")
            if float in kinds and int not in kinds:
                value = float(value)
        return value

    def take(self, key: str, spec: Key) -> Any:
        """The value of ``key`` checked by its declaration."""
        return self.get(key, spec.kind, spec.default, required=spec.required, choices=spec.choices,
                        minimum=spec.minimum, maximum=spec.maximum, above=spec.above, unit=spec.unit)

    def check_keys(self, keys: Mapping[str, Any]) -> None:
        """Refuse a key not in ``keys``, suggesting the nearest known one."""
        for key in self.values:
            if key not in keys:
                raise self.error(key, unknown("key", key, list(keys)))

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


def _range_text(minimum: float | None, maximum: float | None, above: float | None) -> str:
    """``within 1..1000``, ``within (0, 1]``, ``>= 1``, ``> 0`` or ``<= 5``."""
    def g(x: float) -> str:
        return str(x) if isinstance(x, int) else f"{x:g}"

    if maximum is not None and above is not None:
        return f"within ({g(above)}, {g(maximum)}]"
    if maximum is not None and minimum is not None:
        return f"within {g(minimum)}..{g(maximum)}"
    if above is not None:
        return f"> {g(above)}"
    return f">= {g(minimum)}" if minimum is not None else f"<= {g(maximum)}"


def unknown(what: str, name: str, known: list[str]) -> str:
    """``unknown key 'variation' (did you mean 'variations'?)``, or the known names if none is near."""
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    if close:
        return f"unknown {what} {name!r} (did you mean {close[0]!r}?)"
    return f"unknown {what} {name!r}; known: {', '.join(sorted(known)) or '(none)'}"


@dataclass(frozen=True)
class Key:
    """One declared key: its type(s), default and bounds (see :meth:`Section.get`)."""

    kind: type | tuple[type, ...]
    default: Any = None
    minimum: float | None = None
    maximum: float | None = None
    above: float | None = None
    choices: tuple | None = None
    unit: str = ""
    required: bool = False
    help: str = ""  # one line for a reader of the declaration


@dataclass(frozen=True)
class SectionSpec:
    """A section's declaration: ``keys`` maps each known key to its :class:`Key` (or ``None`` when
    ``check`` alone checks it); ``check(section)`` does what declarations cannot (relations between
    keys, an owner's own parser) and raises :class:`InputError` or another ``EvalkitError``."""

    keys: Mapping[str, Key | None]
    check: Callable[[Section], Any] | None = None
    open_keys: bool = False  # plug-ins add keys beyond ``keys``: ``check`` alone refuses unknown ones


SECTIONS: dict[str, SectionSpec] = {}

# Modules that declare sections of the run configuration when imported (by name, lazily, so this
# module depends on none of them; a package that is not installed leaves its section unknown).
SECTION_MODULES = (
    "evalkit.stages",  # [filter]
    "evalkit.render.batch",  # [render]
    "evalkit.pipeline",  # [pipeline]
    "study.config",  # [study]
    "evalkit.metrics.options",  # [metrics]
)


def register_section(name: str, keys: Mapping[str, Key | None], check: Callable[[Section], Any] | None = None, *,
                     open_keys: bool = False) -> None:  # fmt: skip
    """Declare section ``[name]`` of the run configuration (its owner calls this once). With
    ``open_keys``, plug-ins declare keys of the section too and ``check`` alone refuses unknown keys."""
    if name in SECTIONS and SECTIONS[name].keys != keys:
        raise ValueError(f"config section [{name}] is declared twice")
    SECTIONS[name] = SectionSpec(dict(keys), check, open_keys)


def sections() -> dict[str, SectionSpec]:
    """Every declared section (the modules of :data:`SECTION_MODULES` imported first)."""
    for module in SECTION_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module and not module.startswith(f"{exc.name}."):
                raise
    return SECTIONS


def check_section(section: Section) -> dict[str, Any]:
    """Check a declared section completely; returns its declared keys' values, defaults filled in."""
    spec = sections()[section.name]
    if not spec.open_keys:
        section.check_keys(spec.keys)
    out = {k: section.take(k, key) for k, key in spec.keys.items() if key is not None}
    if spec.check is not None:
        try:
            spec.check(section)
        except OptionError as exc:  # the owner's parser named the key: name its line too
            raise section.error(exc.key, exc.message) from None
    return out


def read_section(config_path: str | Path, name: str) -> dict[str, Any]:
    """Section ``[name]`` of a run's saved configuration, checked by its declaration (defaults when
    the file or the section is absent)."""
    path = Path(config_path)
    if not path.exists():
        return check_section(Section(path, "", name, {}))
    raw, text = _read(path)
    values = raw.get(name, {})
    if not isinstance(values, dict):
        raise InputError(path, _line_of(text, name, None), name, "must be a table")
    return check_section(Section(path, text, name, values))


def _read(path: Path) -> tuple[dict[str, Any], str]:
    from evalkit.io import read_text

    raw = load_toml(path)
    return raw, read_text(path)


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


# Sane bounds: far beyond any real run, small enough that a typo fails now instead of running forever.
MAX_SEED = 2**63 - 1
MAX_ROOMS = 100_000  # floor plans of a synthetic split
MAX_TRAIN_ROOMS = 1_000_000
MAX_LIMIT = 10_000_000
MAX_VARIATIONS = 1_000
MAX_BATCH = 10_000
MAX_WORKERS = 1_024

RUN_KEYS: dict[str, Key | None] = {
    "name": None,  # checked by the name rule (evalkit.run.NAME)
    "folder": Key(str),
    "seed": Key(int, 0, minimum=0, maximum=MAX_SEED),
}
# [data]: keys of every kind, then those of one kind only
DATA_KEYS: dict[str, Key | None] = {
    "kind": Key(str, "synthetic", choices=DATA_KINDS),
    "room_type": Key(str, "bedroom"),
    "split": Key(str, "val"),
    "rooms": Key(int, 50, minimum=1, maximum=MAX_ROOMS),
    "train_rooms": Key(int, 500, minimum=1, maximum=MAX_TRAIN_ROOMS),
    "seed": Key(int, None, minimum=0, maximum=MAX_SEED),
    "path": Key(str),
    "train_path": Key(str),
    "limit": Key(int, None, minimum=1, maximum=MAX_LIMIT),
    "front": Key(str),
    "future": Key(str),
    "splits": Key(str),
    "filter": Key(str, None, choices=("atiss",)),  # ATISS's own room selection (evalkit.datasets.atiss_selection)
    "invalid_rooms": Key(str),
    "blacklist": Key(str),
}
DATA_KIND_KEYS: dict[str, tuple[str, ...]] = {
    "synthetic": ("rooms", "train_rooms", "seed"),
    "jsonl": ("path", "train_path", "limit"),
    "threedfront": ("front", "future", "splits", "limit", "seed", "filter", "invalid_rooms", "blacklist"),
}
GENERATE_KEYS: dict[str, Key | None] = {
    "variations": Key(int, 20, minimum=1, maximum=MAX_VARIATIONS),
    # floor plans per work item. Our generator decodes an item's layouts side by side, and a checked
    # decode ends with a tail of steps for its hardest layouts that costs about the same for 240
    # layouts as for 960: at 20 variations, 24 floor plans an item decode 1.3x faster than 12 and
    # 48 another 1.1-1.2x (benchmarks on 96 floor plans), while a killed run loses one item per worker.
    "batch": Key(int, 24, minimum=1, maximum=MAX_BATCH),
    "workers": Key(int, 1, minimum=1, maximum=MAX_WORKERS),
}
# [sources.<name>]: these keys are the run's; every other key is an option of the sampler
SOURCE_KEYS: dict[str, Key | None] = {
    "sampler": Key(str, required=True),
    "filter": Key(bool, True),
    "seed": Key(int, None, minimum=0, maximum=MAX_SEED),
}
register_section("run", RUN_KEYS)
register_section("data", DATA_KEYS)
register_section("generate", GENERATE_KEYS)
register_section("sources", {})  # tables of tables, checked in load_config


def load_config(path: str | Path, *, folder: str | Path | None = None) -> RunConfig:
    """Parse and check a whole run configuration; every problem is an :class:`InputError` (or
    another one-line ``EvalkitError``), raised before any stage starts."""
    from evalkit.run import check_name, within

    path = Path(path).resolve() if Path(path).exists() else Path(path)
    raw, text = _read(path)
    known = sections()

    def sec(name: str) -> Section:
        values = raw.get(name, {})
        if not isinstance(values, dict):
            raise InputError(path, _line_of(text, name, None), name, "must be a table")
        return Section(path, text, name, values)

    for name in raw:
        if name not in known:
            if not isinstance(raw[name], dict):
                raise InputError(path, _top_line(text, name), name, "a key outside any [section]")
            raise InputError(path, _line_of(text, name, None), None,
                             unknown("section", f"[{name}]", [f"[{k}]" for k in known]))  # fmt: skip
    # every declared section but the run's own (checked below) is checked by its owner's declaration
    for name in raw:
        if name not in ("run", "data", "generate", "sources"):
            check_section(sec(name))

    run = sec("run")
    run.check_keys(RUN_KEYS)
    name = run.get("name", str, default=path.stem)
    try:
        check_name(name, "run name")
    except EvalkitError as exc:
        raise run.error("name", str(exc)) from None
    seed = run.take("seed", RUN_KEYS["seed"])
    if folder is not None:
        out = Path(folder)
    elif "folder" in run.values:
        out = run.path_value("folder", must_exist=False)
    else:
        out = within(Path("runs"), name, what="run name")

    data = sec("data")
    data.check_keys(DATA_KEYS)
    kind = data.take("kind", DATA_KEYS["kind"])
    for key in data.values:
        owners = [k for k, keys in DATA_KIND_KEYS.items() if key in keys]
        if owners and kind not in owners:
            raise data.error(key, f"is a key of kind = {' or '.join(map(repr, owners))}, not of kind = {kind!r}")
    data_cfg: dict[str, Any] = {"kind": kind, "room_type": data.take("room_type", DATA_KEYS["room_type"])}
    data_cfg["split"] = data.take("split", DATA_KEYS["split"])
    for key in DATA_KIND_KEYS[kind]:
        data_cfg[key] = data.take(key, DATA_KEYS[key])
    for key, spec in DATA_KEYS.items():  # keys every kind shares beyond kind, room_type and split
        if spec is not None and key not in data_cfg and not any(key in keys for keys in DATA_KIND_KEYS.values()):
            data_cfg[key] = data.take(key, spec)
    if kind == "synthetic":
        from evalkit.datasets import synthetic

        if data_cfg["room_type"] not in synthetic.ROOM_TYPES:
            raise data.error("room_type", f"must be one of {', '.join(synthetic.ROOM_TYPES)}")
        if data_cfg["split"] not in synthetic.SPLITS:
            raise data.error("split", f"must be one of {', '.join(synthetic.SPLITS)}")
        if data_cfg["seed"] is None:
            data_cfg["seed"] = seed
    elif kind == "jsonl":
        data_cfg["path"] = str(data.path_value("path", required=True))
        train = data.path_value("train_path")
        data_cfg["train_path"] = str(train) if train else None
    else:
        data_cfg["front"] = str(data.path_value("front", required=True))
        data_cfg["future"] = str(data.path_value("future", required=True))
        data_cfg["splits"] = str(data.path_value("splits", required=True))
        if data_cfg["seed"] is None:
            data_cfg["seed"] = seed
        for key in ("invalid_rooms", "blacklist"):
            p = data.path_value(key)
            if p is not None and data_cfg["filter"] is None:
                raise data.error(key, 'needs filter = "atiss"')
            data_cfg[key] = str(p) if p is not None else None

    gen = sec("generate")
    gen.check_keys(GENERATE_KEYS)
    variations, batch, workers = (gen.take(k, GENERATE_KEYS[k]) for k in ("variations", "batch", "workers"))

    srcs = raw.get("sources", {})
    if not isinstance(srcs, dict) or not srcs:
        raise InputError(path, None, "sources", "needs at least one [sources.<name>] table")
    sources = []
    for sname, spec in srcs.items():
        s = Section(path, text, f"sources.{sname}", spec if isinstance(spec, dict) else {})
        if not isinstance(spec, dict):
            raise s.error(None, "must be a table")
        try:
            check_name(sname, "source name")
        except EvalkitError as exc:
            raise s.error(None, str(exc)) from None
        sampler = s.take("sampler", SOURCE_KEYS["sampler"])
        if sname == GROUND_TRUTH and sampler != GROUND_TRUTH:
            raise s.error("sampler", f"the source {GROUND_TRUTH!r} is the data set's own layouts; name the "
                                     f"source of sampler {sampler!r} otherwise")  # fmt: skip
        in_sets = s.take("filter", SOURCE_KEYS["filter"])
        s.take("seed", SOURCE_KEYS["seed"])
        opts = {k: v for k, v in spec.items() if k not in ("sampler", "filter")}
        sources.append(SourceSpec(sname, sampler, opts, in_sets))
    if GROUND_TRUTH not in {s.name for s in sources}:
        sources.insert(0, SourceSpec(GROUND_TRUTH, "ground-truth", {}))
    cfg = RunConfig(path, raw, name, Path(out), seed, data_cfg, variations, batch, workers, sources, text)
    return cfg


def _top_line(text: str, key: str) -> int | None:
    """Line of a key set before any section header (a top-level key)."""
    pat = re.compile(r"^\s*[\"']?" + re.escape(key) + r"[\"']?\s*=")
    for i, ln in enumerate(text.splitlines()):
        if re.match(r"^\s*\[", ln):
            return None
        if pat.match(ln):
            return i + 1
    return None
