"""The 3D-FRONT reader on hand-made houses in the real format (tests/fixtures/threedfront/).

Fixture geometry, in 3D-FRONT (X, Z) = evalkit (x, y) before centring:
- house_a: MasterBedroom-1001, floor [0, 5] x [0, 4] (offset (2.5, 2)); door on the wall z = 0,
  a window box on the wall x = 0, a flat window pane on the wall z = 4; a desk without a size
  (its raw_model.obj is off-centre in z) and a "Plant" of an unknown category.
- house_b: SecondBedroom-2002, an L of two floor meshes meeting in a T-junction (one vertex 0.4 mm
  off), a window and a door on the two inner walls; an invalid and a dangling child; a Kitchen.
- house_c: LivingRoom-3001 [0, 5] x [0, 4] and Bedroom-3002 [5.2, 8.7] x [0, 3.5] with a door in the
  0.2 m wall between them, a front door on the living room's wall z = 0 (in line with the bedroom's
  wall z = 0 but beyond its end) and a window on the bedroom's wall x = 8.7.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from shapely.geometry import Point, Polygon

from evalkit.datasets.threedfront import (
    FloorError,
    ReadStats,
    floor_outline,
    load_model_info,
    map_category,
    quaternion_theta,
    read_dataset,
    read_house,
    read_splits,
    reference_theta,
)
from evalkit.errors import EvalkitError, InputError
from evalkit.layout import parse_layout

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "threedfront"
FRONT, FUTURE, SPLITS = FIX / "3D-FRONT", FIX / "3D-FUTURE-model", FIX / "bedroom_threed_front_splits.csv"
PI = math.pi
S2 = math.sqrt(0.5)


def read(**kw):
    kw.setdefault("augment", False)
    return {lay.id: lay for lay in read_dataset(FRONT, FUTURE, **kw)}


def by_cat(layout, cat):
    return [o for o in layout.objects if o.category == cat]


def facing(o):
    return (-math.sin(o.theta), math.cos(o.theta))


def faces_into(layout, o, step=0.3):
    ux, uy = facing(o)
    return Polygon(layout.floor_plan.vertices).contains(Point(o.x + step * ux, o.y + step * uy))


def copy_fixture(tmp_path, houses=("house_a.json", "house_b.json", "house_c.json")):
    front = tmp_path / "front"
    front.mkdir()
    for h in houses:
        shutil.copy(FRONT / h, front / h)
    return front


# ---------------------------------------------------------------------------------------------
# Tables and small readers


def test_category_map_is_case_and_slash_insensitive():
    assert map_category("King-size Bed") == "bed"
    assert map_category("KING-SIZE BED") == "bed"
    assert map_category("Corner/Side Table") == "side_table"
    assert map_category("Sideboard / Side Cabinet / Console Table") == "sideboard"
    assert map_category("Nightstand") == "stand"
    assert map_category("L-shaped Sofa") == "shaped_sofa"
    assert map_category("Pendant Lamp") == "chandelier"
    assert map_category("Plant") is None
    assert map_category(None) is None
    # in a bedroom, ATISS's bedroom table decides: corner/side, round end and dining tables are one class
    assert map_category("Dining Table") == "table" and map_category("Dining Table", "bedroom") == "side_table"
    assert map_category("Lounge Chair / Cafe Chair / Office Chair", "bedroom") == "chair"
    assert map_category("Floor Lamp", "bedroom") == "floor_lamp"  # not in ATISS's table: the fallback


def test_load_model_info():
    info = load_model_info(FUTURE)
    assert len(info) == 13
    desk = info["desk-obj-01"]
    assert (desk.category, desk.super_category, desk.evalkit_category) == ("Desk", "Table", "desk")
    assert info["plant-01"].evalkit_category is None


def test_load_model_info_errors(tmp_path):
    with pytest.raises(EvalkitError, match="3D-FUTURE folder not found"):
        load_model_info(tmp_path / "nope")
    with pytest.raises(InputError, match=r"model_info\.json: no such file"):
        load_model_info(tmp_path)
    bad = '[\n {"model_id": "a", "category": "Desk"},\n {"model_id": }\n]\n'
    (tmp_path / "model_info.json").write_text(bad)
    with pytest.raises(InputError, match=r"model_info\.json:3: malformed JSON"):
        load_model_info(tmp_path)


def test_read_splits():
    splits = read_splits(SPLITS)
    assert splits["MasterBedroom-1001"] == "train"
    assert splits["house_b_SecondBedroom-2002"] == "val"
    assert len(splits) == 5


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a,train\nb,valid\n", r"splits\.csv:2: split: must be train, val or test, got \"valid\"$"),
        ("room,split\n", r"splits\.csv:1: split: .*got \"split\" \(split files have no header row\)"),
        ("a,train\n\nb,val,extra\n", r"splits\.csv:3: expected 2 fields"),
        ("a,train\na,test\n", r"splits\.csv:2: room id: a is listed as both train and test"),
        ("\n", r"splits\.csv: no rows"),
    ],
)
def test_read_splits_errors(tmp_path, text, message):
    path = tmp_path / "splits.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        read_splits(path)


# ---------------------------------------------------------------------------------------------
# Rotations


@pytest.mark.parametrize(
    ("q", "theta", "front"),
    [
        ([0, 0, 0, 1], 0.0, (0, 1)),  # identity: the model's +Z front is evalkit +y
        ([0, -S2, 0, S2], PI / 2, (-1, 0)),  # yaw a = -90 deg: +Z goes to -X
        ([0, S2, 0, S2], -PI / 2, (1, 0)),  # yaw a = +90 deg: +Z goes to +X
        ([0, 1, 0, 6.123233995736766e-17], PI, (0, -1)),  # yaw 180 deg as 3D-FRONT writes it
        # yaw a = 135 deg: q = (0, sin 67.5, 0, cos 67.5), front (sin a, cos a) = (0.707, -0.707)
        ([0, 0.9238795325, 0, 0.3826834324], -3 * PI / 4, (S2, -S2)),
    ],
)
def test_quaternion_theta_by_hand(q, theta, front):
    t = quaternion_theta(q)
    assert t == pytest.approx(theta, abs=1e-9)
    assert (-math.sin(t), math.cos(t)) == pytest.approx(front, abs=1e-9)
    assert math.remainder(t - reference_theta(q), 2 * PI) == pytest.approx(0, abs=1e-9)


def test_quaternion_theta_agrees_with_reference_formula():
    for k in range(-35, 37):
        a = k * PI / 36
        q = [0, math.sin(a / 2), 0, math.cos(a / 2)]
        for qq in (q, [-v for v in q]):  # both quaternions of the rotation
            diff = math.remainder(quaternion_theta(qq) - reference_theta(qq), 2 * PI)
            assert diff == pytest.approx(0, abs=1e-9)
            assert -PI < quaternion_theta(qq) <= PI


# ---------------------------------------------------------------------------------------------
# Floor outlines


def test_floor_outline_joins_meshes_and_drops_collinear_vertices():
    # an L from a 3-triangle rectangle (extra vertex at (1, 0)) and a rectangle on part of its top
    tris = [[(0, 0), (1, 0), (0, 2)], [(1, 0), (4, 0), (4, 2)], [(1, 0), (4, 2), (0, 2)],
            [(0, 2), (2, 3.5), (2, 2)], [(0, 2), (0, 3.5), (2, 3.5)]]  # fmt: skip
    verts, extra = floor_outline(tris)
    assert verts == [(0, 0), (4, 0), (4, 2), (2, 2), (2, 3.5), (0, 3.5)]
    assert extra == 0


def test_floor_outline_keeps_the_outer_loop_of_a_floor_with_a_hole():
    # a 3x3 square around a 1x1 hole, as 8 triangles
    o = [(0, 0), (3, 0), (3, 3), (0, 3)]
    i = [(1, 1), (2, 1), (2, 2), (1, 2)]
    tris = []
    for k in range(4):
        tris += [[o[k], o[(k + 1) % 4], i[(k + 1) % 4]], [o[k], i[(k + 1) % 4], i[k]]]
    verts, extra = floor_outline(tris)
    assert verts == o and extra == 1


def test_floor_outline_keeps_every_piece():
    # two 1 x 1 squares 0.5 m apart: one polygon, both squares and a 1 cm corridor between them
    sq = lambda x0: [[(x0, 0), (x0 + 1, 0), (x0 + 1, 1)], [(x0, 0), (x0 + 1, 1), (x0, 1)]]  # noqa: E731
    verts, extra = floor_outline(sq(0) + sq(1.5))
    plan = Polygon(verts)
    assert extra == 1 and plan.is_valid and Polygon(verts).exterior.is_ccw
    assert 2 + 0.5 * 0.01 <= plan.area <= 2 + 0.5 * 0.01 + 1e-4  # the caps may stick out past a corner
    assert plan.bounds == pytest.approx((0, 0, 2.5, 1), abs=0.005)
    # a bow tie (two triangles touching at a corner) is one floor too
    verts, extra = floor_outline([[(0, 0), (1, 0), (1, 1)], [(1, 1), (2, 1), (2, 2)]])
    assert extra == 1 and Polygon(verts).is_valid and Polygon(verts).area == pytest.approx(1, abs=2e-4)


def test_floor_outline_rejects_a_floor_without_area():
    with pytest.raises(FloorError, match="no area"):
        floor_outline([[(0, 0), (1, 0), (2, 0)], [(0, 0), (0, 0), (1, 1)]])


# ---------------------------------------------------------------------------------------------
# Rooms


def test_every_layout_round_trips_through_the_validator():
    for rt in ("bedroom", "livingroom"):
        for lay in read_dataset(FRONT, FUTURE, room_type=rt, augment=True, seed=3):
            again = parse_layout(json.loads(lay.dumps()))
            assert again == lay and again.meta == lay.meta
            assert lay.floor_plan.problem() is None


def test_rectangular_bedroom_by_hand():
    stats = ReadStats()
    lay = read(stats=stats)["MasterBedroom-1001"]
    assert lay.room_type == "bedroom"
    assert lay.floor_plan.vertices == ((-2.5, -2.0), (2.5, -2.0), (2.5, 2.0), (-2.5, 2.0))
    assert lay.meta == {"source": "ground-truth", "floor_plan_id": "MasterBedroom-1001", "house": "house_a",
                        "room_instance": "MasterBedroom-1001", "front_room_type": "MasterBedroom",
                        "split": None, "offset": [2.5, 2.0]}  # fmt: skip
    got = [(o.category, o.x, o.y, o.w, o.d, round(o.theta, 9), o.h) for o in lay.furniture]
    r = lambda t: round(t, 9)  # noqa: E731
    assert got == [
        ("bed", 0.0, -0.95, 1.8, 2.1, 0.0, 1.0),  # pos (2.5, 1.05), identity rotation
        ("stand", -1.25, -1.8, 0.6, 0.4, 0.0, 0.55),  # scale (1.2, 1, 1) widens the bbox
        ("stand", 1.25, -1.8, 0.5, 0.4, 0.0, 0.55),
        ("wardrobe_cabinet", 2.2, 0.6, 1.6, 0.6, r(PI / 2), 2.2),  # on the wall X = 5, facing -x
        ("tv_stand", 0.0, 1.8, 1.5, 0.4, r(PI), 0.5),  # on the wall Z = 4, facing -y
        ("armchair", -1.8, 1.3, 0.8, 0.8, r(-3 * PI / 4), 0.9),  # "size", 135 deg yaw, faces (+x, -y)
        # pos X 0.25; raw_model.obj x -0.6..0.6, y 0..0.75, z -0.25..0.35: its centre is 0.05 along
        # its front, which faces +x, so x = 0.25 + 0.05 - 2.5
        ("desk", -2.2, 0.2, 1.2, 0.6, r(-PI / 2), 0.75),
    ]
    # the plant (category "Plant") is dropped and counted
    assert stats.dropped["unknown_category"] >= 1 and stats.unknown_categories["Plant"] == 1


def test_rectangular_bedroom_openings():
    lay = read()["MasterBedroom-1001"]
    door, w1, w2 = lay.openings
    # door box X 4.15..4.95, Z -0.2..-0.04: on the wall Z = 0, centred on the wall line
    assert (door.category, door.x, door.y, door.w, door.d, door.theta, door.h) == \
        ("door", 2.05, -2.0, 0.8, 0.16, 0.0, 2.1)  # fmt: skip
    # flat pane at Z = 4.1, X 3.6..4.6: thickness 0 becomes 0.05; faces -y into the room
    assert (w1.category, w1.x, w1.y, w1.w, w1.d, w1.h) == ("window", 1.6, 2.0, 1.0, 0.05, 1.2)
    assert w1.theta == pytest.approx(PI)
    # box X -0.18..-0.06 on the wall X = 0: faces +x
    assert (w2.category, w2.x, w2.y, w2.w, w2.d, w2.h) == ("window", -2.5, 0.2, 1.4, 0.12, 1.3)
    assert w2.theta == pytest.approx(-PI / 2)
    assert all(faces_into(lay, o) for o in lay.openings)


def test_l_shaped_bedroom():
    stats = ReadStats()
    lay = read(stats=stats)["SecondBedroom-2002"]
    # floor X 0..4, Z 0..3.5 -> offset (2, 1.75); two meshes, a T-junction at (2, 2)
    assert lay.floor_plan.vertices == ((-2.0, -1.75), (2.0, -1.75), (2.0, 0.25), (0.0, 0.25),
                                       (0.0, 1.75), (-2.0, 1.75))  # fmt: skip
    assert lay.floor_plan.area == pytest.approx(4 * 2 + 2 * 1.5)
    door, window = lay.openings
    # window box X 2.6..3.6 beyond the inner wall Z = 2: faces -y, down into the room
    assert (window.x, window.y, window.w, window.d) == (1.1, 0.25, 1.0, 0.12)
    assert window.theta == pytest.approx(PI) and faces_into(lay, window)
    # door box Z 2.4..3.2 beyond the inner wall X = 2: faces -x
    assert (door.x, door.y, door.w, door.d) == (0.0, 1.05, 0.8, 0.12)
    assert door.theta == pytest.approx(PI / 2) and faces_into(lay, door)
    assert [o.category for o in lay.furniture] == ["single_bed", "children_cabinet"]
    assert stats.dropped["invalid"] == 1 and stats.dropped["missing_ref"] == 1
    assert "Kitchen-2003" not in read()


def test_door_between_two_rooms_is_in_both():
    bed = read()["Bedroom-3002"]
    living = read(room_type="livingroom")["LivingRoom-3001"]
    # Bedroom X 5.2..8.7, Z 0..3.5 (offset (6.95, 1.75)); the door box X 5.0..5.2, Z 1.0..1.9
    assert [(o.category, o.x, o.y, o.w, o.d) for o in bed.openings] == \
        [("door", -1.75, -0.3, 0.9, 0.2), ("window", 1.75, 0.05, 1.2, 0.1)]  # fmt: skip
    # living room X 0..5, Z 0..4 (offset (2.5, 2)): the shared door and the front door, no window
    assert [(o.category, o.x, o.y, o.w, o.d) for o in living.openings] == \
        [("door", -1.2, -2.0, 1.0, 0.2), ("door", 2.5, -0.55, 0.9, 0.2)]  # fmt: skip
    for lay in (bed, living):
        assert all(faces_into(lay, o) for o in lay.openings)
    assert living.room_type == "livingroom"
    assert [o.category for o in living.furniture] == ["shaped_sofa", "coffee_table", "tv_stand"]


def test_object_without_size_or_obj_is_dropped(tmp_path):
    future = tmp_path / "future"
    future.mkdir()
    shutil.copy(FUTURE / "model_info.json", future)
    stats = ReadStats()
    lay = read_house(FRONT / "house_a.json", load_model_info(future), future_dir=future, stats=stats)[0]
    assert "desk" not in [o.category for o in lay.objects]
    assert stats.dropped["no_size"] == 1


# ---------------------------------------------------------------------------------------------
# Augmentation


def test_augmentation_off_and_on():
    plain = read()["MasterBedroom-1001"]
    assert "augmented" not in plain.meta and not by_cat(plain, "television")
    lay = read(augment=True, seed=0)["MasterBedroom-1001"]
    assert lay.objects[: len(plain.objects)] == plain.objects
    (tv,) = by_cat(lay, "television")
    stand = by_cat(lay, "tv_stand")[0]
    # stand 1.5 x 0.4: w = min(0.8 * 1.5, 1.2), d = clip(0.5 * 0.4, 0.1, 0.2)
    assert (tv.x, tv.y, tv.w, tv.d, tv.theta, tv.h) == (stand.x, stand.y, 1.2, 0.2, stand.theta, 0.6)
    added = lay.meta["augmented"]
    assert added == [o.category for o in lay.objects[len(plain.objects) :]]
    assert added.count("computer") in (0, 1) and added.count("indoor_lamp") in (0, 2)


def test_augmentation_is_deterministic_and_varies_with_seed():
    def added(seed):
        return read(augment=True, seed=seed)["MasterBedroom-1001"].meta["augmented"]

    assert added(5) == added(5)
    outcomes = {tuple(added(s)) for s in range(12)}
    assert any("computer" in o for o in outcomes) and any("computer" not in o for o in outcomes)
    assert any("indoor_lamp" in o for o in outcomes) and any("indoor_lamp" not in o for o in outcomes)
    lay = read_house(FRONT / "house_a.json", load_model_info(FUTURE), future_dir=FUTURE, augment_seed=5)[0]
    assert lay.meta["augmented"] == added(5)  # the draw depends on the room, not on the read


# ---------------------------------------------------------------------------------------------
# Splits, ids, filters, errors


def test_splits_with_both_id_forms():
    train = read(splits_csv=SPLITS, split="train")
    assert list(train) == ["MasterBedroom-1001"] and train["MasterBedroom-1001"].meta["split"] == "train"
    val = read(splits_csv=SPLITS, split="val")  # listed as <house>_<instanceid>: that is the id
    assert list(val) == ["house_b_SecondBedroom-2002"]
    assert val["house_b_SecondBedroom-2002"].meta["room_instance"] == "SecondBedroom-2002"
    every = read(splits_csv=SPLITS)
    expected = {"MasterBedroom-1001": "train", "house_b_SecondBedroom-2002": "val", "Bedroom-3002": "test"}
    assert {k: v.meta["split"] for k, v in every.items()} == expected
    two = read(splits_csv=SPLITS, split=["val", "test"])
    assert list(two) == ["house_b_SecondBedroom-2002", "Bedroom-3002"]
    assert list(read(room_type="livingroom", splits_csv=SPLITS, split="train")) == ["LivingRoom-3001"]


def test_split_errors(tmp_path):
    other = tmp_path / "other.csv"
    other.write_text("Bedroom-1,train\nBedroom-2,val\n")
    with pytest.raises(EvalkitError, match=r"other\.csv: none of its room ids matches a bedroom room"):
        read(splits_csv=other)
    with pytest.raises(EvalkitError, match="needs a split file"):
        read(split="train")
    with pytest.raises(EvalkitError, match="unknown split 'dev'"):
        read(splits_csv=SPLITS, split="dev")


def test_one_room_per_instance_id_the_first_in_file_order(tmp_path):
    front = copy_fixture(tmp_path, ["house_b.json"])
    shutil.copy(front / "house_b.json", front / "house_a2.json")  # sorts first
    stats = ReadStats()
    lays = read_dataset(front, FUTURE, augment=False, stats=stats)
    assert [(lay.id, lay.meta["house"]) for lay in lays] == [("SecondBedroom-2002", "house_a2")]
    assert stats.skipped["duplicate_instance"] == 1


def test_max_objects():
    stats = ReadStats()
    kept = read(max_objects=9, stats=stats)  # the master bedroom has 3 openings + 7 furniture
    assert sorted(kept) == ["Bedroom-3002", "SecondBedroom-2002"]
    assert stats.skipped["max_objects"] == 1 and stats.layouts == 2
    assert "MasterBedroom-1001" in read(max_objects=10)


def test_malformed_house_names_file_and_line(tmp_path):
    front = copy_fixture(tmp_path, ["house_a.json"])
    (front / "house_z.json").write_text('{\n "furniture": [\n  {"uid": "1", "jid": },\n ]\n}\n')
    with pytest.raises(InputError, match=r"house_z\.json:3: malformed JSON: Expecting value"):
        read_dataset(front, FUTURE)


def test_bad_house_structure(tmp_path):
    bad = tmp_path / "h.json"
    bad.write_text(json.dumps({"furniture": [], "mesh": [], "scene": {}}))
    with pytest.raises(InputError, match=r"h\.json: scene\.room: missing"):
        read_house(bad, {})
    data = json.loads((FRONT / "house_a.json").read_text())
    data["scene"]["room"][0]["children"][2]["pos"] = [1, 2]
    bad.write_text(json.dumps(data))
    where = r"h\.json: scene\.room\[0\]\.children\[2\]\.pos"
    with pytest.raises(InputError, match=where + ": must be a list of 3"):
        read_house(bad, load_model_info(FUTURE))


def test_rooms_without_a_usable_floor_are_skipped_and_counted(tmp_path):
    data = json.loads((FRONT / "house_c.json").read_text())
    for m in data["mesh"]:
        if m["uid"] == "3101/floor":  # the bedroom: make its floor a line
            m["xyz"] = [0, 0, 0, 1, 0, 0, 2, 0, 0]
            m["faces"] = [0, 1, 2]
    data["scene"]["room"].append({"type": "Bedroom", "instanceid": "Bedroom-3003", "children": []})
    path = tmp_path / "house_c.json"
    path.write_text(json.dumps(data))
    stats = ReadStats()
    assert read_house(path, load_model_info(FUTURE), stats=stats) == []
    assert stats.skipped == {"bad_floor": 1, "no_floor": 1}
    assert any("Bedroom-3002: skipped: the floor has no area" in n for n in stats.notes)


def test_folders_and_progress(tmp_path):
    with pytest.raises(EvalkitError, match="3D-FRONT folder not found"):
        read_dataset(tmp_path / "nope", FUTURE)
    with pytest.raises(EvalkitError, match=r"no 3D-FRONT house files \(\*\.json\)"):
        read_dataset(tmp_path, FUTURE)
    with pytest.raises(EvalkitError, match="unknown room type 'kitchen'; known: bedroom"):
        read_dataset(FRONT, FUTURE, room_type="kitchen")
    calls = []
    stats = ReadStats()
    read_dataset(FRONT, FUTURE, progress=lambda i, n: calls.append((i, n)), stats=stats)
    assert calls == [(1, 3), (2, 3), (3, 3)]
    assert (stats.houses, stats.rooms, stats.layouts) == (3, 3, 3)
    assert "3 layouts" in stats.summary()
