"""One set of worker processes for a whole pipeline run, and every source's work in one queue."""

from __future__ import annotations

import itertools
import json
import os

import pytest

from evalkit import executor as ex_mod
from evalkit import stages
from evalkit.config import load_config
from evalkit.executor import Executor, executor, shared, worker_state


def _pid_and_count(_item) -> tuple[int, int]:
    """This process's id, and how many items it ran since its worker_state began."""
    return os.getpid(), next(worker_state("test_executor.count", itertools.count))


@pytest.mark.slow
def test_stages_inside_shared_reuse_its_workers_and_their_state():
    with shared(2) as pool:
        with executor(2) as first:
            a = first.map(_pid_and_count, range(6))
        with executor(2) as second:  # the next stage: the same processes, their state kept
            b = second.map(_pid_and_count, range(6))
        with executor(1) as other:  # another count of workers is not the shared executor
            assert other is not pool and other.kind == "inline"
        assert first is second is pool and pool._pool is not None  # left open between stages
    assert pool._pool is None  # closed with the block
    pids = {p for p, _ in a}
    assert {p for p, _ in b} <= pids and os.getpid() not in pids
    counts = {}
    for p, n in a + b:
        counts.setdefault(p, []).append(n)
    assert all(ns == list(range(len(ns))) for ns in counts.values())  # no worker started afresh
    with executor(2) as fresh:  # outside shared: a new executor, closed when its block ends
        assert fresh is not pool
    assert fresh._pool is None


def test_executor_outside_shared_is_closed_after_its_block():
    with executor(1) as ex:
        assert ex.map(abs, [-1, 2]) == [1, 2]
    assert ex._pool is None and not ex_mod._SHARED


CONFIG = """
[run]
name = "q"
seed = 4

[data]
kind = "synthetic"
rooms = 5
train_rooms = 20

[generate]
variations = 2
batch = 2

[sources.random]
sampler = "random"

[sources.retrieval]
sampler = "retrieval"
"""


class Recording(Executor):
    def __init__(self):
        super().__init__(1)
        self.calls = []

    def imap(self, fn, items, **kw):
        items = list(items)
        self.calls.append(items)
        return super().imap(fn, items, **kw)


def test_generate_queues_every_sources_work_at_once_and_logs_each_source(tmp_path):
    path = tmp_path / "q.toml"
    path.write_text(CONFIG)
    cfg = load_config(path, folder=tmp_path / "run")
    rec = Recording()
    run = stages._generate(cfg, rec, progress=False)
    assert len(rec.calls) == 1  # one queue, not one per source
    jobs = rec.calls[0]
    assert [j.source for j in jobs] == ["ground-truth"] * 3 + ["random"] * 3 + ["retrieval"] * 3
    log = [json.loads(line) for line in (run.root / "logs" / "generate.jsonl").read_text().splitlines()]
    assert sorted((e["source"], e["layouts"]) for e in log) == [("ground-truth", 10), ("random", 10),
                                                                 ("retrieval", 10)]  # fmt: skip
    assert all(e["seconds"] >= 0 and e["executor"] == "inline" for e in log)
    # a rerun finds every file written and queues nothing, logging nothing
    (run.layouts_path("random", "bedroom-val-0002")).unlink()
    rec2 = Recording()
    stages._generate(cfg, rec2, progress=False)
    assert [[(j.source, [c.id for c in j.conditions]) for j in jobs] for jobs in rec2.calls] == \
        [[("random", ["bedroom-val-0002"])]]  # fmt: skip


@pytest.mark.slow
def test_a_pipeline_run_starts_its_workers_once(tmp_path, monkeypatch):
    from evalkit.pipeline import run_pipeline

    made = []
    real = ex_mod.ProcessPoolExecutor

    class Counted(real):
        def __init__(self, *a, **k):
            made.append(self)
            super().__init__(*a, **k)

    monkeypatch.setattr(ex_mod, "ProcessPoolExecutor", Counted)
    path = tmp_path / "p.toml"
    path.write_text(CONFIG + '\n[pipeline]\nrender = false\nmetrics = false\nstudy = "none"\n')
    run = run_pipeline(path, folder=tmp_path / "run", workers=2)
    assert run.scores_csv.exists() and run.sets_csv.exists()
    assert len(made) == 1  # generate and score ran on the same two processes
    # the same files as a run of each stage on its own, one process
    solo = stages.generate(path, folder=tmp_path / "solo", workers=1, progress=False)
    for p in sorted(run.layouts_dir.rglob("*.jsonl")):
        assert p.read_bytes() == (solo.layouts_dir / p.relative_to(run.layouts_dir)).read_bytes()
