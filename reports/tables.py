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

from evalkit import scoring
from evalkit.errors import EvalkitError
from evalkit.io import read_table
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


def _mean_ci(values: np.ndarray) -> dict:
    n = len(values)
    mean = float(values.mean()) if n else math.nan
    half = Z80 * float(values.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan
    return {"n": n, "mean_ergo": mean, "ci80_low": mean - half, "ci80_high": mean + half,
            "median_ergo": float(np.median(values)) if n else math.nan}  # fmt: skip


def _ergo_table(scores: pd.DataFrame, sources: list[str]) -> pd.DataFrame:
    """Per source: its layouts, how many gave up (never averaged), and the mean ``ergo`` of the
    complete ones with the 80 % confidence interval of the mean; ``vs_ground_truth`` the relative
    difference of the means."""
    rows = []
    for s in sources:
        part = scores[scores["source"] == s]
        gave = part["gave_up"].astype(bool) if "gave_up" in part else pd.Series(False, index=part.index)
        v = part.loc[~gave, "ergo"].dropna().to_numpy(float)
        rows.append({"source": s, "layouts": len(part), "gave_up": int(gave.sum()),
                     "gave_up_share": float(gave.mean()) if len(part) else math.nan, **_mean_ci(v)})  # fmt: skip
    df = pd.DataFrame(rows)
    gt = df.loc[df["source"] == GROUND_TRUTH, "mean_ergo"]
    if len(gt) and gt.iloc[0]:
        df["vs_ground_truth"] = df["mean_ergo"] / gt.iloc[0] - 1
    return df


def ergo_by_source(scores: pd.DataFrame) -> pd.DataFrame:
    """Every generated layout per source: mean ``ergo`` of the complete ones (80 % CI), with the
    layouts that gave up counted beside it. ``scores`` carries a ``gave_up`` column
    (:func:`with_gave_up`)."""
    return _ergo_table(scores, _order(scores["source"]))


def study_set_layouts(scores: pd.DataFrame, sets: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``scores`` in the kept comparison sets: one layout per source per set."""
    kept = sets.loc[sets["kept"].astype(int) == 1, ["floor_plan_id", "variation"]].astype({"variation": int})
    keys = scores.astype({"floor_plan_id": str, "variation": int})
    return keys.merge(kept.astype({"floor_plan_id": str}), on=["floor_plan_id", "variation"], how="inner")


def ergo_study_sets(scores: pd.DataFrame, sets: pd.DataFrame) -> pd.DataFrame:
    """The paper's ergonomic figure: mean ``ergo`` per source over the scenes of the kept sets
    (those that survive the intersection filter), 80 % CI; a layout that gave up is counted, not
    averaged (the filter already drops its set when its source takes part in it)."""
    return _ergo_table(study_set_layouts(scores, sets), _order(scores["source"]))


def run_layouts(run: RunFolder) -> dict[str, list]:
    """Every layouts file of the run as columns (:class:`evalkit.layout_bulk.LayoutColumns`), per
    source in file order: read once for the tables that need the layouts (no Layout objects: at the
    paper's scale, 46,000 of them took the report 20 s to build, twice)."""
    from evalkit.layout_bulk import read_columns

    out: dict[str, list] = {}
    for path in sorted(run.layouts_dir.rglob("*.jsonl")):
        out.setdefault(path.parent.name, []).append(read_columns(path))
    return out


def gave_up_flags(run: RunFolder, layouts: dict[str, list] | None = None) -> dict[str, bool]:
    """``meta.gave_up`` of every layout of the run, by layout id (False where a sampler has none);
    ``layouts``: :func:`run_layouts`, read here when not given."""
    flags: dict[str, bool] = {}
    for files in (run_layouts(run) if layouts is None else layouts).values():
        for cols in files:
            flags.update(zip(cols.ids, (bool(m.get("gave_up", False)) for m in cols.metas), strict=True))
    return flags


def with_gave_up(scores: pd.DataFrame, run: RunFolder, layouts: dict[str, list] | None = None) -> pd.DataFrame:
    """``scores`` with a ``gave_up`` column read from the layouts themselves."""
    flags = gave_up_flags(run, layouts)
    missing = sorted(set(scores["id"]) - set(flags))
    if missing:
        raise EvalkitError(f"{run.scores_csv}: layout {missing[0]} is not in {run.layouts_dir}; rerun `evalkit score`")
    return scores.assign(gave_up=scores["id"].map(flags).astype(bool))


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
    files = sorted((run.layouts_dir / str(source)).glob("*.jsonl"))
    layouts = read_layouts(files[0]) if files else []
    flag = layouts[0].meta.get("intersection_check") if layouts else None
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


def categories_by_source(run: RunFolder, sources: list[str],
                         layouts: dict[str, list] | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:  # fmt: skip
    """Category frequencies of the furniture per source, the KL divergence of each source's
    distribution from the ground truth's (:func:`evalkit.metrics.categories.kl_divergence`), and
    object counts; ``layouts``: :func:`run_layouts`, read here when not given."""
    from evalkit.layout import CATEGORIES, ROLES

    layouts = run_layouts(run) if layouts is None else layouts
    furniture = np.array([c not in ROLES["opening"] for c in CATEGORIES])
    counts: dict[str, Counter] = {}
    per_layout: dict[str, list[int]] = {}
    for s in sources:
        c = np.zeros(len(CATEGORIES), np.int64)
        n_obj: list[int] = []
        for cols in layouts.get(s, []):
            if s == GROUND_TRUTH:  # the ground truth repeats one layout per variation
                cols = cols.take(np.arange(min(len(cols), 1)))
            keep = furniture[cols.category]
            c += np.bincount(cols.category[keep], minlength=len(CATEGORIES))
            kept = np.concatenate([[0], np.cumsum(keep)])
            n_obj.extend((kept[cols.obj_start[1:]] - kept[cols.obj_start[:-1]]).tolist())
        counts[s] = Counter(dict(zip(CATEGORIES, c.tolist(), strict=True)))
        per_layout[s] = n_obj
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
    return scoring.read_scores(run.scores_csv)


def read_sets(run: RunFolder) -> pd.DataFrame | None:
    """``sets.csv`` if the run has one, every column checked."""
    if not run.sets_csv.exists():
        return None
    kinds = {"set_id": "text", "floor_plan_id": "text", "variation": "int", "kept": "int", "reason": "text?",
             "source": "text?", "pair": "text?"}  # fmt: skip
    return read_table(run.sets_csv, kinds, hint=f"written by `evalkit filter {run.root}`")


def read_study(run: RunFolder) -> dict | None:
    """The study's analysis (realism, funnel, summary) if the run has one."""
    res = run.results_dir
    if not (res / "realism.csv").exists():
        return None
    hint = "written by `evalkit study analyze`"
    realism = {"method": "text", "realism": "float", "ci_low": "float?", "ci_high": "float?"}
    out = {"realism": read_table(res / "realism.csv", realism, hint=hint), "summary": {}}
    if (res / "funnel.csv").exists():
        out["funnel"] = read_table(res / "funnel.csv", {"step": "text", "workers": "int"}, hint=hint)
    if (res / "pairwise.csv").exists():
        out["pairwise"] = read_table(res / "pairwise.csv", {"method_a": "text", "method_b": "text"}, hint=hint)
    if (res / "summary.json").exists():
        try:
            out["summary"] = json.loads((res / "summary.json").read_text())
        except ValueError as exc:
            raise EvalkitError(f"{res / 'summary.json'}: not valid JSON ({exc}); {hint}") from None
        if not isinstance(out["summary"], dict):
            raise EvalkitError(f"{res / 'summary.json'}: expected a JSON object; {hint}")
    return out


def rel(run: RunFolder, path: Path) -> str:
    return str(Path(path).relative_to(run.root))


METRIC_LABELS = {"fid": "FID", "fid_excess": "FID excess", "fid_inf": "FID∞", "kid": "KID", "sca": "SCA",
                 "ckl": "category KL",
                 "navigability": "navigability",
                 "access_reachable": "every access side reachable", "opening_clearance": "openings blocked",
                 "out_of_bounds": "footprint out of bounds"}  # fmt: skip


def read_metrics(run: RunFolder) -> pd.DataFrame | None:
    """``metrics.csv`` (long format) if the run has one."""
    path = run.root / "metrics.csv"
    if not path.exists():
        return None
    kinds = {"source": "text", "metric": "text", "value": "float?", "ci_low": "float?", "ci_high": "float?",
             "n": "int"}  # fmt: skip
    return read_table(path, kinds, hint=f"written by `evalkit metrics {run.root}`")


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
