"""The shipped demo models on the synthetic validation floor plans, against the ground truth and the
retrieval baseline of the same floor plans, all measured in one run: validation cross-entropy, the
mean ergonomic loss with its 80 % interval over complete layouts (a layout that gave up is counted,
never averaged), the share that gave up, bedrooms with a bed, the category KL(ground truth || source)
and the cost of checked sampling against unchecked sampling of the same model.

    .venv/bin/python benchmarks/demo_models.py [--rooms 200] [--n 20] [--ratio-rooms 50]
        [--variants full baseline] [--no-references] [--restart avoid|repeat] [--max-restarts 20]

(--variants and --no-references split the table over processes, one per core.)

Targets (the demo models' brief): full's interval below baseline's without overlap; gave up <= 1 %;
a bed in every bedroom; KL <= 0.05; checked <= 2x unchecked.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections import Counter

import torch

from baselines.reference import RetrievalSampler
from evalkit import ergonomics
from evalkit.datasets import synthetic
from evalkit.generator import checkpoint as ck
from evalkit.generator.sampler import LayoutEnhancerSampler
from evalkit.generator.train import LayoutData, evaluate
from evalkit.layout import Layout
from evalkit.metrics import categories

Z80 = 1.2815515655446004  # two-sided 80 % normal quantile
BEDS = ("bed", "single_bed", "kids_bed")


def mean_ci(values: list[float]) -> str:
    m = statistics.fmean(values)
    half = Z80 * statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    return f"{m:.3f} [{m - half:.3f}, {m + half:.3f}]"


def furniture(lays: list[Layout]) -> Counter:
    return Counter(o.category for lay in lays for o in lay.objects if not o.is_opening)


def category_kl(truth: Counter, other: Counter) -> float:
    """KL(truth || other) of two category counts, by evalkit's one definition."""
    freq = [categories.frequencies([[c[k] for k in categories.FURNITURE]]) for c in (truth, other)]
    return categories.kl_divergence(*freq)


def timed(sampler, conditions, n: int, seed: int) -> tuple[float, list[Layout]]:
    t0 = time.perf_counter()
    out = sampler.sample(conditions, n, seed=seed)
    return time.perf_counter() - t0, [lay for lays in out for lay in lays]


def row(name: str, val_ce: str, lays: list[Layout], truth: Counter, ratio: str) -> str:
    complete = [lay for lay in lays if not lay.meta.get("gave_up")]
    ergo = [r["ergo"] for r in ergonomics.score_layouts(complete)]
    gave = len(lays) - len(complete)
    bed = sum(any(o.category in BEDS for o in lay.furniture) for lay in lays) / len(lays)
    kl = category_kl(truth, furniture(lays))
    return (f"{name:<14}{val_ce:>8}{mean_ci(ergo):>26}{gave:>7} ({gave / len(lays):>5.1%})"
            f"{bed:>9.1%}{kl:>8.3f}{ratio:>18}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=200, help="validation floor plans (the demo models' val split)")
    ap.add_argument("--n", type=int, default=20, help="layouts per floor plan and source")
    ap.add_argument("--ratio-rooms", type=int, default=50, help="floor plans for the checked/unchecked timing")
    ap.add_argument("--train-rooms", type=int, default=2000, help="training rooms retrieval draws from")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--variants", nargs="+", default=list(ck.DEMO_VARIANTS), choices=ck.DEMO_VARIANTS)
    ap.add_argument("--no-references", action="store_true", help="leave out the ground truth and retrieval rows")
    ap.add_argument("--restart", default="avoid", choices=("avoid", "repeat"), help="the sampler's restart rule")
    ap.add_argument("--max-restarts", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    val = synthetic.generate("bedroom", args.rooms, split="val", seed=0)
    conditions = [lay.condition() for lay in val]
    truth = furniture(val)
    print(f"synthetic bedrooms, val split (seed 0): {len(val)} floor plans, {args.n} layouts each per source; "
          f"checked/unchecked timed on {min(args.ratio_rooms, len(val))} floor plans x {args.n}")  # fmt: skip
    print(f"{'source':<14}{'val CE':>8}{'mean ergo [80% CI]':>26}{'gave up':>15}{'beds':>9}{'KL':>8}"
          f"{'checked/unchecked':>18}")  # fmt: skip
    if not args.no_references:
        print(row("ground truth", "", val, truth, ""))
        retrieval = RetrievalSampler(synthetic.generate("bedroom", args.train_rooms, split="train", seed=0))
        print(row("retrieval", "", timed(retrieval, conditions, args.n, args.seed)[1], truth, ""))
    few = conditions[: args.ratio_rooms]
    for variant in args.variants:
        sampler = LayoutEnhancerSampler(f"demo-{variant}", restart=args.restart, max_restarts=args.max_restarts)
        free = LayoutEnhancerSampler(f"demo-{variant}", intersection_check=False)
        order = sampler.ckpt.training.get("config", {}).get("order", "random")  # the order it was trained in
        data = LayoutData(val, sampler.ckpt.bounds, sampler.ckpt.config, order)
        val_ce, _ = evaluate(sampler.ckpt.model, data, 64, variant, 1.0)
        _, lays = timed(sampler, conditions, args.n, args.seed)
        # checked and unchecked side by side, alternating, the faster of two runs each (a noisy machine)
        t_on, t_off = math.inf, math.inf
        for _ in range(2):
            t_on = min(t_on, timed(sampler, few, args.n, args.seed)[0])
            t_off = min(t_off, timed(free, few, args.n, args.seed)[0])
        print(row(variant, f"{val_ce:.4f}", lays, truth, f"{t_on / t_off:.2f}x"), flush=True)


if __name__ == "__main__":
    main()
