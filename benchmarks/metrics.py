"""The metrics stage's costs for 5,000 layouts per source, side by side with their references.

- top-down raster (evalkit.metrics.topdown, 256²) against the report's matplotlib plan
  (evalkit.plot) for the same layouts: images per second and the ratio (target >= 2,000/s);
- plausibility (navigability, clearance, out-of-bounds) in batches: layouts per second;
- Inception features (the FID network, 299²) on this machine's CPU (or GPU): images per second,
  measured on a sample and extrapolated to 5,000, as the ratio to the raster; the images as
  evalkit feeds them on a CPU (channels-last) beside the usual channels-first layout, with the
  ratio and the largest difference of their features.

Wall-clock and CPU-time rates are both printed: on a shared machine the wall clock mostly
measures the other tenants.

    nice -n 10 python benchmarks/metrics.py [--layouts 5000] [--plans 20] [--inception 16]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    from evalkit import plot
    from evalkit.datasets import synthetic
    from evalkit.metrics import inception, plausibility, topdown

    ap = argparse.ArgumentParser()
    ap.add_argument("--layouts", type=int, default=5000)
    ap.add_argument("--plans", type=int, default=20, help="layouts drawn with matplotlib (the reference)")
    ap.add_argument("--inception", type=int, default=16, help="images through the Inception network")
    ap.add_argument("--plausibility", type=int, default=1000, help="layouts for the plausibility metrics")
    args = ap.parse_args()

    layouts = synthetic.generate("bedroom", args.layouts, split="val", seed=0)
    print(f"{len(layouts)} synthetic bedrooms, {np.mean([len(x.objects) for x in layouts]):.1f} objects each")

    index, wall, cpu = timed(lambda: topdown.draw_indices(layouts, 256))
    print(f"raster 256² (palette indices): {len(layouts) / wall:,.0f} images/s wall, {len(layouts) / cpu:,.0f}/s CPU "
          f"({wall:.2f} s for {len(layouts)}; target >= 2,000/s)")  # fmt: skip
    rgb, w2, c2 = timed(lambda: topdown.colorize(index[:1000]))
    print(f"  + RGB lookup: {1000 / w2:,.0f} images/s wall, {1000 / c2:,.0f}/s CPU")
    with tempfile.TemporaryDirectory() as tmp:
        _, w3, c3 = timed(lambda: [topdown.save_png(index[i], f"{tmp}/{i}.png") for i in range(500)])
        print(f"  + PNG writing: {500 / w3:,.0f} images/s wall, {500 / c3:,.0f}/s CPU")
        _, wr, cr = timed(lambda: plot.plot_layouts(layouts[: args.plans], tmp, dpi=40))
    ref_wall, ref_cpu = args.plans / wr, args.plans / cr
    print(f"reference, the report's matplotlib plan: {ref_wall:.1f} images/s wall, {ref_cpu:.1f}/s CPU")
    print(f"ratio raster / matplotlib plan: {len(layouts) / wall / ref_wall:,.0f}x wall, "
          f"{len(layouts) / cpu / ref_cpu:,.0f}x CPU")  # fmt: skip

    sub = layouts[: args.plausibility]
    _, wp, cp = timed(lambda: plausibility.evaluate(sub))
    print(f"plausibility: {len(sub) / wp:,.0f} layouts/s wall, {len(sub) / cp:,.0f}/s CPU "
          f"(5,000 layouts: {5000 * wp / len(sub):.0f} s)")  # fmt: skip

    path = inception.default_path()
    if path is None:
        print("inception: evalkit[metrics] is not installed; skipped")
        return
    net = inception.Inception(path)
    imgs = topdown.colorize(index[: args.inception])
    net.features(imgs[:2])  # warm-up
    net.features(imgs[:2], plain=True)
    # alternate the two, so a change in the machine's load falls on both alike
    half = max(1, args.inception // 2)
    wi = wp = ci = 0.0
    fast, plain = [], []
    for i, part in enumerate((imgs[:half], imgs[half:])):
        for which in ("fast", "plain")[:: 1 if i % 2 == 0 else -1]:
            f, w, c = timed(lambda p=part, k=which: net.features(p, plain=k == "plain"))
            if which == "fast":
                fast.append(f)
                wi, ci = wi + w, ci + c
            else:
                plain.append(f)
                wp += w
    fast, plain = np.concatenate(fast), np.concatenate(plain)
    rate, rate_plain = len(imgs) / wi, len(imgs) / wp
    print(f"inception pool3 features on {net.device}: {rate:.2f} images/s wall, {len(imgs) / ci:.2f}/s CPU "
          f"({len(imgs)} images; 5,000 would take {5000 / rate / 60:.0f} min)")  # fmt: skip
    print(f"  in the usual (channels-first) layout: {rate_plain:.2f} images/s wall; ratio channels-last / usual "
          f"{rate / rate_plain:.2f}x; "
          f"largest feature difference {np.abs(fast - plain).max():.2e} (features up to {np.abs(plain).max():.2f})")
    print(f"ratio raster / inception: {len(layouts) / wall / rate:,.0f}x")


if __name__ == "__main__":
    main()
