"""Sanity statements about the metrics any reader can repeat on a run folder, each printed with its
numbers and PASS or FAIL:

1. two samples of real rooms are as alike as the metrics can say: FID excess and KID of the
   ground truth against the ground truth resampled (the training split) hold 0 within their
   intervals (plain FID, biased upward at small n, and FID∞ where computed are printed beside
   them; they are not expected to at a demo's n);
2. the ``random`` sentinel is the worst source on FID, KID, SCA and access (FID excess is a test
   statistic, how far FID sits above its same-distribution null, and that null widens with a
   source's own spread: it tells whether two sets differ, not which differs more);
3. the source without the intersection check is worse than the one with it on out-of-bounds and
   access;
4. ``random`` and the source without the intersection check are the worst on valid_navigable (the
   share of layouts free of collisions and of furniture out of the room, every access side
   reached: :mod:`evalkit.metrics.plausibility`), each with its interval apart from every checked
   source's (``--checked-sources``; by default every source but those two, the ground truth and
   ``retrieval``, whose training rooms moved into another floor plan are not checked either); the
   others' valid_navigable and every source's pooled share of objects reachable (``reachable``)
   are printed beside it.

Navigability itself is not expected to rank them: furniture piled on other furniture or pushed
out of the room frees floor, so the field's navigability rewards exactly what these two sources
do wrong. Access (every access side reached) does not reward it, though a pile that frees a
passage can help it: its statements stay.

With ``--real N`` it also draws 2N rooms of the run's training split, splits them into two
disjoint halves and prints FID, FID∞ and KID of one half against the other at several n up to N:
how far from 0 each estimate sits, at what n (features are cached in the run folder); with
``--coverage DRAWS`` also how often FID excess's 80 % interval holds 0 over that many pairs of
disjoint samples of real rooms at small n (about 80 % when it is calibrated).

    nice -n 10 python benchmarks/metrics_sanity.py RUN [--real 120 [--coverage 200]] [--no-compute]

The demo's 16-24 images a source are too few for FID and KID to rank sources (every KID interval
there holds 0); ``benchmarks/metrics_sanity.toml`` runs the demo's sources at 200 a source (about
six minutes): ``evalkit pipeline benchmarks/metrics_sanity.toml --out runs/metrics-sanity``, then
this script on ``runs/metrics-sanity``.

It computes RUN's metrics first where they are missing or stale (``evalkit metrics RUN``).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

LOWER_IS_WORSE = {"sca": False, "navigability": True, "access_reachable": True, "valid_navigable": True,
                  "reachable": True}  # higher is worse otherwise
UNCHECKED_WORST = ("valid_navigable",)  # where the sources without the intersection check rank last
# placed without the intersection check, yet no subject of statement 4: retrieval moves training rooms, which
# collide as often as the data set's, into another floor plan
NOT_CHECKED = ("retrieval",)


def _get(table: pd.DataFrame, source: str, metric: str) -> pd.Series | None:
    rows = table[(table["source"] == source) & (table["metric"] == metric)]
    return rows.iloc[0] if len(rows) else None


def _apart(a: pd.Series, b: pd.Series) -> bool:
    """Whether two values' intervals do not meet, in either order."""
    return bool(a.ci_high < b.ci_low or b.ci_high < a.ci_low)


def _fmt(r: pd.Series) -> str:
    ci = "" if math.isnan(r.ci_low) else f" [{r.ci_low:.4g}, {r.ci_high:.4g}]"
    return f"{r.value:.4g}{ci} (n={int(r.n)})"


def statements(table: pd.DataFrame, random: str, checked: str, unchecked: str,
               checked_sources: Sequence[str] | None = None) -> list[tuple[str, object, str]]:  # fmt: skip
    """``(statement, passed, numbers)`` for each check; passed is None when a value is missing and
    "info" for a number printed beside a check, not expected to pass. ``checked_sources``: the
    sources placed with the intersection check that ``random`` and ``unchecked`` are held against
    on valid_navigable (default: every source but those two, the ground truth and
    :data:`NOT_CHECKED`)."""
    out: list[tuple[str, object, str]] = []
    gt = "ground-truth"
    info = {"fid": " (plain FID, biased upward at small n: for comparison)",
            "fid_inf": " (FID∞: its line in 1/n needs n far above a demo's: for comparison)"}
    for metric in ("fid", "fid_excess", "fid_inf", "kid"):
        r = _get(table, gt, metric)
        if r is None or math.isnan(r.value):
            if metric != "fid_inf":  # on request only
                out.append((f"{metric}(ground truth, resampled) holds 0 in its interval", None, "no value"))
            continue
        ok = bool(r.ci_low <= 0 <= r.ci_high) if metric not in info else "info"
        note = info.get(metric, "")
        out.append((f"{metric}(ground truth, ground truth resampled) holds 0 in its interval{note}", ok, _fmt(r)))
    others = sorted(set(table["source"]) - {gt, random})
    for metric in ("fid", "fid_inf", "kid", "sca", "access_reachable"):
        mine = _get(table, random, metric)
        if metric == "fid_inf" and mine is None:
            continue
        theirs = [(s, _get(table, s, metric)) for s in others]
        theirs = [(s, r) for s, r in theirs if r is not None and not math.isnan(r.value)]
        if mine is None or math.isnan(mine.value) or not theirs:
            out.append((f"{random} has the worst {metric}", None, "no value"))
            continue
        lower = LOWER_IS_WORSE.get(metric, False)
        s_worst, worst = (min if lower else max)(theirs, key=lambda t: t[1].value)
        ok = bool(mine.value < worst.value) if lower else bool(mine.value > worst.value)
        gap = "" if math.isnan(mine.ci_low) else f"; intervals {'apart' if _apart(mine, worst) else 'overlap'}"
        out.append((f"{random} has the worst {metric} ({'lowest' if lower else 'highest'})", ok,
                    f"{random} {_fmt(mine)}; worst other: {s_worst} {_fmt(worst)}{gap}"))  # fmt: skip
    for metric in ("out_of_bounds", "access_reachable"):
        a, b = _get(table, unchecked, metric), _get(table, checked, metric)
        if a is None or b is None:
            out.append((f"{unchecked} is worse than {checked} on {metric}", None, "no value"))
            continue
        lower = LOWER_IS_WORSE.get(metric, False)
        ok = bool(a.value < b.value) if lower else bool(a.value > b.value)
        numbers = f"{unchecked} {_fmt(a)}; {checked} {_fmt(b)}; intervals {'apart' if _apart(a, b) else 'overlap'}"
        out.append((f"{unchecked} is worse than {checked} on {metric}", ok, numbers))
    # the sources placed without the intersection check against every source placed with it
    unchecked_sources = [random, unchecked]
    if checked_sources is None:
        checked_sources = sorted(set(table["source"]) - {gt, *unchecked_sources, *NOT_CHECKED})
    for metric in UNCHECKED_WORST:
        lower = LOWER_IS_WORSE.get(metric, False)
        theirs = [(s, _get(table, s, metric)) for s in checked_sources]
        theirs = [(s, r) for s, r in theirs if r is not None and not math.isnan(r.value)]
        for src in unchecked_sources:
            text = f"{src} is worse on {metric} than every checked source, intervals apart"
            mine = _get(table, src, metric)
            if mine is None or math.isnan(mine.value) or not theirs:
                out.append((text, None, "no value"))
                continue
            # the checked interval that comes nearest; worse and apart from it is worse and apart from all
            if lower:
                s_best, nearest = min(theirs, key=lambda t: t[1].ci_low)
                ok = mine.value < min(r.value for _, r in theirs) and mine.ci_high < nearest.ci_low
            else:
                s_best, nearest = max(theirs, key=lambda t: t[1].ci_high)
                ok = mine.value > max(r.value for _, r in theirs) and mine.ci_low > nearest.ci_high
            out.append((text, bool(ok),
                        f"{src} {_fmt(mine)}; nearest checked: {s_best} {_fmt(nearest)}"))  # fmt: skip
    compared = [*unchecked_sources, *checked_sources]
    rest = sorted(set(table["source"]) - set(compared))
    for metric, names, text in (("valid_navigable", rest, "valid_navigable of the sources not compared"),
                                ("reachable", compared + rest, "share of generated objects reachable (pooled)")):
        rows = [(src, _get(table, src, metric)) for src in names]
        rows = [f"{src} {_fmt(r)}" for src, r in rows if r is not None]
        if rows:
            out.append((text, "info", "; ".join(rows)))
    return out


def real_against_real(run_dir: Path, n: int, seed: int, draws: int = 0) -> None:
    """FID, FID excess, FID∞ and KID between two disjoint samples of training-split rooms at several n."""
    from evalkit.metrics import distribution, stage
    from evalkit.metrics.context import RESAMPLED, Context, floor_plan
    from evalkit.metrics.options import MetricsOptions
    from evalkit.run import RunFolder

    run = RunFolder(run_dir)
    opts = MetricsOptions(stage.options_for(run).to_json() | {"seed": seed + 1})
    ctx = Context(run, opts, [], {})
    rooms = ctx.training(2 * n)
    if not rooms or len(rooms) < 8:
        print(f"--real: {run_dir} has no training split to draw from")
        return
    feats = ctx.features(RESAMPLED, rooms)
    half = len(rooms) // 2
    a, b = feats[:half], feats[half : 2 * half]
    ga, gb = [floor_plan(x) for x in rooms[:half]], [floor_plan(x) for x in rooms[half : 2 * half]]
    rng = np.random.default_rng(seed)
    print(f"\ntwo disjoint samples of training-split rooms ({half} each); the true value of every row is 0")
    print(f"{'n':>5}{'FID':>10}{'FID excess [80 %]':>28}{'FID∞ [80 % interval]':>32}{'KID ± sd':>26}")
    for m in sorted({min(24, half), min(48, half), half}):
        fid = distribution.fid(a[:m], b[:m])
        inf, lo, hi = distribution.fid_infinity_interval(a[:m], b[:m], ga[:m], gb[:m], replicates=20, rng=rng)
        ex, elo, ehi = distribution.fid_excess(a[:m], b[:m], permutations=200, rng=rng)
        kid, sd, _ = distribution.kid(a[:m], b[:m], subsets=100, subset_size=1000, rng=rng)
        print(f"{m:>5}{fid:>10.2f}{f'{ex:.2f} [{elo:.2f}, {ehi:.2f}]':>28}{f'{inf:.2f} [{lo:.2f}, {hi:.2f}]':>32}"
              f"{f'{kid:.5f} ± {sd:.5f}':>26}")
    if draws:
        coverage(feats[: 2 * half], draws, sorted({min(16, half), min(24, half), min(48, half)}), rng)


def coverage(pool: np.ndarray, draws: int, sizes: Sequence[int], rng: np.random.Generator) -> None:
    """How often the 80 % interval of FID excess holds 0 when both sides are real rooms: ``draws``
    pairs of disjoint samples of each size from ``pool`` (features of training-split rooms). A
    calibrated interval holds it in about 80 % of the draws, and misses below and above alike."""
    from evalkit.metrics import distribution

    print(f"\nFID excess of two disjoint samples of real rooms, {draws} draws from {len(pool)} rooms a size:")
    print(f"{'n':>5}{'holds 0':>12}{'below':>9}{'above':>9}   (a calibrated 80 % interval: 80 %, 10 %, 10 %)")
    for m in sizes:
        if 2 * m > len(pool):
            continue
        below = above = 0
        for _ in range(draws):
            pick = rng.permutation(len(pool))[: 2 * m]
            _, lo, hi = distribution.fid_excess(pool[pick[:m]], pool[pick[m:]], permutations=200, rng=rng)
            below += hi < 0
            above += lo > 0
        held = draws - below - above
        print(f"{m:>5}{held / draws:>12.1%}{below / draws:>9.1%}{above / draws:>9.1%}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--random", default="random", help="the sentinel source")
    ap.add_argument("--checked", default="layoutenhancer-full")
    ap.add_argument("--unchecked", default="layoutenhancer-full-nocheck")
    ap.add_argument("--checked-sources", default=None, metavar="A,B,...",
                    help="the sources placed with the intersection check (default: all but the ground truth, "
                         "the sentinel, the unchecked source and retrieval)")
    ap.add_argument("--real", type=int, default=0, help="also compare two samples of N training rooms each")
    ap.add_argument("--no-compute", action="store_true", help="read RUN/metrics.csv as it is")
    ap.add_argument("--coverage", type=int, default=0, metavar="DRAWS",
                    help="with --real: how often FID excess's interval holds 0 over DRAWS pairs of real samples")
    args = ap.parse_args()

    from evalkit.metrics import stage

    if not args.no_compute:
        stage.metrics_run(args.run, progress=False)
    table = pd.read_csv(args.run / "metrics.csv")
    checked_sources = None if args.checked_sources is None else [x for x in args.checked_sources.split(",") if x]
    results = statements(table, args.random, args.checked, args.unchecked, checked_sources)
    for text, ok, numbers in results:
        label = {None: "SKIP", "info": "INFO", True: "PASS", False: "FAIL"}[ok]
        print(f"{label}  {text}\n      {numbers}")
    print(f"\n{sum(ok is True for _, ok, _ in results)} PASS, {sum(ok is False for _, ok, _ in results)} FAIL, "
          f"{sum(ok is None for _, ok, _ in results)} SKIP")  # fmt: skip
    if args.real:
        real_against_real(args.run, args.real, stage.options_for(stage.RunFolder(args.run)).seed, args.coverage)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
