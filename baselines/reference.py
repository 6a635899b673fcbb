"""Reference samplers: ``random`` (a plausible set of furniture dropped anywhere in the room, the
study's sentinel) and ``retrieval`` (the training layout whose floor plan is closest, moved into
the condition). Both need no weights, so every pipeline can run them."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from evalkit import geometry
from evalkit.errors import EvalkitError
from evalkit.layout import Condition, Layout, Object
from evalkit.run import layout_id
from evalkit.samplers import SamplerContext, variation_seed

_AXIS = (0.0, math.pi / 2, math.pi, -math.pi / 2)

# Used when no training data is at hand: typical furniture and sizes (w, d, h) per room type.
_TEMPLATES: dict[str, list[tuple[str, float, float, float]]] = {
    "bedroom": [("bed", 1.6, 2.0, 0.5), ("side_table", 0.5, 0.5, 0.55), ("side_table", 0.5, 0.5, 0.55),
                ("wardrobe_cabinet", 1.6, 0.6, 2.1), ("indoor_lamp", 0.3, 0.3, 0.5), ("chandelier", 0.6, 0.6, 0.5),
                ("dresser", 1.2, 0.5, 0.9)],
    "livingroom": [("sofa", 2.2, 0.9, 0.85), ("coffee_table", 1.1, 0.6, 0.45), ("tv_stand", 1.6, 0.45, 0.5),
                   ("television", 1.2, 0.15, 0.7), ("armchair", 0.8, 0.8, 0.9), ("floor_lamp", 0.4, 0.4, 1.6),
                   ("chandelier", 0.7, 0.7, 0.5)],
}  # fmt: skip


def _furniture(layout: Layout) -> list[Object]:
    return [o for o in layout.objects if not o.is_opening]


def _point_in(poly: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Even-odd test of points (x, y) against one polygon, with evalkit.geometry's rule."""
    pts = torch.from_numpy(np.stack([np.asarray(x, float).ravel(), np.asarray(y, float).ravel()], -1))[None]
    inside = geometry.points_in_polygon(pts, torch.from_numpy(np.asarray(poly, float))[None])[0]
    return inside.numpy().reshape(np.shape(x))


class RandomSampler:
    """A category multiset taken from a random training layout (or a template), each object placed
    uniformly inside the floor plan with an axis-aligned orientation; no intersection check."""

    name = "random"

    def __init__(self, training: Sequence[Layout] = ()):
        self._pool = [[(o.category, o.w, o.d, o.h) for o in _furniture(lay)] for lay in training]
        self._pool = [p for p in self._pool if p]

    @classmethod
    def from_config(cls, options: Mapping[str, Any], context: SamplerContext) -> RandomSampler:
        if options:
            raise EvalkitError(f"sampler 'random' takes no options, got {', '.join(options)}")
        try:
            return cls(context.layouts("train"))
        except EvalkitError:
            return cls()

    def sample(self, conditions: Sequence[Condition], n: int, *, seed: int) -> list[list[Layout]]:
        return [[self._one(c, v, seed) for v in range(n)] for c in conditions]

    def _one(self, cond: Condition, v: int, seed: int) -> Layout:
        s = variation_seed(seed, cond.id, v)
        rng = np.random.default_rng(s)
        if self._pool:
            items = self._pool[int(rng.integers(len(self._pool)))]
        else:
            items = [(c, w, d, h) for c, w, d, h in _TEMPLATES.get(cond.room_type, _TEMPLATES["bedroom"])]
        poly = np.asarray(cond.floor_plan.vertices)
        xmin, ymin = poly.min(0)
        xmax, ymax = poly.max(0)
        objs = list(cond.fixed)
        for cat, w, d, h in items:
            for _ in range(100):  # rejection: a centre inside the (maybe L-shaped) floor plan
                x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
                if _point_in(poly, np.array([x]), np.array([y]))[0]:
                    break
            objs.append(Object(cat, float(x), float(y), w, d, _AXIS[int(rng.integers(4))], h))
        meta = {"source": self.name, "floor_plan_id": cond.id, "variation": v, "seed": seed, "variation_seed": s}
        return Layout(layout_id(cond.id, self.name, v), cond.room_type, cond.floor_plan, tuple(objs), meta)


def _rotate(o: Object, k: int, cx: float, cy: float) -> Object:
    """Turn an object by k·90° about (cx, cy), exactly for axis-aligned values."""
    x, y = o.x - cx, o.y - cy
    for _ in range(k % 4):
        x, y = -y, x
    theta = math.remainder(o.theta + (k % 4) * math.pi / 2, 2 * math.pi)
    if theta <= -math.pi + 1e-12:
        theta = math.pi
    return Object(o.category, x, y, o.w, o.d, theta, o.h)


def _mask(vertices: np.ndarray, cells: int, extent: float) -> np.ndarray:
    """Floor-plan occupancy on a ``cells``² grid spanning ``[-extent, extent]``², centred on the bbox."""
    c = (vertices.min(0) + vertices.max(0)) / 2
    g = (np.arange(cells) + 0.5) / cells * 2 * extent - extent
    gx, gy = np.meshgrid(g, g)
    return _point_in(vertices - c, gx.ravel(), gy.ravel())


class RetrievalSampler:
    """The training layout whose floor plan is closest (occupancy-grid distance over the four 90°
    turns), its furniture moved into the condition; variation v takes the v-th closest match."""

    name = "retrieval"

    def __init__(self, training: Sequence[Layout], cells: int = 24, extent: float = 3.5):
        if not training:
            raise EvalkitError("sampler 'retrieval' needs training layouts (the run's train split)")
        self._train = [lay for lay in training if _furniture(lay)]
        self.cells, self.extent = cells, extent
        masks = []
        for lay in self._train:
            v = np.asarray(lay.floor_plan.vertices)
            c = (v.min(0) + v.max(0)) / 2
            for k in range(4):
                r = v - c
                for _ in range(k):
                    r = np.stack([-r[:, 1], r[:, 0]], 1)
                masks.append(_mask(r, cells, extent))
        self._masks = np.stack(masks).astype(np.float32)  # (T*4, cells²)

    @classmethod
    def from_config(cls, options: Mapping[str, Any], context: SamplerContext) -> RetrievalSampler:
        unknown = set(options) - {"cells", "extent"}
        if unknown:
            raise EvalkitError(f"sampler 'retrieval' has no option {sorted(unknown)[0]!r}; its options: cells, extent")
        return cls(context.layouts("train"), **options)

    def sample(self, conditions: Sequence[Condition], n: int, *, seed: int) -> list[list[Layout]]:
        out = []
        for cond in conditions:
            m = _mask(np.asarray(cond.floor_plan.vertices), self.cells, self.extent).astype(np.float32)
            dist = np.abs(self._masks - m).sum(1)
            order = np.argsort(dist, kind="stable")
            out.append([self._transplant(cond, int(order[v % len(order)]), v, seed) for v in range(n)])
        return out

    def _transplant(self, cond: Condition, index: int, v: int, seed: int) -> Layout:
        src = self._train[index // 4]
        k = index % 4
        sv = np.asarray(src.floor_plan.vertices)
        scx, scy = (sv.min(0) + sv.max(0)) / 2
        dv = np.asarray(cond.floor_plan.vertices)
        dcx, dcy = (dv.min(0) + dv.max(0)) / 2
        # after turning, stretch positions so the source's bounding box meets the condition's
        turned = [_rotate(o, k, scx, scy) for o in _furniture(src)]
        r = sv - (scx, scy)
        for _ in range(k):
            r = np.stack([-r[:, 1], r[:, 0]], 1)
        sx = (dv[:, 0].max() - dv[:, 0].min()) / max(r[:, 0].max() - r[:, 0].min(), 1e-6)
        sy = (dv[:, 1].max() - dv[:, 1].min()) / max(r[:, 1].max() - r[:, 1].min(), 1e-6)
        moved = [Object(o.category, float(dcx + o.x * sx), float(dcy + o.y * sy), o.w, o.d, o.theta, o.h)
                 for o in turned]  # fmt: skip
        # stretching to the bounding box can put furniture into an L-shaped room's missing corner: it goes
        inside = _point_in(dv, np.array([o.x for o in moved]), np.array([o.y for o in moved])) if moved else []
        kept = [o for o, ok in zip(moved, inside, strict=True) if ok]
        objs = list(cond.fixed) + kept
        meta = {"source": self.name, "floor_plan_id": cond.id, "variation": v, "seed": seed,
                "retrieved": src.id, "turns": k, "dropped_outside": len(moved) - len(kept)}  # fmt: skip
        return Layout(layout_id(cond.id, self.name, v), cond.room_type, cond.floor_plan, tuple(objs), meta)

