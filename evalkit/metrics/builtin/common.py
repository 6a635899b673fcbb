"""What the Inception-feature metrics (FID, FID excess, FID∞, KID) share: the image sets they embed,
the reference each source is compared with, and ATISS's protocol runs."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from evalkit.metrics import base
from evalkit.metrics.context import HALVINGS, RESAMPLED, Context, halves
from evalkit.run import GROUND_TRUTH


def image_sets(ctx: Context) -> list[tuple[str, list, float | None]]:
    """``(source, layouts, window)`` of every image the FID family embeds: each source's image
    subset, the ground truth resampled and, under ATISS's protocol, the same at ATISS's window."""
    sets = [(s, ctx.image_layouts(s), None) for s in ctx.sources]
    if ctx.resampled():
        sets.append((RESAMPLED, ctx.resampled(), None))
    if ctx.options.protocol == "atiss":
        w = ctx.window()
        sets += [(s, ctx.image_layouts(s), w) for s in ctx.sources]
    return sets


def evalkit_rows(ctx: Context, metric: str, pair: Callable, halved: Callable, *, interval: str,
                 smallest: int = 2) -> list[dict]:  # fmt: skip
    """One row per source: ``pair(x, y, x_groups, y_groups, rng) -> (value, low, high)`` of the
    source's features against the ground truth's. The ground truth's own row compares it with
    the ground truth resampled, or, without a training split, one half of its floor plans with the
    other (``halved(a, b, rng) -> value`` over random halvings: their mean and 10th-90th
    percentiles). Too few images for a value give NaN with their n, never a traceback."""
    rng = ctx.rng(metric)
    gt_lays = ctx.image_layouts(GROUND_TRUTH)
    gt, gt_groups = ctx.features(GROUND_TRUTH, gt_lays), ctx.groups(gt_lays)
    rows = []
    for s in ctx.sources:
        if s == GROUND_TRUTH:
            if not ctx.resampled():
                vals = []
                for _ in range(HALVINGS):
                    a, b = halves(gt_groups, rng)
                    if min(len(a), len(b)) >= smallest:
                        vals.append(halved(gt[a], gt[b], rng))
                rows.append(base.row(s, metric, *base.percentile_row(vals), len(gt), method=ctx.method,
                                     interval="10th-90th percentile over halvings"))  # fmt: skip
                continue
            lays = ctx.resampled()
            x, xg = ctx.features(RESAMPLED, lays), ctx.groups(lays)
        else:
            lays = ctx.image_layouts(s)
            x, xg = ctx.features(s, lays), ctx.groups(lays)
        value = pair(x, gt, xg, gt_groups, rng) if min(len(x), len(gt)) >= smallest else (math.nan,) * 3
        rows.append(base.row(s, metric, *value, len(x), method=ctx.method, interval=interval))
    return rows


def atiss_runs(ctx: Context) -> dict[str, dict]:
    """ATISS's protocol on the fixed-window images, once per run for FID and KID together: per
    generated source, ``{"fid": [...], "kid": [...]}`` over ``atiss_runs`` runs, each drawing as many
    synthetic images as there are real ones, with replacement."""
    from evalkit.metrics import protocol

    def compute():
        w = ctx.window()
        real = ctx.features(GROUND_TRUTH, ctx.atiss_real(), window=w)
        out = {}
        for s in ctx.generated():
            synth = ctx.features(s, ctx.image_layouts(s), window=w)
            out[s] = protocol.atiss_repeats(real, synth, runs=ctx.options.atiss_runs, rng=ctx.rng(f"atiss/{s}"))
        return out

    return ctx.memo("atiss-fid-kid", compute)


def atiss_rows(ctx: Context, metric: str, scale: float = 1.0) -> list[dict]:
    """ATISS's mean ± std rows of ``metric`` (``fid`` or ``kid``) for every generated source."""
    if ctx.options.protocol != "atiss":
        return []
    runs = atiss_runs(ctx)
    n_real = len(ctx.atiss_real())
    rows = []
    for s, r in runs.items():
        v = np.asarray(r[metric], dtype=float)
        m, sd = float(v.mean()), float(v.std())
        rows.append(base.row(s, metric, m, m - sd, m + sd, n_real, protocol="atiss", method=ctx.method,
                             interval=f"mean ± sd over {len(v)} runs"))  # fmt: skip
    return rows
