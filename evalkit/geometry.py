"""Batched, differentiable plane geometry on footprints: corners, exact areas of rotated-rectangle
intersections, the part of a rectangle outside a (possibly non-convex) floor plan, and point in
polygon.

Shapes are given in the docstrings; leading dimensions ``...`` broadcast. Every function works in
the dtype of its input (float32 for scoring, float64 for gradient checks) and keeps gradients
finite at degenerate input (zero-size boxes, coincident boxes, touching edges).

Intersections are computed by Sutherland–Hodgman clipping with a fixed vertex budget, so a batch of
any size is a handful of tensor operations; a non-convex floor plan is handled as the signed fan of
triangles ``(v0, v_i, v_i+1)``, whose signed intersection areas sum to the exact area.
"""

from __future__ import annotations

import torch

# A vertex lies inside a clipping half-plane when its signed distance is >= -EPS_INSIDE (metres
# times edge length). Zero keeps the clip exact; the value is here so it is documented in one place.
EPS_INSIDE = 0.0


def corners(boxes: torch.Tensor) -> torch.Tensor:
    """Footprint corners, counter-clockwise.

    boxes : (..., 5) float, ``x, y, w, d, theta``
    returns : (..., 4, 2) float — rear-right, front-right... in the order
        ``c - s·w/2 - u·d/2``, ``c + s·w/2 - u·d/2``, ``c + s·w/2 + u·d/2``, ``c - s·w/2 + u·d/2``
        with ``s = (cos θ, sin θ)`` (lateral) and ``u = (-sin θ, cos θ)`` (facing).
    """
    x, y, w, d, t = boxes.unbind(-1)
    c, s = torch.cos(t), torch.sin(t)
    hw, hd = w / 2, d / 2
    # lateral s = (c, s); facing u = (-s, c)
    sx, sy = c * hw, s * hw
    ux, uy = -s * hd, c * hd
    px = torch.stack([x - sx - ux, x + sx - ux, x + sx + ux, x - sx + ux], dim=-1)
    py = torch.stack([y - sy - uy, y + sy - uy, y + sy + uy, y - sy + uy], dim=-1)
    return torch.stack([px, py], dim=-1)


def polygon_area(poly: torch.Tensor) -> torch.Tensor:
    """Signed shoelace area, positive for counter-clockwise.

    poly : (..., M, 2) float (repeated vertices allowed) — returns (...,)
    """
    x, y = poly[..., 0], poly[..., 1]
    xn, yn = torch.roll(x, -1, dims=-1), torch.roll(y, -1, dims=-1)
    return 0.5 * (x * yn - xn * y).sum(-1)


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 5) -> (...,): ``w · d``."""
    return boxes[..., 2] * boxes[..., 3]


def _compact(cand: torch.Tensor, valid: torch.Tensor, size: int) -> torch.Tensor:
    """Move valid vertices to the front (order kept), keep ``size`` slots, fill the rest with the
    first vertex so the polygon closes through zero-length edges.

    cand : (P, K, 2), valid : (P, K) bool -> (P, size, 2)
    """
    P = cand.shape[0]
    # each valid vertex goes to its rank among the valid ones; the rest to a spare slot that is cut off
    rank = valid.cumsum(1) - 1
    slot = torch.where(valid, rank, torch.full_like(rank, size)).clamp(max=size)
    out = cand.new_zeros(P, size + 1, 2).scatter(1, slot.unsqueeze(-1).expand(-1, -1, 2), cand)[:, :size]
    count = valid.sum(1, keepdim=True)
    keep = (torch.arange(size, device=cand.device).unsqueeze(0) < count).unsqueeze(-1)
    return torch.where(keep, out, out[:, :1])


def clip_area(subject: torch.Tensor, clip: torch.Tensor, extra: int = 2) -> torch.Tensor:
    """Area of ``subject ∩ clip`` for a convex ``clip`` polygon.

    subject : (P, M, 2) counter-clockwise polygon (convex for an exact vertex budget)
    clip : (P, K, 2) counter-clockwise convex polygon
    extra : slots added per clipping step beyond ``M + 1`` (room for near-collinear vertices)
    returns : (P,) non-negative area

    Each clipping step keeps the vertices on the inner side of one clip edge and the crossings of
    the subject's edges with that edge's line.
    """
    poly = subject
    K = clip.shape[1]
    for k in range(K):
        a = clip[:, k]  # (P, 2)
        e = clip[:, (k + 1) % K] - a  # (P, 2)
        rel = poly - a.unsqueeze(1)  # (P, M, 2)
        s = e[:, None, 0] * rel[..., 1] - e[:, None, 1] * rel[..., 0]  # (P, M) left of edge > 0
        inside = s >= -EPS_INSIDE
        nxt = torch.roll(poly, -1, dims=1)
        s_n = torch.roll(s, -1, dims=1)
        crossing = inside != torch.roll(inside, -1, dims=1)
        denom = torch.where(crossing, s - s_n, torch.ones_like(s))
        t = torch.where(crossing, s / denom, torch.zeros_like(s)).clamp(0, 1)
        inter = poly + t.unsqueeze(-1) * (nxt - poly)
        M = poly.shape[1]
        cand = torch.stack([poly, inter], dim=2).reshape(poly.shape[0], 2 * M, 2)
        valid = torch.stack([inside, crossing], dim=2).reshape(poly.shape[0], 2 * M)
        poly = _compact(cand, valid, min(2 * M, M + 1 + extra))
    return polygon_area(poly).clamp_min(0)


def box_intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact area of the intersection of two rotated rectangles.

    a, b : (..., 5) ``x, y, w, d, theta`` (broadcast) — returns (...,)
    """
    a, b = torch.broadcast_tensors(a, b)
    shape = a.shape[:-1]
    ca = corners(a.reshape(-1, 5))
    cb = corners(b.reshape(-1, 5))
    if ca.shape[0] == 0:
        return a.new_zeros(shape)
    # Clipping by a point-sized box (all edges zero) would keep everything; the intersection can
    # never exceed the smaller area, so the bound is exact and settles that case.
    smaller = torch.minimum(box_area(a), box_area(b)).reshape(-1)
    return torch.minimum(clip_area(ca, cb), smaller).reshape(shape)


# A box is axis-aligned when |sin θ cos θ| is below this: θ a multiple of π/2 up to rounding (the
# float32 value of π/2 gives 4e-8).
ALIGNED_TOL = 1e-6


def aabb_if_aligned(boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each box's axis-aligned extent and whether the box is axis-aligned (so the extent is its
    footprint, exactly up to rounding).

    boxes : (..., 5) — returns lo (..., 2), hi (..., 2), aligned (...,) bool
    """
    c, s = torch.cos(boxes[..., 4]), torch.sin(boxes[..., 4])
    aligned = (c * s).abs() < ALIGNED_TOL
    turned = (s.abs() > c.abs()).unsqueeze(-1)  # a quarter turn swaps width and depth
    wd = boxes[..., 2:4]
    half = torch.where(turned, wd.flip(-1), wd) / 2
    return boxes[..., :2] - half, boxes[..., :2] + half, aligned


def boxes_may_overlap(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Separating-axis test: False where the boxes' interiors are certainly apart (touching counts
    as apart). a, b : (..., 5) -> (...,) bool."""
    ca, cb = corners(a), corners(b)  # (..., 4, 2)
    ok = torch.ones(a.shape[:-1], dtype=torch.bool, device=a.device)
    for box in (a, b):
        t = box[..., 4]
        for axis in (torch.stack([torch.cos(t), torch.sin(t)], -1), torch.stack([-torch.sin(t), torch.cos(t)], -1)):
            pa = (ca * axis.unsqueeze(-2)).sum(-1)  # (..., 4)
            pb = (cb * axis.unsqueeze(-2)).sum(-1)
            ok &= (pa.max(-1).values > pb.min(-1).values + eps) & (pb.max(-1).values > pa.min(-1).values + eps)
    return ok


def fan_triangles(vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed fan ``(v0, v_i, v_i+1)`` of a simple polygon, each triangle made counter-clockwise.

    vertices : (B, V, 2) counter-clockwise (padding by repeating the last vertex is fine)
    returns : triangles (B, V-2, 3, 2), sign (B, V-2) in {-1, 0, +1};
        ``sum_i sign_i · area(X ∩ tri_i) = area(X ∩ polygon)`` for any X.
    """
    v0 = vertices[:, :1].expand(-1, vertices.shape[1] - 2, -1)
    vi, vj = vertices[:, 1:-1], vertices[:, 2:]
    orient = polygon_area(torch.stack([v0, vi, vj], dim=2))
    sign = torch.sign(orient).detach()
    pos = (sign >= 0).unsqueeze(-1)
    tri = torch.stack([v0, torch.where(pos, vi, vj), torch.where(pos, vj, vi)], dim=2)
    return tri, sign


def segments_cross_boxes(a: torch.Tensor, b: torch.Tensor, boxes: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Whether segments ``ab`` pass through the interior of boxes (touching the boundary does not count).

    a, b : (..., 2) segment ends — boxes : (..., 5) — returns (...,) bool (broadcast)
    """
    c, s = torch.cos(boxes[..., 4]), torch.sin(boxes[..., 4])
    hw, hd = boxes[..., 2] / 2 - eps, boxes[..., 3] / 2 - eps

    def local(p):  # into the box frame: lateral (cos, sin), facing (-sin, cos)
        dx, dy = p[..., 0] - boxes[..., 0], p[..., 1] - boxes[..., 1]
        return dx * c + dy * s, -dx * s + dy * c

    ax, ay = local(a)
    bx, by = local(b)
    t0 = torch.zeros_like(ax)
    t1 = torch.ones_like(ax)
    ok = (hw > 0) & (hd > 0)
    for p0, dp, h in ((ax, bx - ax, hw), (ay, by - ay, hd)):
        for sign in (1.0, -1.0):  # slab sign·(p0 + t·dp) < h (Liang–Barsky)
            num = h - sign * p0
            den = sign * dp
            parallel = den.abs() < 1e-15
            ok = ok & ~(parallel & (num <= 0))
            safe = torch.where(parallel, torch.ones_like(den), den)
            t = num / safe
            t1 = torch.where(~parallel & (den > 0), torch.minimum(t1, t), t1)
            t0 = torch.where(~parallel & (den < 0), torch.maximum(t0, t), t0)
    return ok & (t0 < t1)


def _convex(vertices: torch.Tensor) -> torch.Tensor:
    """(B, V, 2) counter-clockwise polygons -> (B,) bool: no vertex turns clockwise (repeated
    vertices of padding turn neither way)."""
    e = torch.roll(vertices, -1, dims=1) - vertices  # (B, V, 2)
    en = torch.roll(e, -1, dims=1)
    turn = e[..., 0] * en[..., 1] - e[..., 1] * en[..., 0]
    return (turn >= 0).all(-1)


def _fan_clip_area(corners_: torch.Tensor, tri: torch.Tensor, sign: torch.Tensor) -> torch.Tensor:
    """Area of quads inside their signed triangle fans, clipping each quad only against the
    triangles whose bounding boxes meet its own (the others contribute exactly 0).

    corners_ : (P, 4, 2) — tri : (P, T, 3, 2) — sign : (P, T) — returns (P,)
    """
    with torch.no_grad():
        lo, hi = corners_.amin(1, keepdim=True), corners_.amax(1, keepdim=True)  # (P, 1, 2)
        meet = ((tri.amin(2) < hi) & (tri.amax(2) > lo)).all(-1) & (sign != 0)  # (P, T)
        ip, it = meet.nonzero(as_tuple=True)
    part = clip_area(corners_[ip], tri[ip, it]) * sign[ip, it]
    return corners_.new_zeros(corners_.shape[0]).index_add(0, ip, part)


def _rectilinear(vertices: torch.Tensor) -> torch.Tensor:
    """(B, V, 2) -> (B,) bool: every edge is exactly horizontal or vertical."""
    e = torch.roll(vertices, -1, dims=1) - vertices
    return ((e[..., 0] == 0) | (e[..., 1] == 0)).all(-1)


def _strip_area(lo: torch.Tensor, hi: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Area of axis-aligned rectangles ``[lo, hi]`` inside their rectilinear polygon.

    lo, hi : (B, N, 2) — vertices : (B, V, 2) counter-clockwise, every edge horizontal or
    vertical — returns (B, N)

    Over the rectangle's columns, a counter-clockwise boundary runs left to right along the bottom
    of each stretch of the polygon and right to left along its top, so ``-∮ f(y) dx`` with
    ``f(y) = clamp(y, y0, y1) - y0``, the boundary cut to the rectangle's columns, is the part of
    every stretch inside the rectangle: the area, exactly. Vertical edges have ``dx = 0``, so only
    horizontal ones count.
    """
    xa, ya = vertices[:, None, :, 0], vertices[:, None, :, 1]  # (B, 1, V)
    xb, yb = torch.roll(xa, -1, dims=-1), torch.roll(ya, -1, dims=-1)
    x0, y0 = lo[..., 0:1], lo[..., 1:2]  # (B, N, 1)
    x1, y1 = hi[..., 0:1], hi[..., 1:2]
    dx = torch.clamp(xb, x0, x1) - torch.clamp(xa, x0, x1)  # (B, N, V)
    f = torch.clamp(ya, y0, y1) - y0
    area = -(torch.where(ya == yb, f * dx, torch.zeros_like(dx))).sum(-1)
    full = (x1 - x0).squeeze(-1) * (y1 - y0).squeeze(-1)
    return torch.minimum(area.clamp_min(0), full)


def box_polygon_intersection_area(boxes: torch.Tensor, vertices: torch.Tensor,
                                  mask: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """Area of each box inside its polygon.

    boxes : (B, N, 5) — vertices : (B, V, 2) counter-clockwise simple polygon — mask : (B, N) bool,
    the boxes wanted (default: all) — returns (B, N), 0 where ``mask`` is False

    Without gradients, an axis-aligned box in a rectilinear polygon takes the exact strip formula
    (:func:`_strip_area`). Of the others, a box that no polygon edge passes through lies wholly
    inside or wholly outside (decided by its centre); only boxes the boundary crosses are clipped:
    against the polygon itself where it is convex, else against the triangles of its fan that
    the box's bounding box meets.
    """
    B, N = boxes.shape[:2]
    if B * N == 0:
        return box_area(boxes)
    wanted = torch.ones(B, N, dtype=torch.bool, device=boxes.device) if mask is None else mask
    out = boxes.new_zeros(B, N)
    if not (torch.is_grad_enabled() and (boxes.requires_grad or vertices.requires_grad)):
        lo, hi, aligned = aabb_if_aligned(boxes)
        fast = wanted & aligned & _rectilinear(vertices).unsqueeze(1)
        if fast.any():
            out = torch.where(fast, _strip_area(lo, hi, vertices), out)
            wanted = wanted & ~fast
    if not wanted.any():
        return out
    return out + _clipped_area(boxes, vertices, wanted)


def _clipped_area(boxes: torch.Tensor, vertices: torch.Tensor, wanted: torch.Tensor) -> torch.Tensor:
    """:func:`box_polygon_intersection_area` of the boxes of ``wanted`` by clipping; 0 elsewhere."""
    B, N = boxes.shape[:2]
    area = box_area(boxes)
    with torch.no_grad():
        ib, inn = wanted.nonzero(as_tuple=True)
        sel = boxes[ib, inn]  # (Q, 5)
        a = vertices[ib]  # (Q, V, 2)
        crossed = segments_cross_boxes(a, torch.roll(a, -1, dims=1), sel.unsqueeze(1)).any(-1)  # (Q,)
        # no edge through the interior: the interior is all inside or all outside, as its centre is
        centre_in = points_in_polygon(sel[:, None, :2], a)[:, 0]
        whole = torch.zeros(B, N, dtype=torch.bool, device=boxes.device)
        whole[ib, inn] = centre_in & ~crossed
    out = torch.where(whole, area, torch.zeros_like(area))
    ib, inn = ib[crossed], inn[crossed]
    if ib.numel() == 0:
        return out
    cb = corners(boxes[ib, inn])  # (P, 4, 2), differentiable
    exact = cb.new_zeros(ib.shape[0])
    convex = _convex(vertices)[ib]
    if convex.any():
        exact = exact.index_put((convex.nonzero(as_tuple=True)[0],), clip_area(cb[convex], vertices[ib[convex]]))
    if not convex.all():
        tri, sign = fan_triangles(vertices)  # (B, T, 3, 2), (B, T)
        rest = ~convex
        fan = _fan_clip_area(cb[rest], tri[ib[rest]], sign[ib[rest]]).clamp_min(0)
        exact = exact.index_put((rest.nonzero(as_tuple=True)[0],), fan)
    return out.index_put((ib, inn), exact)


def box_outside_area(boxes: torch.Tensor, vertices: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Area of each box outside its polygon: (B, N, 5), (B, V, 2) -> (B, N); 0 where ``mask``
    (B, N) is False."""
    inside = box_polygon_intersection_area(boxes, vertices, mask)
    outside = (box_area(boxes) - inside).clamp_min(0)
    return outside if mask is None else torch.where(mask, outside, torch.zeros_like(outside))


def points_in_polygon(points: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Even-odd test of points against their polygon (points on the boundary may go either way).

    points : (B, P, 2) — vertices : (B, V, 2) — returns (B, P) bool
    """
    px, py = points[..., 0].unsqueeze(-1), points[..., 1].unsqueeze(-1)  # (B, P, 1)
    ax, ay = vertices[..., 0].unsqueeze(1), vertices[..., 1].unsqueeze(1)  # (B, 1, V)
    bx, by = torch.roll(ax, -1, dims=-1), torch.roll(ay, -1, dims=-1)
    straddles = (ay > py) != (by > py)
    dy = torch.where(straddles, by - ay, torch.ones_like(by - ay))
    x_cross = ax + (py - ay) * (bx - ax) / dy
    hits = straddles & (px < x_cross)
    return (hits.sum(-1) % 2) == 1


def segment_point_distance(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance of points to segments ``ab`` (broadcast): (..., 2) x3 -> (...,)."""
    ab = b - a
    t = ((points - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)
    q = a + t.clamp(0, 1).unsqueeze(-1) * ab
    return torch.sqrt(((points - q) ** 2).sum(-1) + 1e-18)
