"""The ATISS adapter against ATISS's bare ``generate_boxes`` on the same network, masks and seeds, in
one run: what the adapter adds (mask, budget, conversion) to ATISS's own decoding.

    EVALKIT_ATISS=/path/to/ATISS python benchmarks/atiss_adapter.py [--scenes 6] [--max-boxes 32]

Needs a Python that imports ATISS (torch, torchvision, pytorch-fast-transformers, pyyaml). Builds
ATISS's stock bedroom network from the checkout's config with random weights. Target: the adapter
within a few per cent of bare ``generate_boxes`` (a ratio near 1).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from baselines import atiss  # noqa: E402
from evalkit.layout import Condition, FloorPlan  # noqa: E402
from evalkit.samplers import variation_seed  # noqa: E402

BEDROOM = ["armchair", "bookshelf", "cabinet", "ceiling_lamp", "chair", "children_cabinet", "coffee_table", "desk",
           "double_bed", "dressing_chair", "dressing_table", "kids_bed", "nightstand", "pendant_lamp", "shelf",
           "single_bed", "sofa", "stool", "table", "tv_stand", "wardrobe", "start", "end"]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--max-boxes", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=2, help="runs of each, alternating; the fastest counts")
    args = ap.parse_args()
    checkout = os.environ.get("EVALKIT_ATISS")
    if not checkout:
        sys.exit("set EVALKIT_ATISS to an ATISS checkout")
    import yaml

    config = Path(checkout) / "config" / "bedrooms_config.yaml"
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, checkout)
        import scene_synthesis.networks as networks

        torch.manual_seed(0)
        n = len(BEDROOM)
        net, _, _ = networks.build_network(n + 7, n, yaml.safe_load(config.read_text()))
        torch.save(net.state_dict(), Path(tmp) / "model.pt")
        stats = {"bounds_translations": [-2.8, 0.0, -2.8, 2.8, 3.0, 2.8],
                 "bounds_sizes": [0.03, 0.02, 0.02, 2.5, 1.3, 1.3], "bounds_angles": [-math.pi, math.pi],
                 "class_labels": BEDROOM}  # fmt: skip
        (Path(tmp) / "dataset_stats.txt").write_text(json.dumps(stats))
        sampler = atiss.AtissSampler(str(config), str(Path(tmp) / "model.pt"), str(Path(tmp) / "dataset_stats.txt"),
                                     atiss=checkout, max_boxes=args.max_boxes)  # fmt: skip
        cond = Condition("r", "bedroom", FloorPlan(((0, 0), (4, 0), (4, 2), (2.5, 2), (2.5, 3.5), (0, 3.5))), ())

        def adapter() -> tuple[float, int]:
            t0 = time.perf_counter()
            lays = sampler.sample([cond], args.scenes, seed=0)[0]
            return time.perf_counter() - t0, sum(len(lay.objects) for lay in lays)

        def bare() -> tuple[float, int]:
            t0 = time.perf_counter()
            mask = atiss.room_mask(cond.floor_plan)
            boxes = 0
            for v in range(args.scenes):
                torch.manual_seed(variation_seed(0, cond.id, v))
                with torch.no_grad():
                    out = sampler.network.generate_boxes(mask, max_boxes=args.max_boxes)
                boxes += len(sampler.codec.new_rows(out, 0))
            return time.perf_counter() - t0, boxes

        best = {"adapter": math.inf, "bare": math.inf}
        counts = {}
        for _ in range(args.repeats):
            for name, fn in (("bare", bare), ("adapter", adapter)):
                t, k = fn()
                best[name] = min(best[name], t)
                counts[name] = k
    print(f"ATISS stock bedroom network, random weights, {args.scenes} scenes, max_boxes {args.max_boxes}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.processor() or platform.machine()}")
    print(f"bare generate_boxes: {best['bare']:.2f} s ({counts['bare']} boxes); "
          f"adapter: {best['adapter']:.2f} s ({counts['adapter']} objects)")
    print(f"adapter / bare = {best['adapter'] / best['bare']:.2f}x")


if __name__ == "__main__":
    main()
