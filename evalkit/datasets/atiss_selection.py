"""ATISS's own selection of 3D-FRONT rooms, rule by rule, so ``filter = "atiss"`` keeps exactly the
rooms ATISS's preprocessing keeps (the paper's validation split is ATISS's).

Two stages, as in ATISS. While parsing a house (every room, of any type, in file order; houses in
sorted file-name order) a room goes when a furniture child has a scale component below 1e-5 (a
mirrored model's negative scale included) or above 5, or when it has at most one furniture child;
a room that survives both claims its instance id, and a later room with a claimed id goes. Then the
room type's filter chain, first failing rule first: at least 3 boxes; at most 13 (bedrooms) or 21
(living and dining rooms; libraries have no upper bound); every box's fine label in the room type's
table (:data:`evalkit.datasets.categories.ATISS_TABLES`); the room not in the invalid-room list and
no box's model in the blacklist (both files optional here); a double, single or kids bed (bedrooms);
the boxes' top at most 4 m and bottom at least -0.005 m; the floor's x and z extents each at most
6 m (bedrooms, libraries) or 12 m; the room in the split file. A "box" is every furniture child
whose furniture entry is valid, whatever its label.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from evalkit.datasets.categories import ATISS_TABLES
from evalkit.errors import InputError

SCALE_MIN, SCALE_MAX = 1e-5, 5.0  # a furniture child's scale components must lie in [min, max]
MIN_FURNITURE = 2  # parse time: rooms with fewer furniture children go
MIN_BOXES = 3
MAX_TOP = 4.0  # metres, the highest box corner (y)
MIN_BOTTOM = -0.005  # metres, the lowest box corner (y)
BEDS = ("double_bed", "single_bed", "kids_bed")


@dataclass(frozen=True)
class RoomRules:
    """ATISS's filter settings for one room type."""

    max_boxes: int | None
    floor_limit: float  # metres, the floor's x and z extents each
    needs_bed: bool


RULES: dict[str, RoomRules] = {
    "bedroom": RoomRules(13, 6.0, True),
    "livingroom": RoomRules(21, 12.0, False),
    "diningroom": RoomRules(21, 12.0, False),
    "library": RoomRules(None, 6.0, False),
}

# Reasons a room is dropped, in the order ATISS applies them (the counts report the first one).
REASONS = ("scale", "one_furniture", "duplicate_instance", "few_boxes", "many_boxes", "label", "invalid_room",
           "blacklisted_model", "no_bed", "too_tall", "below_floor", "floor_too_large", "not_in_splits")  # fmt: skip


@dataclass(frozen=True)
class Box:
    """What ATISS's rules see of one furniture child."""

    label: str  # the fine label in ATISS's form (categories.atiss_label)
    jid: str
    bottom: float  # lowest and highest y of its placed bounding box, metres
    top: float


def parse_drop(scales: Sequence[Sequence[float]]) -> str | None:
    """ATISS's parse-time reason to drop a room, from its furniture children's scales (one per valid
    furniture child), or ``None``."""
    for s in scales:
        if any(v < SCALE_MIN for v in s) or any(v > SCALE_MAX for v in s):
            return "scale"
    return "one_furniture" if len(scales) < MIN_FURNITURE else None


def read_id_list(path: str | os.PathLike) -> frozenset[str]:
    """One id a line (ATISS's invalid-room list and model blacklist), stripped as ATISS strips them."""
    p = Path(path)
    try:
        with open(p, encoding="utf-8") as fh:
            return frozenset(line.strip() for line in fh)
    except FileNotFoundError:
        raise InputError(p, None, None, "no such file") from None
    except UnicodeDecodeError:
        raise InputError(p, None, None, "not UTF-8 text") from None


class Selection:
    """ATISS's filter chain for one room type, with the user's invalid-room list and blacklist."""

    def __init__(self, room_type: str, invalid_rooms: Iterable[str] = (), blacklist: Iterable[str] = ()):
        self.room_type = room_type
        self.rules = RULES[room_type]
        self.table = ATISS_TABLES[room_type]
        self.invalid_rooms = frozenset(invalid_rooms)
        self.blacklist = frozenset(blacklist)

    def reject(self, instance_id: str, boxes: Sequence[Box], floor_extent: tuple[float, float] | None) -> str | None:
        """The first rule the room fails (a name of :data:`REASONS`, or ``"no_floor"`` where ATISS would
        need a floor it lacks), or ``None`` when ATISS keeps it (the split apart)."""
        r = self.rules
        if len(boxes) < MIN_BOXES:
            return "few_boxes"
        if r.max_boxes is not None and len(boxes) > r.max_boxes:
            return "many_boxes"
        if not all(b.label in self.table for b in boxes):
            return "label"
        if instance_id in self.invalid_rooms:
            return "invalid_room"
        if any(b.jid in self.blacklist for b in boxes):
            return "blacklisted_model"
        if r.needs_bed and not any(self.table[b.label] in BEDS for b in boxes):
            return "no_bed"
        if max(b.top for b in boxes) > MAX_TOP:
            return "too_tall"
        if min(b.bottom for b in boxes) < MIN_BOTTOM:
            return "below_floor"
        if floor_extent is None:
            return "no_floor"
        if not (floor_extent[0] <= r.floor_limit and floor_extent[1] <= r.floor_limit):
            return "floor_too_large"
        return None
