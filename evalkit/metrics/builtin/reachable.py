"""The share of all generated furniture objects a person can reach from a door: an object that
collides beyond the filter's rule or stands out of the room counts as unreachable
(:mod:`evalkit.metrics.plausibility`). Pooled over a source's objects; the interval treats each
layout as a cluster of objects (a ratio estimator's linearised variance)."""

from __future__ import annotations

import math

import numpy as np

from evalkit.metrics import base
from evalkit.metrics.base import Metric


def pooled_share(successes: np.ndarray, totals: np.ndarray) -> tuple[float, float, float]:
    """``sum(successes) / sum(totals)`` with its 80 % interval, clusters (layouts) as the units."""
    y, m = np.asarray(successes, float), np.asarray(totals, float)
    keep = (m > 0) & ~np.isnan(y) & ~np.isnan(m)  # a layout without a door has no reachable objects to count
    y, m = y[keep], m[keep]
    n = len(m)
    if n == 0:
        return math.nan, math.nan, math.nan
    r = float(y.sum() / m.sum())
    if n < 2:
        return r, math.nan, math.nan
    var = n / (n - 1) * float(((y - r * m) ** 2).sum()) / float(m.sum()) ** 2
    half = base.Z80 * math.sqrt(var)
    return r, max(0.0, r - half), min(1.0, r + half)


class Reachable(Metric):
    name = "reachable"
    label = "objects reachable"
    better = "higher"
    figure = "plausibility"
    describe = ("objects reachable, the share of every generated object reachable from a door, a colliding or "
                "out-of-room one counting as unreachable")  # fmt: skip

    def compute(self, ctx):
        rows = []
        for s in ctx.sources:
            t = ctx.plausibility_of(s)
            y, m = t["reachable_objects"].to_numpy(float), t["objects"].to_numpy(float)
            value, lo, hi = pooled_share(y, m)
            counted = ~np.isnan(y) & ~np.isnan(m)
            rows.append(base.row(s, self.name, value, lo, hi, int(m[counted].sum()),
                                 interval="80% normal over objects in layout clusters"))  # fmt: skip
        return rows
