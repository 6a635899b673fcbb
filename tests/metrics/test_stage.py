"""``evalkit metrics RUN`` on a small run folder made here, with a stand-in for the Inception
network (the real one runs at a few images a second on a CPU; tests/metrics/test_inception.py
checks that one loads and runs)."""

from __future__ import annotations

import math

import pandas as pd
import pytest
import torch

from evalkit.cli import main
from evalkit.datasets import synthetic
from evalkit.layout import write_layouts
from evalkit.metrics.base import defaults
from evalkit.run import RunFolder, layout_id


class MeanFeatures(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.nn.functional.adaptive_avg_pool2d(x, 8).reshape(len(x), -1)  # (B, 192)
        return pooled.repeat(1, 11)[:, :2048]


def make_run(root, net_path, rooms: int = 10, variations: int = 3, extra: str = "") -> RunFolder:
    run = RunFolder(root)
    gt = synthetic.generate("bedroom", rooms, split="val", seed=5)
    other = synthetic.generate("bedroom", rooms * variations, split="train", seed=9)
    for i, lay in enumerate(gt):
        fp = lay.id
        copies = [lay.with_objects(lay.objects, id=layout_id(fp, "ground-truth", v),
                                   meta={"source": "ground-truth", "floor_plan_id": fp, "variation": v})
                  for v in range(variations)]  # fmt: skip
        write_layouts(run.layouts_path("ground-truth", fp), copies)
        mine = [other[i * variations + v] for v in range(variations)]
        mine = [x.with_objects(x.objects, id=layout_id(fp, "other", v),
                               meta={"source": "other", "floor_plan_id": fp, "variation": v})
                for v, x in enumerate(mine)]  # fmt: skip
        write_layouts(run.layouts_path("other", fp), mine)
    run.config_path.write_text(f"""[run]
name = "m"
seed = 1
[metrics]
inception = "{net_path}"
sca_epochs = 2
sca_image_size = 32
bootstrap = 20
kid_subsets = 10
{extra}""")
    return run


@pytest.fixture
def net(tmp_path):
    path = tmp_path / "net.pt"
    torch.jit.script(MeanFeatures()).save(str(path))
    return path


def test_every_metric_for_every_source_with_intervals_and_a_resume(tmp_path, net, capsys):
    run = make_run(tmp_path / "run", net)
    assert main(["metrics", str(run.root)]) == 0
    table = pd.read_csv(run.root / "metrics.csv")
    assert list(table.columns) == ["source", "metric", "value", "ci_low", "ci_high", "n", "protocol", "method",
                                   "interval"]  # fmt: skip
    assert set(table["protocol"]) == {"evalkit"} and table["interval"].notna().all()
    fid_family = table[table["metric"].isin(["fid", "fid_excess", "kid"])]
    assert set(fid_family["method"]) == {"clean-fid clean"}  # the field's mode, by default
    assert set(table.loc[table["metric"] == "sca", "method"]) == {"small CNN from scratch"}
    for metric in defaults():
        sources = set(table.loc[table["metric"] == metric, "source"])
        assert sources == ({"other"} if metric == "sca" else {"ground-truth", "other"}), metric
    for r in table.itertuples():
        assert not math.isnan(r.value) and r.n > 0, r
        assert r.ci_low <= r.value + 1e-12 and r.value <= r.ci_high + 1e-12, r
    gt_rows = table[table["source"] == "ground-truth"].set_index("metric")
    assert gt_rows.loc["navigability", "n"] == 10  # the ground truth counts once per floor plan
    other = table[table["source"] == "other"].set_index("metric")
    assert other.loc["navigability", "n"] == 30 and other.loc["fid", "n"] == 30
    geo = pd.read_csv(run.root / "metrics" / "geometry.csv")
    assert len(geo) == 40 and geo.loc[geo["source"] == "other", "navigability"].mean() == pytest.approx(
        other.loc["navigability", "value"])
    pngs = sorted((run.root / "metrics" / "topdown").rglob("*.png"))
    assert len(pngs) == 40
    capsys.readouterr()
    # a rerun draws no new image, computes no feature and trains no classifier
    stamp = {p: p.stat().st_mtime_ns for p in (run.root / "metrics").rglob("*") if p.is_file()}
    assert main(["metrics", str(run.root)]) == 0
    out = capsys.readouterr().out
    assert "(0 new images, 0 embedded)" in out and "images to embed" not in out and "sca other" not in out
    for p in (run.root / "metrics" / "sca").glob("*.json"):
        assert p.stat().st_mtime_ns == stamp[p]
    assert pd.read_csv(run.root / "metrics.csv").equals(table)


def test_the_legacy_mode_has_features_of_its_own_and_says_so(tmp_path, net):
    run = make_run(tmp_path / "run", net, extra='metrics = ["fid", "kid"]\n')
    assert main(["metrics", str(run.root), "--quiet"]) == 0
    clean = pd.read_csv(run.root / "metrics.csv")
    run.config_path.write_text(run.config_path.read_text() + 'fid_mode = "legacy_tensorflow"\n')
    assert main(["metrics", str(run.root), "--quiet"]) == 0
    legacy = pd.read_csv(run.root / "metrics.csv")
    assert set(legacy["method"]) == {"clean-fid legacy_tensorflow"}
    assert not legacy["value"].equals(clean["value"])  # other features, not the clean ones reused
    assert len(list((run.root / "metrics" / "features").iterdir())) == 2  # one cache per mode


def test_the_atiss_protocol_adds_its_runs_beside_the_intervals(tmp_path, net):
    extra = 'metrics = ["fid", "kid", "sca", "ckl"]\nprotocol = "atiss"\natiss_runs = 3\nwindow = 3.1\n'
    run = make_run(tmp_path / "run", net, extra=extra)
    assert main(["metrics", str(run.root), "--quiet"]) == 0
    table = pd.read_csv(run.root / "metrics.csv")
    atiss = table[table["protocol"] == "atiss"]
    assert set(atiss["metric"]) == {"fid", "kid", "sca"} and set(atiss["source"]) == {"other"}
    assert set(atiss["interval"]) == {"mean ± sd over 3 runs"}
    for r in atiss.itertuples():  # mean ± one sd
        assert r.value - r.ci_low == pytest.approx(r.ci_high - r.value, rel=1e-4, abs=1e-6)  # CSV: 6 digits
    evalkit = table[table["protocol"] == "evalkit"]
    assert {"fid", "kid", "sca", "ckl"} <= set(evalkit["metric"])
    # the fixed-window images are their own: 10 real rooms and the source's 30 at ±3.1 m
    window = sorted((run.root / "metrics" / "topdown-window-3.1").rglob("*.png"))
    assert len(window) == 40


def test_subsets_and_a_chosen_metric(tmp_path, net):
    run = make_run(tmp_path / "run", net, extra='metrics = ["fid", "out_of_bounds"]\nimage_layouts = 10\n')
    assert main(["metrics", str(run.root), "--quiet"]) == 0
    table = pd.read_csv(run.root / "metrics.csv")
    assert set(table["metric"]) == {"fid", "out_of_bounds"}
    assert table.set_index(["source", "metric"]).loc[("other", "fid"), "n"] == 10


def test_bad_config_and_missing_network_are_one_line_errors(tmp_path, net, capsys):
    run = make_run(tmp_path / "run", net, extra='metrics = ["fid", "speed"]\n')
    assert main(["metrics", str(run.root)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "config.toml:" in err and "metrics.metrics" in err and "speed" in err
    assert not (run.root / "metrics.csv").exists()
    run = make_run(tmp_path / "run2", tmp_path / "absent.pt")
    assert main(["metrics", str(run.root)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "absent.pt" in err
