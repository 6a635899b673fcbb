"""The intersection rule shared by sampling and by comparison-set filtering.

Two furniture objects (room, doors and windows excluded) collide when their footprints intersect
by more than ``threshold`` (0.2) times the smaller footprint's area, unless the pair is exempt:
supporter/supported (a tv on its stand), seating/work surface (a chair under a table), and a
chandelier with anything. Every object should also lie at least ``min_inside`` (0.8) inside the
floor plan. Results name the offending pairs, batched over layouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from evalkit import geometry
from evalkit.ergonomics import pairwise_overlap
from evalkit.layout import CATEGORIES, CATEGORY_ID, NUM_CATEGORIES, ROLES, LayoutBatch

THRESHOLD = 0.2
MIN_INSIDE = 0.8


def _exempt_matrix() -> torch.Tensor:
    ids = lambda names: [CATEGORY_ID[c] for c in names]  # noqa: E731
    ex = torch.zeros(NUM_CATEGORIES, NUM_CATEGORIES, dtype=torch.bool)
    pairs = [
        (ROLES["supporter"], ROLES["supported"]),
        (ROLES["seating"] | ROLES["desk_chair"], ROLES["work_surface"]),
        ({"chandelier"}, set(CATEGORIES)),
    ]
    for a, b in pairs:
        ia, ib = ids(a), ids(b)
        ex[torch.tensor(ia)[:, None], torch.tensor(ib)[None, :]] = True
    return ex | ex.T


EXEMPT = _exempt_matrix()  # (C, C) bool, symmetric


def is_exempt(a: str, b: str) -> bool:
    """Whether the categories ``a`` and ``b`` may overlap."""
    return bool(EXEMPT[CATEGORY_ID[a], CATEGORY_ID[b]])


def furniture_mask(batch: LayoutBatch) -> torch.Tensor:
    """(B, N) bool: real objects that are neither doors nor windows."""
    cat = batch.category
    return batch.mask & (cat != CATEGORY_ID["door"]) & (cat != CATEGORY_ID["window"]) & (cat != 0)


def overlap_ratios(batch: LayoutBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Intersection area over the smaller footprint area for every furniture pair.

    returns : ratio (B, N, N) (symmetric, 0 on the diagonal and for non-candidates),
        candidate (B, N, N) bool (i < j, both furniture, not exempt)
    """
    cat = batch.category
    N = cat.shape[1]
    furn = furniture_mask(batch)
    cand = furn.unsqueeze(2) & furn.unsqueeze(1)
    cand &= torch.ones(N, N, dtype=torch.bool, device=cat.device).triu(1)
    cand &= ~EXEMPT.to(cat.device)[cat.unsqueeze(2), cat.unsqueeze(1)]
    boxes = batch.boxes
    inter = pairwise_overlap(boxes.unsqueeze(2), boxes.unsqueeze(1), cand)
    area = geometry.box_area(boxes)
    smaller = torch.minimum(area.unsqueeze(2), area.unsqueeze(1)).clamp_min(1e-12)
    ratio = torch.where(cand, inter / smaller, torch.zeros_like(inter))
    return ratio + ratio.transpose(1, 2), cand


def inside_fraction(batch: LayoutBatch, mask: torch.Tensor | None = None) -> torch.Tensor:
    """(B, N): share of each footprint inside the floor plan (a zero-area footprint counts 1 when
    its centre is inside), for the objects of ``mask`` (B, N) (default: every real object); the
    others, padding among them, get 1."""
    mask = batch.mask if mask is None else mask & batch.mask
    inside = geometry.box_polygon_intersection_area(batch.boxes, batch.vertices, mask)
    area = geometry.box_area(batch.boxes)
    frac = (inside / area.clamp_min(1e-12)).clamp(0, 1)
    small = area <= 1e-12
    if small.any():
        centre_in = geometry.points_in_polygon(batch.boxes[..., :2], batch.vertices).to(frac.dtype)
        frac = torch.where(small, centre_in, frac)
    return torch.where(mask, frac, torch.ones_like(frac))


@dataclass
class CollisionReport:
    """What broke the intersection rule, per batch.

    - ``pairs``: (P, 3) long, rows ``(layout, i, j)`` with object indices in layout order, i < j.
    - ``ratio``: (P,) intersection over the smaller footprint for each offending pair.
    - ``count``: (B,) number of offending pairs per layout.
    - ``inside``: (B, N) inside fraction of each furniture object (1 for padding, doors and
      windows, which stand in the walls).
    - ``furniture``: (B, N) bool.
    """

    pairs: torch.Tensor
    ratio: torch.Tensor
    count: torch.Tensor
    inside: torch.Tensor
    furniture: torch.Tensor

    @property
    def min_inside(self) -> torch.Tensor:
        """(B,): smallest inside fraction of any furniture object (1 without furniture)."""
        frac = torch.where(self.furniture, self.inside, torch.ones_like(self.inside))
        return frac.min(dim=1).values if frac.shape[1] else frac.new_ones(frac.shape[0])

    def outside(self, min_inside: float = MIN_INSIDE) -> torch.Tensor:
        """(B, N) bool: furniture less than ``min_inside`` inside the floor plan."""
        return self.furniture & (self.inside < min_inside)

    def colliding(self) -> torch.Tensor:
        """(B,) bool: the layout has at least one offending pair."""
        return self.count > 0

    def worst(self) -> dict[int, tuple[int, int, float]]:
        """Each colliding layout's pair ``(i, j, ratio)`` of the largest ratio (the first such pair
        of :meth:`offending` where several tie), by layout index; one pass over all pairs."""
        if not len(self.pairs):
            return {}
        pairs, ratio = self.pairs.cpu().numpy(), self.ratio.detach().cpu().numpy()
        order = np.lexsort((-ratio, pairs[:, 0]))  # stable: ties keep the pairs' (i, j) order
        first = order[np.r_[True, pairs[order[1:], 0] != pairs[order[:-1], 0]]]
        return {int(b): (int(i), int(j), float(r)) for (b, i, j), r in zip(pairs[first].tolist(),
                                                                           ratio[first].tolist(), strict=True)}

    def offending(self, layout: int) -> list[tuple[int, int, float]]:
        """The offending pairs ``(i, j, ratio)`` of one layout of the batch."""
        sel = self.pairs[:, 0] == layout
        return [(int(i), int(j), float(r))
                for (_, i, j), r in zip(self.pairs[sel].tolist(), self.ratio[sel].tolist(), strict=True)]  # fmt: skip


def check(batch: LayoutBatch, threshold: float = THRESHOLD) -> CollisionReport:
    """Apply the intersection rule and measure inside fractions for every layout of the batch."""
    with torch.no_grad():
        ratio, cand = overlap_ratios(batch)
        bad = cand & (ratio > threshold)
        idx = bad.nonzero()  # (P, 3) sorted by layout, then i, then j
        furniture = furniture_mask(batch)
        return CollisionReport(idx, ratio[bad], bad.sum((1, 2)), inside_fraction(batch, furniture), furniture)
