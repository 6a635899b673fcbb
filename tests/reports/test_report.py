"""The report: built from a small real run, opened in headless Chromium, numbers recomputed."""

from __future__ import annotations

import json
import math
import shutil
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
    for name in ("ergo_by_source", "realism", "study_funnel", "geometry_by_source", "category_frequencies",
                 "fid_kid", "sca", "plausibility"):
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
    for source, value in head["mean_ergo"].items():
        assert value == pytest.approx(scores.loc[scores["source"] == source, "ergo"].mean(), rel=1e-12)
    gt = scores.loc[scores["source"] == "ground-truth", "ergo"].mean()
    for source, value in head["ergo_vs_ground_truth"].items():
        assert value == pytest.approx(scores.loc[scores["source"] == source, "ergo"].mean() / gt - 1, rel=1e-9)
    realism = pd.read_csv(run.results_dir / "realism.csv")
    assert head["realism"] == pytest.approx(dict(zip(realism["method"], realism["realism"], strict=True)))
    sets = pd.read_csv(run.sets_csv, keep_default_na=False)
    assert (head["sets_kept"], head["sets"]) == (int(sets["kept"].sum()), len(sets))
    for source, value in head["with_intersection"].items():
        assert value == pytest.approx((scores.loc[scores["source"] == source, "collisions"] > 0).mean())
    assert head["simulated"] is True
    # the 80 % interval in the table is mean ± z·sd/√n
    table = pd.read_csv(run.report_dir / "tables" / "ergo_by_source.csv").set_index("source")
    v = scores.loc[scores["source"] == "retrieval", "ergo"]
    half = 1.2815515655446004 * v.std(ddof=1) / math.sqrt(len(v))
    assert table.loc["retrieval", "ci80_high"] == pytest.approx(v.mean() + half, rel=1e-5)


def test_the_metrics_section_traces_every_number_to_metrics_csv(run):
    metrics = pd.read_csv(run.root / "metrics.csv")
    head = json.loads((run.report_dir / "headline.json").read_text())
    assert "metrics.csv" in head["sources"]
    for r in metrics.itertuples():
        assert head["metrics"][r.metric][r.source] == pytest.approx(r.value, rel=1e-12, nan_ok=True)
    page = (run.report_dir / "index.html").read_text()
    assert "Distribution and plausibility" in page and "tables/metrics_by_source.csv" in page
    wide = pd.read_csv(run.report_dir / "tables" / "metrics_by_source.csv").set_index("source")
    fid = metrics[(metrics["metric"] == "fid") & (metrics["source"] == "random")].iloc[0]
    assert wide.loc["random", "FID"].endswith(f"({fid.n})") and f"{fid.value:.3g}" in wide.loc["random", "FID"]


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
