"""``evalkit report RUN``: tables (CSV), figures (PNG and PDF) and one HTML page from a run folder.

Everything is recomputed from the run's files (scores.csv, sets.csv, layouts/, results/, renders/);
each figure and table names the file it came from, and the headline numbers are also written to
``report/headline.json`` so a reader (or a test) can trace them.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import jinja2
import pandas as pd

from evalkit import plot
from evalkit.io import atomic_write, read_table, remove_leftovers
from evalkit.layout import read_layouts
from evalkit.run import GROUND_TRUTH, RunFolder, choose_study_sets, layout_id, safe_name
from evalkit.stages import read_manifest
from reports import figures, tables


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return f"{v:.3f}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def _html_table(df: pd.DataFrame) -> str:
    """A plain HTML table (escaped) of a frame."""
    from html import escape

    head = "".join(f"<th>{escape(str(c))}</th>" for c in df.columns)
    body = "".join("<tr>" + "".join(f"<td>{escape(_fmt(v))}</td>" for v in row) + "</tr>"
                   for row in df.itertuples(index=False))  # fmt: skip
    return f'<div class="scroll"><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


def _write_table(df: pd.DataFrame, out: Path) -> None:
    with atomic_write(out) as fh:
        df.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")


def _payments(run: RunFolder, cfg: dict) -> tuple[str, pd.DataFrame] | None:
    """The study's recruiting and payment in aggregate, from its ledger (never an id)."""
    from study.ledger import Ledger, summary

    path = run.study_dir / "ledger.jsonl"
    if not path.exists():
        return None
    s = summary(Ledger(path))
    platform = str(cfg.get("study", {}).get("platform", "lab"))
    cur = f" {s['currency']}" if s["currency"] else ""
    text = (f"Platform: {platform}. {s['approved']} submissions approved, {s['rejected']} rejected, "
            f"{s['bonused']} participants paid a bonus. Rewards {s['rewards']}{cur}, bonuses {s['bonuses']}{cur}, "
            f"platform fees {s['fees']}{cur}: {s['total']}{cur} in all (from study/ledger.jsonl, which records "
            f"every approval and payment once).")  # fmt: skip
    if s["sandbox_calls"]:
        text += f" {s['sandbox_calls']} calls were made in the platform's sandbox, which moves no money: left out."
    if s["unconfirmed"]:
        text += (f" {s['unconfirmed']} bonus payment(s) could not be confirmed: `evalkit study status` names "
                 f"them; check them on the platform before paying again.")  # fmt: skip
    table = pd.DataFrame([{"platform": platform, **{k: s[k] for k in ("approved", "rejected", "bonused", "rewards",
                                                                       "bonuses", "fees", "total", "currency",
                                                                       "unconfirmed")}}])  # fmt: skip
    return text, table


def _study_sets(run: RunFolder, sets: pd.DataFrame | None, cfg: dict) -> list[str]:
    manifest = run.study_dir / "manifest.csv"
    if manifest.exists():
        ids = read_table(manifest, {"set_id": "text"}, hint="written by `evalkit study build`")["set_id"].tolist()
        return list(dict.fromkeys(ids))
    if sets is None:
        return []
    study = cfg.get("study", {})
    kept = sets.loc[sets["kept"] == 1, "set_id"].tolist()
    return choose_study_sets(kept, int(study.get("sets", 50)), int(study.get("seed", 0)))


def _training_histories(run: RunFolder, cfg: dict) -> tuple[dict[str, list[dict[str, float]]], list[str]]:
    """The training history of each checkpoint the run's LayoutEnhancer sources use (once per
    checkpoint), by checkpoint name, and the files they came from; empty where none has one."""
    from evalkit.errors import EvalkitError
    from evalkit.generator import checkpoint
    from evalkit.generator.train import read_history

    found: dict[str, list[dict[str, float]]] = {}
    files: list[str] = []
    for src in cfg.get("sources", {}).values():
        name = src.get("checkpoint")
        if src.get("sampler") != "layoutenhancer" or not isinstance(name, str) or name in found:
            continue
        cand = Path(name)
        if not cand.is_absolute() and not cand.exists() and (run.config_path.parent / cand).exists():
            cand = run.config_path.parent / cand
        try:
            path = checkpoint.history_path(cand)
        except EvalkitError:
            continue
        if path is not None:
            found[name] = read_history(path)
            files.append(str(path))
    return found, files


def _ergo_cards(headline: dict[str, Any]) -> list[dict[str, str]]:
    """One card per source: the mean ergonomic loss of the study's scenes (or, without sets, of every
    complete layout), with its scene count and how many of all its layouts gave up."""
    sets = "mean_ergo_study_sets" in headline
    means = headline["mean_ergo_study_sets" if sets else "mean_ergo_all_complete_layouts"]
    vs = headline.get("ergo_vs_ground_truth_study_sets", {})
    cards = []
    for s, v in means.items():
        parts = [f"{vs[s]:+.1%} vs ground truth"] if s != GROUND_TRUTH and s in vs else []
        if sets:
            parts.append(f"{headline['scenes_study_sets'][s]} scenes")
        parts.append(f"{headline['gave_up_all_layouts'][s]} of {headline['layouts_all'][s]} layouts gave up")
        label = f"mean ergo, study sets: {s}" if sets else f"mean ergo, complete layouts: {s}"
        cards.append({"label": label, "value": f"{v:.3f}", "note": " · ".join(parts)})
    return cards


def _and(items) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    items = list(items)
    if len(items) < 2:
        return "".join(items)
    return ", ".join(items[:-1]) + " and " + items[-1]


def _sentence(text: str) -> str:
    text = text.strip()
    return text[:1].upper() + text[1:] + ("" if text.endswith(".") else ".")


def _method_text(method: str) -> str:
    """``clean-fid clean`` as ``clean-fid's clean mode``; any other method as metrics.csv says it."""
    tool, _, mode = method.partition(" ")
    return f"clean-fid's {mode} mode" if tool == "clean-fid" and mode else method


GT_COMPARES = {"resampled": "as many rooms of the data set's training split (the ground truth resampled)",
               "halves": "two halves of its floor plans"}  # fmt: skip
GT_LABELS = {"resampled": "ground truth, resampled", "halves": "ground truth, half vs half"}


def _ground_truth_text(kinds: dict[str, str | None], infos: dict) -> str:
    """What the ground-truth rows compare, from :func:`reports.tables.ground_truth_kind` per metric."""
    parts = []
    for kind in ("resampled", "halves"):
        labels = [infos[m].label for m, k in kinds.items() if k == kind]
        if labels:
            rows = "row" if len(labels) == 1 else "rows"
            parts.append((rows, labels, GT_COMPARES[kind]))
    own = [infos[m].label for m, k in kinds.items() if k == "own"]
    text = ""
    for i, (rows, labels, what) in enumerate(parts):
        if not i:
            verb = "compares" if rows == "row" else "compare"
            text = f" The ground-truth {rows} of {_and(labels)} {verb} it with {what}"
        else:
            text += f", {'that' if rows == 'row' else 'those'} of {_and(labels)} {what}"
    if text:
        text += ": what two samples of one distribution reach at that n."
    if own:
        text += (f" The ground truth's {'row' if len(own) == 1 else 'rows'} of {_and(own)} "
                 f"{'is' if len(own) == 1 else 'are'} the value of its own layouts.")  # fmt: skip
    return text


def _n_text(ours: pd.DataFrame, infos: dict) -> str:
    """The n of each metric over the generated sources' rows (a range where they differ)."""
    groups: dict[str, list[str]] = {}
    for m, info in infos.items():
        ns = ours.loc[(ours["metric"] == m) & (ours["source"] != GROUND_TRUTH), "n"].astype(int)
        if len(ns):
            lo, hi = int(ns.min()), int(ns.max())
            groups.setdefault(str(lo) if lo == hi else f"{lo}–{hi}", []).append(info.label)
    if not groups:
        return ""
    if len(groups) == 1:
        [(n, _)] = groups.items()
        return f" Every metric has n = {n} for each generated source."
    said = "; ".join(f"{n} for {_and(labels)}" for n, labels in groups.items())
    return f" Per generated source, n = {said}."


def _reference_text(ours: pd.DataFrame, infos: dict) -> str:
    """How many generated sources' intervals hold each metric's reference value (0 for KID)."""
    said = []
    for m, info in infos.items():
        if info.reference is None:
            continue
        part = ours[(ours["metric"] == m) & (ours["source"] != GROUND_TRUTH) & ours["ci_low"].notna()]
        null = int(((part["ci_low"] <= info.reference) & (part["ci_high"] >= info.reference)).sum())
        if len(part) and null:
            said.append(f"the {info.label} interval of {null} of {len(part)} sources holds "
                        f"{tables.target_text(info.reference * info.scale)}")  # fmt: skip
    if not said:
        return ""
    return (f" At this n {_and(said)}: too few images to tell those sources from the ground truth, or to rank "
            f"them, by {'that metric' if len(said) == 1 else 'these metrics'}.")  # fmt: skip


def _methods_text(metrics: pd.DataFrame, infos: dict) -> str:
    """How the numbers were computed, from metrics.csv's method column."""
    by: dict[str, list[str]] = {}
    for m in infos:
        for method in dict.fromkeys(metrics.loc[metrics["metric"] == m, "method"]):
            if method:
                by.setdefault(method, []).append(m)
    said = []
    for method, names in by.items():
        labels = _and(infos[m].label for m in names)
        if _method_text(method) != method:
            said.append(f"{labels} in {_method_text(method)}")
        elif all(infos[m].figure == "sca" for m in names):
            said.append(f"the classifier of {labels}: {method}")
        else:
            said.append(f"{labels}: {method}")
    return f" Methods: {'; '.join(said)}." if said else ""


def _protocols_text(metrics: pd.DataFrame, infos: dict) -> str:
    """Which protocols metrics.csv holds and what the other protocols' rows are."""
    others = [p for p in tables.protocols(metrics) if p != "evalkit"]
    if not others:
        return " Every row is evalkit's, each value with the interval the table's note names."
    said = []
    for p in others:
        part = metrics[metrics["protocol"] == p]
        labels = _and(infos[m].label for m in dict.fromkeys(part["metric"]))
        how = ", ".join(dict.fromkeys(x for x in part["interval"] if x))
        title = tables.PROTOCOL_TITLES.get(p, f"{p} protocol")
        said.append(f"{labels} under the {title}" + (f" ({how})" if how else ""))
    return (f" Beside evalkit's rows, metrics.csv gives {'; '.join(said)}: hollow squares beside evalkit's dots in "
            "the charts, and a table of their own below evalkit's.")  # fmt: skip


def _metrics_section(run: RunFolder, metrics: pd.DataFrame, order: list[str], out: Path, headline: dict,
                     cfg: dict | None = None) -> dict:  # fmt: skip
    """The "Distribution and plausibility" section: every number, label and sentence from
    metrics.csv and each metric's class (:func:`reports.tables.metric_info`; a class the run's
    ``[metrics] metrics`` names as ``module:Class`` is found through ``cfg``)."""
    src = tables.rel(run, run.root / "metrics.csv")
    _write_table(metrics, out / "tables" / "metrics.csv")
    infos = tables.metric_infos(metrics, tables.run_metric_classes(cfg or {}))
    ours = metrics[metrics["protocol"] == "evalkit"]
    resampled = (run.root / "metrics" / "topdown" / "ground-truth-resampled").is_dir()
    kinds = {m: tables.ground_truth_kind(metrics, m, resampled, infos[m]) for m in infos}
    figs = []
    for group in figures.CHART_TITLES:
        names = figures.chart_metrics(metrics, group, infos)
        if not names:
            continue
        labels = _and(infos[m].shown for m in names)
        compared = {kinds[m] for m in names} - {None}
        gt_label = GT_LABELS.get(next(iter(compared)), GROUND_TRUTH) if len(compared) == 1 else GROUND_TRUTH
        paths = figures.metric_chart(metrics, order, out / "figures", group, gt_label=gt_label, infos=infos)
        caption = f"{labels} per source, each with the interval its axis names"
        refs: dict[str, list[str]] = {}
        for m in names:
            if infos[m].reference is not None:
                refs.setdefault(tables.target_text(infos[m].reference * infos[m].scale), []).append(infos[m].shown)
        if refs:
            lines = _and(f"{ref} ({_and(labels)})" for ref, labels in refs.items())
            caption += f"; the dashed {'line marks' if len(refs) == 1 else 'lines mark'} {lines}"
        if len(compared) == 1 and next(iter(compared)) in GT_COMPARES:
            caption += f"; the ground-truth row compares it with {GT_COMPARES[next(iter(compared))]}"
        others = [p for p in tables.protocols(metrics[metrics["metric"].isin(names)]) if p != "evalkit"]
        if others:
            caption += "; hollow squares: " + _and(tables.PROTOCOL_TITLES.get(p, f"{p} protocol") for p in others)
        figs.append({**paths, "alt": f"{figures.CHART_TITLES[group]} per source: {labels}", "table": "metrics.csv",
                     "source": src, "caption": _sentence(caption)})  # fmt: skip
    text = "The metrics the field reports beside a user study (evalkit metrics), in metrics.csv's order."
    for m, info in infos.items():
        if not info.known:
            text += (f" {m}: a metric this installation does not know (its plug-in is not installed here), shown "
                     "in the table by its name.")  # fmt: skip
        else:
            text += " " + _sentence(info.describe or f"{info.label}, {info.direction}")
    more = _methods_text(metrics, infos) + _protocols_text(metrics, infos) + _n_text(ours, infos)
    more += _ground_truth_text(kinds, infos) + _reference_text(ours, infos)
    tabs = []
    for p in tables.protocols(metrics):
        file = "metrics_by_source.csv" if p == "evalkit" else f"metrics_by_source_{safe_name(p)}.csv"
        _write_table(tables.metrics_raw_by_source(metrics, p), out / "tables" / file)
        tabs.append({"file": file, "source": src, "html": _html_table(tables.metrics_by_source(metrics, p, infos)),
                     "title": tables.table_title(p),
                     "note": "; ".join(x for x in (tables.interval_note(metrics, p, infos),
                                                   "the CSV keeps metrics.csv's raw values") if x)})  # fmt: skip
    headline["metrics"] = {m: dict(zip(part["source"], part["value"], strict=True))
                           for m, part in ours.groupby("metric", sort=False)}  # fmt: skip
    return {"id": "metrics", "title": "Distribution and plausibility", "text": text, "paragraphs": [more.strip()],
            "figures": figs, "tables": tabs}


def _example_rows(run: RunFolder, sets: pd.DataFrame | None, cfg: dict, order: list[str], out: Path,
                  examples: int) -> tuple[list[dict], list]:  # fmt: skip
    """Example renders and plans: the same sets for every source. Returns the rows of the examples
    table and the layouts whose plans it shows."""
    render_rows, to_plot = [], []
    for sid in _study_sets(run, sets, cfg)[:examples]:
        fp, _, var = sid.rpartition("/")
        cells = []
        for s in order:
            lid = layout_id(fp, s, int(var))
            stem = run.render_stem(s, lid)
            poster = stem.with_suffix(".png") if stem.with_suffix(".png").exists() else None
            video = stem.with_suffix(".mp4") if stem.with_suffix(".mp4").exists() else None
            lays = read_layouts(run.layouts_path(s, fp)) if run.layouts_path(s, fp).exists() else []
            lay = next((x for x in lays if x.id == lid), None)
            if lay is not None:
                to_plot.append(lay)
            cells.append({"poster": os.path.relpath(poster, out) if poster else None,
                          "video": os.path.relpath(video, out) if video else None, "alt": f"{s} {sid}",
                          "plan": f"plans/{safe_name(lid)}.png" if lay is not None else None})  # fmt: skip
        render_rows.append({"set_id": sid, "cells": cells})
    return render_rows, to_plot


PLANS_IN_BACKGROUND = 8  # at least this many plans are drawn in a process of their own


def _draw_plans(layouts: list, folder: str) -> None:
    plot.plot_layouts(layouts, folder, names=[safe_name(x.id) for x in layouts])


class _Examples:
    """The example plans, drawn in a second process while the report's figures are drawn here
    (each plan is about a second of matplotlib: the largest part of a report); few are drawn here."""

    def __init__(self, rows: list[dict], layouts: list, folder: Path):
        self.rows, self.pool, self.future = rows, None, None
        if len(layouts) >= PLANS_IN_BACKGROUND:
            from evalkit.executor import process_pool

            self.pool = process_pool(1)
            self.future = self.pool.submit(_draw_plans, layouts, str(folder))
        else:
            _draw_plans(layouts, str(folder))

    def result(self) -> list[dict]:
        if self.future is not None:
            try:
                self.future.result()
            finally:
                self.pool.shutdown()
        return self.rows


def _start_examples(run: RunFolder, sets: pd.DataFrame | None, cfg: dict, order: list[str], out: Path,
                    examples: int) -> _Examples:  # fmt: skip
    rows, layouts = _example_rows(run, sets, cfg, order, out, examples)
    return _Examples(rows, layouts, out / "plans")


def build_report(run_dir: str | Path, *, examples: int = 4) -> Path:
    """Write ``RUN/report/index.html`` with its figures and tables; returns the page's path."""
    run = RunFolder(run_dir)
    manifest = read_manifest(run)  # checked before anything is written
    out = run.report_dir
    (out / "figures").mkdir(parents=True, exist_ok=True)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    remove_leftovers(out)  # what a killed report left half-written
    cfg = run.config() if run.config_path.exists() else {}

    layouts = tables.run_layouts(run)
    scores = tables.with_gave_up(tables.read_scores(run), run, layouts)
    sets = tables.read_sets(run)
    order = tables._order(scores["source"])
    scores_src = tables.rel(run, run.scores_csv)
    lay_src = tables.rel(run, run.layouts_dir) + "/"
    sets_src = tables.rel(run, run.sets_csv)
    sections: list[dict] = []
    examples_rows = _start_examples(run, sets, cfg, order, out, examples)

    # ergonomics: the study's scenes (kept sets) first, as the paper does, then every complete layout
    ergo_all = tables.ergo_by_source(scores)
    acts = tables.activities_by_source(scores[~scores["gave_up"]])
    _write_table(ergo_all, out / "tables" / "ergo_all_layouts.csv")
    _write_table(acts, out / "tables" / "activities_by_source.csv")
    both = f"{scores_src}, {sets_src} and the layouts' gave_up flags"
    all_src = f"{scores_src} and the layouts' gave_up flags"
    if sets is not None:
        ergo_sets = tables.ergo_study_sets(scores, sets)
        _write_table(ergo_sets, out / "tables" / "ergo_study_sets.csv")
        f1 = {**figures.ergo_chart(ergo_sets, out / "figures", "ergo_study_sets", "the scenes of the kept sets"),
              "alt": "mean ergonomic loss per source over the study's sets", "table": "ergo_study_sets.csv",
              "source": both, "caption": "Mean ergonomic loss per source over the scenes of the kept comparison "
                                         "sets, one layout per source per set (80 % CI)."}  # fmt: skip
        first_tab = [{"file": "ergo_study_sets.csv", "source": both, "html": _html_table(ergo_sets),
                      "note": "the study's scenes: kept sets, one layout per source per set"}]  # fmt: skip
    else:
        ergo_sets = None
        f1 = {**figures.ergo_chart(ergo_all, out / "figures", "ergo_all_layouts", "every complete layout"),
              "alt": "mean ergonomic loss per source", "table": "ergo_all_layouts.csv", "source": all_src,
              "caption": "Mean ergonomic loss of every complete layout per source (80 % CI); no sets yet."}
        first_tab = []
    f2 = figures.activity_chart(acts, out / "figures")
    f3 = figures.distribution_chart(scores[~scores["gave_up"]], order, out / "figures")
    sections.append({"id": "ergonomics", "title": "Ergonomic loss", "text":
                     "Mean ergonomic loss per source with the 80 % confidence interval of the mean; lower is "
                     "better. The headline and the first figure take the study's scenes, the sets kept after "
                     "filtering, one layout per source per set, as the paper does; the second table takes every "
                     "complete layout a source generated. A layout whose decoding gave up (it keeps the objects "
                     "placed so far, often a near-empty room) never enters a mean: it is counted in the gave_up "
                     "column. The breakdown shows each term where it is possible, over complete layouts.",
                     "figures": [
                         f1,
                         {**f2, "alt": "ergonomic terms per source", "table": "activities_by_source.csv",
                          "source": all_src, "caption": "Accessibility and the four activities (complete layouts)."},
                         {**f3, "alt": "distribution of the ergonomic loss", "table": "ergo_all_layouts.csv",
                          "source": all_src, "caption": "Distribution of the loss per complete layout."}],
                     "tables": first_tab + [
                         {"file": "ergo_all_layouts.csv", "source": all_src, "html": _html_table(ergo_all),
                          "note": "every generated layout; the means over the complete ones"},
                         {"file": "activities_by_source.csv", "source": all_src,
                          "html": _html_table(acts)}]})  # fmt: skip

    # study
    study = tables.read_study(run)
    simulated = bool(study and study["summary"].get("simulated"))
    headline: dict[str, Any] = {}
    if ergo_sets is not None:
        headline["mean_ergo_study_sets"] = dict(zip(ergo_sets["source"], ergo_sets["mean_ergo"], strict=True))
        headline["ergo_ci80_study_sets"] = {r.source: [r.ci80_low, r.ci80_high] for r in ergo_sets.itertuples()}
        headline["scenes_study_sets"] = dict(zip(ergo_sets["source"], ergo_sets["n"], strict=True))
        headline["gave_up_study_sets"] = dict(zip(ergo_sets["source"], ergo_sets["gave_up"], strict=True))
        if "vs_ground_truth" in ergo_sets:
            headline["ergo_vs_ground_truth_study_sets"] = dict(
                zip(ergo_sets["source"], ergo_sets["vs_ground_truth"], strict=True)
            )
    headline["mean_ergo_all_complete_layouts"] = dict(zip(ergo_all["source"], ergo_all["mean_ergo"], strict=True))
    headline["layouts_all"] = dict(zip(ergo_all["source"], ergo_all["layouts"], strict=True))
    headline["gave_up_all_layouts"] = dict(zip(ergo_all["source"], ergo_all["gave_up"], strict=True))
    headline["gave_up_share_all_layouts"] = dict(zip(ergo_all["source"], ergo_all["gave_up_share"], strict=True))
    sources_used = [scores_src, lay_src]
    if study is not None:
        realism = study["realism"]
        res_src = tables.rel(run, run.results_dir / "realism.csv")
        _write_table(realism, out / "tables" / "realism.csv")
        figs = [{**figures.realism_chart(realism, simulated, out / "figures"), "alt": "realism per method",
                 "table": "realism.csv", "source": res_src,
                 "caption": "Realism of each method against the ground truth, in [-1, 1] (95 % bootstrap CI)."}]
        tabs = [{"file": "realism.csv", "source": res_src, "html": _html_table(realism),
                 "note": "SIMULATED answers" if simulated else ""}]  # fmt: skip
        if ergo_sets is not None:
            paper = {**figures.paper_figure(ergo_sets, realism, simulated, out / "figures"),
                     "alt": "the paper's figure: ergonomic loss and realism per method", "table": "ergo_study_sets.csv",
                     "source": f"{both}; {res_src}",
                     "caption": "The paper's figure: mean ergonomic loss of the study's scenes with 80 % intervals "
                                "(left; table ergo_study_sets.csv) and realism against the ground truth with 95 % "
                                "intervals (right; table realism.csv), the same methods in the same order."
                                + (" The realism half is SIMULATED." if simulated else "")}  # fmt: skip
            sections.insert(0, {"id": "paper-figure", "title": "The paper's figure"
                                + (" — realism SIMULATED" if simulated else ""), "text": "", "figures": [paper],
                                "tables": []})  # fmt: skip
        if "funnel" in study:
            fun_src = tables.rel(run, run.results_dir / "funnel.csv")
            _write_table(study["funnel"], out / "tables" / "study_funnel.csv")
            figs.append({**figures.funnel_chart(study["funnel"], simulated, out / "figures"),
                         "alt": "workers after each filter", "table": "study_funnel.csv", "source": fun_src,
                         "caption": "Workers before and after each filter."})  # fmt: skip
            tabs.append({"file": "study_funnel.csv", "source": fun_src, "html": _html_table(study["funnel"])})
        sections.append({"id": "realism", "title": "Realism (perceptual study)" + (" — SIMULATED" if simulated else ""),
                         "text": "Each generated layout against the ground truth of its set; answers of workers "
                                 "who contradicted themselves or rushed are discarded."
                                 + (" These answers come from simulated workers whose realism per method was "
                                    "planted by the simulator: the numbers test the analysis and say nothing "
                                    "about the methods." if simulated else ""),
                         "figures": figs, "tables": tabs})  # fmt: skip
        headline["realism"] = dict(zip(realism["method"], realism["realism"], strict=True))
        headline["simulated"] = simulated
        n = study["summary"].get("n") or {}
        if n:
            headline["study_n"] = n
        if "note" in realism:
            headline["realism_notes"] = {m: str(v) for m, v in zip(realism["method"], realism["note"], strict=True)
                                         if isinstance(v, str) and v}  # fmt: skip
        sources_used.append(res_src)
    payments = _payments(run, cfg)
    if payments is not None:
        text, table = payments
        _write_table(table, out / "tables" / "study_payments.csv")
        sections.append({"id": "payments", "title": "Recruiting and payment", "text": text, "figures": [],
                         "tables": [{"file": "study_payments.csv", "source": tables.rel(run, run.study_dir /
                                     "ledger.jsonl"), "html": _html_table(table)}]})  # fmt: skip
        headline["payments"] = table.iloc[0].to_dict()

    # training: the per-epoch histories `evalkit train` wrote beside the run's checkpoints
    histories, hist_files = _training_histories(run, cfg)
    if histories:
        rows = [{"model": name, **h} for name, hist in histories.items() for h in hist]
        _write_table(pd.DataFrame(rows), out / "tables" / "training_histories.csv")
        hist_src = ", ".join(hist_files)
        sections.append({"id": "training", "title": "Training", "text":
                         "Cross-entropy and ergonomic loss L_E (per replaced token) on the training and the "
                         "validation set per epoch, for each checkpoint of the run's generator, from the history "
                         "its training wrote. Variants that do not train with L_E (baseline, weight-only) measure it "
                         "on the validation set only.",
                         "figures": [{**figures.training_chart(histories, out / "figures"),
                                      "alt": "training curves per variant", "table": "training_histories.csv",
                                      "source": hist_src, "caption": "Training curves per variant."}],
                         "tables": []})  # fmt: skip

    # geometry and sets
    checks = {s: tables.sampling_check(run, s) for s in order}
    geo = tables.geometry_by_source(scores, sets, checks=checks)
    _write_table(geo, out / "tables" / "geometry_by_source.csv")
    geo_tabs = [{"file": "geometry_by_source.csv", "source": scores_src, "html": _html_table(geo)}]
    text = "Intersections over 20 % of the smaller footprint and objects less than 80 % inside the room."
    if sets is not None:
        kept = int(sets["kept"].sum())
        text += f" Sets kept after filtering: {kept} of {len(sets)} ({kept / max(len(sets), 1):.1%})."
        headline["sets_kept"], headline["sets"] = kept, len(sets)
        sources_used.append(sets_src)
    unchecked = [s for s, c in checks.items() if c == "off"]
    if unchecked:
        text += (" Sampled without the intersection check: " + ", ".join(unchecked)
                 + "; the column sampling_check tells which sources used it.")  # fmt: skip
    headline["with_intersection"] = dict(zip(geo["source"], geo["with_intersection"], strict=True))
    sections.append({"id": "geometry", "title": "Intersections, out-of-room objects and sets", "text": text,
                     "figures": [{**figures.geometry_chart(geo, out / "figures"), "alt": "intersections per source",
                                  "table": "geometry_by_source.csv", "source": scores_src,
                                  "caption": "Share of layouts with an intersection and with an object outside."}],
                     "tables": geo_tabs})  # fmt: skip

    # categories
    freq, cat_stats = tables.categories_by_source(run, order, layouts)
    _write_table(freq, out / "tables" / "category_frequencies.csv")
    _write_table(cat_stats, out / "tables" / "category_stats.csv")
    sections.append({"id": "categories", "title": "Categories and object counts",
                     "text": "Category frequencies of the furniture per source and the KL divergence of each "
                             "source's category distribution from the ground truth's, KL(ground truth || source).",
                     "figures": [{**figures.category_chart(freq, out / "figures"), "alt": "category frequencies",
                                  "table": "category_frequencies.csv", "source": lay_src,
                                  "caption": "Share of each category among a source's furniture."}],
                     "tables": [{"file": "category_stats.csv", "source": lay_src, "html": _html_table(cat_stats)}]})
    headline["category_kl"] = dict(zip(cat_stats["source"], cat_stats["kl_to_ground_truth"], strict=True))

    # distribution and plausibility metrics (evalkit metrics)
    metrics = tables.read_metrics(run)
    if metrics is not None:
        sections.append(_metrics_section(run, metrics, order, out, headline, cfg))
        sources_used.append(tables.rel(run, run.root / "metrics.csv"))

    render_rows = examples_rows.result()  # the plans drawn beside the figures

    with atomic_write(out / "headline.json") as fh:
        from study.analysis import json_safe

        json.dump(json_safe({"sources": sources_used, **headline}), fh, indent=2, sort_keys=True, default=float,
                  allow_nan=False)  # fmt: skip
    cards = _ergo_cards(headline)
    notes = headline.get("realism_notes", {})
    for m, v in headline.get("realism", {}).items():
        note = "; ".join(x for x in ("SIMULATED" if simulated else "", notes.get(m, "")) if x)
        cards.append({"label": f"realism: {m}", "value": f"{v:+.3f}" if math.isfinite(v) else "—", "note": note})
    study_n = headline.get("study_n") or {}
    incomplete = ""
    if study_n and not study_n.get("complete", True):
        designed = study_n.get("assignments_designed")
        incomplete = (f"incomplete study: {study_n['assignments_done']} of {designed} assignments"
                      if designed else f"incomplete study: {study_n['assignments_done']} assignments")  # fmt: skip
    env = jinja2.Environment(loader=jinja2.PackageLoader("reports", "templates"), autoescape=True)
    html = env.get_template("report.html.j2").render(
        run_name=cfg.get("run", {}).get("name", run.root.name), run_root=str(run.root),
        config_path=manifest.get("config", str(run.config_path)), versions=manifest.get("versions", {}),
        simulated=simulated, incomplete=incomplete, study_n=study_n, headline_cards=cards,
        headline_sources=sources_used, sections=sections,
        render_rows=render_rows, render_sources=order,
        config_text=run.config_path.read_text() if run.config_path.exists() else "")  # fmt: skip
    page = out / "index.html"
    with atomic_write(page) as fh:
        fh.write(html)
    return page
