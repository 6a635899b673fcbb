"""Geometric plausibility of each layout, batched: navigability, opening clearance, out-of-bounds, and
the scores colliding or ejected furniture cannot inflate (valid_navigable, reachable).

Every layout of a batch is rasterised at once on a grid of ``cell`` metres over its floor plan's
bounds (padded to the batch's largest grid), as torch tensors (the GPU where present):

- **navigability**: the free floor is where a person, a disc of ``radius``, can stand: the floor
  at least ``radius`` from every wall, minus every furniture footprint dilated by the radius (a
  rounded rectangle: cells within ``radius`` of the footprint). A door's
  threshold is the free floor in its footprint and up to ``radius + 2·cell`` into the room; the
  value is the share of free floor in the 4-connected components that touch a threshold (1 for an
  empty room, 0 when furniture walls in every door; NaN without a door or free floor).
  ``access_reachable`` is whether every piece of furniture with an access side (its interaction
  region in :mod:`evalkit.ergonomics`; a bed's either side) has a reachable free cell in it. A seat
  and a work surface are one workstation, as in the ergonomic loss: a seat with a work surface in
  its front region (a chair tucked under a desk) is reached from behind, and a work surface with a
  seat in its front region is reached through that seat (neither for sofas and coffee tables).
- **opening clearance** (lower is better): the share of each door's swing area, the union of the
  quarter discs of radius ``w`` a leaf hinged at either jamb sweeps into the room (the hinge side
  is not in the data), and of the floor ``window_depth`` deep in front of each window, that
  furniture footprints cover; a layout's value is the mean over its openings (NaN without any).
- **out_of_bounds**: the share of the furniture footprint area outside the floor plan (exact
  polygon clipping, :func:`evalkit.geometry.box_outside_area`).

Navigability rewards furniture piled on other furniture or pushed out of the room, since either
frees floor. Two values such furniture cannot raise:

- **valid_navigable** (1 or 0; NaN without a door, where navigability is undefined): 1 when the
  layout passes the comparison-set filter's intersection rule (:func:`evalkit.collisions.check`:
  no pair of objects overlapping by more than ``collision_threshold``, 0.2, of the smaller
  footprint, its exempt pairs aside: a tv on its stand, a chair under a desk, a chandelier over
  anything), every object lies at least ``min_inside`` (:data:`evalkit.collisions.MIN_INSIDE`,
  0.8) of its footprint inside the floor plan (:func:`evalkit.collisions.inside_fraction`, the
  generator's and the filter's tolerance), and ``access_reachable`` is 1. The first two look at
  every object but doors and windows, as the filter does, supported ones and chandeliers among
  them.
- **reachable**: the share of a layout's furniture (the denominator ``objects``: what a person
  walks into, as for navigability and ``access_reachable``; a tv, a computer or a table lamp is
  reached through what it stands on and a chandelier hangs, so they do not count) that a person
  can reach: an object that neither breaks the intersection rule (a member of any offending pair,
  whatever the other member) nor lies less than ``min_inside`` inside the floor plan, and whose
  access side has a door-connected free cell, by the ``access_reachable`` rule (a tucked seat from
  behind, a work surface through a reachable seat in its front). An object without an access side
  (none of today's furniture categories; every one has an interaction region) needs a
  door-connected free cell within ``person_radius + cell`` of its footprint instead. Each layout
  also gives the counts ``objects`` and ``reachable_objects``, so that a source's share of all its
  generated objects pools them (``reachable`` is NaN without a door, as ``reachable_objects`` is,
  or without furniture; ``objects`` is always the count).

Furniture here is every object but doors, windows, objects standing on others (tv, computer,
table lamp) and chandeliers: what a person walks into. The room side of an opening is the side of
its wall where the floor is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from evalkit import collisions, ergonomics, geometry
from evalkit.layout import CATEGORY_ID, Layout, LayoutBatch, role_table, to_batch

COLUMNS = ("navigability", "access_reachable", "door_blocked", "window_blocked", "opening_clearance",
           "out_of_bounds", "valid_navigable", "reachable", "objects", "reachable_objects")  # fmt: skip


@dataclass(frozen=True)
class PlausibilityConfig:
    person_radius: float = 0.2  # metres by which furniture grows for navigability
    cell: float = 0.1  # raster cell, metres (a person is 4 cells across)
    window_depth: float = 0.5  # floor in front of a window that should stay clear, metres
    collision_threshold: float = collisions.THRESHOLD  # overlap share of the smaller footprint that collides
    min_inside: float = collisions.MIN_INSIDE  # share of a footprint that must lie inside the floor plan


def obstacle_mask(batch: LayoutBatch) -> torch.Tensor:
    """(B, N) bool: the objects a person walks into."""
    never = role_table("supported", batch.category.device) | role_table("opening", batch.category.device)
    never[CATEGORY_ID["chandelier"]] = True
    never[CATEGORY_ID["room"]] = True
    return batch.mask & ~never[batch.category]


def _local(points: torch.Tensor, boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Coordinates of points in each box's frame: points (B, P, 2), boxes (B, N, 5) ->
    lateral and facing offsets (B, P, N)."""
    dx = points[:, :, None, 0] - boxes[:, None, :, 0]
    dy = points[:, :, None, 1] - boxes[:, None, :, 1]
    c, s = torch.cos(boxes[:, None, :, 4]), torch.sin(boxes[:, None, :, 4])
    return dx * c + dy * s, -dx * s + dy * c


def _grid(batch: LayoutBatch, cell: float) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """Cell centres (B, H·W, 2) over each floor plan's bounds and which of them are real (B, H·W)."""
    v, vm = batch.vertices, batch.vertex_mask
    big = torch.finfo(v.dtype).max
    lo = torch.where(vm[..., None], v, torch.full_like(v, big)).amin(1)  # (B, 2)
    hi = torch.where(vm[..., None], v, torch.full_like(v, -big)).amax(1)
    n = torch.ceil((hi - lo) / cell).long().clamp_min(1)  # (B, 2) cells along x, y
    W, H = int(n[:, 0].max()), int(n[:, 1].max())
    iy, ix = torch.meshgrid(torch.arange(H, device=v.device), torch.arange(W, device=v.device), indexing="ij")
    ix, iy = ix.reshape(-1), iy.reshape(-1)
    pts = lo[:, None] + (torch.stack([ix, iy], -1)[None].to(v.dtype) + 0.5) * cell  # (B, H·W, 2)
    real = (ix[None] < n[:, :1]) & (iy[None] < n[:, 1:])
    return pts, real, H, W


def _room_side(batch: LayoutBatch) -> torch.Tensor:
    """(B, N) ±1: along which facing direction of each object the floor lies (for openings)."""
    b = batch.boxes
    u = torch.stack([-torch.sin(b[..., 4]), torch.cos(b[..., 4])], -1)
    probe = b[..., :2] + u * (b[..., 3:4] / 2 + 0.05)
    inside = geometry.points_in_polygon(probe, batch.vertices)
    return torch.where(inside, 1.0, -1.0).to(b.dtype)


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows ``idx`` (B, K) of ``x`` (B, N, ...)."""
    return x.gather(1, idx.reshape(*idx.shape, *([1] * (x.dim() - 2))).expand(*idx.shape, *x.shape[2:]))


def evaluate_batch(batch: LayoutBatch, cfg: PlausibilityConfig = PlausibilityConfig()) -> dict[str, torch.Tensor]:
    """The plausibility columns (:data:`COLUMNS`) for every layout of a batch, each (B,).

    Each part looks only at the objects it is about (what a person walks into, the doors and
    windows), gathered to the front: a room's grid is met by a few objects, not all of them."""
    B, N = batch.mask.shape
    dt = batch.boxes.dtype
    pts, real, H, W = _grid(batch, cfg.cell)
    floor = geometry.points_in_polygon(pts, batch.vertices) & real  # (B, P)
    boxes = batch.boxes
    cat = batch.category

    # furniture a person walks into: footprints, and footprints grown by a person's radius
    oi, ov = ergonomics.members_first(obstacle_mask(batch))
    ob = _take(boxes, oi)  # (B, Ko, 5)
    lx, ly = _local(pts, ob)  # (B, P, Ko)
    # how far past each half-extent a cell lies (<= 0 inside: for floats, a - b <= 0 exactly when a <= b)
    ex = lx.abs_().sub_(ob[:, None, :, 2] / 2)
    ey = ly.abs_().sub_(ob[:, None, :, 3] / 2)
    obst = ov[:, None, :]
    covered = ((ex <= 0) & (ey <= 0) & obst).any(-1) & floor  # (B, P) footprints
    ex, ey = ex.clamp_min_(0), ey.clamp_min_(0)
    blocked = ((ex.mul_(ex).add_(ey.mul_(ey)) <= cfg.person_radius**2) & obst).any(-1)
    # a person's centre keeps its radius from the walls as from the furniture: a gap narrower than a
    # person between a wardrobe and the wall is no passage (the doorway's seeds lie past that band)
    a = batch.vertices[:, None]  # (B, 1, V, 2); padding repeats a vertex, a zero-length wall
    wall = geometry.segment_point_distance(pts[:, :, None], a, torch.roll(a, -1, dims=2)).amin(-1)  # (B, P)
    free = floor & (wall > cfg.person_radius) & ~blocked
    del lx, ly, ex, ey, wall

    # doors and windows, on the room side of their walls
    door_all = (cat == CATEGORY_ID["door"]) & batch.mask
    window_all = (cat == CATEGORY_ID["window"]) & batch.mask
    di, dv = ergonomics.members_first(door_all | window_all)
    door = _take(door_all, di) & dv  # (B, Kd)
    window = _take(window_all, di) & dv
    opb = _take(boxes, di)
    side = _take(_room_side(batch), di)[:, None, :]  # (B, 1, Kd)
    lx, ly = _local(pts, opb)  # (B, P, Kd)
    hw, hd = opb[:, None, :, 2] / 2, opb[:, None, :, 3] / 2
    inward = ly * side  # distance into the room from each opening's centre line
    reach = hd + cfg.person_radius + 2 * cfg.cell
    threshold = (lx.abs() <= hw) & (inward >= -hd) & (inward <= reach) & door[:, None, :]
    seeds = free & threshold.any(-1)

    # components of the free floor (4-connected within each layout, never across layouts)
    grid_free = free.reshape(B, H, W).cpu().numpy()
    structure = np.zeros((3, 3, 3), dtype=bool)
    structure[1] = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    labels, _ = ndimage.label(grid_free, structure=structure)
    labels = torch.from_numpy(labels.reshape(B, H * W)).to(free.device)
    seed_labels = torch.unique(labels[seeds.to(free.device)])
    seed_labels = seed_labels[seed_labels > 0]
    reachable = torch.isin(labels, seed_labels) & free
    n_free = free.sum(1).to(dt)
    has_door = door_all.any(1)
    nav = reachable.sum(1).to(dt) / n_free.clamp_min(1)
    nav = torch.where(has_door & (n_free > 0), nav, torch.full_like(nav, float("nan")))
    nav = torch.where(has_door & (n_free == 0), torch.zeros_like(nav), nav)

    # door swings and the floor in front of windows
    w = opb[:, None, :, 2]
    into = inward - hd  # distance past the wall face into the room
    swing = (into >= 0) & (((lx >= -w / 2) & ((lx + w / 2) ** 2 + into**2 <= w**2))
                           | ((lx <= w / 2) & ((lx - w / 2) ** 2 + into**2 <= w**2)))  # fmt: skip
    front = (into >= 0) & (into <= cfg.window_depth) & (lx.abs() <= hw)
    zone = torch.where(door[:, None, :], swing, front & window[:, None, :]) & floor[..., None]  # (B, P, Kd)
    del lx, ly, inward, swing, front
    area = zone.sum(1).to(dt)
    share = (zone & covered[..., None]).sum(1).to(dt) / area.clamp_min(1)  # (B, Kd)
    opening = (door | window) & (area > 0)

    def mean_over(mask: torch.Tensor) -> torch.Tensor:
        n = mask.sum(1).to(dt)
        m = (share * mask).sum(1) / n.clamp_min(1)
        return torch.where(n > 0, m, torch.full_like(m, float("nan")))

    # access sides: a reachable cell inside any of an object's interaction regions
    regions, rmask, kind = ergonomics.interaction_regions(batch)
    regions, rmask, kind = _take(regions, oi), _take(rmask, oi), _take(kind, oi)  # (B, Ko, 2, 5), (B, Ko, 2), (B, Ko)
    Ko = oi.shape[1]
    needs = rmask & (kind != ergonomics.REGION_OPENING)[..., None] & ov[..., None]  # (B, Ko, 2)
    # a seat and a work surface are one workstation, as in the ergonomic loss: a chair tucked under
    # a desk (the desk in its front region) is pulled out from behind, and a desk with a seat in its
    # front region is used from that seat (the roles pulled_out and sat_at say which)
    ocat = _take(cat, oi)
    seat = role_table("pulled_out", cat.device)[ocat] & ov
    work = role_table("sat_at", cat.device)[ocat] & ov
    pairs = seat[:, :, None] & work[:, None, :]  # (B, Ko, Ko): seat i, surface j
    pairs = pairs | pairs.transpose(1, 2)
    # each front region against the other member's footprint, once for both directions
    meets = ergonomics.pairwise_overlap(regions[:, :, None, 0], ob[:, None], pairs) > 0
    tucked = (meets & seat[:, :, None]).any(-1)  # (B, Ko): seats whose front a work surface takes
    served = meets & work[:, :, None]  # (B, Ko, Ko): surface i has seat j in its front
    # a tucked seat needs its back (region 1 of a one-sided object) instead of its front
    needs = torch.stack([needs[..., 0] & ~tucked, needs[..., 1] | needs[..., 0] & tucked], -1)
    # only the regions some object needs are tested against the grid (most objects have one side
    # or none): gathered to the front, as the objects were
    ri, rv = ergonomics.members_first(needs.reshape(B, Ko * 2))
    flat = _take(regions.reshape(B, Ko * 2, 5), ri)  # (B, Kr, 5)
    rx, ry = _local(pts, flat)
    in_region = (rx.abs() <= flat[:, None, :, 2] / 2) & (ry.abs() <= flat[:, None, :, 3] / 2)  # (B, P, Kr)
    del rx, ry
    hit_r = (in_region & reachable[..., None]).any(1) & rv  # (B, Kr)
    hit = torch.zeros(B, Ko * 2 + 1, dtype=torch.bool, device=hit_r.device)  # a spare slot for the padding
    hit.scatter_(1, torch.where(rv, ri, Ko * 2), hit_r)
    hit = hit[:, : Ko * 2].reshape(B, Ko, 2)
    own = (hit & needs).any(-1) | ~needs.any(-1)
    ok = own | (served & own[:, None, :]).any(-1)  # a work surface its reachable seat serves
    nan = torch.full((B,), float("nan"), dtype=dt, device=ok.device)
    access = torch.where(has_door, ok.all(-1).to(dt), nan)

    # the comparison-set filter's rule: members of an offending pair, objects mostly outside the plan
    rep = collisions.check(batch, cfg.collision_threshold)
    bad = rep.outside(cfg.min_inside)  # (B, N)
    bad[rep.pairs[:, 0], rep.pairs[:, 1]] = True
    bad[rep.pairs[:, 0], rep.pairs[:, 2]] = True
    valid = torch.where(has_door, (~bad.any(1) & ok.all(-1)).to(dt), nan)
    # each piece of furniture: in place, and its access side (or, without one, the floor around it) reached
    bad_o = _take(bad, oi) & ov  # (B, Ko)
    sideless = ov & ~needs.any(-1)
    own = own & ~sideless
    if sideless.any():  # no category today: only then is the ring around footprints rasterised
        si, sv = ergonomics.members_first(sideless)
        sb = _take(ob, si)
        sx, sy = _local(pts, sb)  # (B, P, Ks)
        ex = sx.abs_().sub_(sb[:, None, :, 2] / 2).clamp_min_(0)
        ey = sy.abs_().sub_(sb[:, None, :, 3] / 2).clamp_min_(0)
        ring = ex.mul_(ex).add_(ey.mul_(ey)) <= (cfg.person_radius + cfg.cell) ** 2
        del sx, sy, ex, ey
        near = (ring & reachable[..., None]).any(1) & sv  # (B, Ks)
        spare = torch.zeros(B, Ko + 1, dtype=torch.bool, device=near.device)
        spare.scatter_(1, torch.where(sv, si, Ko), near)
        own = own | spare[:, :Ko]
    own = own & ~bad_o
    fine = (own | (served & own[:, None, :]).any(-1)) & ~bad_o & ov
    n_obj = ov.sum(1).to(dt)
    n_fine = torch.where(has_door, fine.sum(1).to(dt), nan)
    reach_share = torch.where(n_obj > 0, n_fine / n_obj.clamp_min(1), nan)

    # out of bounds: exact areas
    furn = batch.mask & ~role_table("opening", cat.device)[cat]
    area_all = geometry.box_area(boxes) * furn
    outside = geometry.box_outside_area(boxes, batch.vertices, furn)
    total = area_all.sum(1)
    oob = torch.where(total > 0, outside.sum(1) / total.clamp_min(1e-12), torch.zeros_like(total))
    return {"navigability": nav, "access_reachable": access, "door_blocked": mean_over(door & opening),
            "window_blocked": mean_over(window & opening), "opening_clearance": mean_over(opening),
            "out_of_bounds": oob, "valid_navigable": valid, "reachable": reach_share, "objects": n_obj,
            "reachable_objects": n_fine}  # fmt: skip


def evaluate(layouts: Sequence[Layout], cfg: PlausibilityConfig = PlausibilityConfig(), *,
             batch_size: int = 16, device: str | torch.device | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """The plausibility columns for layouts, in order: ``{column: (len(layouts),) float}``."""
    # batches of rooms of about one size: a batch's grids are padded to its largest
    order = sorted(range(len(layouts)), key=lambda i: _cells(layouts[i], cfg.cell))
    out: dict[str, list[np.ndarray]] = {c: [] for c in COLUMNS}
    with torch.no_grad():
        for i in range(0, len(layouts), batch_size):
            batch = to_batch([layouts[j] for j in order[i : i + batch_size]], device=device)
            for c, v in evaluate_batch(batch, cfg).items():
                out[c].append(v.cpu().numpy().astype(float))
    back = np.argsort(np.asarray(order, dtype=np.int64), kind="stable")
    return {c: np.concatenate(v)[back] if v else np.zeros(0) for c, v in out.items()}


def _cells(lay: Layout, cell: float) -> int:
    xmin, ymin, xmax, ymax = lay.floor_plan.bounds
    return math.ceil((xmax - xmin) / cell) * math.ceil((ymax - ymin) / cell)
