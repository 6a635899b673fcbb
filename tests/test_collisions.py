"""The intersection rule: offending pairs, exempt pairs, the 20 % threshold, inside fractions."""

from __future__ import annotations

import pytest
from conftest import FACE_UP, L_SHAPE, batch64, room

from evalkit import collisions
from evalkit.layout import Object


def test_overlap_above_threshold_is_reported_with_the_pair():
    # two dressers 1 x 0.5 offset by 0.5 along x: they share half their area
    a = Object("dresser", 0, 0, 1.0, 0.5, FACE_UP)
    b = Object("dresser", 0.5, 0, 1.0, 0.5, FACE_UP)
    rep = collisions.check(batch64(room(Object("door", 3, 0, 0.9, 0.1, 0.0), a, b)))
    assert rep.offending(0) == [(1, 2, pytest.approx(0.5))]
    assert rep.count.tolist() == [1]


def test_ratio_is_relative_to_the_smaller_footprint():
    big = Object("wardrobe_cabinet", 0, 0, 2.0, 0.6, FACE_UP)
    small = Object("side_table", 0.9, 0, 0.4, 0.4, FACE_UP)  # x in [0.7, 1.1]: 0.3 of 0.4 inside
    rep = collisions.check(batch64(room(big, small)))
    assert rep.offending(0) == [(0, 1, pytest.approx(0.75))]


@pytest.mark.parametrize("shift,collides", [(0.81, False), (0.79, True)])
def test_threshold_is_twenty_percent(shift, collides):
    a = Object("dresser", 0, 0, 1.0, 1.0, FACE_UP)
    b = Object("dresser", shift, 0, 1.0, 1.0, FACE_UP)  # overlap = 1 - shift
    rep = collisions.check(batch64(room(a, b)))
    assert bool(rep.colliding()[0]) is collides


@pytest.mark.parametrize(
    "a,b",
    [
        ("television", "tv_stand"),  # supporter / supported
        ("indoor_lamp", "side_table"),
        ("computer", "desk"),
        ("chair", "desk"),  # seating / work surface
        ("armchair", "coffee_table"),
        ("shaped_sofa", "table"),
        ("chandelier", "bed"),  # chandelier / anything
        ("chandelier", "wardrobe_cabinet"),
    ],
)
def test_exempt_pairs(a, b):
    assert collisions.is_exempt(a, b) and collisions.is_exempt(b, a)
    rep = collisions.check(batch64(room(Object(a, 0, 0, 0.8, 0.8, 0.0), Object(b, 0, 0, 1.0, 1.0, 0.0))))
    assert rep.count.tolist() == [0]


def test_non_exempt_pairs_collide():
    for a, b in [("bed", "wardrobe_cabinet"), ("television", "bed"), ("chair", "chair"), ("desk", "table")]:
        assert not collisions.is_exempt(a, b)
        rep = collisions.check(batch64(room(Object(a, 0, 0, 0.8, 0.8, 0.0), Object(b, 0, 0, 1.0, 1.0, 0.0))))
        assert rep.count.tolist() == [1], (a, b)


def test_doors_and_windows_are_not_furniture():
    door = Object("door", 0, 0, 0.9, 0.1, 0.0)
    window = Object("window", 0, 0, 1.2, 0.1, 0.0)
    wardrobe = Object("wardrobe_cabinet", 0, 0, 1.0, 0.6, 0.0)
    rep = collisions.check(batch64(room(door, window, wardrobe)))
    assert rep.count.tolist() == [0]
    assert rep.furniture[0].tolist() == [False, False, True]


def test_inside_fraction_in_an_l_shaped_room():
    # the notch is x, y in (2, 4); a 1 x 1 box centred on the notch corner is 3/4 inside
    corner = Object("dresser", 2.0, 2.0, 1.0, 1.0, FACE_UP)
    inside = Object("dresser", 1.0, 1.0, 1.0, 1.0, FACE_UP)
    in_notch = Object("dresser", 3.0, 3.0, 1.0, 1.0, FACE_UP)
    rep = collisions.check(batch64(room(corner, inside, in_notch, plan=L_SHAPE)))
    assert rep.inside[0].tolist() == pytest.approx([0.75, 1.0, 0.0])
    assert float(rep.min_inside[0]) == 0.0
    assert rep.outside()[0].tolist() == [True, False, True]


def test_batched_reports_keep_layouts_apart():
    a = Object("dresser", 0, 0, 1.0, 0.5, FACE_UP)
    clean = room(a, id="clean")
    bad = room(a, Object("dresser", 0.2, 0, 1.0, 0.5, FACE_UP), id="bad")
    rep = collisions.check(batch64(clean, bad, clean))
    assert rep.count.tolist() == [0, 1, 0]
    assert rep.pairs.tolist() == [[1, 0, 1]]
    assert rep.offending(0) == [] and rep.offending(1)[0][:2] == (0, 1)


def test_worst_pair_of_each_layout_is_the_first_largest_of_its_offending_pairs():
    from evalkit.datasets import synthetic
    from evalkit.layout import to_batch

    lays = synthetic.generate("bedroom", 300, split="val", seed=5)
    # two equal dressers on one spot: a tie, which goes to the first pair
    lays.append(room(*(Object("dresser", 0, 0, 1.0, 0.5, FACE_UP) for _ in range(3)), id="tie"))
    rep = collisions.check(to_batch(lays))
    worst = rep.worst()
    colliding = [b for b, n in enumerate(rep.count.tolist()) if n]
    assert len(colliding) > 30 and sorted(worst) == colliding
    for b in colliding:
        off = rep.offending(b)
        assert worst[b] == max(off, key=lambda t: t[2])
    assert worst[len(lays) - 1][:2] == (0, 1)
    assert collisions.check(to_batch([room(id="empty")])).worst() == {}
