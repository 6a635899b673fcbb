"""The paper's scale on synthetic rooms, end to end: ``evalkit pipeline`` from a clean run folder
with 289 floor plans x 20 variations, the four variants of our generator + the unchecked one +
retrieval + random, 50 study sets rendered at 256² and 512², the simulated study, its analysis and
the report (the metrics stage is left out: at this scale it is the Inception network's hour, timed
on its own by benchmarks/metrics.py). Prints each stage's time and the total.

    .venv/bin/python benchmarks/paper_scale.py [--checkout DIR ...] [--rounds 1] [--rooms 289] [--resume 0] ...

With several ``--checkout`` (e.g. this one and a ``git worktree`` of an older commit), each round
runs every checkout once, alternating, each from a clean folder, so that load from elsewhere on
the machine hits them alike; the table then has one column per checkout (best round) and the
ratios. Each checkout runs its own code (``python -m evalkit`` in that directory).

Target (2 cores, otherwise idle): at most 8 minutes in all.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIG = """[run]
name = "paper-scale"
seed = 0

[data]
kind = "synthetic"
room_type = "bedroom"
split = "val"
rooms = {rooms}
train_rooms = 500

[generate]
variations = {variations}
workers = {workers}
batch = {batch}

[sources.layoutenhancer-full]
sampler = "layoutenhancer"
checkpoint = "demo-full"

[sources.layoutenhancer-loss-only]
sampler = "layoutenhancer"
checkpoint = "demo-loss-only"

[sources.layoutenhancer-weight-only]
sampler = "layoutenhancer"
checkpoint = "demo-weight-only"

[sources.layoutenhancer-baseline]
sampler = "layoutenhancer"
checkpoint = "demo-baseline"

[sources.layoutenhancer-full-nocheck]
sampler = "layoutenhancer"
checkpoint = "demo-full"
intersection_check = false
filter = false

[sources.retrieval]
sampler = "retrieval"

[sources.random]
sampler = "random"
filter = false

[filter]
threshold = 0.2

[render]
frames = 36
sizes = [{sizes}]

[study]
methods = ["layoutenhancer-full", "layoutenhancer-loss-only", "layoutenhancer-weight-only",
           "layoutenhancer-baseline", "retrieval"]
sets = {sets}
seed = 0
workers = 10
repetitions = 3

[pipeline]
render = true
study = "simulate"
metrics = false            # the paper's scale as issue 16 defines it; benchmarks/metrics.py times the metrics
"""

STAGE = re.compile(r"^\[\d+/\d+\] (.+): done in ([0-9.]+) s$")


def run_once(checkout: Path, config: str, workers: int, resume: int = 0) -> tuple[dict[str, float], float, list[str]]:
    """Run the pipeline of ``checkout`` in a fresh folder; (stage -> seconds, wall seconds, the
    failures it was resumed after). A run that fails is run again in its folder, up to ``resume``
    times (the pipeline takes up where it stopped): its wall time is then the sum of its attempts,
    the work lost with the crash and the second start included, and each stage counts the attempt
    that finished it."""
    tmp = Path(tempfile.mkdtemp(prefix="paper-scale-"))
    try:
        cfg = tmp / "paper-scale.toml"
        cfg.write_text(config)
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        argv = [sys.executable, "-m", "evalkit", "pipeline", str(cfg), "--out", str(tmp / "run")]
        argv += ["--workers", str(workers)]
        stages: dict[str, float] = {}
        wall, failures = 0.0, []
        while True:
            t0 = time.perf_counter()
            proc = subprocess.run(argv, cwd=checkout, env=env, capture_output=True, text=True)
            wall += time.perf_counter() - t0
            stages |= {m.group(1): float(m.group(2)) for m in map(STAGE.match, proc.stdout.splitlines()) if m}
            if proc.returncode == 0:
                return stages, wall, failures
            output = proc.stdout + proc.stderr
            if len(failures) == resume:
                raise SystemExit(f"{checkout}: pipeline failed (exit status {proc.returncode}):\n{output[-3000:]}")
            failures.append(_last_error(output))
            print(f"{checkout}: the pipeline failed after {wall:.1f} s ({failures[-1]}); resuming it", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _last_error(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    hits = [ln for ln in lines if "error" in ln.lower() or "died" in ln.lower() or "corrupt" in ln.lower()]
    return (hits or lines or ["no output"])[-1][:200]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkout", type=Path, action="append", help="evalkit checkouts to run (default: this one)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--rooms", type=int, default=289)
    ap.add_argument("--variations", type=int, default=20)
    ap.add_argument("--sets", type=int, default=50)
    ap.add_argument("--sizes", default="256, 512")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=48, help="[generate] batch: floor plans per work item")
    ap.add_argument("--resume", type=int, default=0,
                    help="times a failed pipeline is run again in its folder (for older checkouts whose workers crash)")
    args = ap.parse_args()
    checkouts = [c.resolve() for c in (args.checkout or [Path(__file__).resolve().parent.parent])]
    config = CONFIG.format(rooms=args.rooms, variations=args.variations, sets=args.sets, sizes=args.sizes,
                           workers=args.workers, batch=args.batch)  # fmt: skip
    print(f"{args.rooms} floor plans x {args.variations} variations, 7 sources, {args.sets} study sets rendered "
          f"at {args.sizes}; {os.cpu_count()} CPUs, {args.workers} workers, batch {args.batch}; load average "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())} at the start")  # fmt: skip
    best: dict[Path, tuple[dict[str, float], float]] = {}
    resumed: dict[Path, list[str]] = {}
    for r in range(args.rounds):
        for c in checkouts:
            stages, wall, failures = run_once(c, config, args.workers, args.resume)
            print(f"round {r + 1}, {c}: {wall:.1f} s "
                  f"(load average {os.getloadavg()[0]:.1f} at the end)"
                  + (f", resumed after {len(failures)} failure(s)" if failures else ""), flush=True)  # fmt: skip
            if c not in best or wall < best[c][1]:
                best[c] = (stages, wall)
                resumed[c] = failures
    names = list(dict.fromkeys(n for stages, _ in best.values() for n in stages))
    width = max(len(n) for n in [*names, "total (wall)"]) + 2
    print(f"\n{'stage':<{width}}" + "".join(f"{str(c)[-28:]:>30}" for c in checkouts)
          + ("   ratio others / first" if len(checkouts) > 1 else ""))  # fmt: skip
    for n in [*names, "total (wall)"]:
        vals = [best[c][1] if n == "total (wall)" else best[c][0].get(n, float("nan")) for c in checkouts]
        ratios = "".join(f"{v / vals[0]:>10.2f}x" for v in vals[1:]) if len(vals) > 1 and vals[0] else ""
        print(f"{n:<{width}}" + "".join(f"{v:>29.1f}s" for v in vals) + f"   {ratios}")
    for c in checkouts:
        if resumed.get(c):
            print(f"{c}: its best round was resumed after a failure ({'; '.join(resumed[c])}); its total "
                  "includes the work lost and the second start")  # fmt: skip
    total = best[checkouts[0]][1]
    print(f"\n{checkouts[0]}: {total / 60:.1f} min in all (target <= 8 min on an otherwise idle machine: "
          f"{'meets' if total <= 480 else 'MISSES'})")


if __name__ == "__main__":
    main()
