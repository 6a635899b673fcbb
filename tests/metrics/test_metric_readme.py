"""The README's "Add a metric": its example, taken from the README itself, is a complete metric (the
interface check), is found through the entry-point group as a package would install it, takes its
option from the run's config, and reaches metrics.csv and the report."""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import pandas as pd
import pytest

from evalkit.cli import main
from evalkit.metrics import base

ROOT = Path(__file__).resolve().parents[2]

CONFIG = """
[run]
name = "plug"
seed = 2
[data]
rooms = 6
train_rooms = 30
[generate]
variations = 2
[sources.random]
sampler = "random"
filter = false
[pipeline]
render = false
study = "none"
"""


def _blocks() -> dict[str, str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("\n## Add a metric\n", 1)[1].split("\n## ", 1)[0]
    return {m.group(2): m.group(3) for m in re.finditer(r"```(\w+)\n# ([^\n]+)\n(.*?)```", section, re.S)}


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """The README's module, installed as a distribution declaring it in ``evalkit.metrics``."""
    blocks = _blocks()
    site = tmp_path / "site"
    site.mkdir()
    (site / "emptyrooms.py").write_text(blocks["emptyrooms.py"], encoding="utf-8")
    dist = site / "emptyrooms-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: emptyrooms\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[evalkit.metrics]\nempty_rooms = emptyrooms:EmptyRooms\n")
    monkeypatch.syspath_prepend(str(site))
    # the pipeline runs the metrics stage in a process of its own: it finds the package as installed too
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")])))
    yield blocks
    sys.modules.pop("emptyrooms", None)


def test_the_readme_metric_is_complete_and_found_by_its_entry_point(installed):
    assert "empty_rooms" in base.names()
    cls = base.resolve("empty_rooms")
    assert base.check_metric(cls) == []


def test_the_readme_metric_reaches_metrics_csv_and_the_report(installed, tmp_path, capsys):
    metrics = installed["metrics section of a run's config.toml"]
    metrics = metrics.replace('"fid", "kid", ', "")  # no Inception network here: the rest is the same
    cfg = tmp_path / "plug.toml"
    cfg.write_text(CONFIG + metrics, encoding="utf-8")
    assert main(["pipeline", str(cfg), "--out", str(tmp_path / "run")]) == 0
    table = pd.read_csv(tmp_path / "run" / "metrics.csv")
    rows = table[table["metric"] == "empty_rooms"]
    assert set(rows["source"]) == {"ground-truth", "random"}
    assert rows["value"].between(0, 1).all() and (rows["ci_low"] <= rows["value"]).all()
    html = (tmp_path / "run" / "report" / "index.html").read_text(encoding="utf-8")
    assert "empty rooms" in html
    # an option the metric does not declare is refused with its file and line, as any other key
    saved = tmp_path / "run" / "config.toml"
    saved.write_text(saved.read_text(encoding="utf-8").replace("empty_below", "empty_belw"), encoding="utf-8")
    capsys.readouterr()
    assert main(["metrics", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "metrics.empty_belw" in err and "did you mean 'empty_below'" in err, err


def test_a_metric_lacking_parts_is_named():
    class Half(base.Metric):
        name = "Half"
        better = "sideways"

    assert base.check_metric(Half) == [
        "name must be lower-case letters, digits and _, got 'Half'",
        "has no label",
        "better must be one of lower, higher, target, got 'sideways'",
        "does not implement compute(ctx)",
    ]
    assert base.check_metric(int) == ["is not a subclass of evalkit.metrics.base.Metric"]
