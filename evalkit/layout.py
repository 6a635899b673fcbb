"""The data model every part of evalkit shares: objects, floor plans, layouts and conditions.

In memory a layout is an immutable dataclass; on disk it is one JSON object per line
(schema ``evalkit.layout/1``, see :func:`read_layouts`); for batched scoring and generation a list
of layouts becomes padded tensors with masks (:func:`to_batch`, :func:`from_batch`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from evalkit.errors import InputError
from evalkit.io import atomic_write, decode_text, parse_json

SCHEMA = "evalkit.layout/1"

# Category names; the index is the reference implementation's category id (its token value).
CATEGORIES: tuple[str, ...] = (
    "room", "door", "window", "bed", "single_bed", "kids_bed", "shaped_sofa", "sofa", "table",
    "desk", "coffee_table", "side_table", "wardrobe_cabinet", "children_cabinet", "dresser",
    "dressing_table", "sideboard", "shelving", "chair", "lounge_chair", "armchair",
    "special_chair", "barstool", "ottoman", "stand", "tv_stand", "television", "computer",
    "floor_lamp", "indoor_lamp", "chandelier",
)  # fmt: skip
CATEGORY_ID: dict[str, int] = {name: i for i, name in enumerate(CATEGORIES)}
NUM_CATEGORIES = len(CATEGORIES)

# Role groups of shared/ERGONOMICS.md; the ergonomic rules and the intersection rule use only these.
ROLES: dict[str, frozenset[str]] = {
    "seating": frozenset({"bed", "single_bed", "kids_bed", "shaped_sofa", "sofa", "chair",
                          "lounge_chair", "armchair", "special_chair", "barstool", "ottoman"}),
    "bed": frozenset({"bed", "single_bed", "kids_bed"}),
    "desk_chair": frozenset({"chair", "lounge_chair", "special_chair", "armchair", "ottoman",
                             "shaped_sofa"}),
    "light": frozenset({"window", "floor_lamp", "indoor_lamp", "chandelier"}),
    "glare": frozenset({"window", "floor_lamp", "indoor_lamp"}),
    "tv": frozenset({"television"}),
    "computer": frozenset({"computer"}),
    "work_surface": frozenset({"table", "desk", "dressing_table", "coffee_table"}),
    "supporter": frozenset({"table", "desk", "coffee_table", "side_table", "dresser",
                            "dressing_table", "sideboard", "shelving", "stand", "tv_stand"}),
    "supported": frozenset({"television", "computer", "indoor_lamp"}),
    "tall": frozenset({"wardrobe_cabinet", "children_cabinet", "shelving"}),
    "opening": frozenset({"door", "window"}),
    # the access check's workstations (evalkit.metrics.plausibility): seats pulled out from under a
    # surface one sits at (not sofas), and those surfaces (not a coffee table, which stands before seats)
    "pulled_out": frozenset({"chair", "lounge_chair", "armchair", "special_chair", "barstool", "ottoman"}),
    "sat_at": frozenset({"table", "desk", "dressing_table"}),
}  # fmt: skip
assert all(c in CATEGORY_ID for group in ROLES.values() for c in group)


def role_table(role: str, device: torch.device | str | None = None) -> torch.Tensor:
    """Boolean lookup ``(NUM_CATEGORIES,)``: ``role_table("seating")[category_ids]``."""
    table = torch.zeros(NUM_CATEGORIES, dtype=torch.bool, device=device)
    table[[CATEGORY_ID[c] for c in ROLES[role]]] = True
    return table


# ----------------------------------------------------------------------------------------------
# In-memory model


@dataclass(frozen=True)
class Object:
    """One footprint: centre ``(x, y)``, lateral extent ``w``, extent ``d`` along the facing
    direction ``(-sin theta, cos theta)``, optional height ``h``; metres and radians."""

    category: str
    x: float
    y: float
    w: float
    d: float
    theta: float = 0.0
    h: float | None = None

    @property
    def category_id(self) -> int:
        return CATEGORY_ID[self.category]

    @property
    def is_opening(self) -> bool:
        return self.category in ROLES["opening"]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"category": self.category, "x": self.x, "y": self.y, "w": self.w,
                               "d": self.d, "theta": self.theta}  # fmt: skip
        if self.h is not None:
            out["h"] = self.h
        return out


@dataclass(frozen=True)
class FloorPlan:
    """A simple polygon, vertices counter-clockwise (clockwise input is reversed)."""

    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        verts = tuple((float(x), float(y)) for x, y in self.vertices)
        if len(verts) >= 3 and _signed_area(verts) < 0:
            verts = verts[::-1]
        object.__setattr__(self, "vertices", verts)

    @classmethod
    def rectangle(cls, width: float, depth: float, cx: float = 0.0, cy: float = 0.0) -> FloorPlan:
        hw, hd = width / 2, depth / 2
        return cls(((cx - hw, cy - hd), (cx + hw, cy - hd), (cx + hw, cy + hd), (cx - hw, cy + hd)))

    @property
    def area(self) -> float:
        return abs(_signed_area(self.vertices))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)``."""
        xs = [v[0] for v in self.vertices]
        ys = [v[1] for v in self.vertices]
        return min(xs), min(ys), max(xs), max(ys)

    @property
    def centroid(self) -> tuple[float, float]:
        """Area centroid of the polygon."""
        a = cx = cy = 0.0
        n = len(self.vertices)
        for i in range(n):
            x0, y0 = self.vertices[i]
            x1, y1 = self.vertices[(i + 1) % n]
            c = x0 * y1 - x1 * y0
            a += c
            cx += (x0 + x1) * c
            cy += (y0 + y1) * c
        return cx / (3 * a), cy / (3 * a)

    def contains(self, x: float, y: float) -> bool:
        """Whether the point ``(x, y)`` lies inside the polygon (a point on a wall may go either way)."""
        from evalkit import geometry

        point = torch.tensor([[[float(x), float(y)]]], dtype=torch.float64)
        return bool(geometry.points_in_polygon(point, torch.tensor([self.vertices], dtype=torch.float64))[0, 0])

    @property
    def is_rectangle(self) -> bool:
        """Four vertices, right angles (within 1e-6 of the edge lengths)."""
        if len(self.vertices) != 4:
            return False
        v = self.vertices
        for i in range(4):
            ax, ay = v[i][0] - v[i - 1][0], v[i][1] - v[i - 1][1]
            bx, by = v[(i + 1) % 4][0] - v[i][0], v[(i + 1) % 4][1] - v[i][1]
            if abs(ax * bx + ay * by) > 1e-6 * (math.hypot(ax, ay) * math.hypot(bx, by) + 1e-12):
                return False
        return True

    def problem(self) -> str | None:
        """Why this polygon is not a valid floor plan, or ``None``."""
        v = self.vertices
        if len(v) < 3:
            return f"needs at least 3 vertices, got {len(v)}"
        for i in range(len(v)):
            if v[i] == v[(i + 1) % len(v)]:
                return f"vertex {i} repeats the next vertex"
        pair = _self_intersection(v)
        if pair is not None:
            return f"is self-intersecting (edges {pair[0]} and {pair[1]} cross)"
        if abs(_signed_area(v)) < 1e-9:
            return "has zero area"
        return None

    def to_json(self) -> dict[str, Any]:
        return {"vertices": [list(p) for p in self.vertices]}


@dataclass(frozen=True)
class Condition:
    """What a generator is conditioned on: a room type, a floor plan, and fixed objects (the real
    doors and windows) that every generated layout keeps unchanged."""

    id: str
    room_type: str
    floor_plan: FloorPlan
    fixed: tuple[Object, ...] = ()


@dataclass(frozen=True)
class Layout:
    """A floor plan and its objects (doors and windows included; the room is the floor plan)."""

    id: str
    room_type: str
    floor_plan: FloorPlan
    objects: tuple[Object, ...]
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False, hash=False)

    @property
    def openings(self) -> tuple[Object, ...]:
        return tuple(o for o in self.objects if o.is_opening)

    @property
    def furniture(self) -> tuple[Object, ...]:
        return tuple(o for o in self.objects if not o.is_opening)

    def condition(self, id: str | None = None) -> Condition:
        """The condition this layout answers: its floor plan with its doors and windows fixed."""
        cid = id if id is not None else str(self.meta.get("floor_plan_id", self.id))
        return Condition(cid, self.room_type, self.floor_plan, self.openings)

    def with_objects(self, objects: Iterable[Object], **changes: Any) -> Layout:
        return replace(self, objects=tuple(objects), **changes)

    def to_json(self) -> dict[str, Any]:
        return {"schema": SCHEMA, "id": self.id, "room_type": self.room_type,
                "floor_plan": self.floor_plan.to_json(),
                "objects": [o.to_json() for o in self.objects], "meta": dict(self.meta)}  # fmt: skip

    def dumps(self) -> str:
        return json.dumps(self.to_json(), separators=(", ", ": "), allow_nan=False)


def _signed_area(v: Sequence[tuple[float, float]]) -> float:
    n = len(v)
    return 0.5 * sum(v[i][0] * v[(i + 1) % n][1] - v[(i + 1) % n][0] * v[i][1] for i in range(n))


def _segments_cross(p1, p2, p3, p4) -> bool:
    """Closed segments p1p2 and p3p4 share a point."""

    def orient(a, b, c):
        val = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        return 0 if abs(val) < 1e-12 else (1 if val > 0 else -1)

    def on_seg(a, b, c):
        return min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12 and \
            min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12  # fmt: skip

    o1, o2, o3, o4 = orient(p1, p2, p3), orient(p1, p2, p4), orient(p3, p4, p1), orient(p3, p4, p2)
    if o1 != o2 and o3 != o4 and 0 not in (o1, o2, o3, o4):
        return True
    return (o1 == 0 and on_seg(p1, p2, p3)) or (o2 == 0 and on_seg(p1, p2, p4)) or \
        (o3 == 0 and on_seg(p3, p4, p1)) or (o4 == 0 and on_seg(p3, p4, p2))  # fmt: skip


def _self_intersection(v: Sequence[tuple[float, float]]) -> tuple[int, int] | None:
    """The first pair of non-neighbouring edges ``(i, j)``, ``i < j``, that share a point, or ``None``.
    Small polygons (almost every room) go pair by pair; larger ones in vectorised chunks of pairs,
    with the same arithmetic, so both give the same answer (tests compare them)."""
    n = len(v)
    if n > _LOOP_VERTICES:
        return _self_intersection_vectorised(v)
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # neighbouring edges share a vertex by construction
            if _segments_cross(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                return i, j
    return None


_LOOP_VERTICES = 32  # up to here the plain loop is faster than numpy's per-call overhead
_PAIR_CHUNK = 1 << 16


def _pairs_cross(p1, p2, p3, p4):
    """numpy: whether closed segments ``p1p2`` and ``p3p4`` share a point, elementwise over arrays
    ``(..., 2)``, by :func:`_segments_cross`'s arithmetic."""
    import numpy as np

    def orient(a, b, c):
        val = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])
        return np.where(np.abs(val) < 1e-12, 0.0, np.sign(val))

    def on_seg(a, b, c):
        return ((np.minimum(a[..., 0], b[..., 0]) - 1e-12 <= c[..., 0])
                & (c[..., 0] <= np.maximum(a[..., 0], b[..., 0]) + 1e-12)
                & (np.minimum(a[..., 1], b[..., 1]) - 1e-12 <= c[..., 1])
                & (c[..., 1] <= np.maximum(a[..., 1], b[..., 1]) + 1e-12))  # fmt: skip

    o1, o2, o3, o4 = orient(p1, p2, p3), orient(p1, p2, p4), orient(p3, p4, p1), orient(p3, p4, p2)
    proper = (o1 != o2) & (o3 != o4) & (o1 != 0) & (o2 != 0) & (o3 != 0) & (o4 != 0)
    touch = ((o1 == 0) & on_seg(p1, p2, p3)) | ((o2 == 0) & on_seg(p1, p2, p4)) | \
        ((o3 == 0) & on_seg(p3, p4, p1)) | ((o4 == 0) & on_seg(p3, p4, p2))  # fmt: skip
    return proper | touch


def _edge_pairs(n: int):
    """The pairs ``(i, j)`` of non-neighbouring edges of an ``n``-gon, in the loop's order: by i, then j."""
    import numpy as np

    first, second = np.triu_indices(n, k=2)
    keep = ~((first == 0) & (second == n - 1))
    return first[keep], second[keep]


def _self_intersection_vectorised(v: Sequence[tuple[float, float]]) -> tuple[int, int] | None:
    import numpy as np

    start = np.asarray(v, dtype=np.float64)
    end = np.roll(start, -1, axis=0)  # edge k runs from vertex k to vertex k + 1
    first, second = _edge_pairs(len(v))
    for s in range(0, len(first), _PAIR_CHUNK):
        i, j = first[s : s + _PAIR_CHUNK], second[s : s + _PAIR_CHUNK]
        hit = np.flatnonzero(_pairs_cross(start[i], end[i], start[j], end[j]))
        if hit.size:
            return int(i[hit[0]]), int(j[hit[0]])
    return None


# ----------------------------------------------------------------------------------------------
# JSON Lines reader and writer


# Plausible physical ranges: every number is checked against one before anything uses it, so a value
# such as 1e308 (which overflows to inf and NaN in a float32 batch) is refused by name.
COORD_LIMIT = 1000.0  # metres: |x|, |y| of object centres and floor-plan vertices
SIZE_LIMIT = 100.0  # metres: w, d and h are within (0, SIZE_LIMIT]
THETA_LIMIT = 4 * math.pi  # radians: two turns either way
# Caps per layout, far above real rooms (3D-FRONT's largest have a few dozen objects), and below what
# makes the checks slow (the floor-plan check is vectorised) or scoring's pairwise tensors large.
MAX_VERTICES = 1000
MAX_OBJECTS = 256
MAX_LINE_BYTES = 16 * 2**20  # one layout's line


@dataclass(frozen=True)
class NumberRule:
    """The range a number of the file must lie in: ``[-limit, limit]``, or ``(0, limit]`` if
    ``positive``. The one table both readers check against (:data:`OBJECT_FIELDS`, :data:`VERTEX_RULE`)."""

    limit: float
    positive: bool = False
    unit: str = "m"


COORD_RULE = NumberRule(COORD_LIMIT)
SIZE_RULE = NumberRule(SIZE_LIMIT, positive=True)
THETA_RULE = NumberRule(THETA_LIMIT, unit="radians")
VERTEX_RULE = COORD_RULE  # each coordinate of a floor-plan vertex
# An object's numbers, required ones in the order they are checked, then the optional height.
OBJECT_FIELDS: dict[str, NumberRule] = {"x": COORD_RULE, "y": COORD_RULE, "w": SIZE_RULE, "d": SIZE_RULE,
                                        "theta": THETA_RULE}  # fmt: skip
OPTIONAL_OBJECT_FIELDS: dict[str, NumberRule] = {"h": SIZE_RULE}
OBJECT_CATEGORIES: tuple[str, ...] = CATEGORIES[1:]  # what an object may be: the room is the floor plan


def _number(value: Any, path: str, line: int, fld: str, rule: NumberRule) -> float:
    """``value`` as a float within ``rule``'s range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, line, fld, f"must be a number, got {json.dumps(value)[:40]}")
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(path, line, fld, f"must be finite, got {value}")
    limit, positive = rule.limit, rule.positive
    low = 0.0 if positive else -limit
    # compared before float(), so a 400-digit integer is out of range rather than an overflow
    if not (low < value if positive else low <= value) or value > limit:
        digits = len(str(value))
        shown = f"{value:g}" if isinstance(value, float) or digits <= 24 else f"a {digits}-digit number"
        span = f"(0, {limit:g}]" if positive else f"[{-limit:g}, {limit:g}]"
        raise InputError(path, line, fld, f"must be within {span} {rule.unit}, got {shown}")
    return float(value)


def _parse_object(obj: Any, path: str, line: int, fld: str) -> Object:
    if not isinstance(obj, dict):
        raise InputError(path, line, fld, "must be an object")
    cat = obj.get("category")
    if not isinstance(cat, str) or cat not in OBJECT_CATEGORIES:
        known = ", ".join(OBJECT_CATEGORIES)
        hint = " (the room is the floor plan)" if cat == "room" else f"; known: {known}"
        raise InputError(path, line, f"{fld}.category", f"unknown category {json.dumps(cat)[:40]}{hint}")
    vals = {}
    for key, rule in OBJECT_FIELDS.items():
        if key not in obj:
            raise InputError(path, line, f"{fld}.{key}", "missing")
        vals[key] = _number(obj[key], path, line, f"{fld}.{key}", rule)
    for key, rule in OPTIONAL_OBJECT_FIELDS.items():
        if obj.get(key) is not None:
            vals[key] = _number(obj[key], path, line, f"{fld}.{key}", rule)
    return Object(cat, **vals)


def parse_layout(record: Any, path: str = "<memory>", line: int = 1) -> Layout:
    """Validate one decoded JSON record and build the layout; raises :class:`InputError`."""
    if not isinstance(record, dict):
        raise InputError(path, line, None, "a layout must be a JSON object")
    schema = record.get("schema")
    if schema != SCHEMA:
        raise InputError(path, line, "schema", f"expected {json.dumps(SCHEMA)}, got {json.dumps(schema)}")
    lid = record.get("id")
    if not isinstance(lid, str) or not lid:
        raise InputError(path, line, "id", "must be a non-empty string")
    room_type = record.get("room_type")
    if not isinstance(room_type, str) or not room_type:
        raise InputError(path, line, "room_type", "must be a non-empty string")
    fp = record.get("floor_plan")
    if not isinstance(fp, dict) or not isinstance(fp.get("vertices"), list):
        raise InputError(path, line, "floor_plan.vertices", "must be a list of [x, y] pairs")
    if len(fp["vertices"]) > MAX_VERTICES:
        raise InputError(path, line, "floor_plan.vertices",
                         f"at most {MAX_VERTICES} vertices, got {len(fp['vertices'])}")  # fmt: skip
    verts = []
    for i, p in enumerate(fp["vertices"]):
        f = f"floor_plan.vertices[{i}]"
        if not isinstance(p, list) or len(p) != 2:
            raise InputError(path, line, f, f"must be an [x, y] pair, got {json.dumps(p)[:40]}")
        verts.append((_number(p[0], path, line, f, VERTEX_RULE), _number(p[1], path, line, f, VERTEX_RULE)))
    plan = FloorPlan(tuple(verts))
    problem = plan.problem()
    if problem:
        raise InputError(path, line, "floor_plan.vertices", problem)
    objs = record.get("objects")
    if not isinstance(objs, list):
        raise InputError(path, line, "objects", "must be a list")
    if len(objs) > MAX_OBJECTS:
        raise InputError(path, line, "objects", f"at most {MAX_OBJECTS} objects per layout, got {len(objs)}")
    objects = tuple(_parse_object(o, path, line, f"objects[{i}]") for i, o in enumerate(objs))
    meta = record.get("meta", {})
    if not isinstance(meta, dict):
        raise InputError(path, line, "meta", "must be an object")
    return Layout(lid, room_type, plan, objects, meta)


def iter_layouts(path: str | os.PathLike) -> Iterator[Layout]:
    """Yield the layouts of a ``.jsonl`` file in order, validating each line (blank lines skip).
    The text follows :func:`evalkit.io.decode_text` (UTF-8; a leading byte-order mark is dropped)."""
    p = str(path)
    try:
        fh = open(p, "rb")  # noqa: SIM115 - closed by the with-block below
    except FileNotFoundError:
        raise InputError(p, None, None, "no such file") from None
    except OSError as exc:
        raise InputError(p, None, None, f"cannot read: {exc.strerror}") from None
    with fh:
        lineno = 0
        while True:
            try:
                data = fh.readline(MAX_LINE_BYTES + 1)
            except OSError as exc:  # a folder, say
                raise InputError(p, None, None, f"cannot read: {exc.strerror}") from None
            if not data:
                break
            lineno += 1
            if len(data) > MAX_LINE_BYTES:
                raise InputError(p, lineno, None, f"line longer than {MAX_LINE_BYTES // 2**20} MiB")
            text = decode_text(data, p, lineno)
            if not text.strip():
                continue
            yield parse_layout(parse_json(text, p, lineno), p, lineno)


def read_layouts(path: str | os.PathLike) -> list[Layout]:
    """Read and validate every layout of a file; no layouts at all, or duplicate ids, are an error.
    The file is checked in bulk (:mod:`evalkit.layout_bulk`); where that path has any doubt, the
    per-record reader (:func:`iter_layouts`) decides, and its message is the error."""
    from evalkit.layout_bulk import read_layouts_bulk

    return read_layouts_bulk(path)


def _check_ids(path: str | os.PathLike, layouts: Sequence[Layout]) -> None:
    if not layouts:
        raise InputError(str(path), None, None, "no layouts (the file is empty or blank)")
    seen: dict[str, int] = {}
    for i, lay in enumerate(layouts):
        if lay.id in seen:
            raise InputError(str(path), None, "id",
                             f"duplicate id {json.dumps(lay.id)} (layouts {seen[lay.id] + 1} and {i + 1})")
        seen[lay.id] = i


def write_layouts(path: str | os.PathLike, layouts: Iterable[Layout]) -> Path:
    """Write layouts as JSON Lines, atomically."""
    with atomic_write(path) as fh:
        for lay in layouts:
            fh.write(lay.dumps() + "\n")
    return Path(path)


# ----------------------------------------------------------------------------------------------
# Batches: padded tensors with masks

X, Y, W, D, THETA = range(5)


@dataclass
class LayoutBatch:
    """Layouts as padded tensors.

    - ``category``: ``(B, N)`` long, category ids; padding is 0 (``room``, which has no role).
    - ``boxes``: ``(B, N, 5)`` float, columns ``x, y, w, d, theta`` (:data:`X` … :data:`THETA`).
    - ``height``: ``(B, N)`` float, NaN where not given.
    - ``mask``: ``(B, N)`` bool, real objects.
    - ``vertices``: ``(B, V, 2)`` float, floor plans counter-clockwise, padded by repeating the
      last vertex (zero-length edges add nothing to areas or crossings).
    - ``vertex_mask``: ``(B, V)`` bool.
    - ``ids``, ``room_types``, ``metas``: per layout, to rebuild layouts with :func:`from_batch`.
    """

    category: torch.Tensor
    boxes: torch.Tensor
    height: torch.Tensor
    mask: torch.Tensor
    vertices: torch.Tensor
    vertex_mask: torch.Tensor
    ids: list[str] = field(default_factory=list)
    room_types: list[str] = field(default_factory=list)
    metas: list[Mapping[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return self.category.shape[0]

    def with_boxes(self, boxes: torch.Tensor) -> LayoutBatch:
        """The same batch with other box values (e.g. a tensor that requires grad)."""
        return replace(self, boxes=boxes)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> LayoutBatch:
        return replace(self, category=self.category.to(device), mask=self.mask.to(device),
                       boxes=self.boxes.to(device, dtype), height=self.height.to(device, dtype),
                       vertices=self.vertices.to(device, dtype),
                       vertex_mask=self.vertex_mask.to(device))  # fmt: skip

    def __getitem__(self, idx: slice) -> LayoutBatch:
        if not isinstance(idx, slice):
            raise TypeError("LayoutBatch supports slicing only")
        return LayoutBatch(self.category[idx], self.boxes[idx], self.height[idx], self.mask[idx],
                           self.vertices[idx], self.vertex_mask[idx], self.ids[idx],
                           self.room_types[idx], self.metas[idx])  # fmt: skip


def to_batch(layouts: Sequence[Layout], *, dtype: torch.dtype = torch.float32,
             device: torch.device | str | None = None, max_objects: int | None = None) -> LayoutBatch:  # fmt: skip
    """Pad a list of layouts into a :class:`LayoutBatch` (objects in their stored order)."""
    B = len(layouts)
    N = max([len(lay.objects) for lay in layouts] + [max_objects or 0, 1])
    V = max([len(lay.floor_plan.vertices) for lay in layouts] + [3])
    # Build flat Python lists once and convert in one call: per-layout tensors cost more than scoring.
    cat = [[0] * N for _ in range(B)]
    boxes = [[[0.0] * 5 for _ in range(N)] for _ in range(B)]
    height = [[math.nan] * N for _ in range(B)]
    mask = [[False] * N for _ in range(B)]
    verts, vmask = [], []
    for b, lay in enumerate(layouts):
        for i, o in enumerate(lay.objects):
            cat[b][i] = CATEGORY_ID[o.category]
            boxes[b][i] = [o.x, o.y, o.w, o.d, o.theta]
            if o.h is not None:
                height[b][i] = o.h
            mask[b][i] = True
        v = list(lay.floor_plan.vertices)
        verts.append(v + [v[-1]] * (V - len(v)))
        vmask.append([True] * len(v) + [False] * (V - len(v)))
    return LayoutBatch(torch.tensor(cat, dtype=torch.long, device=device).reshape(B, N),
                       torch.tensor(boxes, dtype=dtype, device=device).reshape(B, N, 5),
                       torch.tensor(height, dtype=dtype, device=device).reshape(B, N),
                       torch.tensor(mask, dtype=torch.bool, device=device).reshape(B, N),
                       torch.tensor(verts, dtype=dtype, device=device).reshape(B, V, 2),
                       torch.tensor(vmask, dtype=torch.bool, device=device).reshape(B, V),
                       [lay.id for lay in layouts], [lay.room_type for lay in layouts],
                       [lay.meta for lay in layouts])  # fmt: skip


def from_batch(batch: LayoutBatch) -> list[Layout]:
    """Rebuild layouts from a batch (the inverse of :func:`to_batch`, up to float precision)."""
    cat = batch.category.cpu().tolist()
    boxes = batch.boxes.detach().cpu().double().tolist()
    height = batch.height.detach().cpu().double().tolist()
    mask = batch.mask.cpu().tolist()
    verts = batch.vertices.detach().cpu().double().tolist()
    vmask = batch.vertex_mask.cpu().tolist()
    out = []
    for b in range(len(batch)):
        objs = tuple(
            Object(CATEGORIES[cat[b][i]], *boxes[b][i],
                   h=None if math.isnan(height[b][i]) else height[b][i])
            for i in range(len(mask[b])) if mask[b][i]
        )  # fmt: skip
        plan = FloorPlan(tuple(tuple(p) for p, m in zip(verts[b], vmask[b], strict=True) if m))
        lid = batch.ids[b] if b < len(batch.ids) else f"layout-{b}"
        rt = batch.room_types[b] if b < len(batch.room_types) else "unknown"
        meta = batch.metas[b] if b < len(batch.metas) else {}
        out.append(Layout(lid, rt, plan, objs, dict(meta)))
    return out
