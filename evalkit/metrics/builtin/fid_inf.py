"""FID∞ (Chong & Forsyth 2020): FID with its 1/n bias extrapolated away. On request only: its line
in 1/n needs far more images than a demo has."""

from __future__ import annotations

from evalkit.metrics.base import Metric
from evalkit.metrics.builtin import common
from evalkit.metrics.context import HALVINGS


class FIDInfinity(Metric):
    name = "fid_inf"
    label = "FID∞"
    better = "lower"
    figure = "distribution"
    default = False
    describe = "FID∞, FID extrapolated to infinitely many images (value ± z·sd over half-samples)"

    def images(self, ctx):
        return common.image_sets(ctx)

    def compute(self, ctx):
        from evalkit.metrics import distribution

        def pair(x, y, xg, yg, rng):
            return distribution.fid_infinity_interval(x, y, xg, yg, replicates=HALVINGS, rng=rng)

        return common.evalkit_rows(ctx, self.name, pair, lambda a, b, rng: distribution.fid_infinity(a, b, rng=rng),
                                   interval="80% normal over half-samples", smallest=4)  # fmt: skip
