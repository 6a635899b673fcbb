"""The report's numbers, each computed from one CSV (or JSON) of the run folder and written as a
table of its own, so every figure and every number in the report names the file it came from."""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from evalkit.errors import EvalkitError
from evalkit.layout import read_layouts
from evalkit.metrics import categories
from evalkit.run import GROUND_TRUTH, RunFolder

Z80 = 1.2815515655446004  # two-sided 80 % normal quantile (the paper's error bars)
ACTIVITY_COLUMNS = ("E_access", "E_book", "E_tv", "E_computer", "E_work")


@dataclass
class Table:
    """A table and where its numbers come from."""

    name: str
    frame: pd.DataFrame
    source: str  # run-relative path of the input
    note: str = ""


def _order(sources) -> list[str]:
    return sorted(set(sources), key=lambda s: (s != GROUND_TRUTH, s))


def ergo_by_source(scores: pd.DataFrame) -> pd.DataFrame:
    """Mean ``ergo`` per source with the 80 % confidence interval of the mean."""
    rows = []
    for s in _order(scores["source"]):
        v = scores.loc[scores["source"] == s, "ergo"].dropna().to_numpy(float)
        n = len(v)
        mean = float(v.mean()) if n else math.nan
        half = Z80 * float(v.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan
        rows.append({"source": s, "n": n, "mean_ergo": mean, "ci80_low": mean - half, "ci80_high": mean + half,
                     "median_ergo": float(np.median(v)) if n else math.nan})  # fmt: skip
    df = pd.DataFrame(rows)
    gt = df.loc[df["source"] == GROUND_TRUTH, "mean_ergo"]
    if len(gt) and gt.iloc[0]:
        df["vs_ground_truth"] = df["mean_ergo"] / gt.iloc[0] - 1
    return df


def activities_by_source(scores: pd.DataFrame) -> pd.DataFrame:
    """Mean of each term where it is possible, and how often it is possible, per source."""
    rows = []
    for s in _order(scores["source"]):
        part = scores[scores["source"] == s]
        row: dict = {"source": s}
        for col in ACTIVITY_COLUMNS:
            vals = part[col].dropna()
            row[col] = float(vals.mean()) if len(vals) else math.nan
            row[f"{col}_possible"] = len(vals) / max(len(part), 1)
        rows.append(row)
    return pd.DataFrame(rows)


def sampling_check(run: RunFolder, source: str) -> str:
    """Whether a source sampled with the intersection check ("on", "off"), or "" when it has none."""
    files = sorted((run.layouts_dir / source).glob("*.jsonl"))
    if not files:
        return ""
    flag = read_layouts(files[0])[0].meta.get("intersection_check")
    return "" if flag is None else ("on" if flag else "off")


def geometry_by_source(scores: pd.DataFrame, sets: pd.DataFrame | None, min_inside: float = 0.8,
                       checks: dict[str, str] | None = None) -> pd.DataFrame:  # fmt: skip
    """Share of layouts with an intersection and with an object outside the room, per source, with
    whether the source sampled with the intersection check."""
    rows = []
    for s in _order(scores["source"]):
        part = scores[scores["source"] == s]
        rows.append({"source": s, "sampling_check": (checks or {}).get(s, ""), "layouts": len(part),
                     "with_intersection": float((part["collisions"] > 0).mean()),
                     "out_of_room": float((part["min_inside"] < min_inside).mean()),
                     "discarding_sets": int((sets["source"] == s).sum()) if sets is not None else 0})  # fmt: skip
    return pd.DataFrame(rows)


def categories_by_source(run: RunFolder, sources: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Category frequencies of the furniture per source, the KL divergence of each source's
    distribution from the ground truth's (:func:`evalkit.metrics.categories.kl_divergence`), and
    object counts."""
    counts: dict[str, Counter] = {}
    per_layout: dict[str, list[int]] = {}
    for s in sources:
        c: Counter = Counter()
        n_obj = []
        for path in sorted((run.layouts_dir / s).glob("*.jsonl")):
            lays = read_layouts(path)
            if s == GROUND_TRUTH:
                lays = lays[:1]  # the ground truth repeats one layout per variation
            for lay in lays:
                furn = [o.category for o in lay.objects if not o.is_opening]
                c.update(furn)
                n_obj.append(len(furn))
        counts[s], per_layout[s] = c, n_obj
    cats = list(categories.FURNITURE)
    freq = pd.DataFrame({s: [counts[s][c] for c in cats] for s in sources}, index=cats)
    freq = freq.div(freq.sum(axis=0).replace(0, 1), axis=1)
    freq.index.name = "category"
    stats = []
    for s in sources:
        kl = categories.kl_divergence(freq[GROUND_TRUTH].to_numpy(), freq[s].to_numpy()) \
            if GROUND_TRUTH in freq else math.nan
        n = np.asarray(per_layout[s] or [0])
        stats.append({"source": s, "kl_to_ground_truth": kl, "mean_objects": float(n.mean()),
                      "min_objects": int(n.min()), "max_objects": int(n.max())})  # fmt: skip
    return freq.reset_index(), pd.DataFrame(stats)


def read_scores(run: RunFolder) -> pd.DataFrame:
    run.require(run.scores_csv, "score")
    df = pd.read_csv(run.scores_csv)
    missing = {"source", "ergo", "collisions", "min_inside"} - set(df.columns)
    if missing:
        raise EvalkitError(f"{run.scores_csv}: missing columns {', '.join(sorted(missing))}")
    return df


def read_study(run: RunFolder) -> dict | None:
    """The study's analysis (realism, funnel, summary) if the run has one."""
    res = run.results_dir
    if not (res / "realism.csv").exists():
        return None
    out = {"realism": pd.read_csv(res / "realism.csv"), "summary": {}}
    if (res / "funnel.csv").exists():
        out["funnel"] = pd.read_csv(res / "funnel.csv")
    if (res / "pairwise.csv").exists():
        out["pairwise"] = pd.read_csv(res / "pairwise.csv")
    if (res / "summary.json").exists():
        out["summary"] = json.loads((res / "summary.json").read_text())
    return out


def rel(run: RunFolder, path: Path) -> str:
    return str(Path(path).relative_to(run.root))


METRIC_LABELS = {"fid": "FID", "kid": "KID", "sca": "SCA", "ckl": "category KL", "navigability": "navigability",
                 "access_reachable": "every access side reachable", "opening_clearance": "openings blocked",
                 "out_of_bounds": "footprint out of bounds"}  # fmt: skip


def read_metrics(run: RunFolder) -> pd.DataFrame | None:
    """``metrics.csv`` (long format) if the run has one."""
    path = run.root / "metrics.csv"
    if not path.exists():
        return None
    df = pd.read_csv(path)
    missing = {"source", "metric", "value", "ci_low", "ci_high", "n"} - set(df.columns)
    if missing:
        raise EvalkitError(f"{path}: missing columns {', '.join(sorted(missing))}")
    return df


def metrics_by_source(metrics: pd.DataFrame) -> pd.DataFrame:
    """One row per source, one column per metric: ``value [ci_low, ci_high] (n)`` as text, in the
    order metrics.csv gives them."""
    cells: dict[str, dict[str, str]] = {}
    for r in metrics.itertuples(index=False):
        ci = "" if math.isnan(r.ci_low) else f" [{_num(r.ci_low)}, {_num(r.ci_high)}]"
        cells.setdefault(r.source, {})[METRIC_LABELS.get(r.metric, r.metric)] = f"{_num(r.value)}{ci} ({r.n})"
    cols = list(dict.fromkeys(METRIC_LABELS.get(m, m) for m in metrics["metric"]))
    return pd.DataFrame([{"source": s, **{c: cells[s].get(c, "") for c in cols}} for s in _order(cells)])


def _num(v: float) -> str:
    if math.isnan(v):
        return "–"
    return f"{v:.3g}" if abs(v) >= 0.01 or v == 0 else f"{v:.2e}"
