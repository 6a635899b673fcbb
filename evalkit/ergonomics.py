"""The ergonomic loss of shared/ERGONOMICS.md, batched over layouts and differentiable.

``score(batch)`` returns, per layout, ``ergo`` (the rescaled loss of reports and figures),
``ergo_raw`` (the raw-cost aggregate that training uses as a weight) and the breakdown over
accessibility and the four activities, each with a flag saying whether it was possible.
The five rules (visibility, reach, lighting, glare, accessibility) are small functions below; the
activities combine them over role-selected viewers and targets gathered into compact padded
tensors, so cost grows with the number of seats, targets and lights, not with all object pairs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from evalkit import geometry
from evalkit.layout import CATEGORY_ID, Layout, LayoutBatch, role_table, to_batch

ACTIVITIES: tuple[str, ...] = ("access", "book", "tv", "computer", "work")


@dataclass(frozen=True)
class ErgoConfig:
    """Every constant of the ergonomic loss; the defaults are the specification's."""

    beta: float = 10.0  # temperature of the soft minima/maxima
    beta_reach: float = 15.0
    reach_distance: float = 0.8  # metres
    eps: float = math.exp(-5)  # log rescaling: Ē(1) = 5
    book_distance: float = 0.2  # book in front of the reading position, metres
    reading_shift: float = 0.25  # reading position = centre - reading_shift · d · u
    access_depth: float = 0.5  # depth of interaction regions, metres
    norm_eps: float = 1e-9  # norm(v) = v / sqrt(|v|² + norm_eps)


DEFAULT = ErgoConfig()


@dataclass
class ErgoResult:
    """Per-layout scores, all ``(B,)``; ``terms[a]`` is 0 where ``possible[a]`` is False."""

    ergo: torch.Tensor
    ergo_raw: torch.Tensor
    terms: dict[str, torch.Tensor]
    terms_raw: dict[str, torch.Tensor]
    possible: dict[str, torch.Tensor]
    ids: list[str] = field(default_factory=list)

    @property
    def nothing_possible(self) -> torch.Tensor:
        return ~torch.stack([self.possible[a] for a in ACTIVITIES]).any(0)

    def records(self) -> list[dict]:
        """One dict per layout: ``id, ergo, ergo_raw, E_<activity>`` (None where impossible)."""
        cols = {"ergo": self.ergo, "ergo_raw": self.ergo_raw}
        vals = {k: v.detach().cpu().double().tolist() for k, v in cols.items()}
        terms = {a: self.terms[a].detach().cpu().double().tolist() for a in ACTIVITIES}
        poss = {a: self.possible[a].cpu().tolist() for a in ACTIVITIES}
        out = []
        for i in range(len(vals["ergo"])):
            row = {"id": self.ids[i] if i < len(self.ids) else str(i),
                   "ergo": vals["ergo"][i], "ergo_raw": vals["ergo_raw"][i]}  # fmt: skip
            for a in ACTIVITIES:
                row[f"E_{a}"] = terms[a][i] if poss[a][i] else None
            out.append(row)
        return out


# ----------------------------------------------------------------------------------------------
# The rules. Directions are (..., 2); every function broadcasts.


def norm(v: torch.Tensor, cfg: ErgoConfig = DEFAULT) -> torch.Tensor:
    """``v / sqrt(|v|² + norm_eps)``: finite value and gradient at v = 0."""
    return v / torch.sqrt((v * v).sum(-1, keepdim=True) + cfg.norm_eps)


def facing(theta: torch.Tensor) -> torch.Tensor:
    """``u(θ) = (-sin θ, cos θ)``: (...,) -> (..., 2)."""
    return torch.stack([-torch.sin(theta), torch.cos(theta)], dim=-1)


def lateral(theta: torch.Tensor) -> torch.Tensor:
    """``s(θ) = (cos θ, sin θ)``: (...,) -> (..., 2)."""
    return torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def visibility(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``E_V = (1 - <u, v>) / 2`` for view direction ``u`` and unit direction to target ``v``."""
    return (1 - _dot(u, v)) / 2


def reach(p: torch.Tensor, q: torch.Tensor, cfg: ErgoConfig = DEFAULT) -> torch.Tensor:
    """``E_R = sigmoid(beta_R (|q - p| - d_R))``."""
    dist = torch.sqrt(((q - p) ** 2).sum(-1) + cfg.norm_eps)
    return torch.sigmoid(cfg.beta_reach * (dist - cfg.reach_distance))


def soft_aggregate(e: torch.Tensor, mask: torch.Tensor, beta: float, largest: bool) -> torch.Tensor:
    """``<e, softmax(±beta·e)>`` over the last dimension's valid entries; 0 where none is valid."""
    z = beta * e if largest else -beta * e
    z = torch.where(mask, z, torch.full_like(z, -1e4))
    w = torch.softmax(z, dim=-1) * mask
    return (w * torch.where(mask, e, torch.zeros_like(e))).sum(-1)


def _dot_to(v: torch.Tensor, q: torch.Tensor, points: torch.Tensor, cfg: ErgoConfig = DEFAULT,
            outward: bool = False) -> torch.Tensor:  # fmt: skip
    """``<v, norm(q - b)>`` for every point b of ``points`` (``<v, norm(b - q)>`` if ``outward``):
    v, q (..., 2), points (..., K, 2) -> (..., K).

    The arithmetic of ``_dot(v.unsqueeze(-2), norm(q.unsqueeze(-2) - points))``, value for value,
    on x and y apart: tensors whose last dimension is a pair run 4x slower here (their inner loops
    are two elements long), and these (viewers x targets x lights) are the largest of the activities.
    """
    vx, vy = (c.unsqueeze(-1) for c in _xy(v))
    qx, qy = (c.unsqueeze(-1) for c in _xy(q))
    bx, by = _xy(points)
    dx, dy = (bx - qx, by - qy) if outward else (qx - bx, qy - by)
    n = torch.sqrt((dx * dx + dy * dy) + cfg.norm_eps)
    return vx * (dx / n) + vy * (dy / n)


def _xy(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return v[..., 0].contiguous(), v[..., 1].contiguous()


def lighting(v: torch.Tensor, q: torch.Tensor, lights: torch.Tensor, light_mask: torch.Tensor,
             cfg: ErgoConfig = DEFAULT) -> torch.Tensor:  # fmt: skip
    """``E_L``: light should come from behind the viewer onto the target; 1 without lights.

    v, q : (..., 2) view direction and target — lights : (..., L, 2), light_mask : (..., L)
    """
    e = (1 - _dot_to(v, q, lights, cfg)) / 2
    out = soft_aggregate(e, light_mask, cfg.beta, largest=False)
    return torch.where(light_mask.any(-1), out, torch.ones_like(out))


def glare(v: torch.Tensor, p: torch.Tensor, sources: torch.Tensor, source_mask: torch.Tensor,
          cfg: ErgoConfig = DEFAULT) -> torch.Tensor:  # fmt: skip
    """``E_G``: a light source in the field of view dazzles; 0 without glare sources.

    v, p : (..., 2) view direction and viewer — sources : (..., G, 2), source_mask : (..., G)
    """
    e = (1 + _dot_to(v, p, sources, cfg, outward=True)) / 2
    out = soft_aggregate(e, source_mask, cfg.beta, largest=True)
    return torch.where(source_mask.any(-1), out, torch.zeros_like(out))


def rescale(e: torch.Tensor, cfg: ErgoConfig = DEFAULT) -> torch.Tensor:
    """``Ē = -ln(1 + eps - E)``: 0 → ≈ -0.0067, 1 → 5."""
    return -torch.log((1 + cfg.eps - e).clamp_min(cfg.eps * 1e-3))


# ----------------------------------------------------------------------------------------------
# Role selection: gather the objects of a role into compact padded tensors.


@dataclass
class _Group:
    pos: torch.Tensor  # (B, K, 2)
    u: torch.Tensor  # (B, K, 2) facing
    boxes: torch.Tensor  # (B, K, 5)
    mask: torch.Tensor  # (B, K)

    @property
    def any(self) -> torch.Tensor:
        return self.mask.any(-1)


def members_first(member: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The indices of each row's members (``member`` (B, N) bool) first, in their order: indices
    (B, K) and which of them are real (B, K), K the most any row has (at least 1). Slots past a
    row's members point at index 0."""
    B, N = member.shape
    count = member.sum(1)
    K = max(int(count.max()) if member.numel() else 0, 1)
    # each member goes to its rank among them, the rest to a spare slot that is cut off
    rank = torch.where(member, member.cumsum(1) - 1, K)
    idx = torch.arange(N, device=member.device).expand(B, N)
    order = torch.zeros(B, K + 1, dtype=torch.long, device=member.device).scatter_(1, rank, idx)[:, :K]
    return order, torch.arange(K, device=member.device) < count.unsqueeze(1)


def _group(batch: LayoutBatch, role: str | Sequence[str]) -> _Group:
    roles = [role] if isinstance(role, str) else list(role)
    table = torch.zeros_like(role_table(roles[0], batch.category.device))
    for r in roles:
        table |= role_table(r, batch.category.device)
    order, mask = members_first(table[batch.category] & batch.mask)
    boxes = torch.gather(batch.boxes, 1, order.unsqueeze(-1).expand(-1, -1, 5))
    return _Group(boxes[..., :2], facing(boxes[..., 4]), boxes, mask)


# ----------------------------------------------------------------------------------------------
# Activities


def _activity_book(batch: LayoutBatch, lights: _Group, glares: _Group, cfg: ErgoConfig, seats: _Group | None = None):
    seats = seats if seats is not None else _group(batch, "seating")
    p = seats.pos - cfg.reading_shift * seats.boxes[..., 3:4] * seats.u  # (B, S, 2)
    q = p + cfg.book_distance * seats.u
    v = norm(q - p, cfg)
    lm = lights.mask.unsqueeze(1).expand(-1, p.shape[1], -1)
    gm = glares.mask.unsqueeze(1).expand(-1, p.shape[1], -1)
    E_L = lighting(v, q, lights.pos.unsqueeze(1), lm, cfg)
    E_G = glare(v, p, glares.pos.unsqueeze(1), gm, cfg)
    return [E_L, E_G], seats.mask, seats.any


def _pairs(viewers: _Group, targets: _Group):
    """Viewer positions/directions and targets broadcast to pairs (B, P, T, ·)."""
    p = viewers.pos.unsqueeze(2)  # (B, P, 1, 2)
    u = viewers.u.unsqueeze(2)
    q = targets.pos.unsqueeze(1)  # (B, 1, T, 2)
    mask = viewers.mask.unsqueeze(2) & targets.mask.unsqueeze(1)  # (B, P, T)
    return p, u, q, mask


def _expand_sources(src: _Group, pair_mask: torch.Tensor):
    B, P, T = pair_mask.shape
    pos = src.pos[:, None, None]  # (B, 1, 1, L, 2)
    m = src.mask[:, None, None].expand(B, P, T, -1)
    return pos, m


def _activity_view(batch: LayoutBatch, viewer_role: str, target_role: str, rules: Sequence[str],
                   lights: _Group, glares: _Group, cfg: ErgoConfig, group=None):  # fmt: skip
    group = group or (lambda role: _group(batch, role))
    viewers, targets = group(viewer_role), group(target_role)
    p, u, q, mask = _pairs(viewers, targets)
    v = norm(q - p, cfg)  # (B, P, T, 2)
    p_b, q_b = p.expand_as(v), q.expand_as(v)
    costs = []
    for rule in rules:
        if rule == "V":
            costs.append(visibility(u, v))
        elif rule == "R":
            costs.append(reach(p_b, q_b, cfg))
        elif rule == "L":
            pos, m = _expand_sources(lights, mask)
            costs.append(lighting(v, q_b, pos, m, cfg))
        elif rule == "G":
            pos, m = _expand_sources(glares, mask)
            costs.append(glare(v, p_b, pos, m, cfg))
    possible = viewers.any & targets.any
    return costs, mask, possible


# ----------------------------------------------------------------------------------------------
# Accessibility

REGION_DEFAULT, REGION_BED, REGION_OPENING, REGION_NONE = 0, 1, 2, 3


def _region_kind(category: torch.Tensor) -> torch.Tensor:
    kind = torch.full_like(category, REGION_DEFAULT)
    dev = category.device
    kind = torch.where(role_table("bed", dev)[category], REGION_BED, kind)
    kind = torch.where(role_table("opening", dev)[category], REGION_OPENING, kind)
    none = role_table("supported", dev).clone()
    none[CATEGORY_ID["room"]] = True
    none[CATEGORY_ID["chandelier"]] = True
    return torch.where(none[category], REGION_NONE, kind)


@dataclass
class AccessRegions:
    """Interaction regions: ``boxes (B, N, 2, 5)``, ``mask (B, N, 2)``, ``kind (B, N)``, and the
    blocked fraction ``blocked (B, N, 2)`` (in [0, 1]; 1 = fully blocked or outside)."""

    boxes: torch.Tensor
    mask: torch.Tensor
    kind: torch.Tensor
    blocked: torch.Tensor


def interaction_regions(batch: LayoutBatch, cfg: ErgoConfig = DEFAULT) -> tuple[torch.Tensor, ...]:
    """Region rectangles (B, N, 2, 5), their mask (B, N, 2) and each object's kind (B, N)."""
    b = batch.boxes
    c, w, d, t = b[..., :2], b[..., 2], b[..., 3], b[..., 4]
    u, s = facing(t), lateral(t)
    depth = torch.full_like(w, cfg.access_depth)
    kind = _region_kind(batch.category)
    kind = torch.where(batch.mask, kind, REGION_NONE)
    is_bed = (kind == REGION_BED).unsqueeze(-1)
    off_front = (d / 2 + depth / 2).unsqueeze(-1) * u
    off_side = (w / 2 + depth / 2).unsqueeze(-1) * s
    c0 = torch.where(is_bed, c + off_side, c + off_front)
    c1 = torch.where(is_bed, c - off_side, c - off_front)
    w_r = torch.where(is_bed.squeeze(-1), depth, w)
    d_r = torch.where(is_bed.squeeze(-1), d / 2, depth)
    r0 = torch.cat([c0, w_r.unsqueeze(-1), d_r.unsqueeze(-1), t.unsqueeze(-1)], -1)
    r1 = torch.cat([c1, w_r.unsqueeze(-1), d_r.unsqueeze(-1), t.unsqueeze(-1)], -1)
    regions = torch.stack([r0, r1], dim=2)  # (B, N, 2, 5)
    has = kind != REGION_NONE
    two = (kind == REGION_BED) | (kind == REGION_OPENING)
    rmask = torch.stack([has, has & two], dim=-1)
    return regions, rmask, kind


def _blockers(batch: LayoutBatch) -> torch.Tensor:
    """``blocks[b, j, k]``: object k can block the regions of object j. (B, N, N) bool."""
    cat, dev = batch.category, batch.category.device
    N = cat.shape[1]
    never = role_table("supported", dev).clone()
    for name in ("room", "chandelier", "window"):
        never[CATEGORY_ID[name]] = True
    can = batch.mask & ~never[cat]  # (B, N)
    blocks = can.unsqueeze(1).expand(-1, N, -1).clone()
    blocks &= ~torch.eye(N, dtype=torch.bool, device=dev)
    seat, work = role_table("seating", dev)[cat], role_table("work_surface", dev)[cat]
    blocks &= ~(seat.unsqueeze(2) & work.unsqueeze(1))
    blocks &= ~(work.unsqueeze(2) & seat.unsqueeze(1))
    window = cat == CATEGORY_ID["window"]
    tall = role_table("tall", dev)[cat]
    blocks &= ~window.unsqueeze(2) | tall.unsqueeze(1)
    return blocks


def _radius(boxes: torch.Tensor) -> torch.Tensor:
    return 0.5 * torch.sqrt(boxes[..., 2] ** 2 + boxes[..., 3] ** 2)


def pairwise_overlap(a: torch.Tensor, b: torch.Tensor, pair_mask: torch.Tensor) -> torch.Tensor:
    """Exact intersection areas for the masked pairs, 0 elsewhere.

    a, b : (..., 5) broadcast to the shape of pair_mask (...,) — returns (...,)
    Only pairs whose bounding circles meet and that no separating axis splits are clipped; the
    others' area is exactly 0. Without gradients, pairs of axis-aligned boxes are not clipped
    either: their area is the product of their extents' overlaps.
    """
    shape = pair_mask.shape
    area = None
    if not (torch.is_grad_enabled() and (a.requires_grad or b.requires_grad)):
        (lo_a, hi_a, al_a), (lo_b, hi_b, al_b) = geometry.aabb_if_aligned(a), geometry.aabb_if_aligned(b)
        both = pair_mask & al_a & al_b
        ext = [(torch.minimum(hi_a[..., k], hi_b[..., k]) - torch.maximum(lo_a[..., k], lo_b[..., k])).clamp_min_(0)
               for k in (0, 1)]  # fmt: skip
        area = torch.where(both, ext[0] * ext[1], torch.zeros_like(ext[0]))
        pair_mask = pair_mask & ~both
    a = a.expand(*shape, 5)
    b = b.expand(*shape, 5)
    with torch.no_grad():
        where = pair_mask.nonzero(as_tuple=True)
        a_sel, b_sel = a[where], b[where]
        gap = torch.linalg.vector_norm(a_sel[:, :2] - b_sel[:, :2], dim=-1)
        keep = gap < _radius(a_sel) + _radius(b_sel)
        where = tuple(w[keep] for w in where)
        keep = geometry.boxes_may_overlap(a_sel[keep], b_sel[keep])
        where = tuple(w[keep] for w in where)
    area = a.new_zeros(shape) if area is None else area
    if where[0].numel():
        area = area.index_put(where, geometry.box_intersection_area(a[where], b[where]))
    return area


def access_regions(batch: LayoutBatch, cfg: ErgoConfig = DEFAULT) -> AccessRegions:
    """Interaction regions with their blocked fraction ``a(I)`` (before the per-object min/max)."""
    regions, rmask, kind = interaction_regions(batch, cfg)
    B, N = kind.shape
    blocks = _blockers(batch)  # (B, N, N)
    pair_mask = rmask.unsqueeze(-1) & blocks.unsqueeze(2)  # (B, N, 2, N)
    overlap = pairwise_overlap(regions.unsqueeze(3), batch.boxes[:, None, None], pair_mask)
    covered = overlap.sum(-1)  # (B, N, 2)
    # an opening's regions count no wall: only the others meet the floor plan
    wanted = rmask & (kind != REGION_OPENING).unsqueeze(-1)
    outside = geometry.box_outside_area(regions.reshape(B, N * 2, 5), batch.vertices, wanted.reshape(B, N * 2))
    outside = outside.reshape(B, N, 2)
    area = geometry.box_area(regions)
    frac = (covered + outside) / area.clamp_min(1e-12)
    frac = torch.where(rmask, frac.clamp(max=1.0), torch.zeros_like(frac))
    return AccessRegions(regions, rmask, kind, frac)


def _access_cost(batch: LayoutBatch, cfg: ErgoConfig):
    acc = access_regions(batch, cfg)
    a0, a1 = acc.blocked.unbind(-1)
    per_obj = torch.where(acc.kind == REGION_BED, torch.minimum(a0, a1),
                          torch.where(acc.kind == REGION_OPENING, torch.maximum(a0, a1), a0))  # fmt: skip
    has = acc.mask[..., 0]
    return per_obj, has


# ----------------------------------------------------------------------------------------------
# The layout's loss


def score(batch: LayoutBatch, cfg: ErgoConfig = DEFAULT) -> ErgoResult:
    """Ergonomic loss of every layout of the batch (differentiable w.r.t. ``batch.boxes``)."""
    a, has = _access_cost(batch, cfg)
    return score_with_access(batch, a, has, cfg)


def score_with_access(batch: LayoutBatch, access: torch.Tensor, has: torch.Tensor,
                      cfg: ErgoConfig = DEFAULT) -> ErgoResult:  # fmt: skip
    """:func:`score` with each object's accessibility cost ``access`` (B, N) and whether it has
    interaction regions ``has`` (B, N) given: for callers that get them cheaper than from scratch
    (training scores thousands of layouts that differ from one another in one object)."""
    terms = {"access": access_term(access, has, cfg), **activity_terms(batch, ACTIVITIES[1:], cfg)}
    return combine_terms(terms, batch.boxes.dtype, list(batch.ids))


# The roles whose objects an activity reads: an object in none of them cannot change that term.
ACTIVITY_ROLES: dict[str, tuple[str, ...]] = {
    "book": ("seating", "light", "glare"),
    "tv": ("seating", "tv", "glare"),
    "computer": ("seating", "computer", "glare"),
    "work": ("desk_chair", "work_surface", "light"),
}

Term = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # rescaled (B,), raw (B,), possible (B,)


def access_term(access: torch.Tensor, has: torch.Tensor, cfg: ErgoConfig = DEFAULT) -> Term:
    """The accessibility term from per-object costs (B, N) and region flags (B, N)."""
    term = soft_aggregate(rescale(access, cfg), has, cfg.beta, largest=True)
    raw = soft_aggregate(access, has, cfg.beta, largest=True)
    poss = has.any(-1)
    return torch.where(poss, term, torch.zeros_like(term)), torch.where(poss, raw, torch.zeros_like(raw)), poss


def activity_terms(batch: LayoutBatch, names: Sequence[str] = ACTIVITIES[1:],
                   cfg: ErgoConfig = DEFAULT) -> dict[str, Term]:  # fmt: skip
    """The terms of the named activities (any of book, tv, computer, work)."""
    groups: dict[str, _Group] = {}

    def group(role: str) -> _Group:  # each role's objects gathered once per call
        if role not in groups:
            groups[role] = _group(batch, role)
        return groups[role]

    lights, glares = group("light"), group("glare")
    make = {
        "book": lambda: _activity_book(batch, lights, glares, cfg, group("seating")),
        "tv": lambda: _activity_view(batch, "seating", "tv", "VG", lights, glares, cfg, group),
        "computer": lambda: _activity_view(batch, "seating", "computer", "VGR", lights, glares, cfg, group),
        "work": lambda: _activity_view(batch, "desk_chair", "work_surface", "VLR", lights, glares, cfg, group),
    }
    out: dict[str, Term] = {}
    for name in names:
        costs, mask, poss = make[name]()
        e = sum(rescale(c, cfg) for c in costs) / len(costs)
        e_raw = sum(costs) / len(costs)
        flat = mask.reshape(mask.shape[0], -1)
        term = soft_aggregate(e.reshape(flat.shape), flat, cfg.beta, largest=False)
        raw = soft_aggregate(e_raw.reshape(flat.shape), flat, cfg.beta, largest=False)
        zero = torch.zeros_like(term)
        out[name] = (torch.where(poss, term, zero), torch.where(poss, raw, zero), poss)
    return out


def combine_terms(terms: dict[str, Term], dtype: torch.dtype, ids: list[str] | None = None) -> ErgoResult:
    """The layout's loss: the mean of the possible terms (all five of :data:`ACTIVITIES` given)."""
    possible = {a: terms[a][2] for a in ACTIVITIES}
    count = torch.stack([possible[a] for a in ACTIVITIES]).sum(0)
    denom = count.clamp_min(1).to(dtype)
    ergo = sum(terms[a][0] for a in ACTIVITIES) / denom
    ergo_raw = (sum(terms[a][1] for a in ACTIVITIES) / denom).clamp(0, 1)
    return ErgoResult(ergo, ergo_raw, {a: terms[a][0] for a in ACTIVITIES}, {a: terms[a][1] for a in ACTIVITIES},
                      possible, list(ids or []))  # fmt: skip


def score_layouts(layouts: Sequence[Layout], cfg: ErgoConfig = DEFAULT, *, batch_size: int = 2048,
                  device: torch.device | str | None = None) -> list[dict]:  # fmt: skip
    """Score layouts in batches; one record per layout (see :meth:`ErgoResult.records`)."""
    out: list[dict] = []
    with torch.no_grad():
        for start in range(0, len(layouts), batch_size):
            batch = to_batch(layouts[start : start + batch_size], device=device)
            out.extend(score(batch, cfg).records())
    return out
