"""The evalkit.layout/1 format: round trips and validation messages that name file, line, field."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import L_SHAPE, room

from evalkit.errors import InputError
from evalkit.layout import (
    CATEGORIES,
    CATEGORY_ID,
    ROLES,
    FloorPlan,
    Object,
    from_batch,
    read_layouts,
    role_table,
    to_batch,
    write_layouts,
)


def test_category_ids_follow_the_reference_implementation():
    assert len(CATEGORIES) == 31
    assert CATEGORY_ID["room"] == 0 and CATEGORY_ID["door"] == 1 and CATEGORY_ID["bed"] == 3
    assert CATEGORY_ID["wardrobe_cabinet"] == 12 and CATEGORY_ID["tv_stand"] == 25
    assert CATEGORY_ID["chandelier"] == 30
    assert role_table("tall").nonzero().squeeze(-1).tolist() == [12, 13, 17]
    assert ROLES["desk_chair"] <= ROLES["seating"]


def test_roundtrip_through_a_file(tmp_path):
    lay = room(Object("bed", 0.1, 1.2, 1.6, 2.0, 3.14159, h=0.5), Object("door", 3, 0, 0.9, 0.1, 1.5708),
               plan=L_SHAPE, id="bedroom-0001")
    lay = lay.with_objects(lay.objects, meta={"source": "ground-truth", "seed": 3})
    path = write_layouts(tmp_path / "a.jsonl", [lay, lay.with_objects((), id="empty")])
    back = read_layouts(path)
    assert back[0] == lay and back[0].meta == {"source": "ground-truth", "seed": 3}
    assert back[1].objects == ()
    assert json.loads(path.read_text().splitlines()[0])["schema"] == "evalkit.layout/1"


def test_clockwise_floor_plans_are_made_counter_clockwise():
    cw = FloorPlan(((0, 0), (0, 1), (1, 1), (1, 0)))
    assert cw.vertices == ((1, 0), (1, 1), (0, 1), (0, 0))
    assert cw.area == 1.0 and cw.is_rectangle and not L_SHAPE.is_rectangle
    assert L_SHAPE.centroid == pytest.approx((5 / 3, 5 / 3))


def test_batches_pad_and_mask():
    a = room(Object("bed", 0, 0, 1.6, 2.0, 0.0, h=0.5), id="a")
    b = room(Object("desk", 1, 1, 1, 0.5, 0.0), Object("chair", 1, 0.5, 0.5, 0.5, 3.14), plan=L_SHAPE, id="b")
    batch = to_batch([a, b])
    assert batch.category.shape == (2, 2) and batch.vertices.shape == (2, 6, 2)
    assert batch.mask.tolist() == [[True, False], [True, True]]
    assert batch.vertex_mask[0].tolist() == [True] * 4 + [False] * 2
    assert torch.equal(batch.vertices[0, 4], batch.vertices[0, 3])  # padding repeats the last vertex
    assert batch.height[0, 0] == 0.5 and torch.isnan(batch.height[1, 0])
    back = from_batch(to_batch([a, b], dtype=torch.float64))
    assert back[0] == a and back[1] == b


BASE = {"schema": "evalkit.layout/1", "id": "x", "room_type": "bedroom",
        "floor_plan": {"vertices": [[0, 0], [4, 0], [4, 4], [0, 4]]},
        "objects": [{"category": "bed", "x": 1, "y": 1, "w": 1.6, "d": 2, "theta": 0}]}


def _bad(path, mutate):
    rec = json.loads(json.dumps(BASE))
    mutate(rec)
    good = json.dumps(BASE | {"id": "ok"})
    path.write_text(good + "\n" + json.dumps(rec) + "\n")
    return path


@pytest.mark.parametrize(
    "mutate,field,words",
    [
        (lambda r: r["objects"][0].update(category="sofa_bed"), "objects[0].category", "unknown category"),
        (lambda r: r["objects"][0].update(category="room"), "objects[0].category", "floor plan"),
        (lambda r: r["objects"][0].update(w=-0.5), "objects[0].w", "must be within (0, 100] m, got -0.5"),
        (lambda r: r["objects"][0].update(x="1"), "objects[0].x", "must be a number"),
        (lambda r: r["objects"][0].pop("theta"), "objects[0].theta", "missing"),
        (lambda r: r.update(schema="evalkit.layout/2"), "schema", "expected"),
        (lambda r: r.update(floor_plan={"vertices": [[0, 0], [1, 0]]}), "floor_plan.vertices", "at least 3"),
        (lambda r: r.update(floor_plan={"vertices": [[0, 0], [2, 2], [2, 0], [0, 2]]}), "floor_plan.vertices",
         "self-intersecting"),
        (lambda r: r.update(floor_plan={"vertices": [[0, 0], [1, 0], [2, 0]]}), "floor_plan.vertices", "zero area"),
        (lambda r: r.update(id=""), "id", "non-empty"),
    ],
)
def test_validation_names_file_line_and_field(tmp_path, mutate, field, words):
    path = _bad(tmp_path / "bad.jsonl", mutate)
    with pytest.raises(InputError) as info:
        read_layouts(path)
    err = info.value
    assert (err.path, err.line, err.field) == (str(path), 2, field)
    assert str(err).startswith(f"{path}:2: {field}: ") and words in str(err)
    assert "\n" not in str(err)


@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_rejected(tmp_path, value):
    path = tmp_path / "nan.jsonl"
    path.write_text(json.dumps(BASE).replace('"x": 1,', f'"x": {value},') + "\n")
    with pytest.raises(InputError) as info:
        read_layouts(path)
    assert info.value.line == 1 and info.value.field in (None, "objects[0].x")


def test_malformed_json_and_missing_file(tmp_path):
    path = tmp_path / "broken.jsonl"
    path.write_text(json.dumps(BASE) + "\n\n" + '{"schema": "evalkit.layout/1", "id": \n')
    with pytest.raises(InputError, match=r"broken.jsonl:3: malformed JSON"):
        read_layouts(path)
    with pytest.raises(InputError, match="no such file"):
        read_layouts(tmp_path / "nope.jsonl")


def test_duplicate_ids_are_rejected(tmp_path):
    path = tmp_path / "dup.jsonl"
    path.write_text(json.dumps(BASE) + "\n" + json.dumps(BASE) + "\n")
    with pytest.raises(InputError, match="duplicate id"):
        read_layouts(path)
