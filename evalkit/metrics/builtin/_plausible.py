"""The plausibility metrics' shared shape: the mean of one per-layout column of
:meth:`evalkit.metrics.context.Context.plausibility` per source, with its 80 % interval."""

from __future__ import annotations

from evalkit.metrics.base import Metric


class LayoutMean(Metric):
    """A per-layout plausibility value, averaged over a source's layouts (NaN ones left out)."""

    column = ""
    figure = "plausibility"

    def compute(self, ctx):
        return [ctx.mean_row(self.name, s, ctx.plausibility_of(s)[self.column or self.name].to_numpy(float))
                for s in ctx.sources]  # fmt: skip
