"""3D-FRONT read as ATISS reads it, checked against ATISS's own code on stress-case houses.

``tests/fixtures/threedfront/stress/`` holds small houses built so that each bedroom meets one of
ATISS's rules (its README lists them) and ``atiss_expected.json``, which ATISS's own parser and
room selection (``scene_synthesis.datasets``: ``parse_threed_front_scenes``, ``filter_function``,
``ThreedFutureModel``, ``Room``) produced from them through ``atiss_reference.py``. CI compares
against that file; where a user has ATISS (``EVALKIT_ATISS`` = the checkout, ``EVALKIT_ATISS_PYTHON``
= a Python with its dependencies), the last test regenerates it with ATISS and compares again.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import pytest
from shapely.geometry import Polygon

from evalkit.datasets import atiss_selection, categories
from evalkit.datasets.threedfront import ReadStats, read_dataset
from evalkit.errors import EvalkitError, InputError

STRESS = Path(__file__).resolve().parents[1] / "fixtures" / "threedfront" / "stress"
FRONT, FUTURE = STRESS / "3D-FRONT", STRESS / "3D-FUTURE-model"
EXPECTED = json.loads((STRESS / "atiss_expected.json").read_text())
LISTS = {"splits_csv": STRESS / "splits.csv", "invalid_rooms": STRESS / "invalid_rooms.txt",
         "blacklist": STRESS / "black_list.txt"}  # fmt: skip


def atiss_read(room_type="bedroom", stats=None, **kw):
    return read_dataset(FRONT, FUTURE, room_type=room_type, augment=False, selection="atiss", stats=stats,
                        **{**LISTS, **kw})  # fmt: skip


@pytest.mark.parametrize("room_type", ["bedroom", "livingroom"])
def test_filter_atiss_keeps_exactly_the_rooms_atiss_keeps(room_type):
    kept = [[lay.meta["house"], lay.meta["room_instance"]] for lay in atiss_read(room_type)]
    assert kept == EXPECTED["selected"][room_type]["kept"]


def test_each_rule_counts_the_rooms_it_drops():
    stats = ReadStats()
    atiss_read(stats=stats)
    assert dict(stats.skipped) == {
        "atiss:scale": 3,  # h2: a 1e-6 scale, a mirrored (negative) scale, a 5.5 scale
        "atiss:one_furniture": 1,  # Bedroom-403
        "atiss:duplicate_instance": 1,  # h3's MasterBedroom-101 (h3's Bedroom-201 is kept: h2's was dropped)
        "atiss:few_boxes": 1, "atiss:label": 1,  # Bedroom-402 (2 boxes), Bedroom-401 (a plant)
        "atiss:floor_too_large": 1, "atiss:many_boxes": 1, "atiss:too_tall": 1, "atiss:below_floor": 1,  # h5
        "atiss:no_bed": 1, "atiss:invalid_room": 1, "atiss:blacklisted_model": 1, "atiss:not_in_splits": 1,  # h6
    }  # fmt: skip
    assert stats.rooms == 17 and stats.layouts == 2  # KidsRoom-605 is no bedroom to ATISS
    line = stats.rooms_line()
    assert line.startswith("17 rooms of the type, 2 kept; dropped: atiss:scale 3, atiss:one_furniture 1, atiss:dup")
    # the rooms ATISS's parser kept are those not dropped at parse time
    parsed = {tuple(r) for r in EXPECTED["selected"]["bedroom"]["parsed"]}
    assert ("h2_scales", "Bedroom-201") not in parsed and ("h3_dupes", "Bedroom-201") in parsed


def furniture_boxes(room: dict, room_type: str) -> list[dict]:
    """ATISS's boxes of a room that evalkit keeps as objects: a category, and a scale whose size is
    within ATISS's bounds (ATISS drops the whole room otherwise; evalkit without the filter, the object)."""
    lo, hi = atiss_selection.SCALE_MIN, atiss_selection.SCALE_MAX
    return [b for b in room["boxes"] if categories.evalkit_category(b["label"], room_type) is not None
            and all(lo <= abs(s) <= hi for s in b["scale"])]  # fmt: skip


@pytest.mark.parametrize("selection", [None, "atiss"])
@pytest.mark.parametrize("room_type", ["bedroom", "livingroom"])
def test_every_object_within_1mm_and_1mrad_of_where_atiss_puts_it(room_type, selection):
    plain = selection is None
    layouts = read_dataset(FRONT, FUTURE, room_type=room_type, augment=False) if plain else atiss_read(room_type)
    assert layouts
    checked = 0
    for lay in layouts:
        room = EXPECTED["rooms"][f"{lay.meta['house']}/{lay.meta['room_instance']}"]
        assert lay.meta["offset"] == pytest.approx(room["centroid"], abs=1e-6)  # ATISS's room frame
        boxes = furniture_boxes(room, room_type)
        assert len(lay.furniture) == len(boxes), lay.id
        for o, b in zip(lay.furniture, boxes, strict=True):
            assert o.category == categories.evalkit_category(b["label"], room_type)
            assert abs(o.x - b["x"]) < 1e-3 and abs(o.y - b["z"]) < 1e-3, (lay.id, b["uid"])
            assert abs(o.w - 2 * b["size"][0]) < 1e-3 and abs(o.d - 2 * b["size"][2]) < 1e-3
            assert abs(o.h - 2 * b["size"][1]) < 1e-3
            assert abs(math.remainder(o.theta + b["angle"], 2 * math.pi)) < 1e-3  # theta = -ATISS's angle
            checked += 1
    assert checked >= 4


def test_off_centre_mirrored_and_tiny_models_without_the_filter():
    lays = {(lay.meta["house"], lay.id): lay for lay in read_dataset(FRONT, FUTURE, augment=False)}
    # the mirrored room is read (ATISS's parser drops it); its boxes sit where ATISS's box code puts them
    mirrored = lays[("h2_scales", "SecondBedroom-202")]
    bed = EXPECTED["rooms"]["h2_scales/SecondBedroom-202"]["boxes"][0]
    assert (mirrored.furniture[0].x, mirrored.furniture[0].y) == pytest.approx((bed["x"], bed["z"]), abs=1e-6)
    # with |scale| instead, the off-centre bed would be 0.2 m away (its model's centre is 0.1 m off in x)
    assert math.hypot(mirrored.furniture[0].x - bed["x"], mirrored.furniture[0].y - bed["z"]) < 1e-6
    # a tiny or huge scale drops the object, not the room
    assert [o.category for o in lays[("h2_scales", "Bedroom-201")].furniture] == ["single_bed", "desk"]
    # one room per instance id: h3's MasterBedroom-101 is h1's; h2's Bedroom-201 claimed that id first
    assert ("h3_dupes", "MasterBedroom-101") not in lays and ("h3_dupes", "Bedroom-201") not in lays


def test_a_floor_in_two_pieces_keeps_both_and_ignores_other_mesh_types():
    (lay,) = [lay for lay in atiss_read() if lay.id == "MasterBedroom-101"]
    # pieces [0, 4] x [0, 3.5] and [4.1, 5.1] x [1, 2], 0.1 m apart; a mesh typed "floor" at (-3, -3) is not one
    assert lay.meta["offset"] == [2.55, 1.75]
    plan = Polygon(lay.floor_plan.vertices)
    assert plan.is_valid and plan.bounds == pytest.approx((-2.55, -1.75, 2.55, 1.75), abs=0.006)
    assert plan.area == pytest.approx(4 * 3.5 + 1 + 0.1 * 0.01, abs=2e-4)  # both pieces and the corridor


def test_selection_needs_known_names_and_files(tmp_path):
    with pytest.raises(EvalkitError, match="unknown room selection 'paper'"):
        read_dataset(FRONT, FUTURE, selection="paper")
    with pytest.raises(EvalkitError, match="needs selection='atiss'"):
        read_dataset(FRONT, FUTURE, blacklist=STRESS / "black_list.txt")
    with pytest.raises(InputError, match=r"nope\.txt: no such file"):
        atiss_read(invalid_rooms=tmp_path / "nope.txt")


def test_atiss_code_still_gives_the_committed_boxes(tmp_path):
    checkout, python = os.environ.get("EVALKIT_ATISS"), os.environ.get("EVALKIT_ATISS_PYTHON")
    if not checkout or not python:
        pytest.skip("needs ATISS: set EVALKIT_ATISS to its checkout and EVALKIT_ATISS_PYTHON to a Python with "
                    "its dependencies (numpy, trimesh, pillow, simple-3dviz, torch)")
    out = tmp_path / "atiss.json"
    subprocess.run([python, str(STRESS / "atiss_reference.py"), checkout, str(out)], check=True, cwd=tmp_path,
                   capture_output=True, timeout=600)  # fmt: skip
    fresh = json.loads(out.read_text())
    assert fresh["selected"] == EXPECTED["selected"]
    for key, room in EXPECTED["rooms"].items():
        assert fresh["rooms"][key]["centroid"] == pytest.approx(room["centroid"], abs=1e-9)
        for a, b in zip(fresh["rooms"][key]["boxes"], room["boxes"], strict=True):
            assert (a["uid"], a["label"]) == (b["uid"], b["label"])
            assert [a["x"], a["z"], a["angle"], *a["size"]] == pytest.approx([b["x"], b["z"], b["angle"], *b["size"]],
                                                                            abs=1e-9)  # fmt: skip


def test_cli_and_run_config_take_the_filter(tmp_path, capsys):
    from evalkit import datasets
    from evalkit.cli import main
    from evalkit.config import load_config
    from evalkit.layout import read_layouts

    out = tmp_path / "rooms.jsonl"
    args = ["data", "threedfront", "--front", str(FRONT), "--future", str(FUTURE),
            "--splits", str(STRESS / "splits.csv"), "--filter", "atiss",
            "--invalid-rooms", str(STRESS / "invalid_rooms.txt"), "--blacklist", str(STRESS / "black_list.txt"),
            "--no-augment", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    assert [lay.id for lay in read_layouts(out)] == ["MasterBedroom-101", "Bedroom-201"]
    printed = capsys.readouterr().out
    assert "17 rooms of the type, 2 kept; dropped: atiss:scale 3," in printed and "atiss:not_in_splits 1" in printed
    assert main(args[:-2] + ["--split", "val", "--out", str(out)]) == 0
    assert [lay.id for lay in read_layouts(out)] == ["Bedroom-201"]  # h3's room: ATISS dropped h2's first

    cfg = tmp_path / "run.toml"
    cfg.write_text(f'[data]\nkind = "threedfront"\nfront = "{FRONT}"\nfuture = "{FUTURE}"\n'
                   f'splits = "{STRESS / "splits.csv"}"\nfilter = "atiss"\nblacklist = "{STRESS / "black_list.txt"}"\n'
                   '[sources.random]\nsampler = "random"\n')  # fmt: skip
    data = load_config(cfg).data
    assert data["filter"] == "atiss" and data["invalid_rooms"] is None
    # without the invalid-room list, Bedroom-602 (train) is kept
    assert [lay.id for lay in datasets.load(data, "train")] == ["MasterBedroom-101", "Bedroom-602"]
    cfg.write_text(cfg.read_text().replace('filter = "atiss"\n', ""))
    with pytest.raises(InputError, match=r"run\.toml:6: data\.blacklist: needs filter = \"atiss\""):
        load_config(cfg)
