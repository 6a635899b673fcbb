"""Category KL as ATISS reports it, ``KL(gt || source)`` of furniture-category frequencies
(:mod:`evalkit.metrics.categories`), with a percentile-bootstrap interval over floor plans."""

from __future__ import annotations

import numpy as np

from evalkit.metrics import base
from evalkit.metrics.base import Metric
from evalkit.metrics.context import HALVINGS, halves
from evalkit.run import GROUND_TRUTH


class CategoryKL(Metric):
    name = "ckl"
    label = "category KL"
    better = "lower"
    describe = "category KL, KL(ground truth || source) of the furniture-category frequencies"

    def compute(self, ctx):
        from evalkit.metrics import categories

        if GROUND_TRUTH not in ctx.sources:
            return []
        rng = ctx.rng(self.name)
        counts = {s: categories.count_matrix(ctx.layouts[s]) for s in ctx.sources}
        groups = {s: ctx.groups(ctx.layouts[s]) for s in ctx.sources}
        gt = categories.frequencies(counts[GROUND_TRUTH])
        rows = []
        for s, c in counts.items():
            if s == GROUND_TRUTH:  # two halves of its floor plans: what two samples of real rooms reach
                vals = []
                for _ in range(HALVINGS):
                    a, b = halves(groups[s], rng)
                    vals.append(categories.kl_divergence(categories.frequencies(c[a]), categories.frequencies(c[b])))
                rows.append(base.row(s, self.name, *base.percentile_row(vals), len(c),
                                     interval="10th-90th percentile over halvings"))  # fmt: skip
                continue
            value = categories.kl_divergence(gt, categories.frequencies(c))
            by_fp: dict[str, list[int]] = {}
            for i, g in enumerate(groups[s]):
                by_fp.setdefault(g, []).append(i)
            fps = list(by_fp.values())
            reps = []
            for _ in range(ctx.options.bootstrap):
                idx = np.concatenate([fps[j] for j in rng.integers(len(fps), size=len(fps))])
                reps.append(categories.kl_divergence(gt, categories.frequencies(c[idx])))
            lo, hi = np.quantile(reps, [0.1, 0.9])
            rows.append(base.row(s, self.name, value, float(lo), float(hi), len(c),
                                 interval="80% percentile bootstrap over floor plans"))  # fmt: skip
        return rows
