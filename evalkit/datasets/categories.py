"""The one category table: 3D-FUTURE's fine labels and ATISS's coarse classes -> evalkit categories.

ATISS trains on coarse classes made from 3D-FUTURE's fine labels by one table per room type
(bedrooms merge, for instance, every corner/side, round end and dining table into ``table``). The
3D-FRONT reader and the ATISS adapter both go through :data:`ATISS_CLASSES`, so a ground-truth
room and an ATISS layout of the same room type count categories alike: a fine label listed in the
room type's ATISS table becomes ``ATISS_CLASSES[table[label]]``; any other label falls back to
:data:`FINE_LABELS` (labels ATISS's table for the room type lacks: floor lamps in bedrooms, say).
Labels are compared in ATISS's form (:func:`atiss_label`: lower case, ``"/"`` between parts).
"""

from __future__ import annotations

from evalkit.layout import CATEGORY_ID

# ATISS's fine -> coarse tables (facts about ATISS's data: scene_synthesis/datasets/base.py), keyed
# in ATISS's label form.  Dining rooms use the living-room table.
_BEDROOM = {
    "desk": "desk", "nightstand": "nightstand", "king-size bed": "double_bed", "single bed": "single_bed",
    "kids bed": "kids_bed", "ceiling lamp": "ceiling_lamp", "pendant lamp": "pendant_lamp",
    "bookcase/jewelry armoire": "bookshelf", "tv stand": "tv_stand", "wardrobe": "wardrobe",
    "lounge chair/cafe chair/office chair": "chair", "dining chair": "chair", "classic chinese chair": "chair",
    "armchair": "armchair", "dressing table": "dressing_table", "dressing chair": "dressing_chair",
    "corner/side table": "table", "dining table": "table", "round end table": "table",
    "drawer chest/corner cabinet": "cabinet", "sideboard/side cabinet/console table": "cabinet",
    "children cabinet": "children_cabinet", "shelf": "shelf", "footstool/sofastool/bed end stool/stool": "stool",
    "coffee table": "coffee_table", "loveseat sofa": "sofa", "three-seat/multi-seat sofa": "sofa",
    "l-shaped sofa": "sofa", "lazy sofa": "sofa", "chaise longue sofa": "sofa",
}  # fmt: skip
_SHARED = {  # the living-room and library tables agree on these
    "bookcase/jewelry armoire": "bookshelf", "desk": "desk", "pendant lamp": "pendant_lamp",
    "ceiling lamp": "ceiling_lamp", "lounge chair/cafe chair/office chair": "lounge_chair",
    "dining chair": "dining_chair", "dining table": "dining_table", "corner/side table": "corner_side_table",
    "classic chinese chair": "chinese_chair", "armchair": "armchair", "shelf": "shelf",
    "sideboard/side cabinet/console table": "console_table", "footstool/sofastool/bed end stool/stool": "stool",
    "barstool": "stool", "round end table": "round_end_table", "loveseat sofa": "loveseat_sofa",
    "drawer chest/corner cabinet": "cabinet", "wardrobe": "wardrobe", "three-seat/multi-seat sofa": "multi_seat_sofa",
    "wine cabinet": "wine_cabinet", "coffee table": "coffee_table", "lazy sofa": "lazy_sofa",
    "children cabinet": "cabinet", "chaise longue sofa": "chaise_longue_sofa", "l-shaped sofa": "l_shaped_sofa",
}  # fmt: skip
_LIVINGROOM = {**_SHARED, "tv stand": "tv_stand"}
_LIBRARY = {**_SHARED, "dressing table": "dressing_table", "dressing chair": "dressing_chair"}

# evalkit room type -> ATISS's fine -> coarse table for it
ATISS_TABLES: dict[str, dict[str, str]] = {
    "bedroom": _BEDROOM, "livingroom": _LIVINGROOM, "diningroom": _LIVINGROOM, "library": _LIBRARY,
}  # fmt: skip

# ATISS coarse class -> evalkit category: every class of the tables above, and the door and window
# classes of an ATISS retrained with openings.  Judgement calls: the bedroom's ``table`` gathers
# corner/side and round end tables (and the rare dining table in a bedroom), so it is a side table;
# ``cabinet`` (drawer chests, with sideboards in bedrooms and children's cabinets elsewhere) is a
# dresser; ``stool`` (footstools, with barstools outside bedrooms) an ottoman; a nightstand a stand.
ATISS_CLASSES: dict[str, str] = {
    "double_bed": "bed", "single_bed": "single_bed", "kids_bed": "kids_bed",
    "nightstand": "stand", "wardrobe": "wardrobe_cabinet", "cabinet": "dresser",
    "children_cabinet": "children_cabinet", "bookshelf": "shelving", "shelf": "shelving", "wine_cabinet": "shelving",
    "ceiling_lamp": "chandelier", "pendant_lamp": "chandelier",
    "chair": "chair", "dining_chair": "chair", "dressing_chair": "chair", "lounge_chair": "lounge_chair",
    "chinese_chair": "special_chair", "armchair": "armchair", "stool": "ottoman",
    "desk": "desk", "dressing_table": "dressing_table", "coffee_table": "coffee_table", "table": "side_table",
    "dining_table": "table", "corner_side_table": "side_table", "round_end_table": "side_table",
    "console_table": "sideboard", "tv_stand": "tv_stand",
    "sofa": "sofa", "multi_seat_sofa": "sofa", "loveseat_sofa": "sofa", "lazy_sofa": "sofa",
    "chaise_longue_sofa": "sofa", "l_shaped_sofa": "shaped_sofa",
    "door": "door", "window": "window",
}  # fmt: skip

# 3D-FUTURE fine label (ATISS's form) -> evalkit category, for labels outside the room type's ATISS
# table and where no room type is known.  Absent = dropped (Wall Lamp has no floor footprint).
# Each label an ATISS table lists lands where the living-room table's class does, except barstool
# and children cabinet, which that table merges into stool and cabinet.
FINE_LABELS: dict[str, str] = {
    "king-size bed": "bed", "double bed": "bed", "bed frame": "bed", "single bed": "single_bed",
    "kids bed": "kids_bed", "bunk bed": "kids_bed",
    "three-seat/multi-seat sofa": "sofa", "three-seat/multi-person sofa": "sofa", "loveseat sofa": "sofa",
    "lazy sofa": "sofa", "chaise longue sofa": "sofa", "l-shaped sofa": "shaped_sofa", "u-shaped sofa": "shaped_sofa",
    "dining table": "table", "desk": "desk", "coffee table": "coffee_table", "tea table": "coffee_table",
    "corner/side table": "side_table", "round end table": "side_table", "nightstand": "stand",
    "dressing table": "dressing_table",
    "wardrobe": "wardrobe_cabinet", "children cabinet": "children_cabinet", "drawer chest/corner cabinet": "dresser",
    "sideboard/side cabinet/console table": "sideboard", "bookcase/jewelry armoire": "shelving", "shelf": "shelving",
    "wine cabinet": "shelving", "tv stand": "tv_stand",
    "dining chair": "chair", "dressing chair": "chair", "lounge chair/cafe chair/office chair": "lounge_chair",
    "armchair": "armchair", "classic chinese chair": "special_chair", "hanging chair": "special_chair",
    "barstool": "barstool", "footstool/sofastool/bed end stool/stool": "ottoman",
    "floor lamp": "floor_lamp", "table lamp": "indoor_lamp", "pendant lamp": "chandelier", "ceiling lamp": "chandelier",
}  # fmt: skip

for _table in (ATISS_CLASSES, FINE_LABELS):
    for _cat in _table.values():
        assert _cat in CATEGORY_ID and _cat != "room", _cat
for _fine_to_coarse in ATISS_TABLES.values():
    assert set(_fine_to_coarse.values()) <= set(ATISS_CLASSES)


def atiss_label(category: str | None) -> str:
    """A 3D-FUTURE ``category`` as ATISS labels it: lower case with ``" / "`` made ``"/"``;
    ``None`` is ``"unknown_category"``."""
    return "unknown_category" if category is None else category.lower().replace(" / ", "/")


def fine_key(category: str) -> str:
    """The table key of a 3D-FUTURE category, forgiving spacing: ``"Corner / Side  Table"`` ->
    ``"corner/side table"``."""
    return "/".join(" ".join(part.split()) for part in category.lower().split("/"))


def atiss_class(category: str | None, room_type: str) -> str | None:
    """ATISS's coarse class of a 3D-FUTURE category in a room of ``room_type``, or ``None`` when
    ATISS's table for that room type does not list it (ATISS then drops the room)."""
    table = ATISS_TABLES.get(room_type)
    return None if table is None else table.get(atiss_label(category))


def evalkit_category(category: str | None, room_type: str | None = None) -> str | None:
    """The evalkit category of a 3D-FUTURE fine ``category`` in a room of ``room_type`` (``None``:
    no room type), or ``None`` when it has none (the object is dropped)."""
    if category is None:
        return None
    key = fine_key(category)
    coarse = ATISS_TABLES.get(room_type or "", {}).get(key)
    return ATISS_CLASSES[coarse] if coarse is not None else FINE_LABELS.get(key)
