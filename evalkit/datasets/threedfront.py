"""Reader for 3D-FRONT houses with 3D-FUTURE model info: one evalkit layout per room of a type.

A room becomes a floor plan (the outline of its ``Floor`` meshes), its furniture (3D-FUTURE models
placed by the room's children, categories from :mod:`evalkit.datasets.categories`) and the house's
doors and windows that lie on one of its walls.  Rooms, boxes and the room frame are ATISS's: a box
is measured on its model's ``raw_model.obj`` (the house's ``bbox``/``size`` only where the model is
missing), the room is centred on the bounding box of all its ``Floor`` mesh vertices, one room per
instance id (the first in sorted file order), and ``selection="atiss"`` applies ATISS's own room
selection (:mod:`evalkit.datasets.atiss_selection`).
Facts about the formats: shared/FORMATS.md §1-§3.

Coordinates. 3D-FRONT is y-up with the floor in (X, Z); evalkit's floor plane is (x, y) := (X, Z).
A child places a model by ``v_world = R(rot) · (scale ∘ v_local) + pos`` and a 3D-FUTURE model
faces its local +Z, so its facing direction on the floor is f = (R·e_z)_XZ.  Evalkit's facing
direction is u(θ) = (-sin θ, cos θ); solving u(θ) = f gives θ = atan2(-f_x, f_z).  For a yaw
quaternion q = (0, sin(a/2), 0, cos(a/2)), f = (sin a, cos a), so θ = -a = -sign(q_y)·2·arccos(q_w)
(mod 2π): the reference implementation's formula, which therefore implies exactly this axis mapping
(with y = -Z it would be a + π).  The lateral axis (cos θ, sin θ) = (cos a, -sin a) is
(R·e_x)_XZ, so ``w`` is the model's local X extent and ``d`` its local Z extent.  Seen from above
(+Y) the evalkit picture is the top view mirrored; that is harmless for every metric.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import random
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evalkit.datasets import atiss_selection
from evalkit.datasets.categories import atiss_label, evalkit_category
from evalkit.errors import EvalkitError, InputError
from evalkit.layout import FloorPlan, Layout, Object

logger = logging.getLogger(__name__)

# ----------------------------------------------------------------------------------------------
# Tables

# evalkit room type -> substring of the 3D-FRONT room "type" (case-insensitive), ATISS's rule:
# bedroom = Bedroom, MasterBedroom, SecondBedroom; livingroom = LivingRoom, LivingDiningRoom;
# diningroom = DiningRoom, LivingDiningRoom; library = Library.  KidsRoom, ElderlyRoom, ... are not
# bedrooms.
ROOM_TYPES: dict[str, str] = {"bedroom": "bed", "livingroom": "living", "diningroom": "dining",
                              "library": "library"}  # fmt: skip

SPLITS = ("train", "val", "test")

# Tolerances (metres unless said otherwise).
SNAP = 1e-3  # floor vertices are snapped to this grid before the outline is traced
BRIDGE_WIDTH = 0.01  # floor pieces that do not touch along an edge are joined by a corridor this wide
COLLINEAR_TOL = 1.0e-3  # a floor vertex this close to the line through its neighbours is dropped
OPENING_DISTANCE = 0.3  # an opening's centre at most this far from a wall edge's line ...
OPENING_ANGLE = math.radians(10)  # ... with its long axis this parallel to the edge ...
OPENING_OVERHANG = 0.05  # ... and its centre this close to (or inside) the edge's ends
OPENING_MIN_DEPTH = 0.05  # thickness given to a (near-)flat opening
MAX_EXTENT = 20.0  # a model extent above this is implausible (not metres): try the next source
MAX_NOTES = 50  # examples kept in ReadStats.notes


def map_category(name: str | None, room_type: str | None = None) -> str | None:
    """The evalkit category of a 3D-FUTURE fine category (in a room of ``room_type``), or ``None``
    (dropped): :func:`evalkit.datasets.categories.evalkit_category`."""
    return evalkit_category(name, room_type)


# ----------------------------------------------------------------------------------------------
# Model info, split files, statistics


@dataclass(frozen=True)
class ModelInfo:
    """One entry of 3D-FUTURE's ``model_info.json``."""

    model_id: str
    category: str | None
    super_category: str | None = None
    style: str | None = None
    theme: str | None = None
    material: str | None = None

    @property
    def evalkit_category(self) -> str | None:
        return map_category(self.category)


@dataclass
class ReadStats:
    """What a read kept and dropped.  ``dropped``: objects by reason (``invalid``, ``missing_ref``,
    ``unknown_model``, ``unknown_category``, ``no_size``, ``bad_rotation``, ``bad_scale``,
    ``bad_opening``); ``skipped``: rooms by reason (``duplicate_instance``, ``no_floor``,
    ``bad_floor``, ``max_objects``, ``not_in_splits``, ``other_split``, and with ATISS's selection
    ``atiss:<rule>`` for each rule of :data:`evalkit.datasets.atiss_selection.REASONS` and
    ``atiss:unknown_model``/``atiss:no_size``/``atiss:bad_rotation`` where ATISS itself could not
    read the room);
    ``notes``: the first few cases as ``file: room: reason`` lines."""

    houses: int = 0
    rooms: int = 0  # rooms of the requested type
    layouts: int = 0
    objects: int = 0  # furniture placed in layouts (before max_objects; augmentation apart)
    openings: int = 0  # door/window footprints attached to rooms (before max_objects)
    augmented: int = 0
    dropped: Counter = field(default_factory=Counter)
    unknown_categories: Counter = field(default_factory=Counter)
    skipped: Counter = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)

    def note(self, text: str) -> None:
        logger.debug(text)
        if len(self.notes) < MAX_NOTES:
            self.notes.append(text)

    def rooms_line(self) -> str:
        """One line: rooms of the type read, kept, and dropped by each reason (ATISS's rules in its order)."""
        order = [f"atiss:{r}" for r in atiss_selection.REASONS]
        keys = sorted(self.skipped, key=lambda k: (order.index(k) if k in order else len(order), k))
        drops = ", ".join(f"{k} {self.skipped[k]}" for k in keys) or "none"
        return f"{self.rooms} rooms of the type, {self.layouts} kept; dropped: {drops}"

    def summary(self) -> str:
        def fmt(c: Counter) -> str:
            return ", ".join(f"{k} {v}" for k, v in sorted(c.items())) or "none"

        top = ", ".join(f"{k!r} {v}" for k, v in self.unknown_categories.most_common(5))
        return (f"3D-FRONT: {self.houses} houses, {self.rooms} rooms of the type, {self.layouts} layouts, "
                f"{self.objects} objects + {self.openings} openings + {self.augmented} augmented; "
                f"rooms skipped: {fmt(self.skipped)}; objects dropped: {fmt(self.dropped)}"
                + (f"; most common unknown categories: {top}" if top else ""))  # fmt: skip


def _load_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise InputError(path, None, None, "no such file") from None
    except UnicodeDecodeError:
        raise InputError(path, None, None, "not UTF-8 text") from None
    except OSError as exc:
        raise InputError(path, None, None, f"cannot read: {exc.strerror}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, exc.lineno, None, f"malformed JSON: {exc.msg} (column {exc.colno})") from None


def load_model_info(future_dir: str | os.PathLike) -> dict[str, ModelInfo]:
    """``model_id -> ModelInfo`` from ``<future_dir>/model_info.json`` (a JSON list)."""
    folder = Path(future_dir)
    if not folder.is_dir():
        raise EvalkitError(f"{folder}: 3D-FUTURE folder not found")
    path = folder / "model_info.json"
    if not path.is_file():
        raise InputError(path, None, None, "no such file (3D-FUTURE's model list)")
    data = _load_json(path)
    if not isinstance(data, list):
        raise InputError(path, None, None, "must be a JSON list of models")
    out: dict[str, ModelInfo] = {}
    for i, m in enumerate(data):
        if not isinstance(m, dict) or not isinstance(m.get("model_id"), str):
            raise InputError(path, None, f"[{i}].model_id", "each entry needs a string model_id")
        cat = m.get("category")
        if cat is not None and not isinstance(cat, str):
            raise InputError(path, None, f"[{i}].category", f"must be a string or null, got {json.dumps(cat)}")
        other = [
            v if isinstance(v, str) else None for v in map(m.get, ("super-category", "style", "theme", "material"))
        ]
        out[m["model_id"]] = ModelInfo(m["model_id"], cat, *other)
    return out


def read_splits(csv_path: str | os.PathLike) -> dict[str, str]:
    """ATISS split file: no header, rows ``room id,split`` with split in train/val/test."""
    path = Path(csv_path)
    if not path.is_file():
        raise InputError(path, None, None, "no such file")
    out: dict[str, str] = {}
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 2:
                raise InputError(path, line, None, f"expected 2 fields 'room id,split', got {len(row)}")
            rid, split = row[0].strip(), row[1].strip()
            if not rid:
                raise InputError(path, line, "room id", "empty")
            if split not in SPLITS:
                hint = " (split files have no header row)" if line == 1 else ""
                msg = f"must be train, val or test, got {json.dumps(split)}{hint}"
                raise InputError(path, line, "split", msg)
            if out.get(rid, split) != split:
                raise InputError(path, line, "room id", f"{rid} is listed as both {out[rid]} and {split}")
            out[rid] = split
    if not out:
        raise InputError(path, None, None, "no rows")
    return out


# ----------------------------------------------------------------------------------------------
# Rotations


def _quat_matrix(q: Sequence[float]) -> np.ndarray | None:
    """3x3 rotation of a quaternion ``(x, y, z, w)`` (normalised), or ``None`` if it is zero."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 1e-12 or not math.isfinite(n):
        return None
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def _wrap(theta: float) -> float:
    """Into (-pi, pi]; within 1e-9 of a multiple of pi/2 snaps onto it (exact quantisation bins)."""
    theta = math.remainder(theta, 2 * math.pi)
    k = round(theta / (math.pi / 2))
    if abs(theta - k * math.pi / 2) < 1e-9:
        theta = k * math.pi / 2
    return math.pi if theta <= -math.pi else theta + 0.0


def _theta_of(R: np.ndarray) -> float:
    fx, fz = R[0, 2], R[2, 2]  # facing direction = R · e_z on the floor
    if math.hypot(fx, fz) < 1e-9:  # front points up or down: use the lateral axis (cos t, sin t)
        return _wrap(math.atan2(R[2, 0], R[0, 0]))
    return _wrap(math.atan2(-fx, fz))


def quaternion_theta(q: Sequence[float]) -> float:
    """Evalkit theta (in (-pi, pi]) of a 3D-FRONT rotation ``(qx, qy, qz, qw)``; see the module doc."""
    R = _quat_matrix(q)
    if R is None:
        raise ValueError(f"zero quaternion {list(q)}")
    return _theta_of(R)


def reference_theta(q: Sequence[float]) -> float:
    """The reference implementation's ``-sign(q_y) · 2 · arccos(q_w)`` (yaw-only quaternions)."""
    return -math.copysign(1.0, q[1]) * (q[1] != 0) * 2 * math.acos(max(-1.0, min(1.0, q[3])))


# ----------------------------------------------------------------------------------------------
# Floor outline


class FloorError(ValueError):
    """A room's floor meshes do not outline one simple polygon."""


def floor_outline(triangles: np.ndarray) -> tuple[list[tuple[float, float]], int]:
    """Outline of a union of floor triangles ``(T, 3, 2)`` (evalkit x, y), counter-clockwise,
    collinear vertices dropped, and how many holes and extra pieces it had.  Every piece is kept:
    pieces that share no edge (apart, or touching at a corner) are joined by a corridor
    :data:`BRIDGE_WIDTH` wide along their shortest gap, so the floor plan stays one simple polygon;
    holes are filled.  Raises :class:`FloorError` when the triangles have no area.

    Vertices are snapped to :data:`SNAP` first, so shared corners match exactly and a vertex a
    fraction of a millimetre off another mesh's edge (a T-junction) joins it.
    """
    from shapely import ops
    from shapely.geometry import LineString, Polygon

    keys = np.rint(np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 2) / SNAP)
    a, b, c = keys[:, 0], keys[:, 1], keys[:, 2]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    polys = [Polygon(t) for t in keys[cross != 0]]
    if not polys:
        raise FloorError("the floor has no area")
    union = ops.unary_union(polys)
    pieces = sorted((g for g in getattr(union, "geoms", [union]) if isinstance(g, Polygon) and g.area > 0),
                    key=lambda g: -g.area)  # fmt: skip
    if not pieces:
        raise FloorError("the floor has no area")
    extra = sum(len(p.interiors) for p in pieces) + len(pieces) - 1
    width = BRIDGE_WIDTH / SNAP
    main, rest = Polygon(pieces[0].exterior), [Polygon(p.exterior) for p in pieces[1:]]
    for _ in range(2 * len(pieces)):
        if not rest:
            break
        k = min(range(len(rest)), key=lambda i: main.distance(rest[i]))
        piece = rest.pop(k)
        p, q = ops.nearest_points(main, piece)
        # square caps reach width/2 into both pieces, so the corridor overlaps them
        bridge = (p.buffer(width / 2, cap_style="square") if p.distance(q) < 1e-9
                  else LineString([p, q]).buffer(width / 2, cap_style="square"))  # fmt: skip
        joined = ops.unary_union([main, piece, bridge])
        parts = sorted(getattr(joined, "geoms", [joined]), key=lambda g: -g.area)
        main = Polygon(parts[0].exterior)
        rest += [Polygon(g.exterior) for g in parts[1:]]  # only where the corridor failed to join them
    if rest:
        raise FloorError("the floor's pieces could not be joined")
    loop: list[tuple[int, int]] = []
    for x, y in np.rint(np.asarray(main.exterior.coords)[:-1]).astype(np.int64).tolist():
        if not loop or loop[-1] != (x, y):
            loop.append((x, y))
    while len(loop) > 1 and loop[0] == loop[-1]:
        loop.pop()
    if sum(loop[i - 1][0] * loop[i][1] - loop[i][0] * loop[i - 1][1] for i in range(len(loop))) < 0:
        loop.reverse()
    verts = _drop_collinear(loop)
    if len(verts) < 3:
        raise FloorError("the floor outline is degenerate")
    start = min(range(len(verts)), key=lambda i: (verts[i][1], verts[i][0]))
    verts = verts[start:] + verts[:start]
    per_m = round(1 / SNAP)  # integer division by it rounds correctly: 3500 / 1000 == 3.5
    return [(p[0] / per_m, p[1] / per_m) for p in verts], extra


def _drop_collinear(loop: list[tuple]) -> list[tuple]:
    tol = COLLINEAR_TOL / SNAP
    verts = list(loop)
    changed = True
    while changed and len(verts) >= 3:
        changed = False
        for i in range(len(verts)):
            a, b, c = verts[i - 1], verts[i], verts[(i + 1) % len(verts)]
            dx, dy = c[0] - a[0], c[1] - a[1]
            cross = (b[0] - a[0]) * dy - (b[1] - a[1]) * dx
            if abs(cross) <= tol * math.hypot(dx, dy):
                del verts[i]
                changed = True
                break
    return verts


# ----------------------------------------------------------------------------------------------
# Doors and windows


@dataclass(frozen=True)
class _Opening:
    category: str  # "door" or "window"
    uid: str
    points: np.ndarray  # (n, 2) evalkit (x, y) of the mesh vertices
    centre: tuple[float, float]  # centre of the minimum-area rectangle
    axis: float  # angle of its longer side
    elongated: bool  # longer side clearly longer: the axis is meaningful
    h: float


def _convex_hull(points: np.ndarray) -> np.ndarray:
    pts = sorted(set(map(tuple, np.round(points, 6).tolist())))
    if len(pts) <= 2:
        return np.array(pts, dtype=np.float64).reshape(-1, 2)

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:  # fmt: skip
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1], dtype=np.float64)


def _opening(category: str, uid: str, xyz: np.ndarray) -> _Opening | None:
    pts = xyz[:, [0, 2]]
    hull = _convex_hull(pts)
    if len(hull) < 2:
        return None
    best = None  # (area, centre, axis angle, long, short)
    for i in range(len(hull)):
        e = hull[(i + 1) % len(hull)] - hull[i]
        n = math.hypot(*e)
        if n < 1e-9:
            continue
        e = e / n
        s, t = hull @ e, hull @ np.array([-e[1], e[0]])
        ls, lt = s.max() - s.min(), t.max() - t.min()
        area = ls * lt
        if best is None or area < best[0] - 1e-12:
            cs, ct = (s.max() + s.min()) / 2, (t.max() + t.min()) / 2
            centre = (cs * e[0] - ct * e[1], cs * e[1] + ct * e[0])
            ang = math.atan2(e[1], e[0]) if ls >= lt else math.atan2(e[0], -e[1])
            best = (area, centre, ang, max(ls, lt), min(ls, lt))
    if best is None:
        return None
    _, centre, ang, long, short = best
    return _Opening(category, uid, pts, (float(centre[0]), float(centre[1])), ang,
                    long >= 1.5 * short, float(xyz[:, 1].max() - xyz[:, 1].min()))  # fmt: skip


def _attach_openings(openings: Iterable[_Opening], vertices: Sequence[tuple[float, float]]) -> list[Object]:
    """Doors and windows that lie on an edge of the counter-clockwise polygon ``vertices``: centre
    within :data:`OPENING_DISTANCE` of the edge's line and between its ends, long axis within
    :data:`OPENING_ANGLE` of it.  Footprint: ``w`` along the edge, ``d`` across (at least
    :data:`OPENING_MIN_DEPTH`), centred on the wall line, facing into the room.  Parts of one
    opening on one edge (overlapping along it) are merged."""
    V = np.asarray(vertices, dtype=np.float64)
    found: list[list] = []  # [category, edge index, s0, s1, depth, h]
    sin_tol = math.sin(OPENING_ANGLE)
    for op in openings:
        best = None
        for i in range(len(V)):
            a, b = V[i], V[(i + 1) % len(V)]
            length = float(np.hypot(*(b - a)))
            e = (b - a) / length
            n_in = np.array([-e[1], e[0]])  # interior is on the left of a counter-clockwise edge
            c = np.asarray(op.centre) - a
            s, t = float(c @ e), float(c @ n_in)
            if abs(t) > OPENING_DISTANCE or not -OPENING_OVERHANG <= s <= length + OPENING_OVERHANG:
                continue
            diff = op.axis - math.atan2(e[1], e[0])
            off = abs(math.sin(diff)) if op.elongated else abs(math.sin(2 * diff))
            if off > sin_tol:
                continue
            if best is None or abs(t) < best[0]:
                best = (abs(t), i, e, n_in, a)
        if best is None:
            continue
        _, i, e, n_in, a = best
        s = (op.points - a) @ e
        t = (op.points - a) @ n_in
        found.append([op.category, i, float(s.min()), float(s.max()), float(t.max() - t.min()), op.h])
    merged: list[list] = []
    for f in sorted(found, key=lambda f: (f[1], f[0], f[2])):
        last = merged[-1] if merged else None
        if last and last[0] == f[0] and last[1] == f[1] and f[2] < last[3] - 0.01:
            last[3], last[4], last[5] = max(last[3], f[3]), max(last[4], f[4]), max(last[5], f[5])
        else:
            merged.append(f)
    out = []
    for cat, i, s0, s1, depth, h in merged:
        a, b = V[i], V[(i + 1) % len(V)]
        e = (b - a) / np.hypot(*(b - a))
        cx, cy = a + e * (s0 + s1) / 2
        theta = math.atan2(e[1], e[0])  # u(theta) = (-sin, cos)(theta) = (-e_y, e_x), the inward normal
        out.append(Object(cat, float(cx), float(cy), s1 - s0, max(depth, OPENING_MIN_DEPTH), _wrap(theta), h))
    order = {"door": 0, "window": 1}
    return sorted(out, key=lambda o: order[o.category])


# ----------------------------------------------------------------------------------------------
# Houses


def _r(v: float) -> float:
    return round(float(v), 6) + 0.0


def _numbers(value: Any, n: int, path: Path, fld: str) -> list[float]:
    if (not isinstance(value, list) or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):  # fmt: skip
        raise InputError(path, None, fld, f"must be a list of {n} numbers, got {json.dumps(value)[:80]}")
    out = [float(v) for v in value]
    if not all(math.isfinite(v) for v in out):
        raise InputError(path, None, fld, "must be finite")
    return out


def _mesh_arrays(mesh: dict, path: Path, fld: str) -> tuple[np.ndarray, np.ndarray]:
    """``xyz (n, 3)`` and ``faces (m, 3)`` of a mesh entry, checked."""
    try:
        xyz = np.asarray(mesh.get("xyz"), dtype=np.float64)
        faces = np.asarray(mesh.get("faces", []), dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, None, fld, "xyz and faces must be lists of numbers") from None
    if xyz.ndim != 1 or xyz.size % 3 or not np.isfinite(xyz).all():
        raise InputError(path, None, f"{fld}.xyz", "must be a flat list of finite x, y, z numbers")
    if faces.ndim != 1 or faces.size % 3 or not np.array_equal(faces, np.floor(faces)):
        raise InputError(path, None, f"{fld}.faces", "must be a flat list of vertex-index triples")
    xyz, faces = xyz.reshape(-1, 3), faces.astype(np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= len(xyz)):
        raise InputError(path, None, f"{fld}.faces", f"vertex index out of range (the mesh has {len(xyz)})")
    return xyz, faces


@dataclass(frozen=True)
class _Child:
    """A furniture child of a room as both evalkit and ATISS's rules see it."""

    obj: Object | None  # None: evalkit drops it (counted), though ATISS still counts its box
    box: atiss_selection.Box | None  # None: ATISS could not place it (no model info or geometry)
    scale: tuple[float, float, float]
    problem: str | None = None  # why box is None: "unknown_model" or "no_size"


class _Reader:
    """State shared across the houses of one read: model info, model bounds cache, the instance ids
    claimed so far, the room selection, statistics."""

    def __init__(self, model_info: Mapping[str, ModelInfo], future_dir: Path | None, stats: ReadStats,
                 selection: atiss_selection.Selection | None = None):  # fmt: skip
        self.model_info = model_info
        self.future_dir = future_dir
        self.stats = stats
        self.selection = selection
        self.obj_bounds: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}
        self.claimed: set[str] = set()  # instance ids of rooms read so far (ATISS: rooms it parsed)

    def bounds_from_obj(self, jid: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(min, max) of model ``jid``'s bounding box, cached, read as ATISS reads it: its cached
        ``bbox_vertices.npy`` where one exists, else ``raw_model.obj`` through trimesh (vertices that
        faces use).  ``None`` where neither is there or readable."""
        if jid in self.obj_bounds:
            return self.obj_bounds[jid]
        result = None
        if self.future_dir is not None:
            folder = self.future_dir / jid
            result = self._bbox_vertices(folder / "bbox_vertices.npy")
            if result is None and (folder / "raw_model.obj").is_file():
                result = self._obj_bounds(folder / "raw_model.obj")
        self.obj_bounds[jid] = result
        return result

    def _bbox_vertices(self, path: Path) -> tuple[np.ndarray, np.ndarray] | None:
        if not path.is_file():
            return None
        try:
            v = np.load(path, allow_pickle=False)
        except (OSError, ValueError):
            self.stats.note(f"{path}: not a readable .npy file; reading raw_model.obj instead")
            return None
        if v.ndim != 2 or v.shape[1] != 3 or not len(v) or not np.isfinite(v).all():
            self.stats.note(f"{path}: expected (8, 3) finite corners; reading raw_model.obj instead")
            return None
        return v.min(axis=0).astype(np.float64), v.max(axis=0).astype(np.float64)

    def _obj_bounds(self, path: Path) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            import trimesh
        except ImportError:
            raise EvalkitError("reading 3D-FUTURE models needs trimesh: pip install trimesh") from None
        try:
            mesh = trimesh.load(path, process=False, force="mesh", skip_materials=True)
            bounds = None if mesh.is_empty else mesh.bounds
        except Exception as exc:  # trimesh raises many kinds on a malformed file
            self.stats.note(f"{path}: cannot read ({type(exc).__name__}: {exc})")
            return None
        if bounds is None or not np.isfinite(bounds).all():
            self.stats.note(f"{path}: no usable vertices")
            return None
        return np.asarray(bounds[0], dtype=np.float64), np.asarray(bounds[1], dtype=np.float64)

    def read(self, path: Path, room_type: str,
             pick: Callable[[str, str], tuple[str, str | None] | None],
             augment_seed: int | None) -> Iterator[Layout]:  # fmt: skip
        """Layouts of the rooms of ``room_type``; ``pick(house_uid, instanceid)`` returns
        ``(layout id, split)`` or ``None`` to skip the room."""
        stats = self.stats
        data = _load_json(path)
        stats.houses += 1
        if not isinstance(data, dict):
            raise InputError(path, None, None, "a 3D-FRONT house must be a JSON object")
        scene = data.get("scene")
        rooms = scene.get("room") if isinstance(scene, dict) else None
        if not isinstance(rooms, list):
            raise InputError(path, None, "scene.room", "missing or not a list")
        needle = ROOM_TYPES[room_type]
        house_uid = data.get("uid") if isinstance(data.get("uid"), str) else path.stem
        furniture = {}
        for i, f in enumerate(data.get("furniture") or []):
            if not isinstance(f, dict) or not isinstance(f.get("uid"), str):
                raise InputError(path, None, f"furniture[{i}].uid", "each furniture entry needs a string uid")
            furniture[f["uid"]] = f
        meshes = {}
        for i, m in enumerate(data.get("mesh") or []):
            if not isinstance(m, dict) or not isinstance(m.get("uid"), str):
                raise InputError(path, None, f"mesh[{i}].uid", "each mesh entry needs a string uid")
            meshes[m["uid"]] = (i, m)
        openings = None  # the house's doors and windows, built on first use

        for ri, room in enumerate(rooms):
            if not isinstance(room, dict):
                continue
            inst = room.get("instanceid")
            children = room.get("children") or []
            wanted = needle in str(room.get("type", "")).lower()
            if wanted:
                if not isinstance(inst, str) or not inst:
                    raise InputError(path, None, f"scene.room[{ri}].instanceid", "must be a non-empty string")
                if not isinstance(children, list):
                    raise InputError(path, None, f"scene.room[{ri}].children", "must be a list")
            elif not isinstance(inst, str) or not isinstance(children, list):
                continue
            # ATISS parses every room; one that survives its parse-time checks claims its instance id
            valid = [c for c in children if isinstance(c, dict) and _is_valid_furniture(c.get("ref"), furniture)]
            parse_drop = atiss_selection.parse_drop([_scale_of(c) for c in valid]) if self.selection else None
            duplicate = inst in self.claimed
            if parse_drop is None and not duplicate:
                self.claimed.add(inst)
            if not wanted:
                continue
            stats.rooms += 1
            where = f"{path}: {inst}"
            if parse_drop is not None:
                self._skip(f"atiss:{parse_drop}", where)
                continue
            if duplicate:
                self._skip("atiss:duplicate_instance" if self.selection else "duplicate_instance", where,
                           "an earlier house (in file-name order) holds this instance id")  # fmt: skip
                continue

            floors = []
            for c in children:
                ref = c.get("ref") if isinstance(c, dict) else None
                is_floor = isinstance(ref, str) and ref in meshes and meshes[ref][1].get("type") == "Floor"
                if is_floor and not _is_valid_furniture(ref, furniture):  # ATISS: furniture first
                    mi, m = meshes[ref]
                    floors.append(_mesh_arrays(m, path, f"mesh[{mi}]"))
            fld = f"scene.room[{ri}].children"
            kids = [self.child(path, f"{fld}[{ci}]", c, furniture, meshes, room_type, where)
                    for ci, c in enumerate(children)]  # fmt: skip
            kids = [k for k in kids if k is not None]
            frame = None
            if floors:
                allxyz = np.concatenate([xyz for xyz, _ in floors])
                if len(allxyz):
                    lo, hi = allxyz.min(axis=0), allxyz.max(axis=0)
                    frame = ((lo[0] + hi[0]) / 2, (lo[2] + hi[2]) / 2, hi[0] - lo[0], hi[2] - lo[2])
            if self.selection is not None:
                problem = next((k.problem for k in kids if k.box is None), None)
                if problem is not None:  # ATISS itself stops on such a room
                    self._skip(f"atiss:{problem}", where)
                    continue
                reason = self.selection.reject(inst, [k.box for k in kids],
                                               None if frame is None else frame[2:])  # fmt: skip
                if reason is not None:
                    self._skip("no_floor" if reason == "no_floor" else f"atiss:{reason}", where)
                    continue
            if frame is None:
                self._skip("no_floor", where, "no Floor mesh")
                continue
            picked = pick(house_uid, inst)
            if picked is None:
                continue
            lid, split = picked
            try:
                tris = np.concatenate([xyz[:, [0, 2]][faces] for xyz, faces in floors])
                verts, extra = floor_outline(tris)
                plan = FloorPlan(tuple(verts))
                problem = plan.problem()
                if problem:
                    raise FloorError(f"the floor outline {problem}")
            except FloorError as exc:
                self._skip("bad_floor", where, str(exc))
                continue
            if extra:
                stats.note(f"{where}: the floor had {extra} holes or extra pieces: holes filled, pieces joined")

            objects = [k.obj for k in kids if k.obj is not None]
            if openings is None:
                openings = []
                for uid, (mi, m) in meshes.items():
                    mtype = str(m.get("type", "")).lower()
                    cat = "door" if "door" in mtype else "window" if "window" in mtype else None
                    if cat is None:
                        continue
                    xyz, _ = _mesh_arrays(m, path, f"mesh[{mi}]")
                    op = _opening(cat, uid, xyz) if len(xyz) else None
                    if op is None:
                        stats.dropped["bad_opening"] += 1
                        stats.note(f"{path}: mesh {uid}: {cat} mesh without extent")
                    else:
                        openings.append(op)
            doors_windows = _attach_openings(openings, plan.vertices)

            ox, oy = frame[0], frame[1]
            plan = FloorPlan(tuple((_r(x - ox), _r(y - oy)) for x, y in plan.vertices))
            placed = tuple(Object(o.category, _r(o.x - ox), _r(o.y - oy), _r(o.w), _r(o.d), o.theta,
                                  None if o.h is None else _r(o.h))
                           for o in doors_windows + objects)  # fmt: skip
            meta = {"source": "ground-truth", "floor_plan_id": lid, "house": path.stem,
                    "room_instance": inst, "front_room_type": room.get("type"), "split": split,
                    "offset": [_r(ox), _r(oy)]}  # fmt: skip
            layout = Layout(lid, room_type, plan, placed, meta)
            stats.objects += len(objects)
            stats.openings += len(doors_windows)
            if augment_seed is not None:
                layout = augment_layout(layout, augment_seed)
                stats.augmented += len(layout.meta["augmented"])
            yield layout

    def _skip(self, reason: str, where: str, why: str | None = None) -> None:
        self.stats.skipped[reason] += 1
        self.stats.note(f"{where}: skipped: {why or reason}")

    def child(self, path: Path, fld: str, child: Any, furniture: dict, meshes: dict, room_type: str,
              where: str) -> _Child | None:  # fmt: skip
        """A furniture child: its evalkit object (``None`` where dropped, counted) and its ATISS box;
        ``None`` for a mesh child, a dangling reference or invalid furniture."""
        stats = self.stats
        if not isinstance(child, dict):
            raise InputError(path, None, fld, "must be an object")
        ref = child.get("ref")
        f = furniture.get(ref) if isinstance(ref, str) else None
        if f is None:
            if not (isinstance(ref, str) and ref in meshes):
                stats.dropped["missing_ref"] += 1
            return None
        if not f.get("valid"):  # the official toolbox and ATISS use only furniture with valid: true
            stats.dropped["invalid"] += 1
            return None
        scale = tuple(_numbers(child.get("scale", [1, 1, 1]), 3, path, f"{fld}.scale"))
        jid = f.get("jid")
        info = self.model_info.get(jid) if isinstance(jid, str) else None
        if info is None:
            stats.dropped["unknown_model"] += 1
            stats.note(f"{where}: {ref}: model {jid} not in model_info.json")
            return _Child(None, None, scale, "unknown_model")
        pos = np.array(_numbers(child.get("pos"), 3, path, f"{fld}.pos"))
        rot = _numbers(child.get("rot", [0, 0, 0, 1]), 4, path, f"{fld}.rot")
        R = _quat_matrix(rot)
        if R is None:
            stats.dropped["bad_rotation"] += 1
            stats.note(f"{where}: {ref}: zero rotation quaternion")
            return _Child(None, None, scale, "bad_rotation")
        bounds = self.bounds_from_obj(jid)
        if bounds is None:  # the house's own numbers; the model assumed centred in x, z and on the floor
            for key in ("bbox", "size"):
                v = f.get(key)
                if (isinstance(v, list) and len(v) == 3
                        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
                        and all(0 < x <= MAX_EXTENT for x in v)):  # fmt: skip
                    e = np.array(v, dtype=np.float64)
                    bounds = (np.array([-e[0] / 2, 0.0, -e[2] / 2]), np.array([e[0] / 2, e[1], e[2] / 2]))
                    break
        if bounds is None:
            stats.dropped["no_size"] += 1
            stats.note(f"{where}: {ref}: no raw_model.obj for {jid} and no bbox/size")
            return _Child(None, None, scale, "no_size")
        lo, hi = bounds
        s = np.array(scale)
        # ATISS's box: the model's bounding-box corners scaled (signed), rotated and moved; its centre
        # is the mean of the corners, its half extents half the scaled edge lengths
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        placed = (corners * s) @ R.T + pos
        box = atiss_selection.Box(atiss_label(info.category), jid, float(placed[:, 1].min()), float(placed[:, 1].max()))
        cat = evalkit_category(info.category, room_type)
        if cat is None:
            stats.dropped["unknown_category"] += 1
            stats.unknown_categories[info.category or "<none>"] += 1
            return _Child(None, box, scale)
        if not all(atiss_selection.SCALE_MIN <= abs(v) <= atiss_selection.SCALE_MAX for v in scale):
            stats.dropped["bad_scale"] += 1
            stats.note(f"{where}: {ref}: scale {list(scale)} outside [1e-5, 5] in size")
            return _Child(None, box, scale)
        centre = placed.mean(axis=0)
        ext = (hi - lo) * np.abs(s)
        obj = Object(cat, float(centre[0]), float(centre[2]), float(ext[0]), float(ext[2]), _theta_of(R), float(ext[1]))
        return _Child(obj, box, scale)

def _is_valid_furniture(ref: Any, furniture: Mapping[str, dict]) -> bool:
    return isinstance(ref, str) and ref in furniture and bool(furniture[ref].get("valid"))


def _scale_of(child: dict) -> list[float]:
    """A child's scale for ATISS's parse-time check (a malformed one is reported when the room is read)."""
    s = child.get("scale", [1, 1, 1])
    ok = isinstance(s, list) and len(s) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in s)
    return [float(v) for v in s] if ok else [1.0, 1.0, 1.0]


def _check_room_type(room_type: str) -> None:
    if room_type not in ROOM_TYPES:
        raise EvalkitError(f"unknown room type {room_type!r}; known: {', '.join(ROOM_TYPES)}")


SELECTIONS = ("atiss",)


def _selection(room_type: str, selection: str | None, invalid_rooms: str | os.PathLike | None,
               blacklist: str | os.PathLike | None) -> atiss_selection.Selection | None:  # fmt: skip
    if selection is None:
        if invalid_rooms is not None or blacklist is not None:
            raise EvalkitError("an invalid-room list or model blacklist needs selection='atiss'")
        return None
    if selection not in SELECTIONS:
        raise EvalkitError(f"unknown room selection {selection!r}; known: {', '.join(SELECTIONS)}")
    return atiss_selection.Selection(
        room_type,
        atiss_selection.read_id_list(invalid_rooms) if invalid_rooms is not None else (),
        atiss_selection.read_id_list(blacklist) if blacklist is not None else (),
    )


def read_house(path: str | os.PathLike, model_info: Mapping[str, ModelInfo], *,
               room_type: str = "bedroom", augment_seed: int | None = None,
               future_dir: str | os.PathLike | None = None,
               stats: ReadStats | None = None) -> list[Layout]:  # fmt: skip
    """The layouts of one house file's rooms of ``room_type``, ids = room instanceids.

    ``future_dir`` is where each model's ``<jid>/raw_model.obj`` is read (the house's ``bbox`` or
    ``size`` stands in where it is missing); ``augment_seed`` (an int) applies
    :func:`augment_layout`; ``stats`` collects what was dropped.
    """
    _check_room_type(room_type)
    fd = Path(future_dir) if future_dir is not None else None

    def pick(house_uid: str, inst: str) -> tuple[str, None]:
        return inst, None  # a repeated instance id was skipped already

    reader = _Reader(model_info, fd, stats if stats is not None else ReadStats())
    out = list(reader.read(Path(path), room_type, pick, augment_seed))
    reader.stats.layouts += len(out)
    return out


def iter_dataset(front_dir: str | os.PathLike, future_dir: str | os.PathLike, *,
                 room_type: str = "bedroom", splits_csv: str | os.PathLike | None = None,
                 split: str | Sequence[str] | None = None, augment: bool = True, seed: int = 0,
                 max_objects: int | None = None, progress: Callable[[int, int], None] | None = None,
                 stats: ReadStats | None = None, selection: str | None = None,
                 invalid_rooms: str | os.PathLike | None = None,
                 blacklist: str | os.PathLike | None = None) -> Iterator[Layout]:  # fmt: skip
    """Stream :func:`read_dataset`'s layouts, one house file at a time."""
    _check_room_type(room_type)
    chosen = _selection(room_type, selection, invalid_rooms, blacklist)
    front = Path(front_dir)
    if not front.is_dir():
        raise EvalkitError(f"{front}: 3D-FRONT folder not found")
    model_info = load_model_info(future_dir)
    splits = read_splits(splits_csv) if splits_csv is not None else None
    if split is not None:
        if splits is None:
            raise EvalkitError("choosing a split needs a split file (splits_csv)")
        wanted = {split} if isinstance(split, str) else set(split)
        bad = wanted - set(SPLITS)
        if bad:
            raise EvalkitError(f"unknown split {sorted(bad)[0]!r}; known: {', '.join(SPLITS)}")
    else:
        wanted = set(SPLITS)
    files = sorted(p for p in front.iterdir() if p.suffix == ".json" and p.is_file())
    if not files:
        raise EvalkitError(f"{front}: no 3D-FRONT house files (*.json)")
    stats = stats if stats is not None else ReadStats()
    reader = _Reader(model_info, Path(future_dir), stats, chosen)
    used: set[str] = set()
    matched = 0
    current: list[Path] = []

    def pick(house_uid: str, inst: str) -> tuple[str, str | None] | None:
        nonlocal matched
        stem = current[0].stem
        key, sp = inst, None
        if splits is not None:
            for k in dict.fromkeys((inst, f"{stem}_{inst}", f"{house_uid}_{inst}")):
                if k in splits:
                    key, sp = k, splits[k]
                    break
            else:
                stats.skipped["atiss:not_in_splits" if chosen else "not_in_splits"] += 1
                return None
            matched += 1
            if sp not in wanted:
                stats.skipped["other_split"] += 1
                return None
        lid = key if key not in used else f"{stem}_{inst}"
        n = 1
        while lid in used:
            n += 1
            lid = f"{stem}_{inst}~{n}"
        used.add(lid)
        return lid, sp

    for i, path in enumerate(files):
        current[:] = [path]
        for layout in reader.read(path, room_type, pick, seed if augment else None):
            if max_objects is not None and len(layout.objects) > max_objects:
                stats.skipped["max_objects"] += 1
                continue
            stats.layouts += 1
            yield layout
        if progress is not None:
            progress(i + 1, len(files))
    logger.info(stats.summary())
    if splits is not None and matched == 0:
        raise EvalkitError(f"{splits_csv}: none of its room ids matches a {room_type} room in {front} "
                           "(tried the room instanceid and <house>_<instanceid>)")  # fmt: skip
    if splits is not None and stats.layouts == 0:
        logger.warning("%s: no %s room of split %s in %s", splits_csv, room_type, sorted(wanted), front)


def read_dataset(front_dir: str | os.PathLike, future_dir: str | os.PathLike, *,
                 room_type: str = "bedroom", splits_csv: str | os.PathLike | None = None,
                 split: str | Sequence[str] | None = None, augment: bool = True, seed: int = 0,
                 max_objects: int | None = None, progress: Callable[[int, int], None] | None = None,
                 stats: ReadStats | None = None, selection: str | None = None,
                 invalid_rooms: str | os.PathLike | None = None,
                 blacklist: str | os.PathLike | None = None) -> list[Layout]:  # fmt: skip
    """Every room of ``room_type`` in the house files ``<front_dir>/*.json`` (sorted by name).

    - ``splits_csv``/``split``: keep rooms listed in an ATISS split file (of ``split``: a name or
      several; ``None`` = any); a room is looked up as ``instanceid`` and ``<house>_<instanceid>``.
    - Layout id: the split file's id of the room if it has one, else the instanceid; a room whose id
      an earlier house (in file-name order) already used gets ``<house>_<instanceid>``.
    - ``augment``: :func:`augment_layout` with ``seed``; ``max_objects``: drop rooms with more
      objects than this (doors, windows and augmented objects included: the reference model's
      sequence holds 20 objects in all).
    - ``progress(done, total)`` after each house; ``stats`` (a :class:`ReadStats`) collects what was
      kept and dropped, also logged at INFO level.
    - One room per instance id: the first house (in file-name order) that holds it.
    - ``selection="atiss"``: ATISS's own room selection (:mod:`evalkit.datasets.atiss_selection`),
      with ATISS's invalid-room list ``invalid_rooms`` and model blacklist ``blacklist`` where given;
      the split file then plays ATISS's split rule. ``stats.skipped`` counts each rule's rooms.
    """
    return list(iter_dataset(front_dir, future_dir, room_type=room_type, splits_csv=splits_csv,
                             split=split, augment=augment, seed=seed, max_objects=max_objects,
                             progress=progress, stats=stats, selection=selection,
                             invalid_rooms=invalid_rooms, blacklist=blacklist))  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Dataset augmentation (FORMATS.md §1: 3D-FRONT has no televisions, computers or table lamps)


def augment_layout(layout: Layout, seed: int) -> Layout:
    """Add a television on every tv_stand; with probability 0.5 per room a computer on every desk;
    with probability 0.5 per room an indoor_lamp on every stand and side_table.  The draws depend
    only on ``seed`` and the room (house and instanceid in ``meta``, else the id)."""
    key = f"{layout.meta.get('house', '')}/{layout.meta.get('room_instance', layout.id)}"
    rng = random.Random(f"{seed}:{key}")
    computers, lamps = rng.random() < 0.5, rng.random() < 0.5
    added = []
    for o in layout.objects:
        if o.category == "tv_stand":
            added.append(Object("television", o.x, o.y, _r(min(0.8 * o.w, 1.2)),
                                _r(min(max(0.5 * o.d, 0.1), 0.2)), o.theta, 0.6))  # fmt: skip
        elif o.category == "desk" and computers:
            added.append(Object("computer", o.x, o.y, min(0.5, o.w), min(0.3, o.d), o.theta, 0.4))
        elif o.category in ("stand", "side_table") and lamps:
            added.append(Object("indoor_lamp", o.x, o.y, min(0.25, o.w), min(0.25, o.d), o.theta, 0.5))
    meta = {**layout.meta, "augmented": [o.category for o in added]}
    return layout.with_objects(layout.objects + tuple(added), meta=meta)
