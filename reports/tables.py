"""The report's numbers, each computed from one CSV (or JSON) of the run folder and written as a
table of its own, so every figure and every number in the report names the file it came from."""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from evalkit import scoring
from evalkit.errors import EvalkitError
from evalkit.io import read_table
from evalkit.layout import read_layouts
from evalkit.metrics import categories
from evalkit.metrics.base import Z80  # two-sided 80 % normal quantile (the paper's error bars)
from evalkit.run import GROUND_TRUTH, RunFolder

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


# ------------------------------------------------------------------------------------------ metrics

PROTOCOL_TITLES = {"evalkit": "evalkit", "atiss": "ATISS protocol"}


@dataclass(frozen=True)
class MetricInfo:
    """How the report shows one metric of ``metrics.csv``, from its class
    (:class:`evalkit.metrics.base.Metric`). A metric whose class cannot be found here (a plug-in not
    installed where the report is built) keeps its name as its label, no direction and no chart."""

    name: str
    label: str
    better: str = ""  # "lower", "higher", "target", or "" when not known
    target: float | None = None
    figure: str | None = None
    scale: float = 1.0
    scale_label: str = ""
    reference: float | None = None
    describe: str = ""
    known: bool = False

    @property
    def shown(self) -> str:
        """The label with its display scale: ``KID ×10³``."""
        if self.scale == 1:
            return self.label
        return self.scale_label or f"{self.label} {scale_text(self.scale)}"

    @property
    def arrow(self) -> str:
        """↓ (lower is better), ↑ (higher) or →target (best at its target, e.g. →50 %)."""
        if self.better == "target":
            return f"→{target_text(self.target)}" if self.target is not None else "→"
        return {"lower": "↓", "higher": "↑"}.get(self.better, "")

    @property
    def direction(self) -> str:
        if self.better == "target":
            return f"best at {target_text(self.target)}" if self.target is not None else "best at its target"
        return {"lower": "lower is better", "higher": "higher is better"}.get(self.better, "")

    @property
    def heading(self) -> str:
        """The table's column heading: ``KID ×10³ ↓``, ``scene classification accuracy →50 %``."""
        return f"{self.shown} {self.arrow}".strip()


def scale_text(scale: float) -> str:
    """``×10³`` for 1000, ``×10⁻²`` for 0.01, ``×2.5`` otherwise."""
    k = math.log10(scale) if scale > 0 else math.nan
    if math.isfinite(k) and abs(k - round(k)) < 1e-9:
        sup = str(round(k)).translate(str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹"))
        return f"×10{sup}"
    return f"×{scale:g}"


def target_text(t: float | None) -> str:
    """A target as the report says it: a share in (0, 1) in per cent (``50 %``), else the number."""
    if t is None:
        return ""
    return f"{t * 100:g} %" if 0 < t < 1 else f"{t:g}"


def _class_text(cls: type, attr: str) -> str:
    """A text attribute of a metric class; one given as a property is read from an instance."""
    v = getattr(cls, attr, "")
    if isinstance(v, str):
        return v
    try:
        v = getattr(cls(), attr, "")
    except Exception:  # noqa: BLE001 - a plug-in's constructor: the report goes on without its sentence
        return ""
    return v if isinstance(v, str) else ""


def run_metric_classes(cfg: Mapping) -> dict[str, type]:
    """The metric classes a run's ``[metrics] metrics`` names as ``module:Class``, by the name their
    rows have in metrics.csv (a class found by its name needs no entry here); those that no longer
    load are left out, and their rows are shown by name."""
    from evalkit.metrics import base

    section = cfg.get("metrics", {}) if isinstance(cfg, Mapping) else {}
    chosen = section.get("metrics") if isinstance(section, Mapping) else None
    found: dict[str, type] = {}
    for entry in chosen if isinstance(chosen, list) else []:
        if isinstance(entry, str) and ":" in entry:
            try:
                cls = base.resolve(entry)
            except EvalkitError:
                continue
            found[cls.name] = cls
    return found


def metric_info(name: str, classes: Mapping[str, type] | None = None) -> MetricInfo:
    """How the report shows the metric ``name``, read from its class: ``classes[name]``
    (:func:`run_metric_classes`) or :func:`evalkit.metrics.base.resolve`; a metric that does not
    resolve is shown by its name, in the table only."""
    from evalkit.metrics import base

    cls = (classes or {}).get(name)
    if cls is None or base.check_metric(cls):
        try:
            cls = base.resolve(name)
        except EvalkitError:
            return MetricInfo(name=name, label=name)
    target = cls.target if cls.target is not None else (cls.reference if cls.better == "target" else None)
    return MetricInfo(name=name, label=_class_text(cls, "label") or name, better=cls.better,
                      target=None if target is None else float(target), figure=cls.figure,
                      scale=float(cls.scale or 1.0), scale_label=cls.scale_label or "",
                      reference=None if cls.reference is None else float(cls.reference),
                      describe=_class_text(cls, "describe"), known=True)  # fmt: skip


Infos = dict[str, MetricInfo]


def metric_infos(metrics: pd.DataFrame, classes: Mapping[str, type] | None = None) -> Infos:
    """:func:`metric_info` of every metric of ``metrics``, in the order metrics.csv gives them."""
    return {m: metric_info(m, classes) for m in dict.fromkeys(metrics["metric"])}


METRICS_OPTIONAL = {"protocol": "evalkit", "method": "", "interval": ""}
"""The columns newer metrics.csv files have, with the value an older file's rows take."""


def read_metrics(run: RunFolder) -> pd.DataFrame | None:
    """``metrics.csv`` (long format, :data:`evalkit.metrics.base.COLUMNS`) if the run has one; a file
    written before the ``protocol``, ``method`` and ``interval`` columns reads as evalkit's rows."""
    path = run.root / "metrics.csv"
    if not path.exists():
        return None
    kinds = {"source": "text", "metric": "text", "value": "float?", "ci_low": "float?", "ci_high": "float?",
             "n": "int"}  # fmt: skip
    try:
        header = pd.read_csv(path, nrows=0).columns
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError):
        header = []  # read_table names the problem
    kinds.update({c: "text?" for c in METRICS_OPTIONAL if c in header})
    df = read_table(path, kinds, hint=f"written by `evalkit metrics {run.root}`")
    for col, default in METRICS_OPTIONAL.items():
        if col not in df:
            df[col] = default
        df[col] = df[col].astype(str).str.strip()
    df.loc[df["protocol"] == "", "protocol"] = "evalkit"
    return df


def protocols(metrics: pd.DataFrame) -> list[str]:
    """The protocols of ``metrics``: evalkit's first, then the others as metrics.csv gives them."""
    found = list(dict.fromkeys(metrics["protocol"]))
    return sorted(found, key=lambda p: p != "evalkit")


def decimals(values) -> int:
    """Decimals that show a metric's values in fixed notation: three significant digits of the
    largest magnitude, two of the smallest non-zero one (at most two decimals more)."""
    v = np.abs(np.asarray(values, dtype=float))
    v = v[np.isfinite(v) & (v > 0)]
    if not len(v):
        return 0
    most = 2 - math.floor(math.log10(v.max()))
    least = 1 - math.floor(math.log10(v.min()))
    return int(min(max(most, least, 0), max(most, 0) + 2))


def fixed(v: float, places: int) -> str:
    """``v`` in fixed notation with ``places`` decimals (never e-notation, never ``-0``)."""
    if v is None or pd.isna(v):
        return "–"
    if math.isinf(v):
        return "∞" if v > 0 else "-∞"
    text = f"{v:.{places}f}"
    return text.lstrip("-") if float(text) == 0 else text


def _places(metrics: pd.DataFrame, infos: dict[str, MetricInfo]) -> dict[str, int]:
    """Decimals per metric, from the magnitude of its values (every protocol's) as shown."""
    return {m: decimals(metrics.loc[metrics["metric"] == m, "value"].to_numpy(float) * info.scale)
            for m, info in infos.items()}  # fmt: skip


def metrics_by_source(metrics: pd.DataFrame, protocol: str = "evalkit", infos: Infos | None = None) -> pd.DataFrame:
    """One row per source, one column per metric (headed by its label, direction and scale), the
    rows of one protocol as text in each metric's display scale: evalkit's
    ``value [ci_low, ci_high] (n)``, another protocol's ``mean ± sd (n)``. Metrics in the order
    metrics.csv gives them; decimals per metric from the magnitude of its values. ``infos``:
    :func:`metric_infos`, found here when not given."""
    infos = metric_infos(metrics) if infos is None else infos
    places = _places(metrics, infos)
    part = metrics[metrics["protocol"] == protocol]
    headings = _headings(infos, part)
    cells: dict[str, dict[str, str]] = {}
    for r in part.itertuples(index=False):
        info, d = infos[r.metric], places[r.metric]
        v, lo, hi = (float(x) * info.scale for x in (r.value, r.ci_low, r.ci_high))
        if math.isnan(lo) or math.isnan(hi):
            spread = ""
        elif protocol == "evalkit":
            spread = f" [{fixed(lo, d)}, {fixed(hi, d)}]"
        else:
            spread = f" ± {fixed((hi - lo) / 2, d)}"
        cells.setdefault(r.source, {})[headings[r.metric]] = f"{fixed(v, d)}{spread} ({int(r.n)})"
    cols = list(headings.values())
    return pd.DataFrame([{"source": s, **{c: cells[s].get(c, "") for c in cols}} for s in _order(cells)],
                        columns=["source", *cols])  # fmt: skip


def _headings(infos: dict[str, MetricInfo], part: pd.DataFrame) -> dict[str, str]:
    """Each metric of ``part``'s column heading; two metrics of one label keep their names beside it."""
    present = [m for m in infos if (part["metric"] == m).any()]
    count = Counter(infos[m].heading for m in present)
    return {m: infos[m].heading if count[infos[m].heading] == 1 else f"{infos[m].heading} ({m})" for m in present}


def metrics_raw_by_source(metrics: pd.DataFrame, protocol: str = "evalkit") -> pd.DataFrame:
    """The numbers of :func:`metrics_by_source` as metrics.csv has them (raw, KID unscaled): one row
    per source, ``<metric>``, ``<metric>_ci_low``, ``<metric>_ci_high`` and ``<metric>_n`` columns."""
    part = metrics[metrics["protocol"] == protocol]
    names = list(dict.fromkeys(part["metric"]))
    rows: dict[str, dict] = {}
    for r in part.itertuples(index=False):
        rows.setdefault(r.source, {}).update({r.metric: r.value, f"{r.metric}_ci_low": r.ci_low,
                                              f"{r.metric}_ci_high": r.ci_high, f"{r.metric}_n": int(r.n)})
    cols = [c for m in names for c in (m, f"{m}_ci_low", f"{m}_ci_high", f"{m}_n")]
    out = pd.DataFrame([{"source": s, **rows[s]} for s in _order(rows)], columns=["source", *cols])
    return out.astype({f"{m}_n": "Int64" for m in names})


def interval_texts(metrics: pd.DataFrame, metric: str, protocol: str = "evalkit") -> tuple[list[str], list[str]]:
    """What ``ci_low``..``ci_high`` is for one metric and protocol: the generated sources' interval
    texts and the ground truth's where they differ (each empty where metrics.csv says nothing)."""
    part = metrics[(metrics["metric"] == metric) & (metrics["protocol"] == protocol)]
    gen = list(dict.fromkeys(x for x in part.loc[part["source"] != GROUND_TRUTH, "interval"] if x))
    gt = [x for x in dict.fromkeys(part.loc[part["source"] == GROUND_TRUTH, "interval"]) if x and x not in gen]
    return gen, gt


def table_title(protocol: str) -> str:
    """The heading of one protocol's metrics table, with what its cells are."""
    shape = "value [interval] (n)" if protocol == "evalkit" else "mean ± sd (n)"
    return f"{PROTOCOL_TITLES.get(protocol, f'{protocol} protocol')}: {shape}"


def interval_note(metrics: pd.DataFrame, protocol: str = "evalkit", infos: Infos | None = None) -> str:
    """The note under a metrics table: what each metric's interval is, as metrics.csv says."""
    said = []
    for m, info in (metric_infos(metrics) if infos is None else infos).items():
        gen, gt = interval_texts(metrics, m, protocol)
        if gen or gt:
            text = "; ".join(gen) + (f" (ground truth: {'; '.join(gt)})" if gt else "")
            said.append(f"{info.shown}: {text.strip()}")
    return f"intervals: {' · '.join(said)}" if said else ""


def ground_truth_kind(metrics: pd.DataFrame, metric: str, resampled: bool, info: MetricInfo | None = None
                      ) -> str | None:  # fmt: skip
    """What a metric's ground-truth row compares: ``"halves"`` (two halves of its floor plans, as
    its interval says), ``"resampled"`` (a distribution metric against the ground truth resampled),
    ``"own"`` (the ground truth's own value), ``"unknown"`` (a metric whose class is not found), or
    None without a ground-truth row."""
    part = metrics[(metrics["metric"] == metric) & (metrics["source"] == GROUND_TRUTH)
                   & (metrics["protocol"] == "evalkit")]  # fmt: skip
    if not len(part):
        return None
    if part["interval"].str.contains("halving").any():
        return "halves"
    info = metric_info(metric) if info is None else info
    if info.figure == "distribution":
        return "resampled" if resampled else "halves"
    return "own" if info.known else "unknown"
