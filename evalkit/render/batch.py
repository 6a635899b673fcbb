"""Rendering many layouts to files: options (a run's ``[render]`` section, command-line flags), the
output names of one layout, the picklable work item and the worker that renders it, and the two
plans — a run folder's study sets, or any layouts file.

Resumable: each output file is written under a temporary name and renamed, so a file that exists is
complete, and a layout whose outputs all exist is skipped. A worker process keeps one renderer per
image size (:func:`evalkit.executor.worker_state`) and one 3D-FUTURE library.
"""

from __future__ import annotations

import csv
import io
import json
import os
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from evalkit.config import register_section, unknown
from evalkit.errors import EvalkitError, InputError, OptionError
from evalkit.executor import Executor, worker_state
from evalkit.layout import Layout, parse_layout, read_layouts
from evalkit.run import RunFolder, choose_study_sets, file_names, layout_id, within

FORMATS = ("mp4", "gif", "webp", "glb")
MAX_FRAMES = 3600  # five minutes at 12 frames a second
MAX_TOP_EXTENT = 1000.0  # metres; the layout format's coordinate bound


@dataclass(frozen=True)
class RenderOptions:
    """What to render and how. ``sizes``: square frame sizes in pixels, the first one the primary
    (``<stem>.mp4``, ``<stem>.png``), the others ``<stem>_<size>.mp4`` ... (a size that divides a
    larger one is that one's frames averaged, see :func:`drawn_from`); ``formats``: videos
    (``mp4``, ``gif``, ``webp``) and ``glb`` (the 3D scene, y up); a poster PNG (the first frame) per
    size unless ``poster`` is false, a top-down PNG (``<stem>_top.png``) unless ``top`` is false.
    ``style``/``top_style``: ``shaded`` or ``semantic`` (unlit category colours). ``future_dir``: a
    3D-FUTURE folder whose models replace the kit (``model_info`` defaults to its
    ``model_info.json``)."""

    frames: int = 36
    sizes: tuple[int, ...] = (256, 512)
    elevation: float = 45.0
    fov: float = 35.0
    start: float = -90.0
    fps: float = 12.0
    formats: tuple[str, ...] = ("mp4",)
    cutaway: bool = True
    style: str = "shaded"
    poster: bool = True
    top: bool = True
    top_size: int | None = None
    top_style: str = "shaded"
    top_extent: float | None = None
    crf: int = 20
    future_dir: str | None = None
    model_info: str | None = None
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        self.validate("render options")

    def validate(self, where: str) -> None:
        from evalkit.render.offscreen import STYLES

        def bad(key: str, msg: str) -> EvalkitError:
            return OptionError(where, key, msg)

        if not self.sizes:
            raise bad("sizes", "needs at least one size")
        for s in (*self.sizes, *([self.top_size] if self.top_size else [])):
            if not 16 <= s <= 4096 or s % 2:
                raise bad("sizes", f"sizes must be even numbers of pixels within 16..4096, got {s}")
        if len(set(self.sizes)) != len(self.sizes):
            raise bad("sizes", f"repeats a size: {list(self.sizes)}")
        for f in self.formats:
            if f not in FORMATS:
                raise bad("formats", f"unknown format {f!r}; known: {', '.join(FORMATS)}")
        for key in ("style", "top_style"):
            if getattr(self, key) not in STYLES:
                raise bad(key, f"unknown style {getattr(self, key)!r}; known: {', '.join(STYLES)}")
        if not 1 <= self.frames <= MAX_FRAMES:
            raise bad("frames", f"must be within 1..{MAX_FRAMES}, got {self.frames}")
        if not -360.0 <= self.start <= 360.0:
            raise bad("start", f"must be within -360..360 degrees, got {self.start}")
        if not 0 < self.fps <= 120:
            raise bad("fps", f"must be within (0, 120], got {self.fps}")
        if not 0 <= self.crf <= 51:
            raise bad("crf", f"must be within 0..51, got {self.crf}")
        if self.top_extent is not None and not 0 < self.top_extent <= MAX_TOP_EXTENT:
            raise bad("top_extent", f"must be within (0, {MAX_TOP_EXTENT:g}] metres, got {self.top_extent}")
        try:
            _ = self.orbit
        except EvalkitError as exc:
            raise EvalkitError(f"{where}: {exc}") from None

    @property
    def orbit(self):
        from evalkit.render.offscreen import Orbit

        return Orbit(frames=self.frames, elevation=self.elevation, fov=self.fov, start=self.start, cutaway=self.cutaway)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "[render]", base: Path | None = None) -> RenderOptions:
        """Options from a config section; unknown keys and wrong types are one-line errors naming
        ``where``. Relative paths are taken relative to ``base``."""
        types = {f.name: f.type for f in fields(cls)}
        kw: dict[str, Any] = {}
        for key, value in data.items():
            if key == "size":  # one size is a common way to say it
                key, value = "sizes", [value]
            if key not in types:
                raise OptionError(where, key, unknown("key", key, ["size", *types]))
            kw[key] = _coerce(key, value, where)
            if key in ("future_dir", "model_info", "cache_dir") and base is not None and kw[key]:
                kw[key] = str((base / kw[key]).resolve()) if not os.path.isabs(kw[key]) else kw[key]
        obj = cls.__new__(cls)
        for f in fields(cls):
            object.__setattr__(obj, f.name, kw.get(f.name, f.default))
        obj.validate(where)
        return obj

    def with_overrides(self, **changes: Any) -> RenderOptions:
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


def _check_section(section) -> None:
    """The run config's ``[render]`` section, checked as ``evalkit render`` will read it."""
    RenderOptions.from_mapping(section.values, f"{section.path} [render]", base=Path(section.path).parent)


register_section("render", {"size": None, **{f.name: None for f in fields(RenderOptions)}}, _check_section)


def _coerce(key: str, value: Any, where: str) -> Any:
    def bad(expected: str) -> EvalkitError:
        return OptionError(where, key, f"must be {expected}, got {json.dumps(value)}")

    if key in ("frames", "crf", "top_size"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("a whole number")
        return value
    if key == "sizes":
        if isinstance(value, int) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise bad("a list of whole numbers")
        return tuple(value)
    if key == "formats":
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise bad("a list of format names")
        return tuple(dict.fromkeys(value))
    if key in ("elevation", "fov", "start", "fps", "top_extent"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if key in ("cutaway", "top", "poster"):
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if not isinstance(value, str):
        raise bad("a string")
    return value


def output_paths(stem: str | os.PathLike, options: RenderOptions) -> dict[str, Path]:
    """Every file a layout's rendering writes, by name: ``mp4``, ``poster``, ``top``, ``glb``, and for
    each further size ``mp4_<size>``, ``poster_<size>`` ..."""
    stem = str(stem)
    out: dict[str, Path] = {}
    for k, size in enumerate(options.sizes):
        tail = "" if k == 0 else f"_{size}"
        for fmt in options.formats:
            if fmt != "glb":
                out[f"{fmt}{tail}"] = Path(f"{stem}{tail}.{fmt}")
        if options.poster:
            out[f"poster{tail}"] = Path(f"{stem}{tail}.png")
    if options.top:
        out["top"] = Path(f"{stem}_top.png")
    if "glb" in options.formats:
        out["glb"] = Path(f"{stem}.glb")
    return out


# ----------------------------------------------------------------------------------------------
# The work item and its worker


@dataclass(frozen=True)
class RenderItem:
    """One layout to render: its JSON, the output stem, the options. ``threads``: rasteriser threads
    for a worker that shares the machine with others."""

    layout: str
    stem: str
    options: RenderOptions
    force: bool = False
    threads: int | None = None


@dataclass
class ItemResult:
    layout_id: str
    written: list[str] = field(default_factory=list)
    skipped: bool = False
    seconds: float = 0.0


def renderer(size: int, threads: int | None = None):
    """This process's and this thread's renderer of ``size`` pixels (a GL context belongs to the
    thread that made it; a Dask worker may run items in several threads)."""
    from evalkit.render.offscreen import Renderer

    def make():
        if threads:  # Mesa reads it when a context is created
            os.environ.setdefault("LP_NUM_THREADS", str(threads))
        return Renderer(size)

    return worker_state(("evalkit.render.renderer", size, threading.get_ident()), make)


def _library(options: RenderOptions):
    if not options.future_dir:
        return None
    from evalkit.render.future import FutureLibrary

    key = ("evalkit.render.future", options.future_dir, options.model_info, options.cache_dir)
    return worker_state(key, lambda: FutureLibrary(options.future_dir, options.model_info, options.cache_dir))


def needs_gl(options: RenderOptions) -> bool:
    """Whether these outputs need an offscreen renderer (GLB export alone does not)."""
    return bool(set(options.formats) - {"glb"}) or options.poster or options.top


def pending(item: RenderItem) -> dict[str, Path]:
    """The outputs of ``item`` still to write."""
    return {k: p for k, p in output_paths(item.stem, item.options).items() if item.force or not p.exists()}


def render_item(item: RenderItem) -> ItemResult:
    """Render one layout's missing outputs (all of them with ``force``). Module-level, so local
    worker processes and Dask workers can run it."""
    t0 = time.perf_counter()
    opts = item.options
    record = json.loads(item.layout)
    lid = str(record.get("id", "?"))
    todo = pending(item)
    if not todo:
        return ItemResult(lid, skipped=True, seconds=time.perf_counter() - t0)
    try:
        layout = parse_layout(record, path=f"<layout {lid}>")
        written = render_layout(layout, item.stem, opts, only=set(todo), threads=item.threads)
    except InputError as exc:
        # InputError does not survive pickling (its __init__ takes four arguments): send the line
        raise EvalkitError(str(exc)) from None
    return ItemResult(lid, [str(p) for p in written], seconds=time.perf_counter() - t0)


def drawn_from(sizes: Sequence[int]) -> dict[int, int]:
    """For each frame size, the size whose drawing gives its frames: itself, or the smallest larger
    size drawn that is a whole multiple of it. A 256 px orbit beside a 512 px one is the 512 px
    frames averaged over 2 x 2 pixels (the same picture, anti-aliased further), not drawn again:
    drawing is nearly all of rendering's time, averaging a frame takes a millisecond."""
    drawn: list[int] = []
    out: dict[int, int] = {}
    for s in sorted(sizes, reverse=True):
        multiples = [d for d in drawn if d % s == 0]
        out[s] = min(multiples) if multiples else s
        if not multiples:
            drawn.append(s)
    return out


def shrink(frame: np.ndarray, factor: int) -> np.ndarray:
    """``frame`` (H, W, 3) uint8 averaged over ``factor`` x ``factor`` pixel blocks (rounded)."""
    from PIL import Image

    return np.asarray(Image.fromarray(np.ascontiguousarray(frame)).reduce(factor))


def render_layout(layout: Layout, stem: str | os.PathLike, options: RenderOptions = RenderOptions(),
                  only: set[str] | None = None, threads: int | None = None) -> list[Path]:  # fmt: skip
    """Render ``layout`` to the files of :func:`output_paths` (those named in ``only``, if given)."""
    from evalkit.render import encode, scene3d

    outs = output_paths(stem, options)
    want = {k: p for k, p in outs.items() if only is None or k in only}
    tails = {size: "" if k == 0 else f"_{size}" for k, size in enumerate(options.sizes)}
    written: list[Path] = []
    # ffmpeg starts before the scene is built, so its start-up overlaps that work
    writers = {size: encode.Mp4Writer(want[f"mp4{t}"], size, size, options.fps, options.crf)
               for size, t in tails.items() if f"mp4{t}" in want}  # fmt: skip
    try:
        scene = scene3d.build_scene(layout, _library(options))
        if "glb" in want:
            written.append(scene3d.export_glb(scene, want["glb"]))
        source = drawn_from(options.sizes)
        for drawn in (s for s in options.sizes if source[s] == s):
            # this size's frames, and those of the sizes made from them
            wanted = {}
            for size in (s for s in options.sizes if source[s] == drawn):
                tail = tails[size]
                keep = [f for f in ("gif", "webp") if f"{f}{tail}" in want]
                if writers.get(size) is not None or keep or f"poster{tail}" in want:
                    wanted[size] = (writers.get(size), keep, f"poster{tail}" in want, [], [])
            if not wanted:
                continue
            all_frames = any(mp4 is not None or keep for mp4, keep, *_ in wanted.values())
            r = renderer(drawn, threads)
            for frame in r.orbit(scene, options.orbit, options.style):
                for size, (mp4, keep, _, firsts, frames) in wanted.items():
                    f = frame if size == drawn else shrink(frame, drawn // size)
                    if not firsts:
                        firsts.append(f)
                    if mp4 is not None:
                        mp4.write(f)
                    if keep:
                        frames.append(f)
                if not all_frames:
                    break  # posters alone need only the first view
            for size, (mp4, keep, poster, firsts, frames) in wanted.items():
                tail = tails[size]
                if mp4 is not None:
                    written.append(mp4.close())
                    del writers[size]
                if "gif" in keep:
                    written.append(encode.write_gif(want[f"gif{tail}"], frames, options.fps))
                if "webp" in keep:
                    written.append(encode.write_webp(want[f"webp{tail}"], frames, options.fps))
                if poster and firsts:
                    written.append(encode.write_png(want[f"poster{tail}"], firsts[0]))
    finally:
        for w in writers.values():
            w.abort()
    if "top" in want:
        size = options.top_size or options.sizes[0]
        r = renderer(size, threads)
        written.append(encode.write_png(want["top"], r.top_down(scene, options.top_style, options.top_extent)))
    return written


# ----------------------------------------------------------------------------------------------
# Plans


def items_for(layouts: Sequence[tuple[Layout, Path]], options: RenderOptions, force: bool = False,
              workers: int = 1) -> list[RenderItem]:  # fmt: skip
    threads = max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None
    return [RenderItem(lay.dumps(), str(stem), options, force, threads) for lay, stem in layouts]


def plan_layouts_file(path: str | os.PathLike, out_dir: str | os.PathLike) -> list[tuple[Layout, Path]]:
    """Every layout of a ``.jsonl`` file, each to ``out_dir/<safe id>``."""
    layouts = read_layouts(path)
    out_dir = Path(out_dir)
    try:
        names = file_names([lay.id for lay in layouts], "ids")
    except EvalkitError as exc:
        raise EvalkitError(f"{path}: {exc}") from None
    return [(lay, within(out_dir, names[lay.id])) for lay in layouts]


def read_sets_csv(path: Path) -> list[dict[str, Any]]:
    """Rows of a run's ``sets.csv`` with ``variation`` an int and ``kept`` a bool."""
    need = ("set_id", "floor_plan_id", "variation", "kept")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, None, None, "no such file") from None
    rows = []
    reader = csv.DictReader(io.StringIO(text, newline=""))
    missing = [c for c in need if c not in (reader.fieldnames or [])]
    if missing:
        raise InputError(path, 1, None, f"missing column(s) {', '.join(missing)}")
    for row in reader:
        line = reader.line_num
        try:
            variation = int(row["variation"])
        except (TypeError, ValueError):
            raise InputError(path, line, "variation", f"must be a whole number, got {row['variation']!r}") from None
        if row["kept"] not in ("0", "1"):
            raise InputError(path, line, "kept", f"must be 1 or 0, got {row['kept']!r}")
        if not row["set_id"] or not row["floor_plan_id"]:
            raise InputError(path, line, "set_id" if not row["set_id"] else "floor_plan_id", "is empty")
        rows.append({**row, "variation": variation, "kept": row["kept"] == "1", "_line": line})
    return rows


def plan_run(run: RunFolder, sets: int | None = None, seed: int | None = None) -> list[tuple[Layout, Path]]:
    """The layouts of the study's sets (:func:`evalkit.run.choose_study_sets` over the kept sets of
    ``sets.csv``, ``[study] sets`` and ``seed`` of the run's config), every source, each to
    ``renders/<source>/<safe layout id>``."""
    config = run.config() if run.config_path.exists() else {}
    study = config.get("study", {})
    if not isinstance(study, dict):
        raise EvalkitError(f"{run.config_path}: [study] must be a table")
    n = study.get("sets", 50) if sets is None else sets
    sd = study.get("seed", 0) if seed is None else seed
    for key, val in (("sets", n), ("seed", sd)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 0:
            raise EvalkitError(f"{run.config_path}: [study] {key}: must be a non-negative whole number, got {val!r}")
    rows = read_sets_csv(run.require(run.sets_csv, "filter"))
    by_set: dict[str, dict[str, Any]] = {}
    for r in rows:
        if r["kept"]:
            by_set.setdefault(r["set_id"], r)
    chosen = choose_study_sets(list(by_set), n, sd)
    sources = run.sources()
    if not sources:
        raise EvalkitError(f"{run.layouts_dir}: no layouts: run `evalkit generate {run.root}` first")
    files: dict[Path, dict[str, Layout]] = {}
    plan = []
    for sid in chosen:
        row = by_set[sid]
        fp, var = row["floor_plan_id"], row["variation"]
        for source in sources:
            path = run.layouts_path(source, fp)
            if path not in files:
                if not path.exists():
                    raise EvalkitError(f"{path}: missing (set {sid} of sets.csv line {row['_line']} needs it)")
                files[path] = {lay.id: lay for lay in read_layouts(path)}
            lid = layout_id(fp, source, var)
            if lid not in files[path]:
                raise EvalkitError(f"{path}: no layout with id {lid!r} (set {sid} of sets.csv line {row['_line']})")
            plan.append((files[path][lid], run.render_stem(source, lid)))
    return plan


@dataclass
class Summary:
    rendered: int = 0
    skipped: int = 0
    files: int = 0
    seconds: float = 0.0
    per_layout: list[float] = field(default_factory=list)


def run_items(items: Sequence[RenderItem], executor: Executor, progress: bool = True) -> Summary:
    """Render every item with ``executor``; a result is final the moment its files exist."""
    t0 = time.perf_counter()
    out = Summary()
    for _, res in executor.imap(render_item, items, desc="render", progress=progress):
        if res.skipped:
            out.skipped += 1
        else:
            out.rendered += 1
            out.files += len(res.written)
            out.per_layout.append(res.seconds)
    out.seconds = time.perf_counter() - t0
    return out
