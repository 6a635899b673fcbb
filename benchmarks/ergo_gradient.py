"""How strong the ergonomic term pulls against the cross-entropy: the gradient norm of each variant's
ergonomic part over that of its token part, |grad L_E| / |grad L_T|, with L_E averaged over a
sample's replaced tokens (evalkit before it followed the reference) and summed over them (the
reference's training step, and evalkit's now), on the same training batches, one run.

    .venv/bin/python benchmarks/ergo_gradient.py [--batches 4] [--checkpoint demo-full ...]

L_T is mean(CE) (baseline, loss-only) or mean(CE (1 - E)) (weight-only, full); the ergonomic part is
mean(L_E) or mean(L_E E) alike. Baseline and weight-only do not train with the ergonomic part: their
rows say how strong it would be at their parameters.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from evalkit.datasets import synthetic
from evalkit.generator import checkpoint as ck
from evalkit.generator import ergoloss
from evalkit.generator.train import LayoutData, sample_ce


def grad_norm(loss: torch.Tensor, params: list[torch.Tensor]) -> float:
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return float(torch.sqrt(sum((g.double() ** 2).sum() for g in grads if g is not None)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", help="checkpoint names or paths (default: the four demo models)")
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    names = args.checkpoint or [f"demo-{v}" for v in ck.DEMO_VARIANTS]
    layouts = synthetic.generate("bedroom", args.batches * args.batch_size, split="train", seed=0)
    print(f"{args.batches} training batches of {args.batch_size} synthetic bedrooms, augmented")
    print(f"{'checkpoint':<22}{'|grad L_T|':>12}{'|grad L_E| mean':>17}{'|grad L_E| sum':>16}"
          f"{'ratio mean':>12}{'ratio sum':>11}{'tokens/sample':>15}")  # fmt: skip
    for name in names:
        ckpt = ck.load(name)
        variant = ckpt.training.get("variant", "full")
        weighted = variant in ("weight-only", "full")
        order = ckpt.training.get("config", {}).get("order", "random")
        data = LayoutData(layouts, ckpt.bounds, ckpt.config, order)
        rng = np.random.default_rng(0)
        model = ckpt.model.train()
        params = [p for p in model.parameters() if p.requires_grad]
        sums = np.zeros(3)
        counts = []
        for b in range(args.batches):
            batch = data.batch(range(b * args.batch_size, (b + 1) * args.batch_size), rng)
            torch.manual_seed(b)
            logits = model(batch.tokens, room_masks=batch.masks)
            ce = sample_ce(logits, batch.tokens, batch.n_rows)
            le_sum = ergoloss.ergonomic_term(logits, batch.tokens, batch.n_rows, batch.gt, ckpt.bounds)
            n = ergoloss.replaced_counts(batch.n_rows).clamp_min(1).to(le_sum.dtype)
            w = batch.weights if weighted else torch.ones_like(batch.weights)
            sums += [grad_norm((ce * (1 - w if weighted else 1)).mean(), params),
                     grad_norm((le_sum / n * w).mean(), params), grad_norm((le_sum * w).mean(), params)]  # fmt: skip
            counts.append(float(n.mean()))
        t, em, es = sums / args.batches
        print(f"{name:<22}{t:>12.4f}{em:>17.4f}{es:>16.4f}{em / t:>12.3f}{es / t:>11.3f}{np.mean(counts):>15.1f}")


if __name__ == "__main__":
    main()
