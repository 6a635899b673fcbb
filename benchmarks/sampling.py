"""Sampling speed with the intersection check against without it: 1,000 room-conditioned layouts
(50 synthetic validation floor plans x 20 variations) from the same model, both in one run.

    .venv/bin/python benchmarks/sampling.py [--checkpoint demo-full] [--rooms 50] [--n 20]

Target: checked at most 2x the cost of unchecked. (The paper: 1.653 s vs 0.027 s per layout, 61x.)
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from evalkit import collisions
from evalkit.datasets import synthetic
from evalkit.generator.sampler import LayoutEnhancerSampler
from evalkit.layout import to_batch


def run(sampler: LayoutEnhancerSampler, conditions, n: int, seed: int) -> tuple[float, list]:
    t0 = time.perf_counter()
    out = sampler.sample(conditions, n, seed=seed)
    return time.perf_counter() - t0, [lay for lays in out for lay in lays]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo-full")
    ap.add_argument("--rooms", type=int, default=50, help="validation floor plans")
    ap.add_argument("--n", type=int, default=20, help="variations per floor plan")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3, help="runs of each, alternating; the fastest counts")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    conditions = [lay.condition() for lay in synthetic.generate("bedroom", args.rooms, split="val", seed=0)]
    samplers = {check: LayoutEnhancerSampler(args.checkpoint, intersection_check=check, batch_size=args.batch_size)
                for check in (False, True)}  # fmt: skip
    cfg = samplers[True].ckpt.config
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__} with {torch.get_num_threads()} threads"
    )
    print(
        f"model: {args.checkpoint} ({cfg.n_layer} layers x {cfg.n_embd}, room "
        f"{'floor plan' if cfg.floor_plan else 'tokens'}); {args.rooms} floor plans x {args.n} = "
        f"{args.rooms * args.n} layouts, {args.batch_size} decoded side by side"
    )
    best: dict[bool, float] = {}
    layouts: dict[bool, list] = {}
    stats = {}
    for _ in range(args.repeats):  # alternate, so a busy neighbour slows both alike
        for check in (False, True):
            dt, lays = run(samplers[check], conditions, args.n, args.seed)
            if dt < best.get(check, float("inf")):
                best[check], layouts[check], stats[check] = dt, lays, samplers[check].last_stats
    for check in (False, True):
        lays = layouts[check]
        rep = collisions.check(to_batch(lays))
        bad = int((rep.colliding() | (rep.min_inside < collisions.MIN_INSIDE)).sum())
        objs = sum(len(lay.objects) for lay in lays) / len(lays)
        st = stats[check]
        restarted = sum(lay.meta["attempts"] > 1 for lay in lays) / len(lays)
        rejected = sum(lay.meta["rejected"] for lay in lays) / len(lays)
        extra = (f", {rejected:.2f} objects re-sampled per layout, {restarted:.1%} of layouts restarted, "
                 f"{st.ahead} attempts decoded ahead, check {st.check_seconds:.2f} s" if check else "")  # fmt: skip
        print(f"  {'checked  ' if check else 'unchecked'}: {len(lays) / best[check]:7.1f} layouts/s "
              f"({best[check]:.2f} s, {st.steps} decoding steps{extra}); {objs:.1f} objects per layout; "
              f"re-checked by evalkit.collisions: {bad / len(lays):.1%} break the rule")  # fmt: skip
    ratio = best[True] / best[False]
    print(f"ratio checked / unchecked: {ratio:.2f}x (target <= 2x: {'meets' if ratio <= 2 else 'MISSES'}; paper 61x)")


if __name__ == "__main__":
    main()
