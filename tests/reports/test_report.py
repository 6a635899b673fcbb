"""The report: built from a small real run, opened in headless Chromium, numbers recomputed."""

from __future__ import annotations

import json
import math
import re
import shutil
from html import unescape
from pathlib import Path

import pandas as pd
import pytest
import torch

from evalkit.cli import main
from evalkit.run import RunFolder

CONFIG = """
[run]
name = "rep"
seed = 2
[data]
rooms = 8
train_rooms = 40
[generate]
variations = 3
[sources.random]
sampler = "random"
filter = false
[sources.retrieval]
sampler = "retrieval"
[pipeline]
render = false
[metrics]
inception = "NET"
sca_epochs = 2
sca_image_size = 32
[study]
sets = 4
workers = 4
pairs_per_hit = 4
"""


class PooledFeatures(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.adaptive_avg_pool2d(x, 8).reshape(len(x), -1).repeat(1, 11)[:, :2048]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> RunFolder:
    tmp = tmp_path_factory.mktemp("report")
    cfg = tmp / "rep.toml"
    net = tmp / "net.pt"  # a stand-in for the Inception network, which takes seconds an image on a CPU
    torch.jit.script(PooledFeatures()).save(str(net))
    cfg.write_text(CONFIG.replace("NET", str(net)))
    assert main(["pipeline", str(cfg), "--out", str(tmp / "run")]) == 0
    return RunFolder(tmp / "run")


def test_pipeline_makes_every_stage_output(run):
    for p in (run.sets_csv, run.scores_csv, run.study_dir / "manifest.csv", run.results_dir / "realism.csv",
              run.report_dir / "index.html", run.report_dir / "headline.json"):
        assert p.exists(), p
    figs = sorted(p.name for p in (run.report_dir / "figures").iterdir())
    for name in ("ergo_study_sets", "paper_figure", "realism", "study_funnel", "geometry_by_source",
                 "category_frequencies",
                 "distribution", "sca", "plausibility"):
        assert f"{name}.png" in figs and f"{name}.pdf" in figs


def test_rerun_skips_up_to_date_stages(run, capsys):
    capsys.readouterr()
    assert main(["pipeline", str(Path(run.root).parent / "rep.toml"), "--out", str(run.root)]) == 0
    out = capsys.readouterr().out
    for stage in ("filter", "score", "metrics", "study build", "study simulate", "study analyze", "report"):
        assert f"{stage}: up to date" in out, out


def test_headline_numbers_equal_a_recomputation_from_the_csvs(run):
    head = json.loads((run.report_dir / "headline.json").read_text())
    scores = pd.read_csv(run.scores_csv)
    sets = pd.read_csv(run.sets_csv, keep_default_na=False)
    kept = sets.loc[sets["kept"] == 1, ["floor_plan_id", "variation"]]
    in_sets = scores.merge(kept, on=["floor_plan_id", "variation"])
    for source, value in head["mean_ergo_all_complete_layouts"].items():
        assert value == pytest.approx(scores.loc[scores["source"] == source, "ergo"].mean(), rel=1e-12)
    for source, value in head["mean_ergo_study_sets"].items():
        part = in_sets.loc[in_sets["source"] == source, "ergo"]
        assert head["scenes_study_sets"][source] == len(part) == len(kept)  # one layout per source per set
        assert value == pytest.approx(part.mean(), rel=1e-12)
    gt = in_sets.loc[in_sets["source"] == "ground-truth", "ergo"].mean()
    for source, value in head["ergo_vs_ground_truth_study_sets"].items():
        assert value == pytest.approx(in_sets.loc[in_sets["source"] == source, "ergo"].mean() / gt - 1, rel=1e-9)
    assert set(head["gave_up_all_layouts"].values()) == {0}  # these samplers never give up
    realism = pd.read_csv(run.results_dir / "realism.csv")
    assert head["realism"] == pytest.approx(dict(zip(realism["method"], realism["realism"], strict=True)))
    assert (head["sets_kept"], head["sets"]) == (int(sets["kept"].sum()), len(sets))
    for source, value in head["with_intersection"].items():
        assert value == pytest.approx((scores.loc[scores["source"] == source, "collisions"] > 0).mean())
    assert head["simulated"] is True
    # the 80 % interval in the table is mean ± z·sd/√n
    table = pd.read_csv(run.report_dir / "tables" / "ergo_all_layouts.csv").set_index("source")
    v = scores.loc[scores["source"] == "retrieval", "ergo"]
    half = 1.2815515655446004 * v.std(ddof=1) / math.sqrt(len(v))
    assert table.loc["retrieval", "ci80_high"] == pytest.approx(v.mean() + half, rel=1e-5)


def _n_said(text: str, label: str) -> str | None:
    """The n the metrics text gives a metric (by its label)."""
    every = re.search(r"Every metric has n = (\S+) for each generated source", text)
    if every:
        return every.group(1)
    said = re.search(r"Per generated source, n = ([^.]*)\.", text).group(1)
    for part in said.split("; "):
        n, _, labels = part.partition(" for ")
        if re.search(rf"(?:^|, | and ){re.escape(label)}(?=,| and |$)", labels):
            return n
    return None


def test_the_metrics_section_traces_every_number_to_metrics_csv(run):
    from reports import tables

    metrics = pd.read_csv(run.root / "metrics.csv", keep_default_na=False, na_values=[""])
    head = json.loads((run.report_dir / "headline.json").read_text())
    assert "metrics.csv" in head["sources"]
    ours = metrics[metrics["protocol"] == "evalkit"]
    for r in ours.itertuples():
        assert head["metrics"][r.metric][r.source] == pytest.approx(r.value, rel=1e-12, nan_ok=True)
    page = (run.report_dir / "index.html").read_text()
    assert "Distribution and plausibility" in page and "tables/metrics_by_source.csv" in page
    section = unescape(page[page.index('<section id="metrics">'):])
    section = section[:section.index("</section>")]
    # the CSV keeps metrics.csv's raw numbers; the page shows them in fixed notation under label and direction
    wide = pd.read_csv(run.report_dir / "tables" / "metrics_by_source.csv").set_index("source")
    fid = ours[(ours["metric"] == "fid") & (ours["source"] == "random")].iloc[0]
    assert wide.loc["random", "fid"] == pytest.approx(fid.value, rel=1e-5) and wide.loc["random", "fid_n"] == fid.n
    kid = ours[(ours["metric"] == "kid") & (ours["source"] == "random")].iloc[0]
    assert wide.loc["random", "kid"] == pytest.approx(kid.value, rel=1e-5)  # raw, not ×10³
    assert "<th>FID ↓</th>" in section and "<th>KID ×10³ ↓</th>" in section
    assert not re.search(r"\d[eE][+-]?\d", section)  # no e-notation in the text, captions or tables
    # the n the text gives each metric is that of the generated sources' rows
    text = section[section.index("<p>"):section.index("<figure>")]
    for m, part in ours[ours["source"] != "ground-truth"].groupby("metric"):
        lo, hi = int(part["n"].min()), int(part["n"].max())
        want = str(lo) if lo == hi else f"{lo}–{hi}"
        assert _n_said(text, tables.metric_info(m).label) == want, m
    assert "FID, FID excess and KID in clean-fid's clean mode" in text
    # the text says how many sources KID cannot tell from the ground truth at this n, counted here
    kid = ours[(ours["metric"] == "kid") & (ours["source"] != "ground-truth")]
    null = int(((kid["ci_low"] <= 0) & (kid["ci_high"] >= 0)).sum())
    said = f"KID interval of {null} of {len(kid)} sources holds 0"
    assert (said in page) == (null > 0)


@pytest.mark.slow
def test_report_opens_in_chromium_with_every_figure_and_table(run, tmp_path):
    if not shutil.which("chromium") and not Path("/usr/bin/chromium").exists():
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True,
                                    args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                                          "--disable-component-update", "--no-first-run"])
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        page.goto((run.report_dir / "index.html").resolve().as_uri())
        page.wait_for_load_state("load")
        js = "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth])"
        images = page.eval_on_selector_all("img", js)
        assert len(images) >= 6
        broken = [src for src, complete, width in images if not complete or width == 0]
        assert not broken, broken
        assert page.locator("table").count() >= 6
        for section in ("headline", "ergonomics", "realism", "geometry", "categories", "provenance"):
            assert page.locator(f"section#{section}").count() == 1
        assert page.locator("#simulated-banner").is_visible()
        page.screenshot(path=str(tmp_path / "report.png"), full_page=True)
        browser.close()
    assert (tmp_path / "report.png").stat().st_size > 10_000


def test_a_layout_that_gave_up_is_counted_never_averaged():
    from reports import tables

    scores = pd.DataFrame({"id": list("abcdef"), "source": ["ground-truth"] * 2 + ["gen"] * 4,
                           "floor_plan_id": ["r0", "r1", "r0", "r1", "r0", "r1"], "variation": [0, 0, 0, 0, 1, 1],
                           "ergo": [0.5, 0.7, 1.0, 0.0, 0.8, 0.9],
                           "gave_up": [False, False, False, True, False, False]})
    sets = pd.DataFrame({"floor_plan_id": ["r0", "r1", "r0", "r1"], "variation": [0, 0, 1, 1], "kept": [1, 1, 0, 1]})
    every = tables.ergo_by_source(scores).set_index("source")
    assert every.loc["gen", "mean_ergo"] == pytest.approx((1.0 + 0.8 + 0.9) / 3)  # the empty room's 0.0 left out
    assert (every.loc["gen", "layouts"], every.loc["gen", "gave_up"], every.loc["gen", "n"]) == (4, 1, 3)
    assert every.loc["gen", "gave_up_share"] == pytest.approx(0.25)
    study = tables.ergo_study_sets(scores, sets).set_index("source")
    # kept sets (r0, 0), (r1, 0), (r1, 1); gen's layout of (r1, 0) gave up, (r0, 1) is in no kept set
    assert study.loc["gen", "mean_ergo"] == pytest.approx((1.0 + 0.9) / 2)
    assert (study.loc["gen", "layouts"], study.loc["gen", "gave_up"]) == (3, 1)
    assert study.loc["ground-truth", "mean_ergo"] == pytest.approx(0.6)
    assert study.loc["gen", "vs_ground_truth"] == pytest.approx(0.95 / 0.6 - 1)


def _strict_json(text: str):
    def refuse(name):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_a_three_participant_study_is_reported_as_incomplete_without_intervals(run, tmp_path):
    """Three assignments of the design: the analysis and the report say how far the study got, the
    methods get no interval (too few participants), agreement says why it is not estimable, and
    summary.json is valid JSON (null, never NaN)."""
    small = RunFolder(tmp_path / "small")
    shutil.copytree(run.root, small.root)
    rows = (small.study_dir / "simulated_results.csv").read_text().splitlines()
    part = small.study_dir / "three.csv"
    part.write_text("\n".join(rows[:4]) + "\n")  # the header and three assignments
    shutil.rmtree(small.results_dir)
    assert main(["study", "analyze", "--manifest", str(small.study_dir / "manifest.csv"), "--results", str(part),
                 "--out", str(small.results_dir)]) == 0  # fmt: skip
    summary = _strict_json((small.results_dir / "summary.json").read_text())
    design = json.loads((small.study_dir / "design.json").read_text())
    n = summary["n"]
    assert n["assignments_done"] == 3 and n["assignments_designed"] == design["assignments"] and not n["complete"]
    assert n["participants"] <= 3
    for group in ("kept", "all"):
        assert summary["agreement"][group]["alpha_interval"] is None
        assert summary["agreement"][group]["reason"]
    realism = pd.read_csv(small.results_dir / "realism.csv")
    assert realism["ci_low"].isna().all() and realism["p_value"].isna().all()
    assert realism["note"].str.startswith("too few participants").all()
    assert all(c["pairs_designed"] >= c["pairs_answered"] for c in summary["coverage"])
    assert main(["report", str(small.root)]) == 0
    html = (small.report_dir / "index.html").read_text()
    assert f"incomplete study: 3 of {design['assignments']} assignments" in html
    assert "assignments done" in html and "too few participants" in html
    _strict_json((small.report_dir / "headline.json").read_text())
