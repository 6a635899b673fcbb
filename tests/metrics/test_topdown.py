"""Top-down images: the fitted frame and the fixed window (ATISS's framing)."""

from __future__ import annotations

import numpy as np
import pytest

from evalkit.errors import EvalkitError
from evalkit.layout import FloorPlan, Layout, Object
from evalkit.metrics import topdown
from evalkit.metrics.inception import image_hash


def room(width: float, depth: float, cx: float = 0.0, cy: float = 0.0, objects=()) -> Layout:
    return Layout("r", "bedroom", FloorPlan.rectangle(width, depth, cx, cy), tuple(objects))


def drawn_extent(index: np.ndarray) -> tuple[int, int]:
    """Columns and rows that are not background: the floor and its wall line, ``size // 128`` pixels
    wide across the floor's edge (PIL draws a horizontal edge's a pixel further out than a vertical
    one's), so an extent is the floor's to 4 pixels."""
    inside = index != 0
    return int(inside.any(0).sum()), int(inside.any(1).sum())


def test_a_window_shows_the_same_metres_per_pixel_for_every_room():
    size = 256
    # a 4 x 4 m room at ATISS's bedroom window covers 4 / 6.2 of the side, wherever the room lies
    for cx, cy in ((0.0, 0.0), (17.3, -4.2)):
        img = topdown.draw_indices([room(4, 4, cx, cy)], size, window=3.1)[0]
        cols, rows = drawn_extent(img)
        assert abs(cols - size * 4 / 6.2) <= 4 and abs(rows - size * 4 / 6.2) <= 4
        # centred: as many background columns on each side
        left = int(np.argmax((img != 0).any(0)))
        assert abs(left - (size - cols) / 2) <= 1
    # a 2 x 3 m room: each side at the same scale, not stretched to fill the image
    cols, rows = drawn_extent(topdown.draw_indices([room(2, 3)], size, window=3.1)[0])
    assert abs(cols - size * 2 / 6.2) <= 4 and abs(rows - size * 3 / 6.2) <= 4
    # the fitted frame fills the image with the longer side (and its 0.6 m margins)
    cols, rows = drawn_extent(topdown.draw_indices([room(2, 3)], size)[0])
    assert abs(rows - size * 3 / 4.2) <= 4 and abs(cols - size * 2 / 4.2) <= 4


def test_what_lies_outside_the_window_is_cut_off():
    bed = Object("bed", 2.5, 0.0, 1.6, 2.0)  # reaches x = 3.3 m, past the window's 3.1
    img = topdown.draw_indices([room(8, 8, objects=[bed])], 124, window=3.1)[0]
    assert (img != 0).all()  # the 8 m floor covers the whole 6.2 m window: no background at all
    bed_id = topdown._FIRST_CATEGORY + topdown.CATEGORY_ID["bed"]
    assert (img[:, -1] == bed_id).any()  # the bed runs into the right edge
    assert img.shape == (124, 124)


def test_the_fitted_frame_is_unchanged_and_is_a_window_of_its_own_half_side():
    lay = room(3.0, 3.0, 1.0, 2.0, [Object("wardrobe_cabinet", 1.0, 2.0, 1.2, 0.6, 0.3)])
    fitted = topdown.draw_indices([lay], 96)
    assert topdown.frame(lay) == (1.0 - 2.1, 2.0 + 2.1, 4.2)
    assert np.array_equal(fitted, topdown.draw_indices([lay], 96, window=None))
    assert np.array_equal(fitted, topdown.draw_indices([lay], 96, window=2.1))  # a square room's own frame
    assert np.array_equal(topdown.draw(lay, 96), topdown.colorize(fitted)[0])


def test_windows_give_different_images_and_so_different_feature_keys():
    lay = room(4, 3, objects=[Object("side_table", 0.5, 0.5, 0.4, 0.4)])
    images = [topdown.draw_indices([lay], 64, window=w)[0] for w in (None, 3.1, 6.2)]
    keys = {image_hash(img, topdown.PALETTE) for img in images}
    assert len(keys) == 3


def test_a_window_must_be_positive():
    for bad in (0.0, -3.1, float("nan")):
        with pytest.raises(EvalkitError, match="half side in metres"):
            topdown.draw_indices([room(4, 4)], 32, window=bad)


def test_atiss_windows_cover_the_room_types_evalkit_reads():
    from evalkit.datasets.threedfront import ROOM_TYPES

    assert set(topdown.ATISS_WINDOWS) == set(ROOM_TYPES)
    assert topdown.ATISS_WINDOWS["bedroom"] == 3.1 and topdown.ATISS_WINDOWS["livingroom"] == 6.2
