"""The report's "Distribution and plausibility" section from a metrics.csv written here by hand: labels,
directions, scales and charts come from each metric's class, the text from the numbers it describes."""

from __future__ import annotations

import json
import re

import pandas as pd
import pytest
from matplotlib.text import Text

from evalkit.metrics import base
from evalkit.run import GROUND_TRUTH, RunFolder
from reports import build, figures, tables

ORDER = [GROUND_TRUTH, "gen-a", "gen-b"]
EVALKIT = {"protocol": "evalkit", "method": "", "interval": ""}


def _row(source, metric, value, low, high, n, **kw) -> dict:
    return {"source": source, "metric": metric, "value": value, "ci_low": low, "ci_high": high, "n": n,
            **EVALKIT, **kw}  # fmt: skip


def _fid_family(n_gt: int = 24, n_gen: int = 16) -> list[dict]:
    how = {"method": "clean-fid clean"}
    rows = [_row(GROUND_TRUTH, "fid", 41.5, 35.0, 48.25, n_gt, interval="80% bootstrap over floor plans", **how),
            _row("gen-a", "fid", 12345.6, 12000.0, 12500.0, n_gen, interval="80% bootstrap over floor plans", **how),
            _row("gen-b", "fid", 98.7, 90.1, 110.4, n_gen, interval="80% bootstrap over floor plans", **how)]
    for s, v in ((GROUND_TRUTH, -0.00012), ("gen-a", 0.00123), ("gen-b", 0.0456)):
        rows.append(_row(s, "kid", v, v - 0.002, v + 0.002, n_gt if s == GROUND_TRUTH else n_gen,
                         interval="mean ± sd over subsets", **how))  # fmt: skip
    return rows


def _plausibility(n: int = 24) -> list[dict]:
    rows = []
    for s, v in ((GROUND_TRUTH, 0.97), ("gen-a", 0.5), ("gen-b", 0.000031)):
        rows.append(_row(s, "navigability", v, max(v - 0.05, 0), min(v + 0.05, 1), 8 if s == GROUND_TRUTH else n,
                         interval="80% normal, mean over layouts"))  # fmt: skip
    return rows


def _sca() -> list[dict]:
    how = {"method": "small CNN from scratch", "interval": "80% t over folds"}
    return [_row("gen-a", "sca", 0.71, 0.65, 0.77, 24, **how), _row("gen-b", "sca", 0.52, 0.44, 0.6, 24, **how)]


def _atiss() -> list[dict]:
    rows = []
    for s, fid, kid, sca in (("gen-a", 150.2, 0.0123, 0.81), ("gen-b", 101.0, 0.0042, 0.55)):
        how = {"protocol": "atiss", "interval": "mean ± sd over 10 runs"}
        rows += [_row(s, "fid", fid, fid - 6, fid + 6, 40, method="clean-fid clean", **how),
                 _row(s, "kid", kid, kid - 0.002, kid + 0.002, 40, method="clean-fid clean", **how),
                 _row(s, "sca", sca, sca - 0.03, sca + 0.03, 24, method="small CNN from scratch", **how)]
    return rows


def _run(tmp_path, rows: list[dict], *, resampled: bool = True, columns=base.COLUMNS) -> RunFolder:
    run = RunFolder(tmp_path / "run")
    run.root.mkdir(parents=True)
    if resampled:
        (run.root / "metrics" / "topdown" / "ground-truth-resampled").mkdir(parents=True)
    pd.DataFrame(rows)[list(columns)].to_csv(run.root / "metrics.csv", index=False)
    return run


def _section(run: RunFolder, cfg: dict | None = None) -> tuple[dict, dict]:
    out = run.root / "report"
    (out / "figures").mkdir(parents=True, exist_ok=True)
    (out / "tables").mkdir(exist_ok=True)
    headline: dict = {}
    return build._metrics_section(run, tables.read_metrics(run), ORDER, out, headline, cfg), headline


def _text(section: dict) -> str:
    return " ".join([section["text"], *section.get("paragraphs", [])])


@pytest.fixture
def drawn(monkeypatch):
    """Every chart the section draws, by name, with what a reader sees of it."""
    seen: dict[str, dict] = {}
    save = figures._save

    def keep(fig, out_dir, name):
        fig.draw_without_rendering()
        renderer = fig.canvas.get_renderer()
        axes = [ax for ax in fig.axes if ax.get_visible()]
        texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()
                 and t.get_window_extent(renderer).width > 0]  # fmt: skip
        ticks = []
        for ax in axes:
            labels = [t for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
            ticks.append([t.get_window_extent(renderer) for t in labels])
        seen[name] = {"titles": [ax.get_title() for ax in axes], "width": fig.get_size_inches()[0],
                      "axes": axes, "texts": texts, "ticks": ticks,
                      "legend": [t.get_text() for leg in fig.legends for t in leg.get_texts()],
                      "yticks": [t.get_text() for t in axes[0].get_yticklabels()]}  # fmt: skip
        return save(fig, out_dir, name)

    monkeypatch.setattr(figures, "_save", keep)
    return seen


@pytest.fixture
def plugin():
    class ChairsPerTable(base.Metric):
        name = "mine"
        label = "chairs per table"
        better = "higher"
        figure = "plausibility"
        describe = "chairs per table, how many chairs stand at each table"

        def compute(self, ctx):
            return []

    base.register("mine", ChairsPerTable)
    yield ChairsPerTable
    base.REGISTRY.registered.pop("mine", None)


def test_labels_directions_and_scales_come_from_the_metric_classes():
    kid, sca, nav, fid = (tables.metric_info(m) for m in ("kid", "sca", "navigability", "fid"))
    assert (kid.heading, kid.scale, kid.reference) == ("KID ×10³ ↓", 1e3, 0.0)
    assert sca.heading == f"{base.resolve('sca').label} →50 %" and sca.direction == "best at 50 %"
    assert (nav.heading, nav.figure, fid.figure) == ("navigability ↑", "plausibility", "distribution")
    ghost = tables.metric_info("ghost")
    assert (ghost.label, ghost.heading, ghost.figure, ghost.known) == ("ghost", "ghost", None, False)
    assert not hasattr(tables, "METRIC_LABELS")


def test_fixed_notation_with_decimals_from_the_magnitude():
    assert tables.decimals([161.0, 114.0]) == 0 and tables.decimals([0.975, 0.5]) == 3
    assert tables.decimals([12.3, 0.33]) == 2  # two significant digits of the smallest, at most two decimals more
    assert tables.decimals([1.9e-5, 4e-6]) == 7
    assert tables.fixed(-0.0001, 3) == "0.000" and tables.fixed(1.23e-7, 9) == "0.000000123"
    assert tables.fixed(float("nan"), 2) == "–" and tables.fixed(12345.6, 0) == "12346"
    assert tables.scale_text(1e3) == "×10³" and tables.scale_text(0.01) == "×10⁻²" and tables.scale_text(2.5) == "×2.5"


def test_a_plug_in_metric_joins_its_chart_and_an_unknown_one_the_table(tmp_path, drawn, plugin):
    rows = _plausibility() + [_row(s, "mine", v, v - 0.2, v + 0.2, 16, interval="80% normal")
                              for s, v in ((GROUND_TRUTH, 1.9), ("gen-a", 0.4), ("gen-b", 1.2))]  # fmt: skip
    rows += [_row(s, "ghost", v, v - 1, v + 1, 16) for s, v in ((GROUND_TRUTH, 3.0), ("gen-a", 5.0))]
    section, headline = _section(_run(tmp_path, rows))
    assert drawn["plausibility"]["titles"] == ["navigability ↑", "chairs per table ↑"]
    assert not any("ghost" in t for d in drawn.values() for t in d["titles"])
    assert [f["png"] for f in section["figures"]] == ["plausibility.png"]
    html = section["tables"][0]["html"]
    assert "<th>chairs per table ↑</th>" in html and "<th>ghost</th>" in html
    assert "1.90 [1.70, 2.10] (16)" in html and "5.00 [4.00, 6.00] (16)" in html
    text = _text(section)
    assert "Chairs per table, how many chairs stand at each table." in text
    assert "ghost: a metric this installation does not know" in text
    assert text.index("Navigability") < text.index("Chairs per table") < text.index("ghost:")  # metrics.csv's order
    assert headline["metrics"]["mine"] == {GROUND_TRUTH: 1.9, "gen-a": 0.4, "gen-b": 1.2}


def test_a_metric_the_run_names_as_module_and_class_is_shown_as_its_class_says(tmp_path, drawn, monkeypatch):
    (tmp_path / "reportchairs.py").write_text(
        "from evalkit.metrics.base import Metric\n\n\n"
        "class Chairs(Metric):\n"
        "    name = 'chairs'\n    label = 'chairs per table'\n    better = 'lower'\n    figure = 'plausibility'\n"
        "    scale = 100.0\n\n"
        "    def compute(self, ctx):\n        return []\n")  # fmt: skip
    monkeypatch.syspath_prepend(str(tmp_path))
    rows = _plausibility() + [_row(s, "chairs", v, v - 0.1, v + 0.1, 16) for s, v in (("gen-a", 0.4), ("gen-b", 1.2))]
    section, _ = _section(_run(tmp_path, rows), {"metrics": {"metrics": ["navigability", "reportchairs:Chairs"]}})
    assert drawn["plausibility"]["titles"] == ["navigability ↑", "chairs per table ×10² ↓"]
    assert "<th>chairs per table ×10² ↓</th>" in section["tables"][0]["html"]
    assert "40 [30, 50] (16)" in section["tables"][0]["html"]
    plain, _ = _section(_run(tmp_path / "again", rows))  # without the run's config: shown by its name
    assert "<th>chairs</th>" in plain["tables"][0]["html"]


def test_the_metrics_tables_never_use_e_notation_and_show_kid_times_a_thousand(tmp_path):
    section, _ = _section(_run(tmp_path, _fid_family() + _plausibility() + _sca()))
    [table] = section["tables"]
    html = table["html"]
    assert not re.search(r"\d[eE][+-]?\d", html), html
    assert "e-0" not in html and "e+0" not in html
    assert "<th>KID ×10³ ↓</th>" in html and "<th>FID ↓</th>" in html and "→50 %</th>" in html
    assert "1.23 [-0.77, 3.23] (16)" in html  # raw 0.00123 shown ×10³
    assert "12346 [12000, 12500] (16)" in html and "0.00003 [0.00000, 0.05003] (24)" in html
    raw = pd.read_csv(tmp_path / "run" / "report" / "tables" / table["file"]).set_index("source")
    assert raw.loc["gen-a", "kid"] == pytest.approx(0.00123) and raw.loc["gen-a", "kid_n"] == 16  # raw, unscaled
    assert raw.loc["gen-b", "navigability"] == pytest.approx(0.000031)


def test_the_text_gives_each_metrics_n_of_the_generated_sources(tmp_path):
    rows = _fid_family(n_gt=24, n_gen=16) + _plausibility(n=24) + _sca()
    for r in rows:
        if (r["source"], r["metric"]) == ("gen-b", "navigability"):
            r["n"] = 20  # the generated sources' n differ: their range
    section, _ = _section(_run(tmp_path, rows))
    text = _text(section)
    assert "Per generated source, n = 16 for FID and KID; 20–24 for navigability" in text
    assert "24 for FID" not in text  # the ground truth's n is not the generated sources'
    assert "FID and KID in clean-fid's clean mode" in text
    assert "small CNN from scratch" in text and "Every row is evalkit's" in text
    # the ground truth resampled, and the KID interval holding 0 counted from the numbers
    assert "The ground-truth rows of FID and KID compare it with as many rooms of the data set's training" in text
    assert "the KID interval of 1 of 2 sources holds 0" in text  # gen-a: 0.00123 ± 0.002
    assert "scene classification accuracy interval of 1 of 2 sources holds 50 %" in text  # gen-b


def test_without_a_resampled_ground_truth_the_text_says_halves(tmp_path, drawn):
    section, _ = _section(_run(tmp_path, _fid_family(), resampled=False))
    assert "The ground-truth rows of FID and KID compare it with two halves of its floor plans" in _text(section)
    assert drawn["distribution"]["yticks"][0] == "ground truth, half vs half"


def test_atiss_rows_get_a_second_table_and_a_legend(tmp_path, drawn):
    section, headline = _section(_run(tmp_path, _fid_family() + _sca() + _atiss()))
    titles = [t["title"] for t in section["tables"]]
    assert titles == ["evalkit: value [interval] (n)", "ATISS protocol: mean ± sd (n)"]
    evalkit, atiss = section["tables"]
    assert "FID: mean ± sd over 10 runs" in atiss["note"] and "FID: 80% bootstrap over floor plans" in evalkit["note"]
    assert "150 ± 6 (40)" in atiss["html"] and "12.30 ± 2.00 (40)" in atiss["html"] and "±" not in evalkit["html"]
    assert "0.810 ± 0.030 (24)" in atiss["html"] and GROUND_TRUTH not in atiss["html"]
    raw = pd.read_csv(tmp_path / "run" / "report" / "tables" / atiss["file"]).set_index("source")
    assert atiss["file"] == "metrics_by_source_atiss.csv" and raw.loc["gen-a", "kid"] == pytest.approx(0.0123)
    for name in ("distribution", "sca"):
        legend = drawn[name]["legend"]
        assert "ATISS protocol: mean ± sd over 10 runs" in legend, legend
        assert any(t.startswith("evalkit") for t in legend)
    assert "evalkit: 80 % interval" in drawn["sca"]["legend"]
    assert "under the ATISS protocol (mean ± sd over 10 runs)" in _text(section)
    # the headline keeps evalkit's rows only
    assert headline["metrics"]["fid"] == {GROUND_TRUTH: 41.5, "gen-a": 12345.6, "gen-b": 98.7}
    assert headline["metrics"]["sca"] == {"gen-a": 0.71, "gen-b": 0.52}


def test_the_charts_are_legible_at_seven_inches(tmp_path, drawn, plugin):
    rows = _fid_family() + _sca() + _atiss() + _plausibility()
    rows.append(_row("gen-c", "fid", float("nan"), float("nan"), float("nan"), 3, method="clean-fid clean"))
    for m in ("access_reachable", "valid_navigable", "reachable", "opening_clearance", "out_of_bounds", "mine"):
        rows += [{**r, "metric": m} for r in _plausibility()]
    _section(_run(tmp_path, rows))
    assert set(drawn) == {"distribution", "sca", "plausibility"}
    assert len(drawn["plausibility"]["titles"]) == 7
    for name, d in drawn.items():
        assert d["width"] <= figures.PRINT_WIDTH + 1e-9, name
        small = [(t.get_text(), t.get_fontsize()) for t in d["texts"] if t.get_fontsize() < 8]
        assert not small, (name, small)
        lefts = sorted({round(ax.get_position().x0, 3) for ax in d["axes"]})
        assert len(lefts) <= figures.PANELS_A_ROW, name
        for boxes in d["ticks"]:  # no two tick labels of one axis overlap
            boxes = sorted(boxes, key=lambda b: b.x0)
            assert all(a.x1 <= b.x0 for a, b in zip(boxes, boxes[1:], strict=False)), name
    assert drawn["distribution"]["yticks"] == ["ground truth, resampled", "gen-a", "gen-b", "gen-c"]
    assert "no value (n=3)" in [t.get_text() for t in drawn["distribution"]["texts"]]
    assert drawn["sca"]["yticks"] == ["gen-a", "gen-b"]  # the ground truth has no sca row


def test_an_older_metrics_csv_without_protocol_method_and_interval_still_reads(tmp_path):
    old = ("source", "metric", "value", "ci_low", "ci_high", "n")
    run = _run(tmp_path, _fid_family() + _plausibility(), columns=old)
    metrics = tables.read_metrics(run)
    assert set(metrics["protocol"]) == {"evalkit"} and set(metrics["method"]) == {""}
    assert set(metrics["interval"]) == {""}
    section, headline = _section(run)
    assert [t["title"] for t in section["tables"]] == ["evalkit: value [interval] (n)"]
    assert "Methods:" not in _text(section) and headline["metrics"]["kid"]["gen-a"] == pytest.approx(0.00123)
    assert json.dumps(headline)  # plain numbers
