"""FID (Heusel et al. 2017) of each source's top-down images against the ground truth's."""

from __future__ import annotations

from evalkit.metrics.base import Metric
from evalkit.metrics.builtin import common


class FID(Metric):
    name = "fid"
    label = "FID"
    better = "lower"
    figure = "distribution"
    describe = ("FID of Inception features of the top-down images against the ground truth's, with an 80 % "
                "bootstrap interval over floor plans (biased upward at small n)")  # fmt: skip

    def images(self, ctx):
        return common.image_sets(ctx)

    def compute(self, ctx):
        from evalkit.metrics import distribution

        def pair(x, y, xg, yg, rng):
            return distribution.fid_interval(x, y, xg, yg, replicates=ctx.options.bootstrap, rng=rng)

        rows = common.evalkit_rows(ctx, self.name, pair, lambda a, b, rng: distribution.fid(a, b),
                                   interval="80% bootstrap over floor plans")  # fmt: skip
        return rows + common.atiss_rows(ctx, self.name)
