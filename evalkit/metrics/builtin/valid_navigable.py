"""The share of layouts that are valid and navigable: no two pieces of furniture colliding beyond
the comparison-set filter's rule, none out of the room beyond its tolerance, and every object's
access side reachable from a door (:mod:`evalkit.metrics.plausibility`). Colliding or ejected
furniture makes a layout invalid, so it cannot raise this score as it raises navigability."""

from __future__ import annotations

import numpy as np

from evalkit.metrics.base import Metric


class ValidNavigable(Metric):
    name = "valid_navigable"
    label = "valid and navigable"
    better = "higher"
    figure = "plausibility"
    describe = ("valid and navigable, the share of layouts with no collision beyond the filter's rule, nothing out "
                "of the room and every access side reachable: furniture piled up or pushed out of the room, which "
                "frees floor and so raises navigability, makes a layout invalid here")  # fmt: skip

    def compute(self, ctx):
        rows = []
        for s in ctx.sources:
            v = ctx.plausibility_of(s)["valid_navigable"].to_numpy(float)
            v = v[~np.isnan(v)]
            rows.append(ctx.share_row(self.name, s, float(v.sum()), len(v), interval="80% Wilson over layouts"))
        return rows
