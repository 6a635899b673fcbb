"""The floor-plan self-intersection check: pair by pair (the loop small rooms use) against the
vectorised chunks that polygons of more than 32 vertices use, side by side on the same polygons,
and what the caps cost: a layout at MAX_VERTICES and one at MAX_OBJECTS read and checked.

    .venv/bin/python benchmarks/floor_plan_check.py [--vertices 200 500 1000]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

from evalkit import layout


def best_of(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vertices", type=int, nargs="+", default=[100, 300, 1000])
    args = ap.parse_args()
    print(f"{'vertices':>9}{'loop s':>10}{'vectorised s':>14}{'ratio':>8}")
    for n in args.vertices:
        circle = [(10 * math.cos(2 * math.pi * k / n), 10 * math.sin(2 * math.pi * k / n)) for k in range(n)]
        loop = best_of(lambda c=circle: _loop(c), 1)
        vec = best_of(lambda c=circle: layout._self_intersection_vectorised(c))
        print(f"{n:>9}{loop:>10.3f}{vec:>14.3f}{loop / vec:>7.1f}x")
    square = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    loop = best_of(lambda: [_loop(square) for _ in range(1000)]) / 1000
    vec = best_of(lambda: [layout._self_intersection_vectorised(square) for _ in range(1000)]) / 1000
    print(f"a square: loop {loop * 1e6:.1f} us, vectorised {vec * 1e6:.1f} us ({vec / loop:.0f}x slower): "
          "so rooms of up to 32 vertices keep the loop")
    n = layout.MAX_VERTICES
    rec = {"schema": layout.SCHEMA, "id": "big", "room_type": "bedroom",
           "floor_plan": {"vertices": [[10 * math.cos(2 * math.pi * k / n), 10 * math.sin(2 * math.pi * k / n)]
                                       for k in range(n)]},
           "objects": [{"category": "chair", "x": 0.0, "y": 0.0, "w": 0.5, "d": 0.5, "theta": 0.0}]
           * layout.MAX_OBJECTS,
           "meta": {}}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big.jsonl"
        path.write_text(json.dumps(rec) + "\n")
        t = best_of(lambda: layout.read_layouts(path))
    print(f"reading one layout of {n} vertices and {layout.MAX_OBJECTS} objects: {t:.3f} s")


def _loop(v):
    """The pair-by-pair loop, whatever the size (what every polygon used before)."""
    n = len(v)
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue
            if layout._segments_cross(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                return i, j
    return None


if __name__ == "__main__":
    main()
