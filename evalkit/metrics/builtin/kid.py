"""KID (Bińkowski et al. 2018): the unbiased MMD² of Inception features with the cubic kernel,
over random subsets. ``metrics.csv`` keeps it raw, as clean-fid gives it; the report shows it ×10³
and says so."""

from __future__ import annotations

import math

from evalkit.config import Key
from evalkit.metrics.base import Metric
from evalkit.metrics.builtin import common


class KID(Metric):
    name = "kid"
    label = "KID"
    better = "lower"
    figure = "distribution"
    scale = 1e3
    scale_label = "KID ×10³"
    reference = 0.0
    describe = "KID, unbiased and so 0 in expectation for two samples of one distribution (mean ± sd over subsets)"
    options = {
        "kid_subsets": Key(int, 100, minimum=2, help="KID subsets"),
        "kid_subset_size": Key(int, 1000, minimum=2, help="KID subset size (at most half the smaller set is used)"),
    }

    def images(self, ctx):
        return common.image_sets(ctx)

    def compute(self, ctx):
        from evalkit.metrics import distribution

        o = ctx.options

        def pair(x, y, xg, yg, rng):
            if min(len(x), len(y)) < 4:
                return math.nan, math.nan, math.nan
            mean, sd, _ = distribution.kid(x, y, subsets=o.kid_subsets, subset_size=o.kid_subset_size, rng=rng)
            return mean, mean - sd, mean + sd

        rows = common.evalkit_rows(ctx, self.name, pair, lambda a, b, rng: distribution.mmd2_unbiased(a, b),
                                   interval="mean ± sd over subsets", smallest=4)  # fmt: skip
        return rows + common.atiss_rows(ctx, self.name)
