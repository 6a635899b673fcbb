"""Reading a layouts file in bulk: the whole file decoded and validated at once, into columns
(numpy arrays over all objects and all vertices) that pad into a :class:`~evalkit.layout.LayoutBatch`
with a few array operations.

A typed msgspec decoder checks every field against the same rule table as the per-record reader
(:data:`evalkit.layout.OBJECT_FIELDS` and the rest); the floor-plan checks run vectorised over all
plans of one vertex count. This path decides only *whether* a file is valid: on any doubt (a field
out of range, a byte-order mark out of place, a number msgspec reads differently, an oddity it was
not built for) it hands the whole file to :func:`evalkit.layout.iter_layouts`, whose result or error
message is the answer. So a valid file reads identically either way and a bad one fails with the
per-record reader's message; tests run both readers over the same inputs.
"""

from __future__ import annotations

import gc
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from itertools import chain
from operator import attrgetter
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
import torch

from evalkit.io import BOM
from evalkit.layout import (
    CATEGORY_ID,
    MAX_LINE_BYTES,
    MAX_OBJECTS,
    MAX_VERTICES,
    OBJECT_CATEGORIES,
    OBJECT_FIELDS,
    OPTIONAL_OBJECT_FIELDS,
    SCHEMA,
    VERTEX_RULE,
    FloorPlan,
    Layout,
    LayoutBatch,
    NumberRule,
    Object,
    _edge_pairs,
    _pairs_cross,
    iter_layouts,
)

# ---------------------------------------------------------------------------------------------- schema


def _float(rule: NumberRule) -> Any:
    """A float field bounded as the per-record reader bounds it (msgspec refuses bools, strings,
    NaN and numbers beyond a double by itself)."""
    bound = msgspec.Meta(gt=0, le=rule.limit) if rule.positive else msgspec.Meta(ge=-rule.limit, le=rule.limit)
    return Annotated[float, bound]


_NON_EMPTY = Annotated[str, msgspec.Meta(min_length=1)]
_Object = msgspec.defstruct(
    "_Object",
    [("category", Literal[OBJECT_CATEGORIES]), *((k, _float(r)) for k, r in OBJECT_FIELDS.items()),
     *((k, _float(r) | None, math.nan) for k, r in OPTIONAL_OBJECT_FIELDS.items())],
    gc=False,
)  # fmt: skip
_VERTEX = tuple[_float(VERTEX_RULE), _float(VERTEX_RULE)]
_VERTICES = Annotated[list[_VERTEX], msgspec.Meta(max_length=MAX_VERTICES)]
_FloorPlan = msgspec.defstruct("_FloorPlan", [("vertices", _VERTICES)], gc=False)
_Record = msgspec.defstruct(
    "_Record",
    [("schema", Literal[SCHEMA]), ("id", _NON_EMPTY), ("room_type", _NON_EMPTY), ("floor_plan", _FloorPlan),
     ("objects", Annotated[list[_Object], msgspec.Meta(max_length=MAX_OBJECTS)]),
     ("meta", msgspec.Raw | msgspec.UnsetType, msgspec.UNSET)],
)  # fmt: skip
_DECODER = msgspec.json.Decoder(_Record)
_ANY = msgspec.json.Decoder()
_CATEGORY = attrgetter("category")
# meta is decoded on its own; the per-record reader's JSON parser refuses nesting deeper than the
# interpreter's recursion limit allows, so meta with more brackets than this goes that way
_META_BRACKETS = 200


class _Doubt(Exception):
    """The bulk path is not sure; the per-record reader decides."""


# ---------------------------------------------------------------------------------------------- columns


@dataclass
class LayoutColumns:
    """Every layout of a file, columnar. Objects of layout ``b`` are rows
    ``obj_start[b]:obj_start[b + 1]`` of ``category`` and ``boxes`` (columns of
    :data:`~evalkit.layout.OBJECT_FIELDS`) and ``height`` (NaN where not given); its floor plan is
    rows ``vert_start[b]:vert_start[b + 1]`` of ``vertices``, counter-clockwise as
    :class:`~evalkit.layout.FloorPlan` makes them, and ``raw_vertices`` as the file gives them."""

    ids: list[str]
    room_types: list[str]
    metas: list[Mapping[str, Any]]
    obj_start: np.ndarray
    category: np.ndarray
    boxes: np.ndarray
    height: np.ndarray
    vert_start: np.ndarray
    vertices: np.ndarray
    raw_vertices: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def from_layouts(cls, layouts: Sequence[Layout]) -> LayoutColumns:
        objs = list(chain.from_iterable(lay.objects for lay in layouts))
        plans = [lay.floor_plan.vertices for lay in layouts]
        verts = np.array(list(chain.from_iterable(plans)), dtype=np.float64).reshape(-1, 2)
        heights = _fields(objs, OPTIONAL_OBJECT_FIELDS)[:, 0]
        return cls([lay.id for lay in layouts], [lay.room_type for lay in layouts], [lay.meta for lay in layouts],
                   _starts([len(lay.objects) for lay in layouts]), _categories(objs), _fields(objs, OBJECT_FIELDS),
                   heights, _starts(list(map(len, plans))), verts, verts)  # fmt: skip

    @classmethod
    def concat(cls, parts: Sequence[LayoutColumns]) -> LayoutColumns:
        """The layouts of ``parts`` one after another (their ids need not differ)."""
        if len(parts) == 1:
            return parts[0]

        def starts(name: str) -> np.ndarray:
            return _starts(np.concatenate([np.diff(getattr(p, name)) for p in parts]) if parts else [])

        def cat(name: str, width: tuple[int, ...] = ()) -> np.ndarray:
            arrays = [getattr(p, name) for p in parts]
            return np.concatenate(arrays) if arrays else np.zeros((0, *width))

        return cls([i for p in parts for i in p.ids], [r for p in parts for r in p.room_types],
                   [m for p in parts for m in p.metas], starts("obj_start"), cat("category").astype(np.int64),
                   cat("boxes", (len(OBJECT_FIELDS),)), cat("height"), starts("vert_start"), cat("vertices", (2,)),
                   cat("raw_vertices", (2,)))  # fmt: skip

    def batch(self, start: int = 0, stop: int | None = None, *, dtype: torch.dtype = torch.float32,
              device: torch.device | str | None = None, max_objects: int | None = None) -> LayoutBatch:  # fmt: skip
        """Layouts ``start:stop`` padded, equal to :func:`~evalkit.layout.to_batch` of them."""
        stop = len(self) if stop is None else min(stop, len(self))
        B = max(stop - start, 0)
        n_obj = np.diff(self.obj_start[start : stop + 1]) if B else np.zeros(0, np.int64)
        n_vert = np.diff(self.vert_start[start : stop + 1]) if B else np.zeros(0, np.int64)
        N = max(int(n_obj.max(initial=0)), max_objects or 0, 1)
        V = max(int(n_vert.max(initial=0)), 3)
        rows = slice(self.obj_start[start], self.obj_start[stop]) if B else slice(0, 0)
        b_idx = np.repeat(np.arange(B), n_obj)
        i_idx = np.arange(len(b_idx)) - np.repeat(self.obj_start[start:stop] - self.obj_start[start], n_obj)
        cat = np.zeros((B, N), np.int64)
        boxes = np.zeros((B, N, 5), np.float64)
        height = np.full((B, N), math.nan)
        mask = np.zeros((B, N), bool)
        cat[b_idx, i_idx] = self.category[rows]
        boxes[b_idx, i_idx] = self.boxes[rows]
        height[b_idx, i_idx] = self.height[rows]
        mask[b_idx, i_idx] = True
        # padding repeats each plan's last vertex
        pick = self.vert_start[start:stop, None] + np.minimum(np.arange(V)[None, :], n_vert[:, None] - 1)
        verts = self.vertices[pick.reshape(-1)].reshape(B, V, 2) if B else np.zeros((0, V, 2))
        vmask = np.arange(V)[None, :] < n_vert[:, None]
        np_dtype = torch.empty(0, dtype=dtype).numpy().dtype

        def tensor(a: np.ndarray, kind: torch.dtype | None = None) -> torch.Tensor:
            t = torch.from_numpy(np.ascontiguousarray(a if kind is not None else a.astype(np_dtype)))
            return t.to(device) if device is not None else t

        return LayoutBatch(tensor(cat, torch.long), tensor(boxes), tensor(height), tensor(mask, torch.bool),
                           tensor(verts), tensor(vmask, torch.bool), self.ids[start:stop],
                           self.room_types[start:stop], self.metas[start:stop])  # fmt: skip

    def batches(self, batch_size: int, **kwargs) -> Any:
        for start in range(0, len(self), batch_size):
            yield self.batch(start, start + batch_size, **kwargs)

    def object_counts(self) -> np.ndarray:
        """(len(self),) the number of objects of each layout."""
        return np.diff(self.obj_start)

    def take(self, order: np.ndarray) -> LayoutColumns:
        """The layouts ``order`` (an index array), in that order, as columns of their own."""
        order = np.asarray(order, np.int64)

        def rows(start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            counts = np.diff(start)[order]
            new_start = _starts(counts)
            idx = np.arange(int(new_start[-1])) + np.repeat(start[order] - new_start[:-1], counts)
            return idx, new_start

        obj, obj_start = rows(self.obj_start)
        vert, vert_start = rows(self.vert_start)
        pick = order.tolist()
        return LayoutColumns([self.ids[i] for i in pick], [self.room_types[i] for i in pick],
                             [self.metas[i] for i in pick], obj_start, self.category[obj], self.boxes[obj],
                             self.height[obj], vert_start, self.vertices[vert], self.raw_vertices[vert])  # fmt: skip

    def layouts(self) -> list[Layout]:
        """The layouts as :class:`~evalkit.layout.Layout` objects, equal to what the per-record
        reader builds."""
        from evalkit.layout import CATEGORIES

        cats = [CATEGORIES[c] for c in self.category.tolist()]
        boxes = self.boxes.tolist()
        heights = [None if h != h else h for h in self.height.tolist()]
        objs = [Object(c, *b, h=h) for c, b, h in zip(cats, boxes, heights, strict=True)]
        raw = self.raw_vertices.tolist()
        o, v = self.obj_start.tolist(), self.vert_start.tolist()
        return [Layout(self.ids[b], self.room_types[b], FloorPlan(tuple(map(tuple, raw[v[b] : v[b + 1]]))),
                       tuple(objs[o[b] : o[b + 1]]), self.metas[b]) for b in range(len(self))]  # fmt: skip


def _starts(counts: Sequence[int]) -> np.ndarray:
    out = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def _floats(rows: Any, width: int, count: int) -> np.ndarray:
    """``count`` tuples of ``width`` floats as an array ``(count, width)``."""
    return np.fromiter(chain.from_iterable(rows), np.float64, count * width).reshape(count, width)


def _fields(objs: Sequence[Any], names: Sequence[str]) -> np.ndarray:
    """The named float fields of the objects as columns ``(len(objs), len(names))``; None is NaN."""
    if len(names) > 1:  # all at once, one tuple an object (a third faster than a pass a field)
        try:
            flat = np.fromiter(chain.from_iterable(map(attrgetter(*names), objs)), np.float64, len(objs) * len(names))
            return flat.reshape(len(objs), len(names))
        except TypeError:  # a None among them
            pass
    out = np.empty((len(objs), len(names)), np.float64)
    for k, name in enumerate(names):
        values = map(attrgetter(name), objs)
        try:
            out[:, k] = np.fromiter(values, np.float64, len(objs))
        except TypeError:  # a None among them
            out[:, k] = np.array(list(map(attrgetter(name), objs)), dtype=np.float64)
    return out


def _categories(objs: Sequence[Any]) -> np.ndarray:
    return np.fromiter(map(CATEGORY_ID.__getitem__, map(_CATEGORY, objs)), np.int64, len(objs))


# ---------------------------------------------------------------------------------------------- reading


def read_columns(path: str | os.PathLike) -> LayoutColumns:
    """All layouts of a ``.jsonl`` file as :class:`LayoutColumns`; a valid file gives the layouts
    :func:`evalkit.layout.read_layouts` gives, a bad one its error."""
    try:
        return _read_bulk(str(path))
    except _Doubt:
        return LayoutColumns.from_layouts(read_layouts_per_record(path))


def read_layouts_bulk(path: str | os.PathLike) -> list[Layout]:
    """:func:`evalkit.layout.read_layouts` by way of the bulk path."""
    try:
        return _read_bulk(str(path)).layouts()
    except _Doubt:
        return read_layouts_per_record(path)


def read_layouts_per_record(path: str | os.PathLike) -> list[Layout]:
    """The per-record reader: every line parsed and checked on its own, in order; its messages
    are the reference the bulk path falls back to."""
    from evalkit.layout import _check_ids

    layouts = list(iter_layouts(path))
    _check_ids(path, layouts)
    return layouts


def _read_bulk(path: str, start: int = 0, stop: int | None = None) -> LayoutColumns:
    # the decoded records are a few hundred thousand small objects that live until this returns:
    # the cyclic collector's passes over them would cost a third of the time and free nothing
    enabled = gc.isenabled()
    gc.disable()
    try:
        return _read_bulk_unsafe(path, start, stop)
    finally:
        if enabled:
            gc.enable()


def _read_bulk_unsafe(path: str, start: int = 0, stop: int | None = None) -> LayoutColumns:
    """The layouts on the lines of bytes ``start:stop`` of the file (whole lines: ``start`` is 0 or
    follows a newline), their ids unique among themselves."""
    try:
        with open(path, "rb") as fh:
            fh.seek(start)
            data = fh.read() if stop is None else fh.read(stop - start)
    except OSError:
        raise _Doubt from None
    if start == 0 and data.startswith(BOM):
        data = data[len(BOM) :]
    if b"\x00" in data or BOM in data:
        raise _Doubt
    if not data.isascii():
        try:
            data.decode("utf-8")
        except UnicodeDecodeError:
            raise _Doubt from None
    # line by line, as the per-record reader splits them: msgspec's decode_lines reads a stream of
    # values and would take a record broken over two lines, or two on one line
    lines = data.split(b"\n")
    if len(data) >= MAX_LINE_BYTES and max(map(len, lines)) >= MAX_LINE_BYTES - 1:
        raise _Doubt
    lines = list(filter(bytes.strip, lines))
    try:
        records = list(map(_DECODER.decode, lines))
    except (msgspec.DecodeError, RecursionError):
        raise _Doubt from None
    if not records:
        raise _Doubt
    ids = [r.id for r in records]
    if len(set(ids)) != len(ids):
        raise _Doubt
    metas = [_meta(r.meta) for r in records]
    objects = [r.objects for r in records]
    flat = list(chain.from_iterable(objects))
    plans = [r.floor_plan.vertices for r in records]
    n_vert = np.fromiter(map(len, plans), np.int64, len(plans))
    if len(plans) and n_vert.min() < 3:
        raise _Doubt
    raw = _floats(chain.from_iterable(plans), 2, int(n_vert.sum()))
    vert_start = _starts(n_vert)
    return LayoutColumns(ids, [r.room_type for r in records], metas, _starts(list(map(len, objects))),
                         _categories(flat), _fields(flat, OBJECT_FIELDS), _fields(flat, OPTIONAL_OBJECT_FIELDS)[:, 0],
                         vert_start, _checked_plans(raw, vert_start, n_vert), raw)  # fmt: skip


# ---------------------------------------------------------------------------------------------- in parts

PART_BYTES = 4 * 2**20  # a file is read and scored in runs of whole lines of about this size


def map_parts(path: str | os.PathLike, fn: Callable[[LayoutColumns], Any], workers: int) -> tuple[list[Any], list[str]]:
    """``fn`` of the layouts of a ``.jsonl`` file taken in parts, runs of whole lines of about
    :data:`PART_BYTES` each (cut where the file's size says, so the parts do not depend on
    ``workers``; :func:`_cuts`), and the ids of every layout: the results in the file's order.

    With ``workers`` > 1 the parts are shared out among as many processes, forked (nothing is
    imported again), this one among them. A valid file gives ``fn`` of each part whatever the
    number of workers; a file under 1.5 parts gives ``[fn(read_columns(path))]``. A bad file
    raises the per-record reader's error, and no result of ``fn`` comes back."""
    path = str(path)
    cuts = _cuts(path)
    if len(cuts) <= 2:
        cols = read_columns(path)
        return [fn(cols)], list(cols.ids)
    chunks = list(zip(cuts[:-1], cuts[1:], strict=True))
    n = min(workers, len(chunks)) if _can_fork() else 1
    if n == 1:
        done = _parts(path, chunks, fn)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        threads = torch.get_num_threads()
        ctx = multiprocessing.get_context("fork")
        try:
            with ProcessPoolExecutor(n - 1, mp_context=ctx, initializer=_one_thread) as pool:
                theirs = [pool.submit(_parts, path, chunks[k::n], fn) for k in range(1, n)]
                _one_thread()  # this process takes its share beside them, one thread each
                shares = [_parts(path, chunks[0::n], fn)]
                for k, f in enumerate(theirs, 1):
                    try:
                        shares.append(f.result())
                    except BrokenProcessPool:  # a worker was killed (out of memory?): its share is done here
                        print(f"evalkit: a worker process died; reading part {k} of {n} of {path} here",
                              file=sys.stderr)  # fmt: skip
                        shares.append(_parts(path, chunks[k::n], fn))
        finally:
            torch.set_num_threads(threads)
        done = [None] * len(chunks)
        for k, share in enumerate(shares):
            done[k::n] = share
    ids = [i for d in done if d is not None for i in d[0]]
    if any(d is None for d in done) or len(set(ids)) != len(ids):
        cols = LayoutColumns.from_layouts(read_layouts_per_record(path))  # its error, or the layouts it reads
        return [fn(cols)], list(cols.ids)
    return [d[1] for d in done], ids


def _one_thread() -> None:
    # a forked child must not enter the parent's OpenMP thread pool (its threads were not forked,
    # and the child would wait on them for ever); one process a core is the parallelism here
    torch.set_num_threads(1)


def _can_fork() -> bool:
    import multiprocessing

    return sys.platform == "linux" and "fork" in multiprocessing.get_all_start_methods()


def _cuts(path: str) -> list[int]:
    """Byte offsets ``0 = c0 < c1 < ... < ck = size`` cutting the file into ``k`` runs of whole
    lines of about equal size, ``k`` the file's size in :data:`PART_BYTES` (rounded); each cut
    just after the newline at or after ``size · i / k``. ``[0, size]`` for a file of one part."""
    try:
        size = os.path.getsize(path)
    except OSError:
        return [0, 0]
    k = round(size / PART_BYTES)
    cuts = [0]
    if k >= 2:
        with open(path, "rb") as fh:
            for i in range(1, k):
                fh.seek(max(size * i // k - 1, cuts[-1]))
                fh.readline()  # on to the start of the next line
                if fh.tell() >= size:
                    break
                if fh.tell() > cuts[-1]:
                    cuts.append(fh.tell())
    return [*cuts, size]


def _parts(path: str, chunks: Sequence[tuple[int, int]], fn: Callable[[LayoutColumns], Any]) -> list:
    """:func:`_part` of each chunk, stopping at the first the bulk reader is unsure of."""
    out: list = []
    for a, b in chunks:
        out.append(_part(path, a, b, fn))
        if out[-1] is None:
            return out + [None] * (len(chunks) - len(out))
    return out


def _part(path: str, start: int, stop: int, fn: Callable[[LayoutColumns], Any]) -> tuple[list[str], Any] | None:
    """``(ids, fn(columns))`` of one run of lines; None where the bulk reader is unsure of it."""
    try:
        cols = _read_bulk(path, start, stop)
    except _Doubt:
        return None
    return list(cols.ids), fn(cols)


def _meta(raw: Any) -> dict:
    if raw is msgspec.UNSET:
        return {}
    raw = bytes(raw)
    if raw.count(b"[") + raw.count(b"{") > _META_BRACKETS:
        raise _Doubt
    try:
        meta = _ANY.decode(raw)
    except msgspec.DecodeError:
        raise _Doubt from None
    if not isinstance(meta, dict):
        raise _Doubt
    return meta


# ---------------------------------------------------------------------------------------------- floor plans

_BULK_VERTICES = 32  # larger plans (rare) go one by one through the per-record reader's own check
_EPS = np.finfo(np.float64).eps


_PLANS: dict[bytes, np.ndarray] = {}  # a floor plan's vertices as read (bytes) -> checked, counter-clockwise
_PLANS_KEPT = 1 << 16
_PLANS_PER_FILE = 1024  # larger files are checked whole, not plan by plan


def _checked_plans(raw: np.ndarray, start: np.ndarray, n_vert: np.ndarray) -> np.ndarray:
    """The floor plans made counter-clockwise, as :class:`~evalkit.layout.FloorPlan` makes them,
    each checked as :meth:`~evalkit.layout.FloorPlan.problem` checks it; raises :class:`_Doubt`
    where a plan fails or where rounding could make the two computations disagree.

    Each distinct plan is checked once per process: the 20 variations of a floor plan share it in
    each of a run's source files, and small files pay numpy's fixed costs (a run's 2,000 files:
    most of a report's reading)."""
    if len(n_vert) > _PLANS_PER_FILE:  # a large file: one vectorised check costs less than the lookups
        return _check_plans(raw, start, n_vert)
    bounds = start.tolist()
    keys = [raw[a:b].tobytes() for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    found = [_PLANS.get(k) for k in keys]
    first: dict[bytes, int] = {}
    for i, (k, f) in enumerate(zip(keys, found, strict=True)):
        if f is None and k not in first:
            first[k] = i
    if first:
        idx = np.fromiter(first.values(), np.int64, len(first))
        counts = n_vert[idx]
        at = _starts(counts)
        rows = np.arange(int(at[-1])) + np.repeat(start[idx] - at[:-1], counts)
        checked = _check_plans(raw[rows], at, counts)
        fresh = _remember(list(first), checked, at.tolist())
        found = [fresh[k] if f is None else f for k, f in zip(keys, found, strict=True)]
    return np.concatenate(found) if keys else raw.copy()


def _remember(keys: list[bytes], checked: np.ndarray, bounds: list[int]) -> dict[bytes, np.ndarray]:
    """Keep each plan's checked vertices (rows ``bounds[i]:bounds[i + 1]`` of ``checked``)."""
    fresh = {k: checked[a:b] for k, a, b in zip(keys, bounds[:-1], bounds[1:], strict=True)}
    if len(_PLANS) + len(fresh) > _PLANS_KEPT:
        _PLANS.clear()
    _PLANS.update(fresh)
    return fresh


def _check_plans(raw: np.ndarray, start: np.ndarray, n_vert: np.ndarray) -> np.ndarray:
    out = raw.copy()
    for n in np.unique(n_vert).tolist():
        plans = np.flatnonzero(n_vert == n)
        rows = start[plans, None] + np.arange(n)[None, :]
        if n > _BULK_VERTICES:
            for r in rows:
                out[r] = _plan_one_by_one(raw[r])
            continue
        v = raw[rows]  # (P, n, 2)
        area, margin = _area_and_margin(v)
        # the per-record reader sums in another order: keep only plans whose sign and zero-area
        # verdict no rounding of the sum could change
        if np.any(np.abs(area) <= margin) or np.any(np.abs(np.abs(area) - 1e-9) <= margin):
            raise _Doubt
        if np.any(np.abs(area) < 1e-9):
            raise _Doubt
        v = np.where((area < 0)[:, None, None], v[:, ::-1], v)
        if np.any(np.all(v == np.roll(v, -1, axis=1), axis=2)) or np.any(_crossings(v)):
            raise _Doubt
        out[rows] = v
    return out


def _plan_one_by_one(v: np.ndarray) -> np.ndarray:
    plan = FloorPlan(tuple(map(tuple, v.tolist())))
    if plan.problem() is not None:
        raise _Doubt
    return np.array(plan.vertices, dtype=np.float64)


def _area_and_margin(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed areas of plans ``(P, n, 2)`` and a bound on how far any order of summing their
    terms can move them."""
    nxt = np.roll(v, -1, axis=1)
    terms = v[..., 0] * nxt[..., 1] - nxt[..., 0] * v[..., 1]
    n = v.shape[1]
    return 0.5 * terms.sum(axis=1), 0.5 * (2 * n + 4) * _EPS * np.abs(terms).sum(axis=1) + 1e-300


def _crossings(v: np.ndarray) -> np.ndarray:
    """Per plan ``(P, n, 2)``: whether two non-neighbouring edges share a point, by the arithmetic
    of :func:`evalkit.layout._self_intersection`."""
    first, second = _edge_pairs(v.shape[1])
    end = np.roll(v, -1, axis=1)
    return _pairs_cross(v[:, first], end[:, first], v[:, second], end[:, second]).any(axis=1)
