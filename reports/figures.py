"""The report's figures (matplotlib, PNG and PDF each), drawn only from the tables of
:mod:`reports.tables` so a figure shows exactly the numbers the report prints."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from evalkit.io import atomic_write  # noqa: E402
from evalkit.run import GROUND_TRUTH  # noqa: E402
from reports import tables  # noqa: E402

GT_COLOR, OTHER_COLOR, ACCENT = "#444444", "#2f6db5", "#c0392b"


def _save(fig, out_dir: Path, name: str) -> dict[str, str]:
    """``name.png`` and ``name.pdf``, cropped to the same tight box. The box is found once (a draw
    without rendering runs the layout engines first), not once per format: ``bbox_inches="tight"``
    draws the figure an extra time for each file, about a third of a figure's cost."""
    fig.draw_without_rendering()
    box = fig.get_tightbbox(fig.canvas.get_renderer()).padded(plt.rcParams["savefig.pad_inches"])
    paths = {}
    for ext in ("png", "pdf"):
        path = out_dir / f"{name}.{ext}"
        with atomic_write(path, "wb") as fh:
            fig.savefig(fh, format=ext, dpi=130, bbox_inches=box)
        paths[ext] = path.name
    plt.close(fig)
    return paths


def _ergo_bars(ax, table: pd.DataFrame) -> None:
    y = np.arange(len(table))[::-1]
    colors = [GT_COLOR if s == GROUND_TRUTH else OTHER_COLOR for s in table["source"]]
    err = np.vstack([table["mean_ergo"] - table["ci80_low"], table["ci80_high"] - table["mean_ergo"]])
    ax.barh(y, table["mean_ergo"], color=colors, alpha=0.85, height=0.6)
    ax.errorbar(table["mean_ergo"], y, xerr=np.nan_to_num(err), fmt="none", ecolor="black", capsize=4, lw=1.2)
    gt = table.loc[table["source"] == GROUND_TRUTH, "mean_ergo"]
    if len(gt):
        ax.axvline(float(gt.iloc[0]), color=GT_COLOR, ls="--", lw=1)
    ax.set_yticks(y, table["source"])
    ax.grid(axis="x", alpha=0.3)


def ergo_chart(table: pd.DataFrame, out_dir: Path, name: str = "ergo_by_source", what: str = "") -> dict[str, str]:
    """Mean ergonomic loss per source with its 80 % confidence interval (lower is better)."""
    fig, ax = plt.subplots(figsize=(6.4, 0.45 * len(table) + 1.4))
    _ergo_bars(ax, table)
    ax.set_xlabel("mean ergonomic loss (80 % CI of the mean; lower is better)")
    if what:
        ax.set_title(what, fontsize=9)
    return _save(fig, out_dir, name)


def paper_figure(ergo: pd.DataFrame, realism: pd.DataFrame, simulated: bool, out_dir: Path) -> dict[str, str]:
    """The paper's figure as one image: the mean ergonomic loss of the study's scenes with 80 %
    intervals (left) and the realism against the ground truth in [-1, 1] with 95 % intervals
    (right), for the same methods in the same order, the ground truth first and marked."""
    methods = [GROUND_TRUTH] + [m for m in realism["method"] if m != GROUND_TRUTH]
    e = ergo.set_index("source").reindex(methods).reset_index()
    r = realism.set_index("method").reindex(methods)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.5, 0.5 * len(methods) + 1.6), sharey=True,
                                      constrained_layout=True)  # fmt: skip
    _ergo_bars(left, e)
    left.set_xlabel("mean ergonomic loss (80 % CI; lower is better)")
    y = np.arange(len(methods))[::-1]
    is_gt = np.array([m == GROUND_TRUTH for m in methods])
    val = r["realism"].to_numpy(float)
    err = np.vstack([val - r["ci_low"].to_numpy(float), r["ci_high"].to_numpy(float) - val])
    right.errorbar(val[~is_gt], y[~is_gt], xerr=np.nan_to_num(err[:, ~is_gt]), fmt="o", color=OTHER_COLOR,
                   ecolor="black", capsize=4)  # fmt: skip
    _mark_no_interval(right, val, y, err, ~is_gt)
    right.plot([0], y[is_gt], marker="D", color=GT_COLOR, ls="none")
    right.annotate("ground truth (reference, 0)", (0, y[is_gt][0]), xytext=(6, 0), textcoords="offset points",
                   va="center", fontsize=8, color=GT_COLOR)  # fmt: skip
    right.axvline(0, color=GT_COLOR, ls="--", lw=1)
    right.set_xlim(-1, 1)
    right.set_xlabel("realism vs ground truth (95 % CI; < 0: ground truth looked more realistic)")
    right.grid(axis="x", alpha=0.3)
    for label in left.get_yticklabels():
        if label.get_text() == GROUND_TRUTH:
            label.set_fontweight("bold")
    if simulated:
        right.text(0.5, 0.5, "SIMULATED", transform=right.transAxes, ha="center", va="center", fontsize=34,
                   color=ACCENT, alpha=0.25, rotation=20, fontweight="bold")  # fmt: skip
        right.set_title("realism: SIMULATED answers (not a real study)", color=ACCENT, fontsize=10, fontweight="bold")
    else:
        right.set_title("realism (perceptual study)", fontsize=10)
    left.set_title("ergonomic loss of the study's scenes", fontsize=10)
    return _save(fig, out_dir, "paper_figure")


def training_chart(histories: dict[str, list[dict[str, float]]], out_dir: Path) -> dict[str, str]:
    """Cross-entropy and ergonomic loss on the training and validation sets per epoch, per model."""
    from evalkit.generator.train import draw_histories

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), constrained_layout=True)
    draw_histories(axes, histories)
    return _save(fig, out_dir, "training")


def activity_chart(table: pd.DataFrame, out_dir: Path) -> dict[str, str]:
    cols = ["E_access", "E_book", "E_tv", "E_computer", "E_work"]
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    width = 0.8 / max(len(table), 1)
    x = np.arange(len(cols))
    cmap = plt.get_cmap("tab10")
    for i, row in enumerate(table.itertuples(index=False)):
        vals = [getattr(row, c) for c in cols]
        color = GT_COLOR if row.source == GROUND_TRUTH else cmap(i % 10)
        ax.bar(x + (i - (len(table) - 1) / 2) * width, vals, width, label=row.source, color=color)
    ax.set_xticks(x, [c[2:] for c in cols])
    ax.set_ylabel("mean rescaled cost where possible")
    ax.legend(fontsize=7, ncols=2)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, out_dir, "activities_by_source")


def distribution_chart(scores: pd.DataFrame, order: list[str], out_dir: Path) -> dict[str, str]:
    fig, ax = plt.subplots(figsize=(7.0, 0.45 * len(order) + 1.4))
    data = [scores.loc[scores["source"] == s, "ergo"].dropna().to_numpy() for s in order][::-1]
    ax.boxplot(data, orientation="horizontal", tick_labels=order[::-1], showfliers=True, flierprops={"markersize": 2})
    ax.set_xlabel("ergonomic loss per layout")
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, out_dir, "ergo_distribution")


def _mark_no_interval(ax, val: np.ndarray, y: np.ndarray, err: np.ndarray, rows: np.ndarray) -> None:
    """Say so beside an estimate the analysis gave no interval (too few participants)."""
    for i in np.flatnonzero(rows & np.isnan(err).any(axis=0) & np.isfinite(val)):
        right = val[i] <= 0  # on the side with room
        ax.annotate("no interval: too few participants", (val[i], y[i]), xytext=(8 if right else -8, 0),
                    textcoords="offset points", ha="left" if right else "right", va="center", fontsize=8,
                    color=ACCENT)  # fmt: skip


def realism_chart(table: pd.DataFrame, simulated: bool, out_dir: Path) -> dict[str, str]:
    """Realism of each method against the ground truth, in [-1, 1], with 95 % CIs."""
    fig, ax = plt.subplots(figsize=(6.4, 0.5 * len(table) + 1.5))
    y = np.arange(len(table))[::-1]
    err = np.vstack([table["realism"] - table["ci_low"], table["ci_high"] - table["realism"]]).astype(float)
    ax.errorbar(table["realism"], y, xerr=np.nan_to_num(err), fmt="o", color=OTHER_COLOR, ecolor="black", capsize=4)
    _mark_no_interval(ax, table["realism"].to_numpy(float), y, err, np.ones(len(table), bool))
    ax.axvline(0, color=GT_COLOR, ls="--", lw=1)
    ax.set_yticks(y, table["method"])
    ax.set_xlim(-1, 1)
    ax.set_xlabel("realism vs ground truth (95 % CI): < 0 ground truth looked more realistic")
    if simulated:
        ax.set_title("SIMULATED answers (not a real study)", color=ACCENT, fontsize=10, fontweight="bold")
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, out_dir, "realism")


def funnel_chart(funnel: pd.DataFrame, simulated: bool, out_dir: Path) -> dict[str, str]:
    fig, ax = plt.subplots(figsize=(6.0, 2.8))
    ax.bar(funnel["step"], funnel["workers"], color=OTHER_COLOR)
    for i, v in enumerate(funnel["workers"]):
        ax.text(i, v, str(int(v)), ha="center", va="bottom", fontsize=8)
    ax.set_ylabel("workers")
    if simulated:
        ax.set_title("SIMULATED workers", color=ACCENT, fontsize=10, fontweight="bold")
    ax.tick_params(axis="x", labelsize=8)
    return _save(fig, out_dir, "study_funnel")


def geometry_chart(table: pd.DataFrame, out_dir: Path) -> dict[str, str]:
    fig, ax = plt.subplots(figsize=(7.0, 3.2))
    x = np.arange(len(table))
    ax.bar(x - 0.2, table["with_intersection"], 0.4, label="layouts with an intersection > 20 %", color=ACCENT)
    ax.bar(x + 0.2, table["out_of_room"], 0.4, label="an object < 80 % inside the room", color=OTHER_COLOR)
    ax.set_xticks(x, table["source"], rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("share of layouts")
    ax.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncols=2, frameon=False)  # above the bars
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, out_dir, "geometry_by_source")


def category_chart(freq: pd.DataFrame, out_dir: Path) -> dict[str, str]:
    f = freq.set_index("category")
    f = f[(f > 0).any(axis=1)]
    fig, ax = plt.subplots(figsize=(1.1 * len(f.columns) + 3, 0.28 * len(f) + 1.2))
    im = ax.imshow(f.to_numpy(), aspect="auto", cmap="Blues")
    ax.set_yticks(range(len(f)), f.index, fontsize=7)
    ax.set_xticks(range(len(f.columns)), f.columns, rotation=25, ha="right", fontsize=8)
    fig.colorbar(im, ax=ax, label="share of the source's furniture")
    return _save(fig, out_dir, "category_frequencies")


PRINT_WIDTH = 7.0  # inches: the widest the report shows a figure; its text is 8 pt or more there
PANELS_A_ROW = 3
CHART_FONTS = {"font.size": 8, "axes.titlesize": 9, "axes.labelsize": 8, "xtick.labelsize": 8,
               "ytick.labelsize": 8, "legend.fontsize": 8}  # fmt: skip
CHART_TITLES = {"distribution": "distribution metrics", "sca": "scene classification", "plausibility": "plausibility"}
"""What each chart of the metrics shows (its alt text), by figure group
(:data:`evalkit.metrics.base.FIGURES`)."""
MUTED = "#5a6275"


def chart_metrics(metrics: pd.DataFrame, group: str, infos: tables.Infos | None = None) -> list[str]:
    """The metrics of ``metrics`` whose class puts them in the chart ``group``, in metrics.csv's order."""
    infos = tables.metric_infos(metrics) if infos is None else infos
    return [m for m, info in infos.items() if info.figure == group and (metrics["metric"] == m).any()]


def _axis_text(metrics: pd.DataFrame, info: tables.MetricInfo) -> str:
    """A panel's axis label: the metric's direction and what its evalkit interval is."""
    gen, gt = tables.interval_texts(metrics, info.name)
    parts = [info.direction, *gen] + [f"ground truth: {x}" for x in gt]
    return "; ".join(p for p in parts if p)


def _dots(ax, part: pd.DataFrame, y_of: dict[str, float], scale: float, *, hollow: bool, n: bool) -> None:
    """One marker per row of ``part`` with its interval (ground truth in grey); ``n`` above it. A
    row without a value (too few images, say) says so at the left of its line."""
    for r in part.itertuples(index=False):
        v, lo, hi = (float(x) * scale for x in (r.value, r.ci_low, r.ci_high))
        y = y_of[r.source]
        if not np.isfinite(v):
            if n:
                ax.text(0.02, y, f"no value (n={int(r.n)})", transform=ax.get_yaxis_transform(), fontsize=8,
                        va="center", color=MUTED)  # fmt: skip
            continue
        color = GT_COLOR if r.source == GROUND_TRUTH else OTHER_COLOR
        err = None if np.isnan(lo) or np.isnan(hi) else [[max(v - lo, 0)], [max(hi - v, 0)]]
        ax.errorbar(v, y, xerr=err, fmt="s" if hollow else "o", ms=5 if hollow else 5.5, color=color,
                    mfc="white" if hollow else color, mew=1.3, ecolor=color if hollow else "black", capsize=3,
                    lw=1, zorder=3)  # fmt: skip
        if n:
            ax.annotate(f"n={int(r.n)}", (v, y), textcoords="offset points", xytext=(0, 4.5), fontsize=8,
                        ha="center", va="bottom", color=MUTED, zorder=4,
                        bbox={"boxstyle": "square,pad=0.05", "fc": "white", "ec": "none", "alpha": 0.8})  # fmt: skip


def _interval_panel(ax, part: pd.DataFrame, sources: list[str], info: tables.MetricInfo, others: list[str],
                    wrap: int) -> None:  # fmt: skip
    """One metric per source in its display scale: evalkit's value with its interval (a filled dot)
    and, a little below it, each other protocol's (a hollow square); the metric's reference line."""
    import textwrap

    from matplotlib.ticker import MaxNLocator

    y_of = {s: float(len(sources) - 1 - i) for i, s in enumerate(sources)}
    step = 0.36 / max(len(others), 1) if others else 0.0
    _dots(ax, part[part["protocol"] == "evalkit"], {s: y + step / 2 for s, y in y_of.items()}, info.scale,
          hollow=False, n=True)  # fmt: skip
    for k, p in enumerate(others):
        below = {s: y + step / 2 - step * (k + 1) for s, y in y_of.items()}
        _dots(ax, part[part["protocol"] == p], below, info.scale, hollow=True, n=False)
    if info.reference is not None:
        ax.axvline(info.reference * info.scale, color=GT_COLOR, ls="--", lw=1, zorder=1)
    ax.set_title(info.heading)
    ax.set_xlabel("\n".join(textwrap.wrap(_axis_text(part, info), wrap)))
    ax.xaxis.set_major_locator(MaxNLocator(nbins=4))
    ax.margins(x=0.12)
    ax.set_ylim(-0.6, len(sources) - 0.35)
    ax.grid(axis="x", alpha=0.3)


def _legend_text(rows: pd.DataFrame, protocol: str) -> str:
    """What a protocol's markers show, from its rows' interval texts."""
    said = list(dict.fromkeys(x for x in rows.loc[(rows["protocol"] == protocol)
                                                  & (rows["source"] != GROUND_TRUTH), "interval"] if x))  # fmt: skip
    title = tables.PROTOCOL_TITLES.get(protocol, f"{protocol} protocol")
    if protocol == "evalkit":
        if said and all(x.startswith("80%") or x.startswith("80 %") for x in said):
            return "evalkit: 80 % interval"
        return "evalkit: the interval under each panel"
    return f"{title}: {' / '.join(said)}" if said else title


def metric_chart(metrics: pd.DataFrame, order: list[str], out_dir: Path, group: str, gt_label: str = GROUND_TRUTH,
                 infos: tables.Infos | None = None) -> dict[str, str] | None:  # fmt: skip
    """One chart of a figure group (``distribution``, ``sca``, ``plausibility``): a panel per metric
    of the group in ``metrics`` (labels, direction, scale and reference line from each metric's
    class), at most three panels a row, 7 inches wide at most with 8-point text or larger.
    ATISS-protocol rows are drawn beside evalkit's (hollow) with a legend saying which is which.
    Written as ``<group>.png``/``.pdf``; None when no metric of ``metrics`` is in the group.
    ``infos``: :func:`reports.tables.metric_infos`, found here when not given."""
    infos = tables.metric_infos(metrics) if infos is None else infos
    panels = chart_metrics(metrics, group, infos)
    if not panels:
        return None
    rows = metrics[metrics["metric"].isin(panels)]
    present = set(rows["source"])
    sources = [s for s in order if s in present] + sorted(present - set(order))
    others = [p for p in tables.protocols(rows) if p != "evalkit"]
    cols = min(PANELS_A_ROW, len(panels))
    lines = math.ceil(len(panels) / cols)
    width = min(PRINT_WIDTH, 2.4 + 2.3 * cols)
    wrap = int(15 * (width - 1.6) / cols)  # characters of 8-point text a panel's width holds
    texts = [_axis_text(rows[rows["metric"] == m], infos[m]) for m in panels]
    label_lines = max(math.ceil(len(t) / wrap) for t in texts) if any(texts) else 0
    height = lines * ((0.3 + 0.12 * len(others)) * len(sources) + 0.75 + 0.14 * label_lines) + 0.3 * bool(others)
    with plt.rc_context(CHART_FONTS):
        fig, axes = plt.subplots(lines, cols, figsize=(width, height), sharey=True, squeeze=False,
                                 layout="constrained")  # fmt: skip
        for ax, m in zip(axes.flat, panels, strict=False):
            _interval_panel(ax, rows[rows["metric"] == m], sources, infos[m], others, wrap)
        for ax in axes.flat[len(panels):]:
            ax.set_visible(False)
        y = np.arange(len(sources))[::-1]
        axes[0, 0].set_yticks(y, [gt_label if s == GROUND_TRUTH else s for s in sources])
        if others:
            from matplotlib.lines import Line2D

            handles = [Line2D([], [], marker="o", ls="none", color=OTHER_COLOR, ms=5.5,
                              label=_legend_text(rows, "evalkit"))]  # fmt: skip
            handles += [Line2D([], [], marker="s", ls="none", color=OTHER_COLOR, mfc="white", mew=1.3, ms=5,
                               label=_legend_text(rows, p)) for p in others]  # fmt: skip
            fig.legend(handles=handles, loc="outside upper center", ncols=min(len(handles), 2), frameon=False)
        return _save(fig, out_dir, group)
