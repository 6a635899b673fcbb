"""One category table: a 3D-FUTURE label read by the 3D-FRONT reader and the ATISS class ATISS makes
of it, decoded by the ATISS adapter, land in the same evalkit category."""

from __future__ import annotations

import json
import math

import pytest
import torch

from baselines import atiss
from evalkit.datasets import categories
from evalkit.datasets.threedfront import read_dataset
from evalkit.layout import CATEGORY_ID, FloorPlan

# ATISS's stock bedroom class list (its dataset_stats.txt for 3D-FRONT bedrooms), start/end apart
STOCK_BEDROOM = ["armchair", "bookshelf", "cabinet", "ceiling_lamp", "chair", "children_cabinet", "coffee_table",
                 "desk", "double_bed", "dressing_chair", "dressing_table", "kids_bed", "nightstand", "pendant_lamp",
                 "shelf", "single_bed", "sofa", "stool", "table", "tv_stand", "wardrobe"]  # fmt: skip
# the 3D-FUTURE categories as model_info.json spells them
FUTURE_LABELS = ["Children Cabinet", "Nightstand", "Bookcase / jewelry Armoire", "Wardrobe", "Coffee Table",
                 "Corner/Side Table", "Sideboard / Side Cabinet / Console Table", "Wine Cabinet", "TV Stand",
                 "Drawer Chest / Corner cabinet", "Shelf", "Round End Table", "King-size Bed", "Bunk Bed", "Bed Frame",
                 "Single bed", "Kids Bed", "Dining Chair", "Lounge Chair / Cafe Chair / Office Chair", "Dressing Chair",
                 "Classic Chinese Chair", "Barstool", "Dressing Table", "Dining Table", "Desk",
                 "Three-Seat / Multi-seat Sofa", "armchair", "Loveseat Sofa", "L-shaped Sofa", "Lazy Sofa",
                 "Chaise Longue Sofa", "Footstool / Sofastool / Bed End Stool / Stool", "Pendant Lamp",
                 "Ceiling Lamp"]  # fmt: skip


def test_the_adapter_uses_the_shared_table():
    assert atiss.CLASS_MAP is categories.ATISS_CLASSES
    assert set(STOCK_BEDROOM) <= set(categories.ATISS_CLASSES)
    for table in categories.ATISS_TABLES.values():
        assert set(table.values()) <= set(categories.ATISS_CLASSES)
    assert set(categories.ATISS_CLASSES.values()) <= set(CATEGORY_ID)


def test_every_3d_future_label_has_a_category_in_every_room_type():
    for rt in categories.ATISS_TABLES:
        for label in FUTURE_LABELS:
            assert categories.evalkit_category(label, rt) in CATEGORY_ID, (rt, label)
    # every label ATISS's tables know is a 3D-FUTURE label in ATISS's form
    known = {categories.atiss_label(x) for x in FUTURE_LABELS}
    for table in categories.ATISS_TABLES.values():
        assert set(table) <= known


def house_with_every_label(tmp_path, labels):
    future = tmp_path / "future"
    future.mkdir()
    info = [{"model_id": f"m{i}", "category": lab} for i, lab in enumerate(labels)]
    (future / "model_info.json").write_text(json.dumps(info))
    floor = {"uid": "floor", "jid": "", "type": "Floor", "xyz": [0, 0, 0, 9, 0, 0, 9, 0, 9, 0, 0, 9],
             "faces": [0, 2, 1, 0, 3, 2]}  # fmt: skip
    furniture = [{"uid": f"f{i}", "jid": f"m{i}", "valid": True, "bbox": [0.4, 0.5, 0.3]} for i in range(len(labels))]
    children = [{"ref": "floor", "pos": [0, 0, 0], "rot": [0, 0, 0, 1], "scale": [1, 1, 1]}]
    children += [{"ref": f"f{i}", "pos": [0.5 + (i % 8), 0, 0.5 + i // 8], "rot": [0, 0, 0, 1], "scale": [1, 1, 1]}
                 for i in range(len(labels))]  # fmt: skip
    front = tmp_path / "front"
    front.mkdir()
    rooms = [{"type": t, "instanceid": f"{t}-1", "children": children}
             for t in ("Bedroom", "LivingRoom", "DiningRoom", "Library")]  # fmt: skip
    (front / "h.json").write_text(json.dumps({"furniture": furniture, "mesh": [floor], "scene": {"room": rooms}}))
    return front, future


@pytest.mark.parametrize("room_type", ["bedroom", "livingroom", "diningroom", "library"])
def test_reader_and_adapter_put_each_label_in_one_category(tmp_path, room_type):
    table = categories.ATISS_TABLES[room_type]
    labels = [x for x in FUTURE_LABELS if categories.atiss_label(x) in table]
    front, future = house_with_every_label(tmp_path, labels)
    (layout,) = read_dataset(front, future, room_type=room_type, augment=False)
    read_side = [o.category for o in layout.furniture]
    # ATISS's side: the coarse class of each label, as boxes the adapter decodes
    classes = sorted(set(table.values())) + ["start", "end"]
    codec = atiss.BoxCodec(atiss.Bounds((-3, 0, -3, 3, 3, 3), (0, 0, 0, 2, 2, 2), (-math.pi, math.pi), tuple(classes)))
    names = [table[categories.atiss_label(x)] for x in labels]
    boxes = {"class_labels": torch.eye(len(classes))[[classes.index(n) for n in names]][None],
             "translations": torch.zeros(1, len(names), 3), "sizes": torch.zeros(1, len(names), 3),
             "angles": torch.zeros(1, len(names), 1)}  # fmt: skip
    objs, unknown = codec.decode(boxes, FloorPlan.rectangle(4, 4))
    assert unknown == []
    assert read_side == [o.category for o in objs]
    assert len(read_side) == len(labels)
