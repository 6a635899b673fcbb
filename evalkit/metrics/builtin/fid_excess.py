"""FID excess: FID less the FID two samples of one distribution give at the same sizes
(:func:`evalkit.metrics.distribution.fid_excess`)."""

from __future__ import annotations

from evalkit.metrics.base import Metric
from evalkit.metrics.builtin import common


class FIDExcess(Metric):
    name = "fid_excess"
    label = "FID excess"
    better = "lower"
    figure = "distribution"
    reference = 0.0
    describe = ("FID excess, FID less the FID of random splits of the pooled images (0 = as alike as two samples "
                "of one distribution at this n)")  # fmt: skip

    def images(self, ctx):
        return common.image_sets(ctx)

    def compute(self, ctx):
        from evalkit.metrics import distribution

        def pair(x, y, xg, yg, rng):
            return distribution.fid_excess(x, y, permutations=ctx.options.bootstrap, rng=rng)

        def halved(a, b, rng):
            return distribution.fid_excess(a, b, permutations=50, rng=rng)[0]

        return common.evalkit_rows(ctx, self.name, pair, halved, interval="80% range of the permutation null")
