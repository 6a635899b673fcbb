"""Layouts as token sequences, exactly as the LayoutEnhancer reference implementation writes them,
so that its checkpoints read our sequences unchanged (shared/FORMATS.md §1).

One row of six tokens per object, ``[category, theta, x, y, w, d]``: the room row first (the floor
plan's bounding box, centred at the origin, theta 0), then the doors and windows, then the furniture;
the stop token 256 ends the sequence. Values fall into 256 bins between one global min/max per
attribute; theta uses the fixed range ``[-pi + 2pi/256, pi]`` with a wrap rule, so axis-aligned
angles land on exact bins. Training augmentation (4 quarter turns x optional mirror, furniture rows
shuffled or in a given order) lives here too, because it must transform rows, floor plans and
bounds consistently.
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from evalkit.errors import EvalkitError
from evalkit.layout import CATEGORIES, CATEGORY_ID, FloorPlan, Layout, Object

VALUE_BINS = 256
STOP = 256  # stop and padding token
VOCAB_SIZE = 257
ROW = 6
MAX_ROWS = 21  # room + 20 objects
SEQ_LEN = MAX_ROWS * ROW + 1  # 127
PAD_INDEX_ID = SEQ_LEN - 1  # index id of stop/pad tokens (the reference's max_len - 1)
THETA_MIN = -math.pi + 2 * math.pi / VALUE_BINS
THETA_MAX = math.pi
THETA_WRAP = -math.pi + math.pi / VALUE_BINS  # at or below this, theta is wrapped by +2pi first
ATTRIBUTES = ("theta", "x", "y", "w", "d")  # token order after the category slot
DOOR, WINDOW = CATEGORY_ID["door"], CATEGORY_ID["window"]


@dataclass(frozen=True)
class Bounds:
    """Global quantisation range of x, y, w, d in metres (theta's range is fixed)."""

    lo: tuple[float, float, float, float]
    hi: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        for name, a, b in zip(("x", "y", "w", "d"), self.lo, self.hi, strict=True):
            if not (math.isfinite(a) and math.isfinite(b) and b > a):
                raise EvalkitError(f"quantisation bounds of {name} must satisfy min < max, got [{a}, {b}]")

    def ranges(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower bounds and spans ``(5,)`` in token order theta, x, y, w, d."""
        lo = torch.tensor([THETA_MIN, *self.lo], dtype=dtype)
        hi = torch.tensor([THETA_MAX, *self.hi], dtype=dtype)
        return lo, hi - lo

    def to_json(self) -> dict[str, list[float]]:
        return {"min": list(self.lo), "max": list(self.hi)}

    @classmethod
    def from_json(cls, data: Mapping[str, Sequence[float]]) -> Bounds:
        return cls(tuple(float(v) for v in data["min"]), tuple(float(v) for v in data["max"]))

    @classmethod
    def from_layouts(cls, layouts: Sequence[Layout]) -> Bounds:
        """Min/max over the training set, rooms included, as seen through every augmentation.

        Quarter turns map x to ±y and mirroring flips the sign of x, so across the eight variants
        both coordinates range over ``[-M, M]`` with M the largest |x| or |y|; the room's extents
        swap under a quarter turn, so its w and d count for both size bounds.
        """
        if not layouts:
            raise EvalkitError("cannot compute quantisation bounds from an empty training set")
        m, ws, ds = 0.0, [], []
        for lay in layouts:
            cx, cy, rw, rd = room_box(lay.floor_plan)
            ws += [rw, rd]
            ds += [rw, rd]
            for o in lay.objects:
                m = max(m, abs(o.x - cx), abs(o.y - cy))
                ws.append(o.w)
                ds.append(o.d)
        m = m if m > 0 else 1.0
        return cls((-m, -m, min(ws), min(ds)), (m, m, max(ws), max(ds)))

    # The reference implementation's files: ``<set>_minvalues.pkl`` / ``<set>_maxvalues.pkl``, each
    # a dict category id -> tensor [cat, x, y, w, d, theta], the same global values for every id.
    def reference_dicts(self) -> tuple[dict[int, torch.Tensor], dict[int, torch.Tensor]]:
        lo = torch.tensor([0.0, *self.lo, THETA_MIN], dtype=torch.float32)
        hi = torch.tensor([len(CATEGORIES) - 1.0, *self.hi, THETA_MAX], dtype=torch.float32)
        return ({i: lo.clone() for i in range(len(CATEGORIES))}, {i: hi.clone() for i in range(len(CATEGORIES))})

    @classmethod
    def from_reference_files(cls, min_path: str | Path, max_path: str | Path) -> Bounds:
        """Read the reference implementation's min/max pickles."""
        vals = []
        for path in (min_path, max_path):
            try:
                with open(path, "rb") as fh:
                    data = pickle.load(fh)  # noqa: S301 - the user's own checkpoint files
            except FileNotFoundError:
                raise EvalkitError(f"{path}: no such file") from None
            except Exception as exc:  # a corrupt pickle raises many kinds of errors
                raise EvalkitError(f"{path}: cannot read the min/max pickle: {exc}") from None
            if not isinstance(data, Mapping) or not data:
                raise EvalkitError(f"{path}: expected a dict category id -> tensor of 6 values")
            row = torch.as_tensor(next(iter(data.values())), dtype=torch.float64).reshape(-1)
            if row.numel() != 6:
                raise EvalkitError(f"{path}: expected 6 values [cat, x, y, w, d, theta], got {row.numel()}")
            vals.append(row)
        lo, hi = vals
        return cls(tuple(float(v) for v in lo[1:5]), tuple(float(v) for v in hi[1:5]))


def room_box(plan: FloorPlan) -> tuple[float, float, float, float]:
    """Centre and extents ``(cx, cy, w, d)`` of a floor plan's bounding box."""
    x0, y0, x1, y1 = plan.bounds
    return (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0


def wrap_theta(theta: torch.Tensor) -> torch.Tensor:
    """Angles to (-pi, pi] (values already there are unchanged, bit for bit)."""
    out = theta - 2 * math.pi * torch.round(theta / (2 * math.pi))
    return torch.where(out <= -math.pi, out + 2 * math.pi, out)


def quantize(values: torch.Tensor, bounds: Bounds) -> torch.Tensor:
    """Value tokens of attribute rows.

    values : (..., 5) float, columns theta, x, y, w, d — returns (..., 5) long in [0, 255]
    """
    v = values.to(torch.float64).clone()
    theta = wrap_theta(v[..., 0])
    v[..., 0] = torch.where(theta <= THETA_WRAP, theta + 2 * math.pi, theta)
    lo, span = bounds.ranges()
    q = torch.round((v - lo) / span * (VALUE_BINS - 1))
    return q.clamp(0, VALUE_BINS - 1).long()


def dequantize(tokens: torch.Tensor, bounds: Bounds) -> torch.Tensor:
    """Bin centres (or fractional bins) back to values: (..., 5) -> (..., 5) float64."""
    lo, span = bounds.ranges()
    return lo + tokens.to(torch.float64) / (VALUE_BINS - 1) * span


def index_ids(tokens: torch.Tensor) -> torch.Tensor:
    """The index-in-row ids the reference feeds beside the tokens: ``t mod 6``, 126 for stop/pad."""
    t = torch.arange(tokens.shape[-1], device=tokens.device).expand_as(tokens)
    return torch.where(tokens == STOP, torch.full_like(tokens, PAD_INDEX_ID), t % ROW)


def position_ids(tokens: torch.Tensor) -> torch.Tensor:
    return torch.arange(tokens.shape[-1], device=tokens.device).expand_as(tokens)


# ----------------------------------------------------------------------------------------------
# Rows: a layout as (category ids, attribute values) in the room-centred frame.


@dataclass
class Rows:
    """A layout as rows in the room-centred frame, room row first.

    ``category`` (R,) int64; ``values`` (R, 5) float64 theta, x, y, w, d; ``vertices`` (V, 2) the
    floor plan in the same frame; ``centre`` the world position of the frame's origin;
    ``n_fixed`` the room row plus the doors and windows.
    """

    category: np.ndarray
    values: np.ndarray
    vertices: np.ndarray
    centre: tuple[float, float]
    n_fixed: int


def prefix_order(objects: Sequence[Object]) -> list[Object]:
    """Every door, then every window, then everything else, each group in its stored order.

    The reference sorts its rows by category id and shuffles only the furniture, so its models
    only ever saw the doors before the windows; a condition must reach them in that order.
    """
    rank = {DOOR: 0, WINDOW: 1}
    return sorted(objects, key=lambda o: rank.get(o.category_id, 2))  # sorted() is stable


def layout_rows(layout: Layout) -> Rows:
    """Room row, then the doors, then the windows, then the furniture, each in its stored order."""
    cx, cy, rw, rd = room_box(layout.floor_plan)
    objs = prefix_order(layout.objects)
    openings = [o for o in objs if o.category_id in (DOOR, WINDOW)]
    if len(objs) + 1 > MAX_ROWS:
        raise EvalkitError(f"layout {layout.id!r} has {len(objs)} objects; sequences hold at most {MAX_ROWS - 1}")
    cat = np.array([0] + [o.category_id for o in objs], dtype=np.int64)
    vals = np.array([[0.0, 0.0, 0.0, rw, rd]] + [[o.theta, o.x - cx, o.y - cy, o.w, o.d] for o in objs],
                    dtype=np.float64).reshape(-1, 5)  # fmt: skip
    verts = np.array(layout.floor_plan.vertices, dtype=np.float64) - np.array([cx, cy])
    return Rows(cat, vals, verts, (cx, cy), 1 + len(openings))


def augment(rows: Rows, variant: int, order: np.ndarray | None = None) -> Rows:
    """One of the eight symmetries: ``variant = 4 * mirror + quarter_turns`` (counter-clockwise),
    mirror (x -> -x) applied first; ``order`` permutes the furniture rows (after the fixed rows).

    Rotating the room swaps its extents; objects keep w and d (they are in the object's frame).
    """
    if not 0 <= variant < 8:
        raise ValueError(f"augmentation variant must be in 0..7, got {variant}")
    vals = rows.values.copy()
    verts = rows.vertices.copy()
    theta, x, y = vals[:, 0].copy(), vals[:, 1].copy(), vals[:, 2].copy()  # not views: vals is rewritten below
    if variant >= 4:
        x, theta = -x, -theta
        verts = verts * np.array([-1.0, 1.0])
    k = variant % 4
    for _ in range(k):  # (x, y) -> (-y, x), theta + pi/2
        x, y = -y, x
        theta = theta + math.pi / 2
        verts = np.stack([-verts[:, 1], verts[:, 0]], axis=1)
    vals[:, 0] = wrap_theta(torch.from_numpy(np.ascontiguousarray(theta))).numpy()
    vals[:, 1], vals[:, 2] = x, y
    vals[0, :3] = 0.0  # the room stays centred and unrotated
    if k % 2:
        vals[0, 3], vals[0, 4] = rows.values[0, 4], rows.values[0, 3]
    if variant >= 4:
        verts = verts[::-1].copy()  # mirroring reverses the orientation; keep counter-clockwise
    cat = rows.category
    if order is not None:
        f = rows.n_fixed
        if sorted(order.tolist()) != list(range(len(cat) - f)):
            raise ValueError("order must permute the furniture rows")
        perm = np.concatenate([np.arange(f), f + np.asarray(order, dtype=np.int64)])
        cat, vals = cat[perm], vals[perm]
    return Rows(cat.copy(), vals, verts, rows.centre, rows.n_fixed)


def encode_rows(category: np.ndarray | torch.Tensor, values: np.ndarray | torch.Tensor, bounds: Bounds) -> torch.Tensor:
    """Rows to a token sequence with the stop token: (R,), (R, 5) -> (6R + 1,) long."""
    cat = torch.as_tensor(category, dtype=torch.long).reshape(-1, 1)
    q = quantize(torch.as_tensor(values, dtype=torch.float64).reshape(-1, 5), bounds)
    return torch.cat([torch.cat([cat, q], dim=1).reshape(-1), torch.tensor([STOP])])


def encode_layout(layout: Layout, bounds: Bounds, variant: int = 0, order: np.ndarray | None = None) -> torch.Tensor:
    """The token sequence of a layout (optionally augmented), stop token included."""
    rows = layout_rows(layout)
    if variant or order is not None:
        rows = augment(rows, variant, order)
    return encode_rows(rows.category, rows.values, bounds)


def split_rows(tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The complete rows before the first stop token: (T,) -> category (R,), value tokens (R, 5).

    A category slot that holds no category id ends the sequence, like a stop token.
    """
    t = tokens.reshape(-1).long()
    stop = (t == STOP).nonzero()
    end = int(stop[0]) if stop.numel() else t.numel()
    rows = t[: end // ROW * ROW].reshape(-1, ROW)
    bad = (rows[:, 0] >= len(CATEGORIES)) | (rows[:, 1:] >= VALUE_BINS).any(1)
    if bad.any():
        rows = rows[: int(bad.nonzero()[0])]
    return rows[:, 0], rows[:, 1:]


def decode_layout(tokens: torch.Tensor, bounds: Bounds, *, id: str = "layout", room_type: str = "bedroom",
                  floor_plan: FloorPlan | None = None, meta: Mapping[str, Any] | None = None) -> Layout:  # fmt: skip
    """A layout from a token sequence.

    With ``floor_plan`` the sequence is read in that plan's centred frame and the room row is
    ignored; without, the floor plan is the room row's rectangle (centred at its decoded x, y).
    Room rows after the first are dropped.
    """
    cat, q = split_rows(tokens)
    if cat.numel() == 0:
        raise EvalkitError(f"{id}: the sequence has no room row")
    vals = dequantize(q, bounds).tolist()
    if floor_plan is None:
        _, rx, ry, rw, rd = vals[0]
        floor_plan = FloorPlan.rectangle(max(rw, 1e-3), max(rd, 1e-3), rx, ry)
        cx = cy = 0.0
    else:
        cx, cy, _, _ = room_box(floor_plan)
    objs = [Object(CATEGORIES[c], v[1] + cx, v[2] + cy, v[3], v[4], v[0])
            for c, v in zip(cat.tolist()[1:], vals[1:], strict=True) if c != 0]  # fmt: skip
    return Layout(id, room_type, floor_plan, tuple(objs), dict(meta or {}))
