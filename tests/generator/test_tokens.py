"""Tokens: the reference implementation's quantisation, the exact round trip of bin-aligned values,
the theta wrap rule, position/index ids, and augmentation that keeps every layout's ergonomics."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from conftest import L_SHAPE

from evalkit import ergonomics
from evalkit.generator import tokens as tk
from evalkit.layout import CATEGORIES, FloorPlan, Layout, Object

BOUNDS = tk.Bounds((-3.0, -2.5, 0.1, 0.05), (3.0, 2.5, 6.0, 5.0))


def _aligned(q: torch.Tensor) -> torch.Tensor:
    """Values that sit exactly on the given bins."""
    lo, span = BOUNDS.ranges()
    return lo + q.double() / 255 * span


def test_bin_aligned_values_round_trip_exactly():
    q = torch.randint(0, 256, (500, 5), generator=torch.Generator().manual_seed(0))
    vals = _aligned(q)
    assert torch.equal(tk.quantize(vals, BOUNDS), q)
    assert torch.allclose(tk.dequantize(tk.quantize(vals, BOUNDS), BOUNDS), vals, rtol=0, atol=1e-12)


def test_layout_round_trips_through_tokens_when_bin_aligned():
    lo, span = BOUNDS.ranges()

    def val(a, q):  # attribute a (0 theta .. 4 d) on bin q
        return float(lo[a] + q / 255 * span[a])

    plan = FloorPlan.rectangle(val(3, 200), val(4, 150))
    objs = (
        Object("door", val(1, 10), val(2, 30), val(3, 20), val(4, 5), val(0, 191)),
        Object("bed", val(1, 100), val(2, 140), val(3, 60), val(4, 80), val(0, 63)),
        Object("wardrobe_cabinet", val(1, 180), val(2, 200), val(3, 50), val(4, 15), val(0, 255)),
    )
    lay = Layout("r", "bedroom", plan, objs)
    toks = tk.encode_layout(lay, BOUNDS)
    assert toks.tolist()[:6] == [0, 127, 128, 128, 200, 150]  # room row: category 0, theta 0, centred
    assert toks.tolist()[6:12] == [CATEGORIES.index("door"), 191, 10, 30, 20, 5]
    assert toks[-1] == tk.STOP and len(toks) == 6 * 4 + 1
    back = tk.decode_layout(toks, BOUNDS, floor_plan=plan)
    assert [o.category for o in back.objects] == [o.category for o in objs]
    for a, b in zip(objs, back.objects, strict=True):
        assert (b.x, b.y, b.w, b.d, b.theta) == pytest.approx((a.x, a.y, a.w, a.d, a.theta), abs=1e-12)


@pytest.mark.parametrize(
    "theta,bin_",
    [
        (0.0, 127),
        (math.pi / 2, 191),
        (math.pi, 255),
        (-math.pi, 255),
        (-math.pi / 2, 63),
        (-math.pi + math.pi / 256, 255),
        (-math.pi + 2 * math.pi / 256, 0),
        (3 * math.pi / 2, 63),
    ],
)
def test_theta_wrap_rule_puts_axis_angles_on_exact_bins(theta, bin_):
    q = tk.quantize(torch.tensor([[theta, 0.0, 0.0, 1.0, 1.0]]), BOUNDS)
    assert int(q[0, 0]) == bin_


def test_values_outside_the_bounds_are_clipped():
    q = tk.quantize(torch.tensor([[0.0, -10.0, 10.0, 100.0, -1.0]]), BOUNDS)
    assert q[0, 1:].tolist() == [0, 255, 255, 0]


def test_position_and_index_ids_follow_the_reference():
    toks = torch.tensor([[0, 127, 128, 128, 200, 150, 3, 1, 2, 3, 4, 5, 256, 256]])
    assert tk.position_ids(toks).tolist() == [list(range(14))]
    assert tk.index_ids(toks).tolist() == [[0, 1, 2, 3, 4, 5, 0, 1, 2, 3, 4, 5, 126, 126]]


def test_rows_put_the_room_first_then_doors_then_windows():
    # stored window first: the reference's rows are sorted by category (door 1, window 2), so its
    # models only saw doors before windows; within a category the stored order stays
    lay = Layout(
        "r",
        "bedroom",
        FloorPlan.rectangle(4, 3, cx=1.0, cy=2.0),
        (
            Object("bed", 1.0, 2.5, 1.6, 2.0, 0.0),
            Object("window", 3.0, 2.0, 1.0, 0.1, math.pi / 2),
            Object("door", 1.0, 0.5, 0.9, 0.1, 0.0),
            Object("window", -1.0, 2.0, 1.2, 0.1, -math.pi / 2),
            Object("door", 2.0, 0.5, 0.8, 0.1, 0.0),
        ),
    )
    rows = tk.layout_rows(lay)
    assert [CATEGORIES[c] for c in rows.category] == ["room", "door", "door", "window", "window", "bed"]
    assert rows.n_fixed == 5
    assert rows.values[0].tolist() == [0.0, 0.0, 0.0, 4.0, 3.0]
    assert [v[3] for v in rows.values[1:5].tolist()] == pytest.approx([0.9, 0.8, 1.0, 1.2])  # stable in a category
    assert rows.values[5].tolist() == pytest.approx([0.0, 0.0, 0.5, 1.6, 2.0])  # centred at the room


def _rows_layout(rows: tk.Rows) -> Layout:
    objs = [
        Object(CATEGORIES[c], x, y, w, d, t)
        for c, (t, x, y, w, d) in zip(rows.category[1:], rows.values[1:], strict=True)
    ]
    return Layout("a", "bedroom", FloorPlan(tuple(map(tuple, rows.vertices))), tuple(objs))


def test_every_symmetry_keeps_the_ergonomic_scores_and_the_room_centred():
    lay = Layout(
        "l",
        "bedroom",
        L_SHAPE,
        (
            Object("door", 4.0, 0.8, 0.9, 0.1, math.pi / 2),
            Object("window", 1.0, 4.0, 1.2, 0.1, math.pi),
            Object("bed", 1.0, 1.0, 1.4, 2.0, -math.pi / 2),
            Object("wardrobe_cabinet", 0.3, 3.0, 1.2, 0.6, -math.pi / 2),
            Object("desk", 3.0, 1.7, 1.2, 0.6, math.pi),
            Object("chair", 3.0, 1.1, 0.5, 0.5, 0.0),
            Object("floor_lamp", 1.8, 3.6, 0.4, 0.4, 0.3),
            Object("television", 0.8, 0.3, 1.0, 0.1, 0.0),
        ),
    )
    base = ergonomics.score_layouts([lay])[0]
    rows = tk.layout_rows(lay)
    rng = np.random.default_rng(0)
    for v in range(8):
        aug = tk.augment(rows, v, rng.permutation(len(rows.category) - rows.n_fixed))
        got = ergonomics.score_layouts([_rows_layout(aug)])[0]
        for key in ("ergo", "ergo_raw", "E_access", "E_book", "E_tv", "E_work"):
            assert got[key] == pytest.approx(base[key], abs=1e-4), (v, key)
        assert aug.values[0, :3].tolist() == [0.0, 0.0, 0.0]
        assert FloorPlan(tuple(map(tuple, aug.vertices))).area == pytest.approx(L_SHAPE.area)
        assert list(aug.category[: rows.n_fixed]) == list(rows.category[: rows.n_fixed])
    # a quarter turn swaps the room's extents and turns the objects
    q = tk.augment(rows, 1)
    assert q.values[0, 3:].tolist() == [rows.values[0, 4], rows.values[0, 3]]
    assert q.values[3, 1:3].tolist() == pytest.approx([-rows.values[3, 2], rows.values[3, 1]])


def test_bounds_cover_every_augmentation_and_match_the_reference_pickles(tmp_path):
    lay = Layout("r", "bedroom", FloorPlan.rectangle(5, 3), (Object("bed", 1.0, -0.5, 1.6, 2.0, 0.0),))
    b = tk.Bounds.from_layouts([lay])
    assert b.lo[:2] == (-1.0, -1.0) and b.hi[:2] == (1.0, 1.0)
    assert (b.lo[2], b.hi[2]) == (1.6, 5.0) and (b.lo[3], b.hi[3]) == (2.0, 5.0)
    lo, hi = b.reference_dicts()
    assert sorted(lo) == list(range(31)) and lo[7].tolist() == pytest.approx([0, -1, -1, 1.6, 2.0, tk.THETA_MIN])
    for name, d in (("min", lo), ("max", hi)):
        with open(tmp_path / f"set_{name}values.pkl", "wb") as fh:
            pickle.dump(d, fh)
    back = tk.Bounds.from_reference_files(tmp_path / "set_minvalues.pkl", tmp_path / "set_maxvalues.pkl")
    assert back.lo == pytest.approx(b.lo) and back.hi == pytest.approx(b.hi)


def test_decoding_stops_at_the_stop_token_and_at_a_non_category():
    toks = torch.tensor([0, 127, 128, 128, 200, 150, 3, 1, 2, 3, 4, 5, 200, 1, 2, 3, 4, 5, 256])
    cat, q = tk.split_rows(toks)
    assert cat.tolist() == [0, 3] and q.shape == (2, 5)
    lay = tk.decode_layout(toks, BOUNDS)  # no floor plan: the room row's rectangle
    assert lay.floor_plan.is_rectangle and [o.category for o in lay.objects] == ["bed"]
