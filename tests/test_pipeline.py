"""The pipeline's stage beside the others: its process, its log, its failure and its stop."""

from __future__ import annotations

import time

import pytest

from evalkit.errors import EvalkitError
from evalkit.pipeline import Stage, _Beside, stages_for
from evalkit.run import RunFolder


def test_metrics_runs_beside_render_and_the_study_and_inline_when_the_report_is_next(tmp_path):
    run = RunFolder(tmp_path / "run")
    every = stages_for(tmp_path / "c.toml", run, {"render": True, "metrics": True, "study": "simulate"}, None)
    names = [s.name for s in every]
    assert names.index("generate") < names.index("metrics") < names.index("filter")  # it reads only the layouts
    assert names.index("metrics") < names.index("render") < names.index("report")
    assert [s.name for s in every if s.beside] == ["metrics"]
    alone = stages_for(tmp_path / "c.toml", run, {"render": False, "metrics": True, "study": "none"}, None)
    assert [s.name for s in alone] == ["generate", "metrics", "filter", "score", "report"]


def test_a_stage_beside_that_fails_stops_the_pipeline_with_its_log_line(tmp_path):
    run = RunFolder(tmp_path / "run")
    run.root.mkdir()
    stage = Stage("metrics", lambda r: ["metrics", str(r.root / "no-such-run")], lambda r: [], lambda r: [])
    b = _Beside("[4/9] metrics", stage, run)
    with pytest.raises(EvalkitError) as err:
        b.wait()
    text = str(err.value)
    assert "stage 'metrics' failed (exit status 2" in text and "no such run folder" in text
    assert str(run.root / "metrics" / "log.txt") in text


def test_a_stage_beside_is_stopped_when_the_pipeline_stops(tmp_path, monkeypatch):
    import sys

    run = RunFolder(tmp_path / "run")
    run.root.mkdir()
    sleep = [sys.executable, "-c", "import time; time.sleep(120)"]
    monkeypatch.setattr("evalkit.pipeline._command", lambda argv: sleep)
    b = _Beside("[4/9] metrics", Stage("metrics", lambda r: [], lambda r: [], lambda r: []), run)
    assert b.proc.poll() is None
    t0 = time.perf_counter()
    b.stop()
    assert b.proc.returncode is not None and time.perf_counter() - t0 < 10
