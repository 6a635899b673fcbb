"""Top-down raster images of layouts for the distribution metrics (FID, KID, SCA).

An orthographic 2D drawing with PIL, not the 3D renderer, so a run's thousands of layouts take
seconds: the floor plan, furniture footprints filled by category colour with a facing tick, doors
and windows. The colours and the framing are the report's plans' (:mod:`evalkit.plot`): the floor
colour and outline, the category palette, objects on top of others drawn last and lighter, and a
view of the floor plan's bounds with 0.6 m around them (square: the longer side fills the image).
The framing depends on the floor plan only, so every source of a floor plan is drawn alike.

A fixed window (``window=``, a half side in metres) frames every room alike instead, as ATISS's
top-down renders do: the square ``[c - window, c + window]²`` around the centre ``c`` of the floor
plan's bounding box (ATISS centres a room at its floor mesh's bounding-box centre), at the same
metres per pixel for every room; whatever lies outside is cut off at the image's edge.
:data:`ATISS_WINDOWS` holds ATISS's half sides per room type (:mod:`evalkit.metrics.protocol`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from evalkit.errors import EvalkitError
from evalkit.layout import CATEGORIES, CATEGORY_ID, Layout
from evalkit.plot import CATEGORY_COLORS

PAD = 0.6  # metres around the floor plan's bounds, as the report's plans
FLOOR = (0xF2, 0xEF, 0xE9)
WALL = (0x33, 0x33, 0x33)
TICK = (0x11, 0x11, 0x11)
BACKGROUND = (255, 255, 255)
ABOVE = frozenset({"television", "computer", "indoor_lamp", "chandelier"})  # drawn last, as in plot.py
# ATISS's orthographic half sides (metres): 3.1 by default, 6.2 for living and dining rooms
ATISS_WINDOWS: dict[str, float] = {"bedroom": 3.1, "livingroom": 6.2, "diningroom": 6.2, "library": 3.1}


def _blend(color: tuple[float, float, float], alpha: float) -> tuple[int, int, int]:
    """A category colour laid over the floor with the plans' opacity."""
    return tuple(int(round(255 * alpha * c + (1 - alpha) * f)) for c, f in zip(color, FLOOR, strict=True))


FILL = {c: _blend(rgb, 0.55 if c in ABOVE else 0.85) for c, rgb in CATEGORY_COLORS.items()}
_BACKGROUND, _FLOOR, _WALL, _TICK, _FIRST_CATEGORY = range(5)
PALETTE = np.zeros((256, 3), dtype=np.uint8)  # palette index -> RGB
PALETTE[[_BACKGROUND, _FLOOR, _WALL, _TICK]] = [BACKGROUND, FLOOR, WALL, TICK]
PALETTE[_FIRST_CATEGORY : _FIRST_CATEGORY + len(CATEGORIES)] = [FILL[c] for c in CATEGORIES]


def frame(layout: Layout, window: float | None = None) -> tuple[float, float, float]:
    """``(x0, y_top, side)``: the square of the floor plane an image shows (metres), centred on the
    floor plan's bounding box: fitted to the floor plan (``window=None``) or ``2 * window`` wide."""
    xmin, ymin, xmax, ymax = layout.floor_plan.bounds
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    if window is not None:
        return cx - window, cy + window, 2 * window
    side = max(xmax - xmin, ymax - ymin) + 2 * PAD
    return cx - side / 2, cy + side / 2, side


def _corners(objs: np.ndarray) -> np.ndarray:
    """(N, 5) rows ``x, y, w, d, theta`` -> (N, 4, 2) corners (the order of evalkit.geometry.corners)."""
    x, y, w, d, t = objs.T
    c, s = np.cos(t), np.sin(t)
    lat = np.stack([c, s], -1)  # lateral direction
    fac = np.stack([-s, c], -1)  # facing direction
    sw = np.array([-1, 1, 1, -1])[None, :, None] * (w / 2)[:, None, None]
    sd = np.array([-1, -1, 1, 1])[None, :, None] * (d / 2)[:, None, None]
    return np.stack([x, y], -1)[:, None] + sw * lat[:, None] + sd * fac[:, None]


def draw(layout: Layout, size: int = 256, *, window: float | None = None) -> np.ndarray:
    """One layout as a ``(size, size, 3)`` uint8 RGB image (``window``: as :func:`draw_indices`)."""
    return colorize(draw_indices([layout], size, window=window))[0]


def colorize(index: np.ndarray) -> np.ndarray:
    """Palette indices ``(..., H, W)`` uint8 -> RGB ``(..., H, W, 3)`` uint8."""
    return PALETTE[index]


def draw_indices(layouts: Sequence[Layout], size: int = 256, *, window: float | None = None) -> np.ndarray:
    """``(B, size, size)`` uint8 palette indices (:data:`PALETTE`; :func:`colorize` gives RGB).

    ``window`` (metres, > 0): every image shows ``[c - window, c + window]²`` around its floor
    plan's bounding-box centre ``c``, clipped at the edges; ``None`` fits each image to its floor
    plan (:func:`frame`). Every coordinate of the batch is transformed in one numpy pass; only PIL's
    fills are per object."""
    if window is not None and not (np.isfinite(window) and window > 0):
        raise EvalkitError(f"the top-down window is a half side in metres > 0, got {window!r}")
    if not layouts:
        return np.empty((0, size, size), dtype=np.uint8)
    frames = np.array([frame(lay, window) for lay in layouts])  # (B, 3)
    k = size / frames[:, 2]
    counts = [len(lay.objects) for lay in layouts]
    owner = np.repeat(np.arange(len(layouts)), counts)
    rows = np.array([[o.x, o.y, o.w, o.d, o.theta] for lay in layouts for o in lay.objects], dtype=float).reshape(-1, 5)
    tick = np.maximum(0.12, 0.35 * rows[:, 3])
    tips = rows[:, :2] + tick[:, None] * np.stack([-np.sin(rows[:, 4]), np.cos(rows[:, 4])], -1)
    pts = np.concatenate([_corners(rows), rows[:, None, :2], tips[:, None]], axis=1)  # (M, 6, 2)
    pts = _to_pixels(pts, frames[owner], k[owner]).reshape(-1, 12)
    boxes, ticks = pts[:, :8].tolist(), pts[:, 8:].tolist()
    width = max(1, size // 128)
    # Draw palette indices into one 8-bit image (1 byte a pixel: a copy out costs a memcpy), then
    # colour the whole batch with one lookup.
    img = Image.new("L", (size, size), 0)
    core = ImageDraw.Draw(img).draw  # PIL's drawing core: fills without per-call colour parsing
    index = np.empty((len(layouts), size, size), dtype=np.uint8)
    start = 0
    for b, lay in enumerate(layouts):
        core.draw_rectangle((0, 0, size - 1, size - 1), _BACKGROUND, 1)
        floor = _to_pixels(np.asarray(lay.floor_plan.vertices)[None], frames[b : b + 1], k[b : b + 1])
        floor = floor.reshape(-1).tolist()
        core.draw_polygon(floor, _FLOOR, 1)
        core.draw_polygon(floor, _WALL, 0, width)
        objs = lay.objects
        for i in sorted(range(len(objs)), key=lambda i: objs[i].category in ABOVE):
            core.draw_polygon(boxes[start + i], _FIRST_CATEGORY + CATEGORY_ID[objs[i].category], 1)
            if not objs[i].is_opening:
                core.draw_lines(ticks[start + i], _TICK, 1)
        start += len(objs)
        index[b] = np.frombuffer(img.tobytes(), dtype=np.uint8).reshape(size, size)
    return index


def save_png(index: np.ndarray, path) -> None:
    """Write one image of palette indices as an 8-bit palette PNG (atomically)."""
    from evalkit.io import atomic_write

    img = Image.frombytes("P", (index.shape[1], index.shape[0]), np.ascontiguousarray(index).tobytes())
    img.putpalette(PALETTE.reshape(-1).tolist())
    with atomic_write(path, "wb") as fh:
        img.save(fh, format="png", compress_level=1)


def _to_pixels(pts: np.ndarray, frames: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(M, P, 2) metres -> pixel coordinates (column, row) of each point's frame."""
    col = (pts[..., 0] - frames[:, None, 0]) * k[:, None]
    row = (frames[:, None, 1] - pts[..., 1]) * k[:, None]
    return np.stack([col, row], -1)
