"""The shipped demo models on the synthetic validation floor plans: validation cross-entropy per
variant, and the mean ergonomic loss of their room-conditioned layouts against the ground truth of
the same floor plans (layouts that gave up left out), all measured in one run.

    .venv/bin/python benchmarks/demo_models.py [--rooms 200] [--n 4]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from evalkit import collisions, ergonomics
from evalkit.datasets import synthetic
from evalkit.generator import checkpoint as ck
from evalkit.generator.sampler import LayoutEnhancerSampler
from evalkit.generator.train import LayoutData, evaluate
from evalkit.layout import to_batch

Z80 = 1.2815515655446004  # two-sided 80 % normal quantile
BEDS = ("bed", "single_bed", "kids_bed")


def mean_ci(values: list[float]) -> str:
    m = statistics.fmean(values)
    half = Z80 * statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    return f"{m:.3f} [{m - half:.3f}, {m + half:.3f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=200, help="validation floor plans (the demo models' val split)")
    ap.add_argument("--n", type=int, default=4, help="layouts per floor plan and variant")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    val = synthetic.generate("bedroom", args.rooms, split="val", seed=0)
    conditions = [lay.condition() for lay in val]
    gt = [r["ergo"] for r in ergonomics.score_layouts(val)]
    gt_coll = float(collisions.check(to_batch(val)).colliding().float().mean())
    print(f"synthetic bedrooms, val split (seed 0): {len(val)} floor plans, {args.n} layouts each per variant")
    head = f"{'source':<14}{'val CE':>8}{'  mean ergo [80% CI]':>26}{'collide':>9}"
    print(head + f"{'rejected/layout':>17}{'gave up':>9}{'with a bed':>12}{'layouts/s':>11}")
    gt_bed = sum(any(o.category in BEDS for o in lay.furniture) for lay in val) / len(val)
    print(f"{'ground truth':<14}{'':>8}{mean_ci(gt):>26}{gt_coll:>9.1%}{'':>17}{'':>9}{gt_bed:>12.1%}")
    for variant in ck.DEMO_VARIANTS:
        sampler = LayoutEnhancerSampler(f"demo-{variant}")
        order = sampler.ckpt.training.get("config", {}).get("order", "random")  # the order it was trained in
        data = LayoutData(val, sampler.ckpt.bounds, sampler.ckpt.config, order)
        val_ce, _ = evaluate(sampler.ckpt.model, data, 64, variant, 1.0)
        t0 = time.perf_counter()
        lays = [lay for lays in sampler.sample(conditions, args.n, seed=args.seed) for lay in lays]
        dt = time.perf_counter() - t0
        # a layout that gave up is no sample of the model (the study's filter drops its sets too)
        complete = [lay for lay in lays if not lay.meta["gave_up"]]
        ergo = [r["ergo"] for r in ergonomics.score_layouts(complete)]
        coll = float(collisions.check(to_batch(lays)).colliding().float().mean())
        rej = sum(lay.meta["rejected"] for lay in lays) / len(lays)
        gave_up = 1 - len(complete) / len(lays)
        bed = sum(any(o.category in BEDS for o in lay.furniture) for lay in lays) / len(lays)
        print(f"{variant:<14}{val_ce:>8.4f}{mean_ci(ergo):>26}{coll:>9.1%}{rej:>17.1f}{gave_up:>9.1%}{bed:>12.1%}"
              f"{len(lays) / dt:>11.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
