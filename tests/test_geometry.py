"""Geometry against shapely as an oracle, and hand-checked special cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

shapely = pytest.importorskip("shapely")
from shapely.geometry import Point, Polygon  # noqa: E402

from evalkit import geometry  # noqa: E402

L_VERTS = [(0, 0), (4, 0), (4, 2), (2, 2), (2, 4), (0, 4)]


def _boxes(rng: np.random.Generator, n: int) -> torch.Tensor:
    b = np.empty((n, 5))
    b[:, :2] = rng.uniform(-1, 1, (n, 2))
    b[:, 2:4] = rng.uniform(0.05, 2.0, (n, 2))
    b[:, 4] = rng.uniform(-math.pi, math.pi, n)
    return torch.tensor(b, dtype=torch.float64)


def _poly(box: torch.Tensor) -> Polygon:
    return Polygon(geometry.corners(box).numpy())


# shapely's overlay in floating point can lose a polygon whose edges nearly coincide with the
# other's (a box nested in a wider one with shared edges gave an empty intersection); snapping to
# a 1e-12 grid makes the oracle robust at an area error far below the tests' tolerances
GRID = 1e-12


def test_corners_face_and_order():
    c = geometry.corners(torch.tensor([1.0, 2.0, 2.0, 1.0, 0.0], dtype=torch.float64))
    assert c.tolist() == [[0.0, 1.5], [2.0, 1.5], [2.0, 2.5], [0.0, 2.5]]
    # at 90° the facing direction is -x: the front edge (corners 2, 3) is at x = cx - d/2
    c = geometry.corners(torch.tensor([0.0, 0.0, 2.0, 1.0, math.pi / 2], dtype=torch.float64))
    assert torch.allclose(c[2:, 0], torch.tensor([-0.5, -0.5], dtype=torch.float64))
    assert float(geometry.polygon_area(c)) == pytest.approx(2.0)  # counter-clockwise


def test_box_intersection_matches_shapely_on_random_rotated_boxes():
    rng = np.random.default_rng(0)
    a, b = _boxes(rng, 3000), _boxes(rng, 3000)
    got = geometry.box_intersection_area(a, b).numpy()
    ref = np.array([_poly(a[i]).intersection(_poly(b[i]), grid_size=GRID).area for i in range(len(a))])
    assert np.abs(got - ref).max() < 1e-6


def test_box_intersection_exact_at_touching_and_coincident_edges():
    rng = np.random.default_rng(1)
    a = _boxes(rng, 1000)
    a[:, 4] = torch.tensor(rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2], 1000))
    b = a.clone()
    b[:500, 0] += (a[:500, 2] + b[:500, 2]) / 2  # side by side along x for theta=0 ...
    b[500:750, 2] *= 0.5  # nested, sharing an edge line
    got = geometry.box_intersection_area(a, b).numpy()
    ref = np.array([_poly(a[i]).intersection(_poly(b[i]), grid_size=GRID).area for i in range(1000)])
    assert np.abs(got - ref).max() < 1e-6
    same = geometry.box_intersection_area(a, a)
    assert torch.allclose(same, a[:, 2] * a[:, 3], atol=1e-9)


def test_known_values():
    unit = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    shifted = torch.tensor([0.5, 0.5, 1.0, 1.0, 0.0], dtype=torch.float64)
    assert float(geometry.box_intersection_area(unit, shifted)) == pytest.approx(0.25)
    rotated = torch.tensor([0.0, 0.0, 1.0, 1.0, math.pi / 4], dtype=torch.float64)
    # a unit square and the same square turned 45°: a regular octagon of area 2(√2 - 1)
    assert float(geometry.box_intersection_area(unit, rotated)) == pytest.approx(2 * (math.sqrt(2) - 1))
    zero = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.3], dtype=torch.float64)
    assert float(geometry.box_intersection_area(unit, zero)) == 0.0


def test_outside_area_of_l_shaped_room_matches_shapely():
    rng = np.random.default_rng(2)
    boxes = _boxes(rng, 3000)
    boxes[:, :2] = torch.tensor(rng.uniform(-0.5, 4.5, (3000, 2)))
    verts = torch.tensor([L_VERTS], dtype=torch.float64)
    got = geometry.box_outside_area(boxes[None], verts)[0].numpy()
    room = Polygon(L_VERTS)
    ref = np.array([_poly(boxes[i]).difference(room, grid_size=GRID).area for i in range(len(boxes))])
    assert np.abs(got - ref).max() < 1e-6
    # the box [1.5, 2.5]² around the notch's corner: a quarter lies in the cut-away part
    box = torch.tensor([[[2.0, 2.0, 1.0, 1.0, 0.0]]], dtype=torch.float64)
    assert float(geometry.box_outside_area(box, verts)) == pytest.approx(0.25)


def test_padded_polygons_give_the_same_areas():
    verts = torch.tensor([L_VERTS + [L_VERTS[-1]] * 3], dtype=torch.float64)
    box = torch.tensor([[[2.5, 2.5, 1.0, 1.0, 0.3]]], dtype=torch.float64)
    ref = geometry.box_outside_area(box, torch.tensor([L_VERTS], dtype=torch.float64))
    assert torch.allclose(geometry.box_outside_area(box, verts), ref)


def test_point_in_polygon_matches_shapely():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.5, 4.5, (4000, 2))
    got = geometry.points_in_polygon(torch.tensor(pts)[None], torch.tensor([L_VERTS], dtype=torch.float64))[0]
    room = Polygon(L_VERTS)
    ref = np.array([room.contains(Point(p)) for p in pts])
    assert (got.numpy() == ref).all()


finite = st.floats(-3, 3, allow_nan=False)
size = st.floats(0.0, 3, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
box_st = st.tuples(finite, finite, size, size, angle)


@settings(max_examples=400, deadline=None)
@given(box_st, box_st)
# a box nested in a wider one along shared edges: shapely's unsnapped overlay said 0 here
@example((0.0, -2.00001, 1.2782940057005199, 1.2782940057005199, -2.00001),
         (0.0, -2.00001, 1.9408178894212593, 1.2782940057005199, -2.00001))
def test_box_intersection_property(a, b):
    ta = torch.tensor(a, dtype=torch.float64)
    tb = torch.tensor(b, dtype=torch.float64)
    got = float(geometry.box_intersection_area(ta, tb))
    pa, pb = _poly(ta), _poly(tb)
    ref = pa.intersection(pb, grid_size=GRID).area if pa.is_valid and pb.is_valid else 0.0
    assert got == pytest.approx(ref, abs=1e-6)
    assert got == pytest.approx(float(geometry.box_intersection_area(tb, ta)), abs=1e-9)


# L-shaped rooms with random proportions and a random notch corner
@st.composite
def l_rooms(draw):
    w, h = draw(st.floats(2.5, 6)), draw(st.floats(2.5, 6))
    cw, ch = draw(st.floats(0.5, w - 1.2)), draw(st.floats(0.5, h - 1.2))
    v = [(0, 0), (w, 0), (w, h - ch), (w - cw, h - ch), (w - cw, h), (0, h)]
    turns = draw(st.integers(0, 3))
    for _ in range(turns):  # rotate the shape by 90° so the notch moves to another corner
        v = [(-y, x) for x, y in v]
    return v


@settings(max_examples=300, deadline=None)
@given(l_rooms(), st.tuples(st.floats(-6, 6), st.floats(-6, 6), size, size, angle))
def test_outside_area_property(verts, box):
    tb = torch.tensor(box, dtype=torch.float64)
    got = float(geometry.box_outside_area(tb[None, None], torch.tensor([verts], dtype=torch.float64)))
    ref = _poly(tb).difference(Polygon(verts), grid_size=GRID).area if _poly(tb).is_valid else 0.0
    assert got == pytest.approx(ref, abs=1e-6)


def test_gradients_of_areas():
    a = torch.tensor([[0.1, 0.2, 1.0, 0.8, 0.3]], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([[0.5, 0.1, 0.9, 1.2, -0.4]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: geometry.box_intersection_area(x, b), (a,))
    verts = torch.tensor([L_VERTS], dtype=torch.float64)
    c = torch.tensor([[[2.3, 2.4, 1.1, 0.7, 0.2]]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: geometry.box_outside_area(x, verts), (c,))


def test_gradients_finite_at_degenerate_input():
    a = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    b = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    geometry.box_intersection_area(a, b).sum().backward()
    assert torch.isfinite(a.grad).all()


# ---------------------------------------------------------------------------------------------------
# Fast paths: without gradients, axis-aligned boxes skip clipping. They must give the clipped values.

QUARTER_TURNS = [0.0, math.pi / 2, math.pi, -math.pi / 2, float(np.float32(math.pi / 2))]


def _aligned_boxes(rng: np.random.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    b = np.empty((n, 5))
    b[:, :2] = rng.uniform(lo, hi, (n, 2))
    b[:, 2:4] = rng.uniform(0.0, 2.0, (n, 2))
    b[: n // 20, 2] = 0.0  # some zero-width boxes
    b[:, 4] = rng.choice(QUARTER_TURNS, n)
    return torch.tensor(b, dtype=torch.float64)


def _clipped_inside(boxes: torch.Tensor, verts: torch.Tensor) -> torch.Tensor:
    """The clipping path, forced by asking for gradients."""
    with torch.enable_grad():
        x = boxes.clone().requires_grad_(True)
        return geometry.box_polygon_intersection_area(x, verts).detach()


@pytest.mark.parametrize("verts", [L_VERTS, [(0, 0), (3, 0), (3, 2.5), (0, 2.5)],
                                   [(-y, x) for x, y in L_VERTS]])  # fmt: skip
def test_strip_formula_matches_shapely_and_clipping(verts):
    rng = np.random.default_rng(7)
    boxes = _aligned_boxes(rng, 2000, -1.0, 5.0)
    if min(x for x, _ in verts) < 0:  # the turned L lies at x in [-4, 0]
        boxes[:, 0] -= 4.0
    tv = torch.tensor([verts], dtype=torch.float64)
    with torch.no_grad():
        got = geometry.box_polygon_intersection_area(boxes[None], tv)[0]
    room = Polygon(verts)
    ref = np.array([_poly(b).intersection(room, grid_size=GRID).area if _poly(b).is_valid else 0.0 for b in boxes])
    # float32's π/2 turns a box by 4e-8 rad from the axes: the areas differ by that much
    assert np.abs(got.numpy() - ref).max() < 1e-7
    assert torch.allclose(got, _clipped_inside(boxes[None], tv)[0], atol=1e-7)


def test_mask_selects_boxes_and_zeroes_the_rest():
    rng = np.random.default_rng(8)
    boxes = torch.cat([_aligned_boxes(rng, 30, -1, 5), _boxes(rng, 30) + torch.tensor([2.0, 2.0, 0, 0, 0])])
    boxes = boxes.reshape(3, 20, 5)
    verts = torch.tensor([L_VERTS] * 3, dtype=torch.float64)
    mask = torch.tensor(rng.random((3, 20)) < 0.5)
    full = geometry.box_polygon_intersection_area(boxes, verts)
    part = geometry.box_polygon_intersection_area(boxes, verts, mask)
    assert torch.equal(part, torch.where(mask, full, torch.zeros_like(full)))
    assert torch.equal(geometry.box_outside_area(boxes, verts, mask)[~mask], torch.zeros(int((~mask).sum()),
                       dtype=torch.float64))  # fmt: skip


def test_aligned_pairs_match_clipping():
    from evalkit.ergonomics import pairwise_overlap

    rng = np.random.default_rng(9)
    a = torch.cat([_aligned_boxes(rng, 300, 0, 2), _boxes(rng, 100)]).reshape(40, 10, 5)
    b = torch.cat([_aligned_boxes(rng, 300, 0, 2), _boxes(rng, 100)]).reshape(40, 10, 5)
    mask = torch.tensor(rng.random((40, 10, 10)) < 0.7)
    with torch.no_grad():
        fast = pairwise_overlap(a.unsqueeze(2), b.unsqueeze(1), mask)
    with torch.enable_grad():
        slow = pairwise_overlap(a.unsqueeze(2).requires_grad_(True), b.unsqueeze(1), mask).detach()
    assert torch.allclose(fast, slow, atol=1e-7)
    assert (fast[~mask] == 0).all() and (fast[mask] > 0).any()
