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


# ------------------------------------------------------------------------------------------------
# valid_navigable and reachable: navigability that piled-up or ejected furniture cannot raise

ACROSS = math.pi / 2  # a bed turned to lie along x: 2.0 m along x, 1.6 m along y


def test_beds_piled_on_each_other_raise_navigability_but_are_not_valid():
    # apart, the two beds lie end to end across the room at y = 0 (x -2..0 and 0..2, touching,
    # not overlapping): the half beyond them is lost, yet every object is in place and reached
    # (each bed's side towards the door); piled on the left, they leave the right half open
    dresser = Object("dresser", 1.5, -1.75, 0.8, 0.5, FACE_UP)  # against the door's wall, clear of both
    apart = room(Object("bed", -1.0, 0.0, 1.6, 2.0, ACROSS), Object("bed", 1.0, 0.0, 1.6, 2.0, ACROSS), dresser)
    piled = room(Object("bed", -1.0, 0.0, 1.6, 2.0, ACROSS), Object("bed", -1.0, 0.0, 1.6, 2.0, ACROSS), dresser)
    v = evaluate(apart, piled)
    assert v["navigability"][0] == pytest.approx(0.5, abs=0.06)
    assert v["navigability"][1] == 1.0 > v["navigability"][0]
    assert v["access_reachable"].tolist() == [1.0, 1.0]  # the access rule alone does not see the pile
    assert v["valid_navigable"].tolist() == [1.0, 0.0]
    assert v["objects"].tolist() == [3.0, 3.0]
    assert v["reachable_objects"].tolist() == [3.0, 1.0]  # both piled beds count unreachable
    assert v["reachable"][0] == 1.0 and v["reachable"][1] == pytest.approx(1 / 3)


@pytest.mark.parametrize("y", [3.0, 2.0])  # wholly outside; half through the wall
def test_a_wardrobe_pushed_out_of_the_room_raises_navigability_but_is_not_valid(y):
    # inside, a bed (x -2..0) and a wardrobe (x 0..2) cut the room at y = 0; pushed out of the
    # room the wardrobe frees the far half
    bed = Object("bed", -1.0, 0.0, 1.6, 2.0, ACROSS)
    inside = room(bed, Object("wardrobe_cabinet", 1.0, 0.0, 2.0, 0.6, math.pi))  # facing the door's half
    out = room(bed, Object("wardrobe_cabinet", 1.0, y, 2.0, 0.6, math.pi))
    v = evaluate(inside, out)
    assert v["navigability"][1] == 1.0 > v["navigability"][0]
    assert v["out_of_bounds"][1] > 0
    assert v["valid_navigable"].tolist() == [1.0, 0.0]
    assert v["reachable_objects"].tolist() == [2.0, 1.0]
    assert v["reachable"].tolist() == [1.0, 0.5]


def test_a_footprint_a_little_through_the_wall_is_within_the_tolerance():
    # a wardrobe against the wall y = 2, 0.1 of its 0.6 m depth past the wall (5/6 inside, above
    # MIN_INSIDE); the same 0.3 m past it (half inside) is out of the room
    for past, expected in ((0.1, 1.0), (0.3, 0.0)):
        wardrobe = Object("wardrobe_cabinet", 0.0, 2.0 - 0.3 + past, 2.0, 0.6, math.pi)
        v = evaluate(room(wardrobe))
        assert v["valid_navigable"][0] == expected, past
        assert v["reachable"][0] == expected, past


def test_a_clean_layout_is_valid_and_every_object_reachable():
    bed = Object("bed", 0.0, 1.0, 1.6, 2.0, math.pi)  # head against the wall y = 2
    side = Object("side_table", 1.1, 1.75, 0.5, 0.5, math.pi)
    wardrobe = Object("wardrobe_cabinet", -1.7, -0.5, 1.6, 0.6, -math.pi / 2)  # against the wall x = -2
    lamp = Object("indoor_lamp", 1.1, 1.75, 0.3, 0.3, math.pi)  # on the side table: not counted
    chandelier = Object("chandelier", 0.0, 0.0, 0.6, 0.6)  # over anything: not counted, not colliding
    v = evaluate(room(bed, side, wardrobe, lamp, chandelier))
    assert v["access_reachable"][0] == 1.0
    assert v["valid_navigable"][0] == 1.0
    assert v["reachable"][0] == 1.0
    assert v["objects"][0] == 3.0 and v["reachable_objects"][0] == 3.0


def test_an_object_walled_in_behind_a_row_of_wardrobes_is_unreachable():
    # the row of the test above, fronts towards the door, and a dresser in the half nobody reaches
    row = [Object("wardrobe_cabinet", x, 0.0, 1.0, 0.6, math.pi) for x in (-1.5, -0.5, 0.5, 1.5)]
    dresser = Object("dresser", 0.0, 1.75, 1.2, 0.5, math.pi)  # against the far wall, facing the row
    v = evaluate(room(*row, dresser))
    assert 0.5 < v["navigability"][0] < 0.6  # the far half, less the dresser's floor, is lost
    assert v["access_reachable"][0] == 0.0
    assert v["valid_navigable"][0] == 0.0
    assert v["objects"][0] == 5.0 and v["reachable_objects"][0] == 4.0
    assert v["reachable"][0] == pytest.approx(0.8)


def test_exempt_pairs_are_no_collisions_and_others_are():
    # a chair tucked under a desk and a tv on its stand overlap by the rule's exemptions
    desk = Object("desk", 0.0, 1.7, 0.6, 0.6, math.pi)
    chair = Object("chair", 0.0, 1.35, 0.5, 0.5, 0.0)
    stand = Object("tv_stand", -1.75, 0.0, 1.6, 0.45, -math.pi / 2)  # against the wall x = -2
    tv = Object("television", -1.8, 0.0, 1.2, 0.15, -math.pi / 2)
    v = evaluate(room(desk, chair, stand, tv))
    assert v["valid_navigable"][0] == 1.0
    assert v["objects"][0] == 3.0 and v["reachable"][0] == 1.0  # the tv is reached through its stand
    # the same tv sunk into a wardrobe breaks the rule: the wardrobe counts unreachable, the tv not at all
    wardrobe = Object("wardrobe_cabinet", 1.7, 0.0, 1.6, 0.6, math.pi / 2)  # against the wall x = 2
    tv_in = Object("television", 1.7, 0.0, 1.2, 0.15, math.pi / 2)
    v = evaluate(room(desk, chair, wardrobe, tv_in))
    assert v["access_reachable"][0] == 1.0 and v["valid_navigable"][0] == 0.0
    assert v["objects"][0] == 3.0 and v["reachable_objects"][0] == 2.0


def test_the_collision_threshold_is_the_filters():
    # two dressers side by side against the wall y = -2 (right of the door), overlapping by 0.1 m
    # of 0.8 (1/8 of the smaller footprint) or by 0.3 m (3/8): only the second collides
    for overlap, expected in ((0.1, 1.0), (0.3, 0.0)):
        a = Object("dresser", 0.9, -1.75, 0.8, 0.5, FACE_UP)
        b = Object("dresser", 0.9 + 0.8 - overlap, -1.75, 0.8, 0.5, FACE_UP)
        v = evaluate(room(a, b))
        assert v["valid_navigable"][0] == expected, overlap
        assert v["reachable_objects"][0] == (2.0 if expected else 0.0), overlap
    stricter = plausibility.PlausibilityConfig(cell=0.05, collision_threshold=0.1)
    b = Object("dresser", 1.6, -1.75, 0.8, 0.5, FACE_UP)  # the 1/8 overlap again
    assert evaluate(room(a, b), cfg=stricter)["valid_navigable"][0] == 0.0


def test_without_a_door_or_furniture():
    no_door = Layout("x", "bedroom", FloorPlan.rectangle(3, 5), (Object("bed", 0, 0, 1.6, 2, 0.0),))
    v = evaluate(no_door, room())
    assert math.isnan(v["valid_navigable"][0]) and math.isnan(v["reachable"][0])
    assert math.isnan(v["reachable_objects"][0]) and v["objects"][0] == 1.0
    assert v["valid_navigable"][1] == 1.0 and math.isnan(v["reachable"][1])  # an empty room: nothing to reach
    assert v["objects"][1] == 0.0 and v["reachable_objects"][1] == 0.0


@pytest.mark.parametrize("sideless", [False, True])
def test_an_object_without_an_access_side_needs_free_floor_beside_it(monkeypatch, sideless):
    # every furniture category has an interaction region; with a dresser's taken away, the dresser
    # is reached from the free floor around its footprint instead. A dresser facing the wall x = 2
    # from 0.25 m away has its front out of reach, and its other sides free: reachable only when
    # it has no access side. Behind a row of wardrobes it is out of reach either way.
    from evalkit import ergonomics
    from evalkit.layout import CATEGORY_ID

    if sideless:
        regions = ergonomics.interaction_regions

        def no_dresser_side(batch, *a, **k):
            r, m, kind = regions(batch, *a, **k)
            return r, m & (batch.category != CATEGORY_ID["dresser"])[..., None], kind

        monkeypatch.setattr(ergonomics, "interaction_regions", no_dresser_side)
    to_wall = Object("dresser", 1.5, 0.0, 0.8, 0.5, -math.pi / 2)
    row = [Object("wardrobe_cabinet", c, 0.0, 1.0, 0.6, math.pi) for c in (-1.5, -0.5, 0.5, 1.5)]
    behind = Object("dresser", 0.0, 1.75, 0.8, 0.5, 0.0)  # against the far wall, facing it
    v = evaluate(room(to_wall), room(*row, behind))
    assert v["reachable"][0] == (1.0 if sideless else 0.0)
    assert v["access_reachable"][0] == (1.0 if sideless else 0.0)  # no side to reach: the access rule passes
    assert v["reachable_objects"][1] == 4.0
