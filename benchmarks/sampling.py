"""Sampling speed with the intersection check against without it, each with prefix sharing on and
off: 1,000 room-conditioned layouts (50 synthetic validation floor plans x 20 variations) from the
same model, all four in one run, alternating.

    .venv/bin/python benchmarks/sampling.py [--checkpoint demo-full] [--rooms 50] [--n 20] [--resample object]

Targets: checked at most 1.3x the cost of unchecked (the paper: 1.653 s vs 0.027 s per layout,
61x); prefix sharing changes no layout (checked here token for token) and saves time in both.
"""

from __future__ import annotations

import argparse
import dataclasses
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
    ap.add_argument("--resample", default="object", choices=("object", "category"),
                    help="what replaces a rejected object (the sampler's resample option)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    conditions = [lay.condition() for lay in synthetic.generate("bedroom", args.rooms, split="val", seed=0)]
    samplers = {(check, share): LayoutEnhancerSampler(args.checkpoint, intersection_check=check,
                                                      batch_size=args.batch_size, resample=args.resample)
                for check in (False, True) for share in (False, True)}  # fmt: skip
    for (_, share), smp in samplers.items():
        smp.options = dataclasses.replace(smp.options, share_prefixes=share)
    cfg = samplers[True, True].ckpt.config
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__} with {torch.get_num_threads()} threads, load average "
        f"{', '.join(f'{x:.1f}' for x in os.getloadavg())} at the start"
    )
    print(
        f"model: {args.checkpoint} ({cfg.n_layer} layers x {cfg.n_embd}, room "
        f"{'floor plan' if cfg.floor_plan else 'tokens'}); {args.rooms} floor plans x {args.n} = "
        f"{args.rooms * args.n} layouts, {args.batch_size} decoded side by side; resample = {args.resample}"
    )
    best: dict[tuple[bool, bool], float] = {}
    layouts: dict[tuple[bool, bool], list] = {}
    stats = {}
    for _ in range(args.repeats):  # alternate, so a busy neighbour slows all alike
        for key in samplers:
            dt, lays = run(samplers[key], conditions, args.n, args.seed)
            if dt < best.get(key, float("inf")):
                best[key], layouts[key], stats[key] = dt, lays, samplers[key].last_stats
    for key in samplers:
        check, share = key
        lays = layouts[key]
        rep = collisions.check(to_batch(lays))
        bad = int((rep.colliding() | (rep.min_inside < collisions.MIN_INSIDE)).sum())
        objs = sum(len(lay.objects) for lay in lays) / len(lays)
        st = stats[key]
        restarted = sum(lay.meta["attempts"] > 1 for lay in lays) / len(lays)
        rejected = sum(lay.meta["rejected"] for lay in lays) / len(lays)
        extra = (f", {rejected:.2f} objects re-sampled per layout, {restarted:.1%} of layouts restarted, "
                 f"{st.ahead} attempts decoded ahead, check {st.check_seconds:.2f} s" if check else "")  # fmt: skip
        shared = (f"; shared: {st.shared_prefixes} prefixes and {st.shared_rows} objects copied" if share else "")
        print(f"  {'checked  ' if check else 'unchecked'} sharing {'on ' if share else 'off'}: "
              f"{len(lays) / best[key]:7.1f} layouts/s ({best[key]:.2f} s, {st.steps} steps, {st.fed} tokens fed"
              f"{shared}{extra}); {objs:.1f} objects per layout; "
              f"re-checked by evalkit.collisions: {bad / len(lays):.1%} break the rule")  # fmt: skip
    for check in (False, True):
        same = [(a.objects, a.meta["rejected"], a.meta["attempts"]) for a in layouts[check, True]] == [
            (b.objects, b.meta["rejected"], b.meta["attempts"]) for b in layouts[check, False]]
        name = "checked" if check else "unchecked"
        print(f"{name} layouts with sharing on and off: {'identical' if same else 'DIFFERENT'} "
              "(objects, rejections, attempts)")
    for check in (False, True):
        name = "checked" if check else "unchecked"
        print(f"prefix sharing, {name}: {best[check, False] / best[check, True]:.2f}x faster "
              f"({best[check, False]:.2f} s -> {best[check, True]:.2f} s)")
    for share in (True, False):
        ratio = best[True, share] / best[False, share]
        verdict = "meets" if ratio <= 1.3 else "MISSES"
        print(f"ratio checked / unchecked, sharing {'on' if share else 'off'}: {ratio:.2f}x"
              + (f" (target <= 1.3x: {verdict}; paper 61x)" if share else ""))
    # where the ratio comes from: a slot feeds one token a step, so a layout needs at least as many
    # steps as it has tokens to decode one after another (a rejected object's six among them), and
    # a step costs about the same however many slots it feeds
    print("where the ratio comes from (sharing on):")
    per, step_ms = {}, {}
    for check in (False, True):
        st = stats[check, True]
        per[check] = sum(st.layout_steps) / max(len(st.layout_steps), 1)
        step_ms[check] = 1e3 * best[check, True] / max(st.steps, 1)
        print(f"  {'checked  ' if check else 'unchecked'}: {per[check]:.1f} tokens a layout decoded one after "
              f"another; {st.steps} steps at {step_ms[check]:.1f} ms a step, "
              f"{st.fed / max(st.steps, 1):.0f} of {args.batch_size} slots fed a step")  # fmt: skip
    print(f"  ratio of tokens a layout decodes in turn {per[True] / per[False]:.2f}x, of steps "
          f"{stats[True, True].steps / max(stats[False, True].steps, 1):.2f}x, of time a step "
          f"{step_ms[True] / step_ms[False]:.2f}x")  # fmt: skip

if __name__ == "__main__":
    main()
