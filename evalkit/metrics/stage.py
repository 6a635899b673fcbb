"""``evalkit metrics RUN``: the field's standard metrics for every source of a run.

Writes ``metrics.csv`` (long format: ``source, metric, value, ci_low, ci_high, n``) and
``metrics/``: ``geometry.csv`` (the plausibility values of every layout), ``topdown/<source>/``
(the images FID, KID and SCA see), ``features/`` (Inception features by image hash) and
``sca/<source>.json`` (each source's folds). Images already written, features already computed
and classifiers already trained on the same inputs are kept, so a killed run resumes and a rerun
costs little.

Intervals (``ci_low``, ``ci_high``):

- navigability, access_reachable, opening_clearance, out_of_bounds: the mean over layouts with
  its 80 % normal interval; n layouts with a value (NaN ones, e.g. no door, left out);
- fid: an 80 % bootstrap interval over floor plans centred on the value; fid_excess (FID minus the
  FID of random splits of the pooled images, the same-distribution FID at these sizes): the 80 %
  range of that permutation null laid around the value, which holds 0 four times in five when
  both sides come from one distribution; fid_inf (on request; FID with its 1/n bias extrapolated
  away): value ± z·sd over half-samples of the floor plans; ckl: the percentile bootstrap 80 %
  interval over floor plans; kid: mean ± one standard deviation over subsets;
- sca: mean balanced test accuracy over the folds with its 80 % t interval;
- the ground truth's own fid, fid_excess, fid_inf and kid rows compare it with **the ground truth
  resampled**: as many layouts of the data set's training split (another sample of the same
  distribution, seeded), the values two samples of real rooms reach at that n (0 within its
  interval for fid_excess and kid; plain FID stays well above 0 at small n, and so does FID∞ until
  n is large). Without a training split they compare
  one half of the ground truth's floor plans with the other (20 random halvings: their mean and
  10th–90th percentiles), as its ckl row always does; the ground truth has no sca row.
- sca's real class is the ground truth and, as ATISS's protocol has it, the data set's training
  split (the classifier needs many distinct real rooms to learn from: with a run's few floor plans
  alone it learns nothing), up to as many real images as generated ones.

The ground truth repeats its one layout per variation; it counts once per floor plan here.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from evalkit.errors import EvalkitError
from evalkit.io import atomic_write
from evalkit.layout import Layout, read_layouts
from evalkit.metrics import METRICS, categories, distribution, plausibility, topdown
from evalkit.metrics.options import MetricsOptions, read_options
from evalkit.run import GROUND_TRUTH, RunFolder, safe_name

Z80 = distribution.Z80
HALVINGS = 20
RESAMPLED = f"{GROUND_TRUTH}-resampled"  # images of training-split layouts, under metrics/topdown/
COLUMNS = ("source", "metric", "value", "ci_low", "ci_high", "n")


def metrics_csv(run: RunFolder) -> Path:
    return run.root / "metrics.csv"


def metrics_dir(run: RunFolder) -> Path:
    return run.root / "metrics"


def options_for(run: RunFolder) -> MetricsOptions:
    from evalkit.config import Section

    raw = run.config() if run.config_path.exists() else {}
    values = raw.get("metrics", {})
    text = run.config_path.read_text(encoding="utf-8") if run.config_path.exists() else ""
    section = Section(run.config_path, text, "metrics", values if isinstance(values, dict) else {})
    if not isinstance(values, dict):
        raise section.error(None, "must be a table")
    seed = raw.get("run", {}).get("seed", 0) if isinstance(raw.get("run", {}), dict) else 0
    return read_options(section, run_seed=int(seed))


# ---------------------------------------------------------------------------------------------- layouts


def _floor_plan(lay: Layout) -> str:
    return str(lay.meta.get("floor_plan_id", lay.id.rsplit("/", 2)[0]))


def _variation(lay: Layout) -> int:
    v = lay.meta.get("variation")
    return int(v) if v is not None else int(lay.id.rsplit("/", 1)[-1])


def read_source(run: RunFolder, source: str) -> list[Layout]:
    lays: list[Layout] = []
    for path in sorted((run.layouts_dir / source).glob("*.jsonl")):
        lays.extend(read_layouts(path))
    return lays


def spread_subset(layouts: Sequence[Layout], n: int | None, seed: int) -> list[Layout]:
    """``n`` layouts spread evenly over the floor plans: each floor plan's variations in a seeded
    order that depends on the floor plan only (so every source keeps the same sets), dealt one
    floor plan after another. All of them, in their order, when ``n`` is None or large enough."""
    if n is None or n >= len(layouts):
        return list(layouts)
    by_fp: dict[str, list[Layout]] = {}
    for lay in layouts:
        by_fp.setdefault(_floor_plan(lay), []).append(lay)
    ranked = []
    for fp, lays in by_fp.items():
        key = int(hashlib.sha256(f"{seed}/{fp}".encode()).hexdigest()[:8], 16)
        variations = sorted({_variation(x) for x in lays})
        order = np.random.default_rng(key).permutation(len(variations))
        rank = {variations[j]: r for r, j in enumerate(order)}
        ranked.extend((rank[_variation(x)], fp, _variation(x), x) for x in lays)
    ranked.sort(key=lambda t: t[:3])
    return sorted((t[3] for t in ranked[:n]), key=lambda x: (_floor_plan(x), _variation(x)))


def unique_ground_truth(layouts: Sequence[Layout]) -> list[Layout]:
    """The ground truth's one layout per floor plan (its file repeats it per variation)."""
    seen: dict[str, Layout] = {}
    for lay in layouts:
        seen.setdefault(_floor_plan(lay), lay)
    return list(seen.values())


def training_layouts(run: RunFolder, n: int, seed: int) -> list[Layout] | None:
    """``n`` layouts (a seeded subset, fewer when it has fewer) of the run's data set's training
    split: more real rooms, from the same distribution as the ground truth; None when the run's
    data set (as its manifest records it) has none, or the run evaluates the training split."""
    if n <= 0:
        return []
    from evalkit import datasets

    data = None
    if run.manifest_path.exists():  # the checked [data] section the generate stage ran with
        data = json.loads(run.manifest_path.read_text(encoding="utf-8")).get("data")
    if not isinstance(data, dict) or data.get("split", "val") == "train":
        return None
    data = {k: v for k, v in data.items() if k not in ("hash", "floor_plans")}
    try:
        train = datasets.load(data, "train")
    except (EvalkitError, OSError, KeyError, ValueError) as exc:
        print(f"evalkit: note: no training split to draw more real rooms from ({exc})", file=sys.stderr)
        return None
    if not train:
        return None
    order = np.random.default_rng(seed).permutation(len(train))[:n]
    return [train[i] for i in sorted(order)]


# ---------------------------------------------------------------------------------------------- summaries


def mean_interval(values: np.ndarray) -> tuple[float, float, float, int]:
    v = np.asarray(values, dtype=float)
    v = v[~np.isnan(v)]
    n = len(v)
    if n == 0:
        return math.nan, math.nan, math.nan, 0
    m = float(v.mean())
    half = Z80 * float(v.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan
    return m, m - half, m + half, n


def _halves(groups: Sequence[str], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    names = sorted(set(groups))
    pick = set(np.asarray(names)[rng.permutation(len(names))[: len(names) // 2]].tolist())
    mask = np.array([g in pick for g in groups])
    return np.flatnonzero(mask), np.flatnonzero(~mask)


def _percentile_row(values: list[float]) -> tuple[float, float, float]:
    if not values:
        return math.nan, math.nan, math.nan
    lo, hi = np.quantile(values, [0.1, 0.9])
    return float(np.mean(values)), float(lo), float(hi)


def category_kl_rows(counts: dict[str, np.ndarray], groups: dict[str, list[str]], opts: MetricsOptions) -> list[dict]:
    """``ckl`` per source: KL(gt || source) and its bootstrap interval over the source's floor plans."""
    if GROUND_TRUTH not in counts:
        return []
    gt = categories.frequencies(counts[GROUND_TRUTH])
    rng = np.random.default_rng(opts.seed)
    rows = []
    for s, c in counts.items():
        if s == GROUND_TRUTH:
            vals = []
            for _ in range(HALVINGS):
                a, b = _halves(groups[s], rng)
                vals.append(categories.kl_divergence(categories.frequencies(c[a]), categories.frequencies(c[b])))
            rows.append(_row(s, "ckl", *_percentile_row(vals), len(c)))
            continue
        value = categories.kl_divergence(gt, categories.frequencies(c))
        by_fp: dict[str, list[int]] = {}
        for i, g in enumerate(groups[s]):
            by_fp.setdefault(g, []).append(i)
        fps = list(by_fp.values())
        reps = []
        for _ in range(opts.bootstrap):
            idx = np.concatenate([fps[j] for j in rng.integers(len(fps), size=len(fps))])
            reps.append(categories.kl_divergence(gt, categories.frequencies(c[idx])))
        lo, hi = np.quantile(reps, [0.1, 0.9])
        rows.append(_row(s, "ckl", value, float(lo), float(hi), len(c)))
    return rows


def _row(source: str, metric: str, value: float, low: float, high: float, n: int) -> dict:
    return {"source": source, "metric": metric, "value": value, "ci_low": low, "ci_high": high, "n": int(n)}


# ---------------------------------------------------------------------------------------------- images


class Images:
    """Top-down images of layouts, drawn once per call and written to ``metrics/topdown/`` when
    missing or older than their layouts file."""

    def __init__(self, run: RunFolder, size: int):
        self.run, self.size = run, size
        self.folder = metrics_dir(run) / "topdown"
        self.written = 0

    def path(self, source: str, lay: Layout) -> Path:
        return self.folder / source / f"{safe_name(lay.id)}.png"

    def draw(self, source: str, layouts: Sequence[Layout]) -> tuple[np.ndarray, list[str]]:
        """Palette-index images ``(n, S, S)`` and their hashes."""
        from evalkit.metrics.inception import image_hash

        index = topdown.draw_indices(layouts, self.size)
        for lay, img in zip(layouts, index, strict=True):
            path = self.path(source, lay)
            src = self.run.layouts_path(source, _floor_plan(lay))
            if not path.exists() or (src.exists() and path.stat().st_mtime_ns < src.stat().st_mtime_ns):
                topdown.save_png(img, path)
                self.written += 1
        return index, [image_hash(img, topdown.PALETTE) for img in index]


def inception_features(net, cache, index: np.ndarray, hashes: list[str], progress: bool) -> np.ndarray:
    todo = cache.missing(hashes)
    if todo:
        where = {h: i for i, h in enumerate(hashes)}
        t0 = time.perf_counter()
        step = 32
        for i in range(0, len(todo), step):
            part = todo[i : i + step]
            rgb = topdown.colorize(index[[where[h] for h in part]])
            cache.add(part, net.features(rgb))
        if progress:
            dt = time.perf_counter() - t0
            print(f"  inception: {len(todo)} new images in {dt:.1f} s ({len(todo) / max(dt, 1e-9):.1f}/s, "
                  f"{net.device})", flush=True)  # fmt: skip
    return cache.get(hashes)


# ---------------------------------------------------------------------------------------------- the stage


def metrics_run(run_dir: str | Path, *, inception: str | Path | None = None, progress: bool = True) -> pd.DataFrame:
    """Compute the chosen metrics for every source of a run; writes ``metrics.csv`` and ``metrics/``."""
    run = RunFolder(run_dir)
    run.require(run.layouts_dir, "generate")
    opts = options_for(run)
    sources = run.sources()
    if GROUND_TRUTH not in sources:
        raise EvalkitError(f"{run.layouts_dir}: no {GROUND_TRUTH} layouts; the metrics compare against them")
    want = set(opts.metrics)
    t_all = time.perf_counter()
    layouts: dict[str, list[Layout]] = {}
    for s in sources:
        lays = read_source(run, s)
        if s == GROUND_TRUTH:
            lays = unique_ground_truth(lays)
        layouts[s] = spread_subset(lays, opts.layouts, opts.seed)
    rows: list[dict] = []
    times: dict[str, float] = {}
    images = Images(run, opts.image_size)
    # the scene classifiers train in processes of their own from the start, beside the plausibility
    # and Inception work here: started after them, they were the stage's last 45 s on the demo, the
    # first classifier of each process (oneDNN's first convolutions) three times the later ones
    sca_jobs = _start_sca(run, layouts, images, opts) if "sca" in want else None
    try:
        rows += _main_metrics(run, sources, layouts, images, opts, inception, want, progress, times)
        if sca_jobs is not None:
            t0 = time.perf_counter()
            rows.extend(sca_jobs.finish(progress))
            times["sca beyond them"] = time.perf_counter() - t0
    finally:
        if sca_jobs is not None:
            sca_jobs.close()

    order = {m: i for i, m in enumerate((*METRICS, "access_reachable"))}
    table = pd.DataFrame(rows, columns=COLUMNS)
    table["_s"] = table["source"].map({s: i for i, s in enumerate(sources)})
    table["_m"] = table["metric"].map(order)
    table = table.sort_values(["_m", "_s"], kind="stable").drop(columns=["_s", "_m"]).reset_index(drop=True)
    with atomic_write(metrics_csv(run)) as fh:
        table.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")
    if progress:
        print(format_table(table))
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in times.items())
        total = time.perf_counter() - t_all
        print(f"wrote {metrics_csv(run)} ({images.written} new images) in {total:.1f} s ({parts})")
    return table


def _main_metrics(run, sources, layouts, images, opts: MetricsOptions, inception, want, progress,
                  times: dict[str, float]) -> list[dict]:  # fmt: skip
    """Plausibility, category KL, FID and KID: the rows, and the time of each part in ``times``."""
    rows: list[dict] = []
    t0 = time.perf_counter()

    # plausibility, per layout
    geo_names = ("navigability", "opening_clearance", "out_of_bounds")
    if want & set(geo_names):
        cfg = plausibility.PlausibilityConfig(opts.person_radius, opts.cell, opts.window_depth)
        frames = []
        for s in sources:
            vals = plausibility.evaluate(layouts[s], cfg)
            df = pd.DataFrame({"id": [x.id for x in layouts[s]], "source": s,
                               "floor_plan_id": [_floor_plan(x) for x in layouts[s]],
                               "variation": [_variation(x) for x in layouts[s]], **vals})  # fmt: skip
            frames.append(df)
            for name in ("navigability", "access_reachable", "opening_clearance", "out_of_bounds"):
                if ("navigability" if name == "access_reachable" else name) in want:
                    rows.append(_row(s, name, *mean_interval(vals[name])))
            if progress:
                print(f"  plausibility {s}: {len(layouts[s])} layouts", flush=True)
        geo = pd.concat(frames, ignore_index=True)
        with atomic_write(metrics_dir(run) / "geometry.csv") as fh:
            geo.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")

    times["plausibility"] = time.perf_counter() - t0

    # category KL
    if "ckl" in want:
        counts = {s: categories.count_matrix(layouts[s]) for s in sources}
        groups = {s: [_floor_plan(x) for x in layouts[s]] for s in sources}
        rows.extend(category_kl_rows(counts, groups, opts))

    t0 = time.perf_counter()
    if want & {"fid", "fid_excess", "fid_inf", "kid"}:
        rows.extend(_fid_kid(run, layouts, images, opts, inception, want, progress))
    times["fid/kid"] = time.perf_counter() - t0
    return rows


def _fid_kid(run, layouts, images: Images, opts: MetricsOptions, inception, want, progress) -> list[dict]:
    from evalkit.metrics.inception import FeatureCache, Inception

    path = inception or opts.inception
    net = Inception(path)
    cache = FeatureCache(metrics_dir(run) / "features" / net.sha1[:12])
    feats, groups = {}, {}
    for s, lays in layouts.items():
        sub = spread_subset(lays, opts.image_layouts, opts.seed) if s != GROUND_TRUTH else lays
        index, hashes = images.draw(s, sub)
        feats[s] = inception_features(net, cache, index, hashes, progress)
        groups[s] = [_floor_plan(x) for x in sub]
        if progress:
            print(f"  {s}: {len(sub)} images", flush=True)
    gt, gt_groups = feats[GROUND_TRUTH], groups[GROUND_TRUTH]
    resampled = training_layouts(run, len(gt), opts.seed)
    if resampled:
        index, hashes = images.draw(RESAMPLED, resampled)
        feats[RESAMPLED] = inception_features(net, cache, index, hashes, progress)
        groups[RESAMPLED] = [_floor_plan(x) for x in resampled]
        if progress:
            print(f"  {GROUND_TRUTH} resampled (training split): {len(resampled)} images", flush=True)
    rng = np.random.default_rng(opts.seed)
    rows = []
    for s in layouts:
        x, xg = feats[s], groups[s]
        if s == GROUND_TRUTH:
            if RESAMPLED not in feats:
                rows.extend(_halved_rows(x, xg, want, rng))
                continue
            x, xg = feats[RESAMPLED], groups[RESAMPLED]
        # too few images for a value (a tiny run): the row says so with NaN and its n, never a traceback
        small = min(len(x), len(gt))
        if "fid" in want:
            value, lo, hi = distribution.fid_interval(x, gt, xg, gt_groups, replicates=opts.bootstrap, rng=rng) \
                if small >= 2 else (math.nan,) * 3  # fmt: skip
            rows.append(_row(s, "fid", value, lo, hi, len(x)))
        if "fid_excess" in want:
            value, lo, hi = distribution.fid_excess(x, gt, permutations=opts.bootstrap, rng=rng) \
                if small >= 2 else (math.nan,) * 3  # fmt: skip
            rows.append(_row(s, "fid_excess", value, lo, hi, len(x)))
        if "fid_inf" in want:
            value, lo, hi = distribution.fid_infinity_interval(x, gt, xg, gt_groups, replicates=HALVINGS, rng=rng) \
                if small >= 4 else (math.nan,) * 3  # fmt: skip
            rows.append(_row(s, "fid_inf", value, lo, hi, len(x)))
        if "kid" in want:
            mean, sd = distribution.kid(x, gt, subsets=opts.kid_subsets, subset_size=opts.kid_subset_size,
                                        rng=rng)[:2] if small >= 4 else (math.nan, math.nan)  # fmt: skip
            rows.append(_row(s, "kid", mean, mean - sd, mean + sd, len(x)))
    return rows


def _halved_rows(x: np.ndarray, groups: list[str], want, rng: np.random.Generator) -> list[dict]:
    """The ground truth's fid, fid_excess, fid_inf and kid rows from halves of its floor plans."""
    vals: dict[str, list[float]] = {"fid": [], "fid_excess": [], "fid_inf": [], "kid": []}
    for _ in range(HALVINGS):
        a, b = _halves(groups, rng)
        if min(len(a), len(b)) >= 2:
            vals["fid"].append(distribution.fid(x[a], x[b]))
            if "fid_excess" in want:
                vals["fid_excess"].append(distribution.fid_excess(x[a], x[b], permutations=50, rng=rng)[0])
        if min(len(a), len(b)) >= 4 and "fid_inf" in want:
            vals["fid_inf"].append(distribution.fid_infinity(x[a], x[b], rng=rng))
        if min(len(a), len(b)) >= 4:
            vals["kid"].append(distribution.mmd2_unbiased(x[a], x[b]))
    return [_row(GROUND_TRUTH, m, *_percentile_row(v), len(x)) for m, v in vals.items() if m in want]


class _SCAJobs:
    """The sources' SCA, started: the rows of sources with too few floor plans, the saved results
    that still hold, and the classifiers training; ``finish`` waits for them and gives the rows."""

    def __init__(self, rows: list[dict], results: dict, jobs: _Classifiers, order: list[str]):
        self.rows, self.results, self.jobs, self.order = rows, results, jobs, order

    def finish(self, progress: bool) -> list[dict]:
        rows, results = list(self.rows), dict(self.results)
        for s, key, _, n_real, r, seconds in self.jobs.results():  # each written as it was trained
            results[s] = _sca_result(key, n_real, r)
            if progress:
                print(f"  sca {s}: {r.accuracy:.3f} over {len(r.folds)} folds ({r.n} generated, {n_real} real "
                      f"images) in {seconds:.1f} s", flush=True)  # fmt: skip
        for s, result in results.items():
            if result is None:  # too few floor plans: its NaN row is in already
                continue
            rows.append(_row(s, "sca", result["accuracy"], result["low"], result["high"], result["n"]))
        order = {s: i for i, s in enumerate(self.order)}
        return sorted(rows, key=lambda r: order[r["source"]])

    def close(self) -> None:
        self.jobs.close()


def _sca_result(key: str, n_real: int, r) -> dict:
    """One source's SCA result as ``sca/<source>.json`` holds it."""
    return {"key": key, "accuracy": r.accuracy, "low": r.low, "high": r.high, "folds": r.folds, "n": r.n,
            "real": n_real}  # fmt: skip


def _save_sca(head: tuple, r) -> None:
    """Write the result ``r`` of the classifier ``head`` (``(source, key, saved, n_real)``)."""
    _, key, saved, n_real = head
    with atomic_write(saved) as fh:
        json.dump(_sca_result(key, n_real, r), fh, indent=2)


def _start_sca(run, layouts, images: Images, opts: MetricsOptions) -> _SCAJobs:
    """Draw each source's SCA images and hand its classifier to :class:`_Classifiers` (a saved
    result with the same inputs is kept instead)."""
    from evalkit.metrics import sca

    gt_by_fp = {_floor_plan(x): x for x in layouts[GROUND_TRUTH]}
    subs = {s: [x for x in spread_subset(lays, opts.sca_layouts, opts.seed) if _floor_plan(x) in gt_by_fp]
            for s, lays in layouts.items() if s != GROUND_TRUTH}  # fmt: skip
    most = max((len(v) for v in subs.values()), default=0)
    extra = training_layouts(run, most - len(gt_by_fp), opts.seed)
    rows: list[dict] = []
    jobs = _Classifiers(opts, len(subs))  # classifiers to train, each started once its images are drawn
    results: dict[str, dict | None] = {}
    for s, sub in subs.items():
        if len({_floor_plan(x) for x in sub}) < opts.sca_folds:  # fewer floor plans than folds: no split
            rows.append(_row(s, "sca", math.nan, math.nan, math.nan, len(sub)))
            continue
        index, hashes = images.draw(s, sub)
        if extra is None:  # no other real rooms: the ground truth of each set, as often
            real = [gt_by_fp[_floor_plan(x)] for x in sub]
        else:  # the ground truth of these floor plans once, and training rooms up to as many
            real = list({_floor_plan(x): gt_by_fp[_floor_plan(x)] for x in sub}.values())
            real += extra[: max(0, len(sub) - len(real))]
        ours = list({x.id: x for x in real if _floor_plan(x) in gt_by_fp}.values())
        more = list({x.id: x for x in real if _floor_plan(x) not in gt_by_fp}.values())
        unique = ours + more
        where = {x.id: i for i, x in enumerate(unique)}
        parts = [images.draw(GROUND_TRUTH, ours), images.draw(RESAMPLED, more)]
        gt_index = np.concatenate([p[0] for p in parts])
        gt_hashes = parts[0][1] + parts[1][1]
        real_index = gt_index[[where[x.id] for x in real]]
        real_hashes = [gt_hashes[where[x.id]] for x in real]
        inputs = [hashes, real_hashes, opts.sca_folds, opts.sca_epochs, opts.sca_image_size, opts.seed, sca.VERSION]
        key = hashlib.sha256(json.dumps(inputs).encode()).hexdigest()
        saved = metrics_dir(run) / "sca" / f"{safe_name(s)}.json"
        result = None
        if saved.exists():
            data = json.loads(saved.read_text())
            if data.get("key") == key:
                result = data
        if result is None:
            jobs.submit((s, key, saved, len(real)), (topdown.colorize(index), [_floor_plan(x) for x in sub],
                                                     topdown.colorize(real_index), [_floor_plan(x) for x in real]))
        results[s] = result
    return _SCAJobs(rows, results, jobs, list(subs))


def _one_classifier(args: tuple, opts: MetricsOptions):
    from evalkit.metrics import sca

    t0 = time.perf_counter()
    r = sca.scene_classification_accuracy(*args, folds=opts.sca_folds, epochs=opts.sca_epochs,
                                          image_size=opts.sca_image_size, seed=opts.seed)  # fmt: skip
    return r, time.perf_counter() - t0


class _Classifiers:
    """The sources' classifiers, trained as they are handed in: ``submit`` them, then ``results``
    gives ``(source, key, saved, n_real, result, seconds)`` for each, in the order handed in.

    Each trains on one thread (the same sums in the same order on every machine), so on the CPU
    two of them train at once, one per core, in spawned processes, starting while the next
    source's images are drawn; the results are those of one after another. On the GPU, or on one
    core, they train here in turn. Each result is written to its ``saved`` file as soon as it is
    trained."""

    def __init__(self, opts: MetricsOptions, most: int):
        from evalkit.metrics import sca

        self.opts = opts
        self.workers = min(os.cpu_count() or 1, 2, most) if sca.device().type == "cpu" else 1
        self.pool = None
        self.items: list[tuple] = []  # (head, future or args)

    def submit(self, head: tuple, args: tuple) -> None:
        if self.workers > 1:
            if self.pool is None:
                from evalkit.executor import process_pool

                self.pool = process_pool(self.workers)
            future = self.pool.submit(_one_classifier, args, self.opts)

            def keep(f, head=head):  # saved the moment it is trained: a run killed later keeps it
                if not f.cancelled() and f.exception() is None:
                    _save_sca(head, f.result()[0])

            future.add_done_callback(keep)
            self.items.append((head, future))
        else:
            self.items.append((head, args))

    def results(self):
        try:
            for head, job in self.items:
                if self.pool is not None:
                    yield (*head, *job.result())
                else:
                    r, seconds = _one_classifier(job, self.opts)
                    _save_sca(head, r)
                    yield (*head, r, seconds)
        finally:
            self.close()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None


def _train_classifiers(todo: list, opts: MetricsOptions):
    """Train ``todo``'s classifiers (``(source, key, saved, n_real, inputs)``): see :class:`_Classifiers`."""
    jobs = _Classifiers(opts, len(todo))
    for t in todo:
        jobs.submit(t[:4], t[4])
    yield from jobs.results()


def format_table(table: pd.DataFrame) -> str:
    lines = [f"{'source':<30}{'metric':<19}{'value':>10}{'80% interval':>24}{'n':>6}"]
    for r in table.itertuples():
        ci = "" if math.isnan(r.ci_low) else f"[{r.ci_low:.4g}, {r.ci_high:.4g}]"
        lines.append(f"{r.source:<30}{r.metric:<19}{r.value:>10.4g}{ci:>24}{r.n:>6}")
    return "\n".join(lines)
