"""Navigability, opening clearance and out-of-bounds on rooms worked out by hand."""

from __future__ import annotations

import math

import pytest

from evalkit.layout import FloorPlan, Layout, Object
from evalkit.metrics import plausibility

FACE_UP = 0.0  # a door in the wall y = -2 facing into the room
DOOR = Object("door", 0.0, -2.0, 0.9, 0.1, FACE_UP)


def room(*objects: Object, id: str = "room") -> Layout:
    return Layout(id, "bedroom", FloorPlan.rectangle(4, 4), (DOOR, *objects))


FINE = plausibility.PlausibilityConfig(cell=0.05)  # the hand-worked values to a few per cent


def evaluate(*layouts: Layout, cfg: plausibility.PlausibilityConfig = FINE) -> dict:
    return plausibility.evaluate(list(layouts), cfg)


def test_empty_room_is_fully_navigable_and_clear():
    v = evaluate(room())
    assert v["navigability"][0] == 1.0
    assert v["access_reachable"][0] == 1.0
    assert v["door_blocked"][0] == 0.0 and v["opening_clearance"][0] == 0.0
    assert v["out_of_bounds"][0] == 0.0
    assert math.isnan(v["window_blocked"][0])


def test_door_walled_in_by_a_wardrobe_has_navigability_zero():
    wardrobe = Object("wardrobe_cabinet", 0.0, -1.7, 1.6, 0.6, FACE_UP)  # against the wall, over the door
    bed = Object("bed", 0.0, 1.0, 1.6, 2.0, FACE_UP)
    v = evaluate(room(wardrobe, bed))
    assert v["navigability"][0] == 0.0
    assert v["access_reachable"][0] == 0.0
    assert v["door_blocked"][0] > 0.5


def test_a_bed_across_half_the_door_swing_blocks_half_of_it():
    # the swing (two quarter discs of radius 0.9, one per jamb) is symmetric about x = 0; the bed
    # covers x < 0 from the wall to y = 0, so exactly the left half of it
    bed = Object("bed", -1.0, -1.0, 2.0, 2.0, FACE_UP)
    v = evaluate(room(bed))
    assert v["door_blocked"][0] == pytest.approx(0.5, abs=0.03)
    assert v["opening_clearance"][0] == pytest.approx(0.5, abs=0.03)
    assert v["navigability"][0] == 1.0  # the rest of the floor is one piece with the doorway
    coarse = evaluate(room(bed), cfg=plausibility.PlausibilityConfig())  # the default 0.1 m raster
    assert coarse["door_blocked"][0] == pytest.approx(0.5, abs=0.08)


def test_a_window_with_a_wardrobe_in_front_and_a_clear_door():
    window = Object("window", -2.0, 0.0, 1.0, 0.1, -math.pi / 2)  # in the wall x = -2
    # the front runs from the window's inner face (x = -1.95) 0.5 m into the room; the wardrobe,
    # against the wall, reaches x = -1.70: half of it
    wardrobe = Object("wardrobe_cabinet", -1.85, 0.0, 1.2, 0.3, -math.pi / 2)
    v = evaluate(room(window, wardrobe))
    assert v["window_blocked"][0] == pytest.approx(0.5, abs=0.03)
    assert v["door_blocked"][0] == 0.0
    assert v["opening_clearance"][0] == pytest.approx(0.25, abs=0.02)  # mean of the two openings


def test_a_room_cut_in_two_counts_the_unreachable_part():
    # a row of wardrobes across the room at y = 0 (4 m wide room): the half behind them is lost
    toward = [Object("wardrobe_cabinet", x, 0.0, 1.0, 0.6, math.pi) for x in (-1.5, -0.5, 0.5, 1.5)]
    away = [Object("wardrobe_cabinet", x, 0.0, 1.0, 0.6, FACE_UP) for x in (-1.5, -0.5, 0.5, 1.5)]
    v = evaluate(room(*toward), room(*away))
    # free floor: the door's half (y < -0.5) against the far half (y > 0.5), both 4 m wide
    assert v["navigability"][0] == pytest.approx(0.5, abs=0.03)
    assert v["access_reachable"][0] == 1.0  # their fronts face the door's half
    assert v["access_reachable"][1] == 0.0  # their fronts face the half nobody reaches


@pytest.mark.parametrize(("gap", "expected"), [(0.3, 0.5), (0.6, 1.0)])
def test_a_gap_to_the_wall_is_a_passage_only_when_a_person_fits(gap, expected):
    # wardrobes across the room at y = 0 from the wall x = -2 to x = 2 - gap: behind them lies half
    # the free floor; a person (radius 0.2) passes beside them only where the gap to the wall x = 2
    # is wider than 2 · 0.2, since its centre keeps the radius from the wall as from the furniture
    w = 4.0 - gap
    row = Object("wardrobe_cabinet", -2.0 + w / 2, 0.0, w, 0.6, FACE_UP)
    v = evaluate(room(row))
    assert v["navigability"][0] == pytest.approx(expected, abs=0.03)


@pytest.mark.parametrize("behind", [None, "wardrobe"])
def test_a_chair_tucked_under_a_desk_is_reached_from_behind(behind):
    # a desk against the wall y = 2 facing the room, its chair tucked under it (facing the desk):
    # the chair's front region lies under the desk, so the chair is pulled out from behind and the
    # desk is used from the chair, as the ergonomic loss treats the pair; a wardrobe right behind
    # the chair, against nothing, takes that space and the workstation can no longer be reached
    desk = Object("desk", 0.0, 1.7, 0.6, 0.6, math.pi)  # no wider than the chair with its margin
    chair = Object("chair", 0.0, 1.35, 0.5, 0.5, 0.0)
    objs = [desk, chair]
    if behind:
        objs.append(Object("wardrobe_cabinet", 0.0, 0.65, 2.0, 0.5, math.pi))  # faces the door's side
    v = evaluate(room(*objs))
    assert v["access_reachable"][0] == (1.0 if behind is None else 0.0)
    # without the desk the chair's own front is its access side again: 0.25 m from the wall, too
    # narrow for a person, so the rule is not "any chair from behind"
    alone = evaluate(room(chair))
    assert alone["access_reachable"][0] == 0.0


def test_a_sofa_behind_a_coffee_table_keeps_its_front_as_access_side():
    # a sofa against the wall y = 2 facing the room, a coffee table in its front region: a sofa is
    # not pulled out from behind, and its front is reachable beside the table (x > 0.7)
    sofa = Object("sofa", 0.0, 1.55, 2.0, 0.9, math.pi)
    table = Object("coffee_table", 0.0, 0.6, 1.0, 0.5, math.pi)
    v = evaluate(room(sofa, table))
    assert v["access_reachable"][0] == 1.0


def test_out_of_bounds_is_the_share_of_footprint_outside():
    half_out = Object("wardrobe_cabinet", 2.0, 0.0, 1.0, 0.6, -math.pi / 2)  # centred on the wall x = 2
    inside = Object("bed", -0.5, 0.5, 1.0, 1.0, FACE_UP)
    v = evaluate(room(half_out, inside))
    outside_area = 0.5 * 1.0 * 0.6
    assert v["out_of_bounds"][0] == pytest.approx(outside_area / (0.6 + 1.0), abs=1e-6)


def test_no_door_gives_nan_and_batches_agree_with_singles():
    no_door = Layout("x", "bedroom", FloorPlan.rectangle(3, 5), (Object("bed", 0, 0, 1.6, 2, 0.0),))
    wardrobe = Object("wardrobe_cabinet", 0.0, -1.7, 1.6, 0.6, FACE_UP)
    lays = [room(), no_door, room(wardrobe), room(Object("bed", -1.0, -1.0, 2.0, 2.0, FACE_UP))]
    together = evaluate(*lays)
    assert math.isnan(together["navigability"][1])
    for i, lay in enumerate(lays):
        alone = evaluate(lay)
        for c in plausibility.COLUMNS:
            a, b = together[c][i], alone[c][0]
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, abs=1e-9), c
