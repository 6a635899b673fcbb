"""The generate, filter and score stages on a run folder: resumable, reproducible, parallel."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from evalkit import stages
from evalkit.cli import main
from evalkit.layout import read_layouts

FIXTURES = Path(__file__).parent / "fixtures"

CONFIG = """
[run]
name = "t"
seed = 11

[data]
kind = "synthetic"
rooms = {rooms}
train_rooms = 30

[generate]
variations = {variations}
batch = {batch}

[sources.random]
sampler = "random"

[sources.retrieval]
sampler = "retrieval"
{extra}
"""


def write_config(tmp_path, rooms=6, variations=3, batch=2, extra="", name="run.toml"):
    path = tmp_path / name
    path.write_text(CONFIG.format(rooms=rooms, variations=variations, batch=batch, extra=extra))
    return path


def tree(root: Path) -> dict[str, bytes]:
    """Every output file (the logs of timings aside) with its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.parts[len(root.parts)] != "logs"}


def test_generate_writes_one_file_per_source_and_floor_plan(tmp_path):
    run = stages.generate(write_config(tmp_path), folder=tmp_path / "run", progress=False)
    assert run.sources() == ["ground-truth", "random", "retrieval"]
    for source in run.sources():
        files = sorted((run.layouts_dir / source).glob("*.jsonl"))
        assert len(files) == 6
        lays = read_layouts(files[0])
        assert [lay.meta["variation"] for lay in lays] == [0, 1, 2]
        assert all(lay.meta["source"] == source for lay in lays)
    gt = read_layouts(run.layouts_path("ground-truth", "bedroom-val-0000"))
    rnd = read_layouts(run.layouts_path("random", "bedroom-val-0000"))
    assert all(r.objects[: len(gt[0].openings)] == gt[0].openings for r in rnd)
    m = stages.read_manifest(run)
    assert m["seed"] == 11 and m["generate"]["complete"] and set(m["versions"]) >= {"evalkit", "torch"}
    assert m["data"]["hash"] and set(m["generate"]["sources"]) == {"ground-truth", "random", "retrieval"}
    assert (run.root / "config.toml").read_text() == (tmp_path / "run.toml").read_text()


def test_rerun_leaves_finished_files_untouched_and_changed_sources_are_redone(tmp_path):
    cfg = write_config(tmp_path)
    run = stages.generate(cfg, folder=tmp_path / "run", progress=False)
    f = run.layouts_path("random", "bedroom-val-0001")
    before = f.stat().st_mtime_ns
    stages.generate(cfg, folder=tmp_path / "run", progress=False)
    assert f.stat().st_mtime_ns == before
    cfg2 = write_config(tmp_path, extra='seed = 3\n'.replace("seed", "[sources.random2]\nsampler = \"random\"\nseed"))
    stages.generate(cfg2, folder=tmp_path / "run", progress=False)
    assert f.stat().st_mtime_ns == before and run.layouts_path("random2", "bedroom-val-0001").exists()


@pytest.mark.slow
def test_workers_do_not_change_the_bytes(tmp_path):
    cfg = write_config(tmp_path, rooms=8, batch=1)
    a = stages.generate(cfg, folder=tmp_path / "one", workers=1, progress=False)
    b = stages.generate(cfg, folder=tmp_path / "two", workers=2, progress=False)
    ta, tb = tree(a.root), tree(b.root)
    ta.pop("manifest.json"), tb.pop("manifest.json")
    assert ta == tb and len(ta) == 1 + 3 * 8


@pytest.mark.slow
def test_sigkill_mid_run_then_rerun_gives_the_uninterrupted_bytes(tmp_path):
    extra = '[sources.slow]\nsampler = "slow_sampler:SlowRandomSampler"\ndelay = 0.15\n'
    cfg = write_config(tmp_path, rooms=12, variations=4, batch=1, extra=extra)
    env = dict(os.environ, PYTHONPATH=f"{FIXTURES}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    cmd = [sys.executable, "-m", "evalkit", "generate", str(cfg), "--out", str(tmp_path / "killed")]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    slow_dir = tmp_path / "killed" / "layouts" / "slow"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(slow_dir.glob("*.jsonl"))) < 4:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(slow_dir.glob("*.jsonl")))
    assert 4 <= done < 12, "the kill should land mid-run"
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    full = [sys.executable, "-m", "evalkit", "generate", str(cfg), "--out", str(tmp_path / "full")]
    assert subprocess.run(full, env=env, capture_output=True).returncode == 0
    killed, clean = tree(tmp_path / "killed"), tree(tmp_path / "full")
    assert not [k for k in killed if k.endswith(".tmp") or "/." in k]
    assert killed == clean


@pytest.mark.slow
def test_dask_cluster_gives_the_same_files(tmp_path):
    distributed = pytest.importorskip("distributed")
    cfg = write_config(tmp_path, rooms=4, batch=1)
    local = stages.generate(cfg, folder=tmp_path / "local", progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        dask_run = stages.generate(cfg, folder=tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    ta, tb = tree(local.root), tree(dask_run.root)
    ta.pop("manifest.json"), tb.pop("manifest.json")
    assert ta == tb
    log = (dask_run.root / "logs" / "generate.jsonl").read_text()
    assert '"executor": "dask"' in log


@pytest.mark.parametrize(
    "text,expected",
    [
        ('[sources.x]\nsampler = "atis"\n', "unknown sampler 'atis' (did you mean 'atiss'?); known samplers: "),
        ('[sources.x]\nsampler = "atiss"\nconfig = "c.yaml"\nweights = "w.pt"\nstats = "s.txt"\n',
         "ATISS config file not found"),
        ('[sources.x]\nsampler = "retrieval"\nbogus = 1\n', "has no option 'bogus'"),
    ],
)
def test_bad_sources_fail_before_any_work(tmp_path, capsys, text, expected):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[data]\nrooms = 3\ntrain_rooms = 5\n' + text)
    assert main(["generate", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0] and "sources.x" in err[0]
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "text,where",
    [
        ('[generate]\nvariations = "20"\n[sources.r]\nsampler = "random"\n',
         "bad.toml:2: generate.variations: must be int"),
        ('[data]\nkind = "synthetic"\nrooms = 0\n[sources.r]\nsampler = "random"\n',
         "bad.toml:3: data.rooms: must be within 1..100000, got 0"),
        ('[data]\nkind = "csv"\n[sources.r]\nsampler = "random"\n', "bad.toml:2: data.kind: must be one of"),
        ('[sources.r]\nseed = 1\n', "bad.toml:1: sources.r: missing key 'sampler'"),
        ('[run\nname = 1\n', "bad.toml: Expected ']'"),
        ("", "sources: needs at least one"),
    ],
)
def test_bad_config_names_file_line_and_key(tmp_path, capsys, text, where):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert main(["generate", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert where in err and len(err.splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_filter_and_score_a_run(tmp_path, capsys):
    run = stages.generate(write_config(tmp_path, rooms=10, variations=2), folder=tmp_path / "run", progress=False)
    assert main(["filter", str(run.root)]) == 0
    out = capsys.readouterr().out
    assert "with intersection" in out and "sets kept:" in out
    sets = pd.read_csv(run.sets_csv, keep_default_na=False)
    assert list(sets.columns) == ["set_id", "floor_plan_id", "variation", "kept", "reason", "source", "pair"]
    assert len(sets) == 20 and set(sets["reason"]) <= {"", "intersection", "missing"}
    bad = sets[sets["kept"] == 0]
    assert len(bad) and (bad["reason"] == "intersection").all() and bad["pair"].str.contains(r" x .*%").all()
    assert ((sets["kept"] == 1) == (sets["reason"] == "")).all()
    # the ground truth is the same layout in every variation, so its verdict holds for all of them
    gt_bad = set(sets[sets["source"] == "ground-truth"]["floor_plan_id"])
    assert all((sets[sets["floor_plan_id"] == fp]["kept"] == 0).all() for fp in gt_bad)
    # cross-check the verdicts against the intersection rule applied one layout at a time
    from evalkit import collisions
    from evalkit.layout import to_batch

    for row in sets.itertuples():
        lays = [read_layouts(run.layouts_path(s, row.floor_plan_id))[row.variation] for s in run.sources()]
        any_bad = any(collisions.check(to_batch([lay])).count.item() for lay in lays)
        assert bool(row.kept) == (not any_bad)

    assert main(["score", str(run.root)]) == 0
    scores = pd.read_csv(run.scores_csv)
    assert list(scores.columns[:4]) == ["id", "source", "floor_plan_id", "variation"]
    assert len(scores) == 3 * 10 * 2 and set(scores["source"]) == {"ground-truth", "random", "retrieval"}
    m = stages.read_manifest(run)
    assert m["filter"]["sets"] == 20 and m["score"]["layouts"] == 60


def _small_run(tmp_path, variations: int, sources: str):
    """A generated run of 8 synthetic floor plans with the given ``[sources.*]`` sections."""
    cfg = tmp_path / "small.toml"
    cfg.write_text(f"[data]\nrooms = 8\ntrain_rooms = 20\n[generate]\nvariations = {variations}\n{sources}")
    return stages.generate(cfg, folder=tmp_path / "run", progress=False)


def test_a_layout_its_generator_gave_up_on_discards_its_set(tmp_path):
    import dataclasses

    from evalkit.layout import write_layouts

    run = _small_run(tmp_path, 2, '[sources.retrieval]\nsampler = "retrieval"\n')
    before = stages.filter_sets(run.root, progress=False)
    kept = before[before["kept"] == 1]
    assert len(kept)
    fp, v = kept.iloc[0]["floor_plan_id"], int(kept.iloc[0]["variation"])
    path = run.layouts_path("retrieval", fp)
    lays = read_layouts(path)
    lays[v] = dataclasses.replace(lays[v], meta={**lays[v].meta, "gave_up": True})
    write_layouts(path, lays)
    after = stages.filter_sets(run.root, progress=False)
    row = after[(after["floor_plan_id"] == fp) & (after["variation"] == v)].iloc[0]
    assert (row["kept"], row["reason"], row["source"]) == (0, "gave-up", "retrieval")
    assert after["kept"].sum() == before["kept"].sum() - 1


def test_filter_before_generate_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["filter", str(tmp_path / "empty")]) == 2
    assert "generate stage has not finished" in capsys.readouterr().err


def test_sources_marked_filter_false_do_not_discard_sets(tmp_path):
    run = _small_run(tmp_path, 3, '[sources.random]\nsampler = "random"\nfilter = false\n')
    sets = stages.filter_sets(run.root, progress=False)
    assert "random" not in set(sets["source"])
    m = stages.read_manifest(run)
    assert m["generate"]["not_in_sets"] == ["random"] and m["filter"]["intersection_share"]["random"] > 0


MINE = '[sources.mine]\nsampler = "contract_samplers:{cls}"\n{options}'


def test_generate_names_every_layout_and_keeps_the_samplers_own_meta(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(FIXTURES))
    own = 'meta = {attempts = 3, source = "plain", floor_plan_id = "x", variation = 9, seed = 5}\n'
    run = _small_run(tmp_path, 2, MINE.format(cls="Plain", options=own))
    lays = read_layouts(run.layouts_path("mine", "bedroom-val-0003"))
    assert [lay.id for lay in lays] == ["bedroom-val-0003/mine/00", "bedroom-val-0003/mine/01"]
    assert lays[1].meta == {"source": "mine", "floor_plan_id": "bedroom-val-0003", "variation": 1, "seed": 0,
                            "attempts": 3}  # fmt: skip
    gt = read_layouts(run.layouts_path("ground-truth", "bedroom-val-0003"))[0]
    assert gt.meta["seed"] == 0 and gt.meta["dataset_id"] == "bedroom-val-0003" and "dataset_seed" in gt.meta


@pytest.mark.parametrize(
    "cls,options,variation,expected",
    [
        ("Plain", 'room_type = "livingroom"\n', 0, "room_type is 'livingroom', the condition's is 'bedroom'"),
        ("Plain", 'category = "sofa_bed"\n', 0, "].category: unknown category 'sofa_bed'"),
        ("ReturnsNaN", "", 0, "].d is nan, not a finite number"),
        ("Plain", "same_id = true\n", 1, "id 'same' is variation 0's too"),
        ("MovesWindow", "", 0, "the condition's window at ("),
    ],
)
def test_generate_refuses_a_bad_layout_naming_source_floor_plan_and_variation(tmp_path, monkeypatch, capsys, cls,
                                                                              options, variation, expected):
    monkeypatch.syspath_prepend(str(FIXTURES))
    cfg = tmp_path / "bad.toml"
    sources = MINE.format(cls=cls, options=options)
    cfg.write_text(f"[data]\nrooms = 2\ntrain_rooms = 5\n[generate]\nvariations = 2\n{sources}")
    assert main(["generate", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("generate ")]  # progress
    assert len(err) == 1 and expected in err[0]
    where = f"source 'mine' (sampler 'contract_samplers:{cls}'), floor plan 'bedroom-val-0000', variation {variation}"
    assert err[0].startswith(f"evalkit: error: {where}: ")
    assert not (tmp_path / "run" / "layouts" / "mine").exists()


@pytest.fixture
def scored_run(tmp_path):
    run = _small_run(tmp_path, 2, '[sources.random]\nsampler = "random"\n')
    stages.filter_sets(run.root, progress=False)
    stages.score_run(run.root, progress=False)
    return run


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_a_malformed_run_folder_is_one_line_naming_file_and_field(scored_run, capsys):
    import json

    run = scored_run
    scores = run.scores_csv.read_text().splitlines()
    good = "\n".join(scores) + "\n"
    # what the stage used to write for a sampler that left meta empty: no source, no floor plan
    cells = scores[2].split(",")
    cells[1] = cells[2] = ""
    run.scores_csv.write_text("\n".join(scores[:2] + [",".join(cells)] + scores[3:]) + "\n")
    assert main(["report", str(run.root)]) == 2
    assert f"{run.scores_csv}:3: source: empty (written by `evalkit score RUN`)" in _one_line(capsys)
    col = scores[0].split(",").index("collisions")
    cells = scores[1].split(",")
    cells[col] = "none"
    run.scores_csv.write_text("\n".join([scores[0], ",".join(cells), *scores[2:]]) + "\n")
    assert main(["report", str(run.root)]) == 2
    assert ": collisions: expected a whole number, got 'none'" in _one_line(capsys)
    run.scores_csv.write_text(good)
    sets = run.sets_csv.read_text()
    run.sets_csv.write_text(sets.replace(",1,,,\n", ",yes,,,\n", 1).replace(",0,intersection", ",yes,intersection", 1))
    assert main(["report", str(run.root)]) == 2
    assert f"{run.sets_csv}:" in (line := _one_line(capsys)) and ": kept: expected a whole number, got 'yes'" in line
    run.sets_csv.write_text(sets)
    # a layouts file whose identity is not the run's
    path = run.layouts_path("random", "bedroom-val-0002")
    lines = path.read_text().splitlines()
    rec = json.loads(lines[1])
    del rec["meta"]["source"]
    path.write_text("\n".join([lines[0], json.dumps(rec), *lines[2:]]) + "\n")
    assert main(["score", str(run.root)]) == 2
    assert f"{path}:2: meta.source: expected 'random' (the file's folder), got None" in _one_line(capsys)
    assert main(["filter", str(run.root)]) == 2
    assert f"{path}:2: meta.source:" in _one_line(capsys)
    rec["meta"].update(source="random", variation=0)
    path.write_text("\n".join([lines[0], json.dumps(rec), *lines[2:]]) + "\n")
    assert main(["score", str(run.root)]) == 2
    assert f"{path}:2: meta.variation: expected 1, got 0" in _one_line(capsys)


def test_report_readers_keep_labels_as_text_and_check_the_study_tables(tmp_path):
    from evalkit.errors import InputError
    from evalkit.run import RunFolder
    from reports import tables

    run = RunFolder(tmp_path)
    run.results_dir.mkdir()
    (run.results_dir / "realism.csv").write_text("method,realism,ci_low,ci_high\nNA,0.1,,\n1,-0.2,-0.3,0\n")
    study = tables.read_study(run)
    assert list(study["realism"]["method"]) == ["NA", "1"] and study["realism"]["realism"].tolist() == [0.1, -0.2]
    (run.results_dir / "realism.csv").write_text("method,ci_low\nx,0\n")
    with pytest.raises(InputError, match=r"realism.csv:1: missing columns realism, ci_high"):
        tables.read_study(run)


def test_work_items_are_the_fewest_of_at_most_batch_floor_plans_and_even():
    from evalkit.stages import even_chunks

    for n in range(0, 120):
        for most in (1, 2, 5, 24, 48):
            chunks = even_chunks(n, most)
            assert [a for a, _ in chunks[1:]] == [b for _, b in chunks[:-1]]  # contiguous
            assert (chunks[0][0], chunks[-1][1]) == (0, n) if n else chunks == []
            sizes = [b - a for a, b in chunks]
            assert len(chunks) == -(-n // most) and max(sizes, default=0) <= most
            assert max(sizes, default=0) - min(sizes, default=0) <= 1
    assert even_chunks(289, 48)[-1] == (247, 289)
