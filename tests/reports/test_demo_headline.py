"""The demo report's ergonomic headline, recomputed by hand from scores.csv, sets.csv and the layouts'
gave_up flags, equals headline.json and what the page prints. A smaller run of the demo's own
sources (the shipped demo models, retrieval, the random sentinel), the models without restarts so
that some layouts give up; it depends on the demo checkpoints' exact outputs only through needing at
least one of them."""

from __future__ import annotations

import json
import math
import re
from html import unescape
from pathlib import Path

import pandas as pd
import pytest

from evalkit.cli import main
from evalkit.generator import checkpoint as ck
from evalkit.layout import read_layouts
from evalkit.run import RunFolder

CONFIG = """
[run]
name = "demo-small"
seed = 0
[data]
kind = "synthetic"
room_type = "bedroom"
split = "val"
rooms = 8
train_rooms = 200
[generate]
variations = 8
batch = 8
[sources.layoutenhancer-full]
sampler = "layoutenhancer"
checkpoint = "demo-full"
max_restarts = 0  # no restarts, so that some layouts give up (with them, the demo models rarely do),
resample = "category"  # and the reference's replacements, which fail far more often
[sources.layoutenhancer-baseline]
sampler = "layoutenhancer"
checkpoint = "demo-baseline"
max_restarts = 0
resample = "category"
[sources.retrieval]
sampler = "retrieval"
[sources.random]
sampler = "random"
filter = false
[pipeline]
render = false
study = "simulate"
[study]
methods = ["layoutenhancer-full", "layoutenhancer-baseline", "retrieval"]
sets = 6
workers = 6
"""
Z80 = 1.2815515655446004


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> RunFolder:
    tmp = tmp_path_factory.mktemp("demo-headline")
    (tmp / "demo.toml").write_text(CONFIG)
    assert main(["pipeline", str(tmp / "demo.toml"), "--out", str(tmp / "run")]) == 0
    return RunFolder(tmp / "run")


def _by_hand(run: RunFolder):
    scores = pd.read_csv(run.scores_csv)
    sets = pd.read_csv(run.sets_csv, keep_default_na=False)
    gave = {lay.id: bool(lay.meta.get("gave_up")) for p in run.layouts_dir.rglob("*.jsonl") for lay in read_layouts(p)}
    scores["gave"] = scores["id"].map(gave)
    kept = {(r.floor_plan_id, int(r.variation)) for r in sets.itertuples() if r.kept == 1}
    in_sets = scores[[(f, int(v)) in kept for f, v in zip(scores["floor_plan_id"], scores["variation"], strict=True)]]
    out = {}
    for s, part in scores.groupby("source"):
        study = in_sets[(in_sets["source"] == s) & ~in_sets["gave"]]["ergo"].tolist()
        complete = part[~part["gave"]]["ergo"].tolist()
        m = sum(study) / len(study)
        sd = math.sqrt(sum((x - m) ** 2 for x in study) / (len(study) - 1))
        out[s] = {"study": m, "ci": (m - Z80 * sd / math.sqrt(len(study)), m + Z80 * sd / math.sqrt(len(study))),
                  "scenes": len(study), "complete": sum(complete) / len(complete), "gave_up": int(part["gave"].sum()),
                  "layouts": len(part), "gave_in_sets": int(in_sets[in_sets["source"] == s]["gave"].sum())}
    return out, len(kept)


@pytest.mark.slow
def test_the_demo_headline_equals_a_recomputation_by_hand(run):
    want, n_kept = _by_hand(run)
    assert sum(w["gave_up"] for w in want.values()) >= 1  # the rule is exercised: some layouts gave up
    head = json.loads((run.report_dir / "headline.json").read_text())
    for s, w in want.items():
        assert head["mean_ergo_study_sets"][s] == pytest.approx(w["study"], rel=1e-12)
        assert head["ergo_ci80_study_sets"][s] == pytest.approx(list(w["ci"]), rel=1e-9)
        assert head["scenes_study_sets"][s] == w["scenes"] == n_kept
        assert head["gave_up_study_sets"][s] == w["gave_in_sets"] == 0
        assert head["mean_ergo_all_complete_layouts"][s] == pytest.approx(w["complete"], rel=1e-12)
        assert head["gave_up_all_layouts"][s] == w["gave_up"]
        assert head["gave_up_share_all_layouts"][s] == pytest.approx(w["gave_up"] / w["layouts"])
    # what the page prints: one card per source with the study-set mean and the gave-up count
    page = unescape((run.report_dir / "index.html").read_text())
    found = re.findall(r"<span>mean ergo, study sets: ([^<]+)</span><b>([^<]+)</b><span>([^<]*)</span>", page)
    cards, notes = {m[0]: m[1] for m in found}, {m[0]: m[2] for m in found}
    assert set(cards) == set(want)
    for s, w in want.items():
        assert cards[s] == f"{w['study']:.3f}"
        assert f"{w['scenes']} scenes" in notes[s] and f"{w['gave_up']} of {w['layouts']} layouts gave up" in notes[s]


@pytest.mark.slow
def test_the_demo_report_shows_the_papers_figure_and_the_training_curves(run):
    figs = run.report_dir / "figures"
    assert (figs / "paper_figure.png").stat().st_size > 10_000 and (figs / "training.png").stat().st_size > 10_000
    hist = pd.read_csv(run.report_dir / "tables" / "training_histories.csv")
    assert set(hist["model"]) == {"demo-full", "demo-baseline"}  # the shipped histories, once per checkpoint
    shipped = pd.read_csv(Path(ck.DEMO_DIR) / "demo-full-history.csv")
    assert hist.loc[hist["model"] == "demo-full", "val_ergo"].tolist() == pytest.approx(shipped["val_ergo"].tolist())
    page = (run.report_dir / "index.html").read_text()
    assert 'id="paper-figure"' in page and 'id="training"' in page and "SIMULATED" in page
