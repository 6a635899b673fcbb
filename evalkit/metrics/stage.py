"""``evalkit metrics RUN``: the field's standard metrics for every source of a run.

Writes ``metrics.csv`` (long format: :data:`evalkit.metrics.base.COLUMNS`) and
``metrics/``: ``geometry.csv`` (the plausibility values of every layout), ``topdown/<source>/``
(the images FID, KID and SCA see), ``features/`` (Inception features by image hash) and
``sca/<source>.json`` (each source's folds). Images already written, features already computed
and classifiers already trained on the same inputs are kept, so a killed run resumes and a rerun
costs little.

Intervals (``ci_low``, ``ci_high``; the ``interval`` column says which each row has):

- navigability, access_reachable, opening_clearance, out_of_bounds: the mean over layouts with
  its 80 % normal interval; n layouts with a value (NaN ones, e.g. no door, left out);
  valid_navigable: the share of layouts with its 80 % Wilson interval; reachable: the share of
  all generated objects, an 80 % normal interval with layouts as clusters (n objects);
- fid: an 80 % bootstrap interval over floor plans centred on the value; fid_excess (FID minus the
  FID of random splits of the pooled images, the same-distribution FID at these sizes): the 80 %
  range of that permutation null laid around the value, which holds 0 four times in five when
  both sides come from one distribution; fid_inf (on request; FID with its 1/n bias extrapolated
  away): value ± z·sd over half-samples of the floor plans; ckl: the percentile bootstrap 80 %
  interval over floor plans; kid: mean ± one standard deviation over subsets;
- sca: mean balanced test accuracy over the folds with its 80 % t interval;
- rows of ``protocol = atiss`` (``[metrics] protocol = "atiss"``): ATISS's mean ± one standard
  deviation over its runs, on fixed-window images (:mod:`evalkit.metrics.protocol`);
- the ground truth's own fid, fid_excess, fid_inf and kid rows compare it with **the ground truth
  resampled**: as many layouts of the data set's training split (another sample of the same
  distribution, seeded), the values two samples of real rooms reach at that n (0 within its
  interval for fid_excess and kid; plain FID stays well above 0 at small n, and so does FID∞ until
  n is large). Without a training split they compare one half of the ground truth's floor plans
  with the other (20 random halvings: their mean and 10th–90th percentiles), as its ckl row always
  does; the ground truth has no sca row.

Each metric is a plug-in (:mod:`evalkit.metrics.base`); they share one
:class:`~evalkit.metrics.context.Context`, so an image is drawn and embedded once whichever metrics
use it. The ground truth repeats its one layout per variation; it counts once per floor plan here.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pandas as pd

from evalkit.errors import EvalkitError
from evalkit.io import atomic_write
from evalkit.layout import Layout, read_layouts
from evalkit.metrics import base
from evalkit.metrics.context import Context, spread_subset, unique_ground_truth
from evalkit.metrics.options import MetricsOptions, read_options
from evalkit.run import GROUND_TRUTH, RunFolder

COLUMNS = base.COLUMNS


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


def read_source(run: RunFolder, source: str) -> list[Layout]:
    lays: list[Layout] = []
    for path in sorted((run.layouts_dir / source).glob("*.jsonl")):
        lays.extend(read_layouts(path))
    return lays


def metrics_run(run_dir: str | Path, *, inception: str | Path | None = None, progress: bool = True) -> pd.DataFrame:
    """Compute the chosen metrics for every source of a run; writes ``metrics.csv`` and ``metrics/``."""
    run = RunFolder(run_dir)
    run.require(run.layouts_dir, "generate")
    opts = options_for(run)
    sources = run.sources()
    if GROUND_TRUTH not in sources:
        raise EvalkitError(f"{run.layouts_dir}: no {GROUND_TRUTH} layouts; the metrics compare against them")
    t_all = time.perf_counter()
    layouts: dict[str, list[Layout]] = {}
    for s in sources:
        lays = read_source(run, s)
        if s == GROUND_TRUTH:
            lays = unique_ground_truth(lays)
        layouts[s] = spread_subset(lays, opts.layouts, opts.seed)
    ctx = Context(run, opts, sources, layouts, inception=inception, progress=progress)
    metrics = [base.resolve(name)() for name in opts.metrics]
    rows: list[dict] = []
    try:
        # slow work that runs beside the rest (the scene classifiers) starts first
        for m in metrics:
            m.prepare(ctx)
        # every image the metrics embed, counted and estimated before the network starts
        sets: dict[tuple, tuple] = {}
        for m in metrics:
            for s, lays, window in m.images(ctx):
                sets.setdefault((s, window, tuple(x.id for x in lays)), (s, lays, window))
        if sets:
            t0 = time.perf_counter()
            ctx.embed(list(sets.values()))
            ctx.timing("inception", time.perf_counter() - t0)
        for m in metrics:
            t0 = time.perf_counter()
            got = m.compute(ctx)
            for r in got:
                missing = [c for c in ("source", "metric", "value") if c not in r]
                if missing:
                    raise EvalkitError(f"metric {m.name!r} gave a row without {', '.join(missing)}")
            rows.extend(got)
            ctx.timing(m.name, time.perf_counter() - t0)
    finally:
        for m in metrics:
            m.close()
    table = _table(rows, sources, [m.name for m in metrics])
    with atomic_write(metrics_csv(run)) as fh:
        table.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")
    if progress:
        print(format_table(table))
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in ctx.times.items() if v >= 0.05)
        total = time.perf_counter() - t_all
        print(f"wrote {metrics_csv(run)} ({ctx.written} new images, {ctx.embedded} embedded) in {total:.1f} s "
              f"({parts})")  # fmt: skip
    return table


def _table(rows: list[dict], sources: list[str], order: list[str]) -> pd.DataFrame:
    """The rows in the order of the chosen metrics, then protocol, then the run's sources."""
    defaults = {"ci_low": math.nan, "ci_high": math.nan, "n": 0, "protocol": "evalkit", "method": "", "interval": ""}
    table = pd.DataFrame([{**defaults, **r} for r in rows], columns=COLUMNS)
    rank = {m: i for i, m in enumerate(order)}
    table["_m"] = table["metric"].map(lambda m: rank.get(m, len(rank)))
    table["_p"] = (table["protocol"] != "evalkit").astype(int)
    table["_s"] = table["source"].map({s: i for i, s in enumerate(sources)})
    table = table.sort_values(["_m", "_p", "_s"], kind="stable").drop(columns=["_m", "_p", "_s"])
    return table.reset_index(drop=True)


def format_table(table: pd.DataFrame) -> str:
    lines = [f"{'source':<30}{'metric':<19}{'value':>10}{'interval':>24}{'n':>6}  how"]
    for r in table.itertuples():
        ci = "" if math.isnan(r.ci_low) else f"[{r.ci_low:.4g}, {r.ci_high:.4g}]"
        how = ", ".join(x for x in (r.protocol if r.protocol != "evalkit" else "", r.method, r.interval) if x)
        lines.append(f"{r.source:<30}{r.metric:<19}{r.value:>10.4g}{ci:>24}{r.n:>6}  {how}")
    return "\n".join(lines)
