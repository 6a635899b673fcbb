"""Top-down plan images of layouts (matplotlib): the floor plan, footprints coloured by category
with labels and facing arrows, doors and windows, colliding pairs and blocked interaction regions
highlighted, and the layout's ergonomic loss in the title."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.patches import FancyArrow, Polygon  # noqa: E402

from evalkit import collisions, ergonomics, geometry  # noqa: E402
from evalkit.io import atomic_write  # noqa: E402
from evalkit.layout import CATEGORIES, Layout, to_batch  # noqa: E402

# One colour per category, shared by every figure of the project (and the renderer's palette).
_BASE = plt.get_cmap("tab20").colors + plt.get_cmap("tab20b").colors
CATEGORY_COLORS: dict[str, tuple[float, float, float]] = {
    c: tuple(_BASE[(i * 7) % len(_BASE)][:3]) for i, c in enumerate(CATEGORIES)
}
CATEGORY_COLORS["door"] = (0.55, 0.35, 0.17)
CATEGORY_COLORS["window"] = (0.35, 0.7, 0.95)

_SHORT = {
    "wardrobe_cabinet": "wardrobe", "children_cabinet": "kids cabinet", "dressing_table": "dressing tbl",
    "coffee_table": "coffee tbl", "television": "tv", "indoor_lamp": "lamp", "floor_lamp": "floor lamp",
}  # fmt: skip


def _safe_name(layout_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", layout_id).strip("_") or "layout"


def plot_layouts(layouts: Sequence[Layout], out_dir: str | Path, *, dpi: int = 110,
                 names: Sequence[str] | None = None) -> list[Path]:  # fmt: skip
    """Write ``<out_dir>/<id>.png`` for every layout (ids made file-safe, or ``names``); returns the paths."""
    out_dir = Path(out_dir)
    if not layouts:
        return []
    batch = to_batch(layouts, dtype=torch.float64)
    with torch.no_grad():
        rep = collisions.check(batch)
        acc = ergonomics.access_regions(batch)
        res = ergonomics.score(batch)
        corner = geometry.corners(batch.boxes)
    paths = []
    for b, lay in enumerate(layouts):
        path = out_dir / f"{names[b] if names is not None else _safe_name(lay.id)}.png"
        fig = _figure(lay, b, rep, acc, corner[b].numpy(), float(res.ergo[b]), float(res.ergo_raw[b]))
        with atomic_write(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=dpi)
        plt.close(fig)
        paths.append(path)
    return paths


def _figure(lay: Layout, b: int, rep, acc, corners, ergo: float, ergo_raw: float):
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    ax.add_patch(Polygon(lay.floor_plan.vertices, closed=True, facecolor="#f2efe9", edgecolor="#333333",
                         linewidth=2.5, zorder=0))  # fmt: skip
    offending = rep.offending(b)
    bad = {i for i, j, _ in offending} | {j for i, j, _ in offending}
    outside = rep.outside()[b].tolist()
    # interaction regions, shaded by how blocked they are
    for i in range(len(lay.objects)):
        for r in range(2):
            if not bool(acc.mask[b, i, r]):
                continue
            frac = float(acc.blocked[b, i, r])
            rc = geometry.corners(acc.boxes[b, i, r]).numpy()
            blocked = frac > 0.05
            ax.add_patch(Polygon(rc, closed=True, facecolor=(0.9, 0.1, 0.1, min(0.6, 0.15 + frac)) if blocked
                                 else (0.2, 0.6, 0.2, 0.06), edgecolor=(0.8, 0.1, 0.1) if blocked else (0.3, 0.6, 0.3),
                                 linestyle="--", linewidth=0.8, zorder=1))  # fmt: skip
    order = sorted(range(len(lay.objects)), key=lambda i: lay.objects[i].category in ("television", "computer",
                   "indoor_lamp", "chandelier"))  # fmt: skip
    for i in order:
        o = lay.objects[i]
        color = CATEGORY_COLORS[o.category]
        above = o.category in ("television", "computer", "indoor_lamp", "chandelier")
        edge = "#d00000" if i in bad or outside[i] else "#222222"
        lw = 2.2 if i in bad or outside[i] else 0.8
        ax.add_patch(Polygon(corners[i], closed=True, facecolor=(*color, 0.55 if above else 0.85),
                             edgecolor=edge, linewidth=lw, zorder=3 if above else 2,
                             hatch="///" if outside[i] else None))  # fmt: skip
        if o.category not in ("door", "window"):
            u = (-math.sin(o.theta), math.cos(o.theta))
            length = max(0.12, 0.35 * o.d)
            ax.add_patch(FancyArrow(o.x, o.y, u[0] * length, u[1] * length, width=0.015,
                                    head_width=0.08, head_length=0.07, color="#111111",
                                    length_includes_head=True, zorder=4))  # fmt: skip
            # objects standing on others get their label above the centre, the rest below it
            ax.text(o.x, o.y + 0.06 if above else o.y - 0.06, _SHORT.get(o.category, o.category.replace("_", " ")),
                    ha="center", va="bottom" if above else "top", fontsize=6.5, zorder=5,
                    bbox={"boxstyle": "round,pad=0.12", "fc": "white", "ec": "none", "alpha": 0.7})  # fmt: skip
    for i, j, ratio in offending:
        a, c = lay.objects[i], lay.objects[j]
        ax.plot([a.x, c.x], [a.y, c.y], color="#d00000", linewidth=1.5, zorder=6)
        ax.text((a.x + c.x) / 2, (a.y + c.y) / 2, f"{ratio:.0%}", color="#d00000", fontsize=7,
                fontweight="bold", zorder=6, ha="center")  # fmt: skip
    xmin, ymin, xmax, ymax = lay.floor_plan.bounds
    pad = 0.6
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    n_bad = len(offending)
    ax.set_title(f"{lay.id}\nergo {ergo:.2f}  (raw {ergo_raw:.2f})   collisions {n_bad}", fontsize=9)
    ax.tick_params(labelsize=7)
    # fixed margins for the two-line title and the small tick labels: tight_layout measured every
    # text of the figure, a quarter of a plan's time, to land within a few pixels of these
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.05, top=0.92)
    return fig
