"""The bulk reader against the per-record reader: the same layouts and batches from valid files,
the same error line from bad ones (the hostile corpus, the validation cases of test_layout, and
randomly corrupted records); and scores.csv byte for byte as pandas writes it."""

from __future__ import annotations

import json
import math
import os
import random
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import L_SHAPE, room
from test_hostile import HOSTILE, LAYOUTS, LAYOUTS_OK
from test_layout import BASE, _bad

from benchmarks.ergonomics import table_by_records
from evalkit import layout_bulk, scoring
from evalkit.datasets import synthetic
from evalkit.errors import InputError
from evalkit.layout import FloorPlan, Layout, Object, read_layouts, to_batch, write_layouts
from evalkit.layout_bulk import LayoutColumns, read_columns, read_layouts_bulk, read_layouts_per_record


def _outcome(read, path):
    """What a reader makes of a file: its layouts with their meta, or its one-line error."""
    try:
        lays = read(path)
    except InputError as exc:
        return ("error", str(exc))
    return ("layouts", lays, [lay.meta for lay in lays])


def _same(path, *, bulk_taken: bool | None = None):
    slow = _outcome(read_layouts_per_record, path)
    assert _outcome(read_layouts_bulk, path) == slow
    cols = _outcome(lambda p: read_columns(p).layouts(), path)
    assert cols == slow
    if bulk_taken is not None:  # whether the bulk path itself (not its fallback) accepted the file
        try:
            layout_bulk._read_bulk(str(path))
            taken = True
        except layout_bulk._Doubt:
            taken = False
        assert taken == bulk_taken
    return slow


def _assert_batches_equal(a, b):
    for f in ("category", "boxes", "height", "mask", "vertices", "vertex_mask"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        assert torch.equal(x.nan_to_num(-7.0) if x.is_floating_point() else x,
                           y.nan_to_num(-7.0) if y.is_floating_point() else y), f  # fmt: skip
        if x.is_floating_point():
            assert torch.equal(x.isnan(), y.isnan()), f
    assert a.ids == b.ids and a.room_types == b.room_types and list(a.metas) == list(b.metas)


# ---------------------------------------------------------------------------------------------- valid files


@pytest.fixture(scope="module")
def synthetic_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("bulk") / "rooms.jsonl"
    lays = synthetic.generate("bedroom", 150, split="val", seed=3) + \
        synthetic.generate("livingroom", 50, split="train", seed=1)  # fmt: skip
    write_layouts(path, lays)
    return path


def test_synthetic_rooms_read_identically(synthetic_file):
    kind, lays, metas = _same(synthetic_file, bulk_taken=True)
    assert kind == "layouts" and len(lays) == 200 and all(metas)
    cols = read_columns(synthetic_file)
    for start, size in ((0, 64), (64, 64), (128, 100), (0, 200)):
        for dtype in (torch.float32, torch.float64):
            chunk = lays[start : start + size]
            _assert_batches_equal(cols.batch(start, start + size, dtype=dtype), to_batch(chunk, dtype=dtype))
    _assert_batches_equal(cols.batch(5, 9, max_objects=40), to_batch(lays[5:9], max_objects=40))
    _assert_batches_equal(LayoutColumns.from_layouts(lays).batch(0, 200), to_batch(lays))


def test_edge_cases_read_identically(tmp_path):
    cw = FloorPlan(((0, 0), (0, 5), (5, 5), (5, 0)))
    turn = [2 * math.pi * k / 40 for k in range(40)]
    big = FloorPlan(tuple((10 * math.cos(t), 10 * math.sin(t)) for t in turn))  # over 32 vertices: checked one by one
    lays = [
        room(Object("door", 3, 0, 0.9, 0.1, math.pi), Object("window", 0, 2, 1.2, 0.1, -math.pi / 2, h=1.1),
             Object("bed", 1, 1, 1.6, 2.0, 0.5, h=0.45), Object("wardrobe_cabinet", 0.3, 3, 1.0, 0.6, 0.0),
             plan=L_SHAPE, id="openings-and-furniture"),
        Layout("clockwise", "bedroom", cw, (Object("desk", 1, 1, 1, 0.5, -12.5), Object("chair", 1, 0.5, 0.5, 0.5)),
               {"source": "ground-truth", "gave_up": True, "fixed": [0, 1], "nested": {"a": [1, 2.5, None, "x"]}}),
        Layout("ünïcödé — 寝室 🛏", "спальня", big, (), {"name": "Zoë's \"room\"\\n", "big": 10**30}),
        Layout("limits", "bedroom", FloorPlan.rectangle(1999.9, 1999.9),
               (Object("sofa", 1000, -1000, 100, 1e-300, 4 * math.pi, h=100), Object("ottoman", -0.0, 0.0, 0.5, 0.5))),
    ]  # fmt: skip
    path = write_layouts(tmp_path / "edges.jsonl", lays)
    kind, got, metas = _same(path, bulk_taken=True)
    assert got == lays and metas == [lay.meta for lay in lays]
    _assert_batches_equal(read_columns(path).batch(), to_batch(got))
    # hand-written forms of the same numbers: integers, no h, h null, keys in another order, extra keys
    rec = {"objects": [{"theta": 0, "d": 2, "w": 1, "y": 1, "x": 1, "category": "bed", "h": None, "extra": [1]}],
           "id": "handwritten", "room_type": "bedroom", "schema": "evalkit.layout/1", "unknown": {"k": 1},
           "floor_plan": {"vertices": [[0, 0], [4, 0], [4, 4], [0, 4]], "note": "x"}}  # fmt: skip
    path = tmp_path / "hand.jsonl"
    second = json.dumps(rec | {"id": "2"}).encode()
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(rec).encode() + b"\r\n\n   \n" + second)
    kind, got, metas = _same(path, bulk_taken=True)
    assert [lay.objects[0] for lay in got] == [Object("bed", 1.0, 1.0, 1.0, 2.0, 0.0)] * 2 and metas == [{}, {}]


def test_take_reorders_whole_layouts(synthetic_file):
    cols = read_columns(synthetic_file)
    lays = cols.layouts()
    order = np.random.default_rng(0).permutation(len(lays))[: len(lays) - 3]
    assert cols.take(order).layouts() == [lays[i] for i in order]
    assert cols.object_counts().tolist() == [len(lay.objects) for lay in lays]
    assert cols.take(np.zeros(0, np.int64)).layouts() == []


def test_concat_is_the_layouts_one_after_another(synthetic_file, tmp_path):
    cols = read_columns(synthetic_file)
    lays = cols.layouts()
    parts = [cols.take(np.arange(a, b)) for a, b in ((0, 70), (70, 71), (71, 200))]
    both = LayoutColumns.concat(parts)
    assert both.layouts() == lays and both.metas == cols.metas
    _assert_batches_equal(both.batch(), cols.batch())
    for name in ("obj_start", "category", "boxes", "vert_start", "vertices", "raw_vertices"):
        assert np.array_equal(getattr(both, name), getattr(cols, name)), name
    assert np.array_equal(both.height, cols.height, equal_nan=True)
    assert LayoutColumns.concat(parts[:1]) is parts[0]


def test_floor_plans_checked_once_read_alike_in_every_file(tmp_path, monkeypatch):
    # a run's source files share their floor plans: each distinct plan is checked once per process
    monkeypatch.setattr(layout_bulk, "_PLANS", {})
    checks = []
    inner = layout_bulk._check_plans
    monkeypatch.setattr(layout_bulk, "_check_plans", lambda *a: checks.append(len(a[2])) or inner(*a))
    cw = FloorPlan(((0, 0), (0, 5), (5, 5), (5, 0)))  # clockwise in the file, counter-clockwise read
    plans = [cw, L_SHAPE, FloorPlan.rectangle(3.0, 4.0)]
    files = []
    for k in range(3):
        lays = [Layout(f"f{k}/{v}", "bedroom", plans[(k + v) % 3] if v < 4 else plans[k],
                       (Object("bed", 1, 1, 1.6, 2.0, 0.0),)) for v in range(20)]  # fmt: skip
        files.append(write_layouts(tmp_path / f"f{k}.jsonl", lays))
    for path in files + files:
        _same(path, bulk_taken=True)
    assert sum(checks) == 3  # three distinct plans, each checked once, however many files hold them
    bad = room(plan=FloorPlan(((0, 0), (2, 2), (0, 2), (2, 0))), id="bow-tie")  # crosses itself
    good = write_layouts(tmp_path / "mixed.jsonl", [bad, *read_layouts(files[0])[:2]])
    kind, message = _same(good, bulk_taken=False)
    assert kind == "error" and "floor_plan" in message


def test_read_layouts_is_the_bulk_path(synthetic_file, monkeypatch):
    calls = []
    monkeypatch.setattr(layout_bulk, "iter_layouts", lambda p: calls.append(p) or iter(()))
    assert len(read_layouts(synthetic_file)) == 200 and calls == []


# ---------------------------------------------------------------------------------------------- bad files


@pytest.mark.parametrize("name", sorted([*LAYOUTS, *LAYOUTS_OK]))
def test_hostile_corpus_gives_the_same_outcome(name):
    kind, *rest = _same(HOSTILE / "layouts" / name)
    assert kind == ("layouts" if name in LAYOUTS_OK else "error")


def test_missing_folder_and_overlong_line_give_the_same_error(tmp_path):
    _same(tmp_path / "nope.jsonl")
    _same(tmp_path)
    long = tmp_path / "long.jsonl"
    long.write_bytes(json.dumps(BASE).encode() + b"\n" + b" " * (16 * 2**20) + b"\n")
    assert _same(long)[1].endswith("long.jsonl:2: line longer than 16 MiB")


MUTATIONS = [
    lambda r: r["objects"][0].update(category="sofa_bed"),
    lambda r: r["objects"][0].update(category="room"),
    lambda r: r["objects"][0].update(w=-0.5),
    lambda r: r["objects"][0].update(x="1"),
    lambda r: r["objects"][0].pop("theta"),
    lambda r: r.update(schema="evalkit.layout/2"),
    lambda r: r.update(floor_plan={"vertices": [[0, 0], [1, 0]]}),
    lambda r: r.update(floor_plan={"vertices": [[0, 0], [2, 2], [2, 0], [0, 2]]}),
    lambda r: r.update(floor_plan={"vertices": [[0, 0], [1, 0], [2, 0]]}),
    lambda r: r.update(floor_plan={"vertices": [[0, 0], [1, 0], [1, 0], [0, 1]]}),
    lambda r: r.update(floor_plan={"vertices": [[0, 0], [1e-5, 0], [0, 1e-5]]}),
    lambda r: r.update(id=""),
    lambda r: r.update(meta=None),
    lambda r: r.update(meta=[1]),
]


@pytest.mark.parametrize("k", range(len(MUTATIONS)))
def test_validation_cases_give_the_same_error(tmp_path, k):
    kind, message = _same(_bad(tmp_path / "bad.jsonl", MUTATIONS[k]))
    assert kind == "error" and ":2: " in message


def test_two_records_on_a_line_or_one_over_two_lines_are_refused(tmp_path):
    good = json.dumps(BASE)
    for text in (good + " " + json.dumps(BASE | {"id": "y"}), good[:60] + "\n" + good[60:],
                 good.replace('"objects": [', '"objects": [\n'), good + "\n" + good):  # fmt: skip
        path = tmp_path / "odd.jsonl"
        path.write_text(text + "\n")
        assert _same(path)[0] == "error"


@pytest.mark.parametrize("old,new", [
    ('"x": 1,', '"x": 5, "x": 1,'), ('"x": 1,', '"x": 1, "x": 1e9,'), ('"id": "x"', '"id": "", "id": "x"'),
    ('"id": "x"', '"id": "\\udc00"'), ('"id": "x"', '"id": "a\x01b"'), ('"x": 1,', '"x": 01,'), ('"x": 1,', '"x": +1,'),
    ('"x": 1,', '"x": 1.,'), ('"theta": 0}', '"theta": 0,}'), ('"x": 1,', '"x": 1E+2,'), ('"x": 1,', '"x": -0,'),
    ('"bedroom"', '"\\u00e9\\ud83d\\ude00"'), ('{"schema"', '\ufeff{"schema"'), ('{"schema"', '\u00a0{"schema"'),
])  # fmt: skip
def test_json_oddities_give_the_same_outcome(tmp_path, old, new):
    text = json.dumps(BASE)
    assert old in text
    path = tmp_path / "odd.jsonl"
    path.write_bytes(b"\n" + text.replace(old, new, 1).encode("utf-8") + b"\n\x0c\n")
    _same(path)


JUNK = [None, True, False, 0, -1, 1e308, -1e308, 10**400, 1e-320, "", "x", "bed", [], [1, 2], [[0, 0]], {},
        {"x": 1}, 4 * math.pi, 4 * math.pi + 1e-15, 1000, 1000.0000000001, 100, 100.00000000001, -0.0, 2**63]


def _corrupt(rng: random.Random, rec: dict) -> str:
    """One random damage: a value replaced, a key dropped or added, or the text itself cut, spliced or garbled."""
    rec = json.loads(json.dumps(rec))
    spots = [(rec, k) for k in list(rec)]
    spots += [(rec["floor_plan"], "vertices")]
    spots += [(rec["floor_plan"]["vertices"], i) for i in range(len(rec["floor_plan"]["vertices"]))]
    spots += [(rec["floor_plan"]["vertices"][i], j) for i in range(len(rec["floor_plan"]["vertices"])) for j in (0, 1)]
    for o in rec["objects"]:
        spots += [(o, k) for k in list(o)]
    spots += [(rec["objects"], i) for i in range(len(rec["objects"]))]
    how = rng.random()
    where, key = rng.choice(spots)
    if how < 0.5:
        where[key] = rng.choice(JUNK) if rng.random() < 0.6 else (where[key] * rng.choice([-1, 10, 1e3, 1e-3])
                                                                  if isinstance(where[key], float) else None)
    elif how < 0.65 and isinstance(where, dict):
        del where[key]
    elif how < 0.75 and isinstance(where, dict):
        where[rng.choice(["h", "meta", "extra", "id", "category"])] = rng.choice(JUNK)
    text = json.dumps(rec, allow_nan=True)
    if how >= 0.75:
        i = rng.randrange(len(text))
        text = rng.choice([text[:i], text[:i] + text[i + 1 :], text[:i] + rng.choice('{}[],:"\\\n0-eE.a ') + text[i:],
                           text[:i] + "\ufeff" + text[i:], text[:i] + "NaN" + text[i:], text + text[i:]])  # fmt: skip
    return text


@pytest.mark.parametrize("seed", range(8))
def test_randomly_corrupted_records_give_the_same_outcome(tmp_path, synthetic_file, seed):
    rng = random.Random(seed)
    pool = [json.loads(line) for line in synthetic_file.read_text().splitlines()[:40]]
    pool.append(json.loads(json.dumps(BASE)))
    errors = 0
    for case in range(40):
        recs = [rng.choice(pool) | {"id": f"r{i}"} for i in range(rng.randint(1, 4))]
        lines = [json.dumps(r) for r in recs]
        k = rng.randrange(len(lines))
        lines[k] = _corrupt(rng, recs[k])
        path = tmp_path / f"c{case}.jsonl"
        path.write_bytes(rng.choice(["\n", "\r\n"]).join(lines).encode("utf-8", "surrogatepass") + b"\n")
        errors += _same(path)[0] == "error"
    assert errors >= 10  # the corruptions do reach the checks


# ---------------------------------------------------------------------------------------------- scores.csv


def _pandas_bytes(df: pd.DataFrame, tmp_path: Path) -> bytes:
    path = tmp_path / "pandas.csv"
    with open(path, "w", encoding="utf-8", newline="") as fh:
        df.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")
    return path.read_bytes()


def test_scores_of_real_layouts_are_the_rows_and_bytes_of_before(tmp_path, synthetic_file):
    lays = read_layouts(synthetic_file)
    before = table_by_records(lays, batch_size=64)
    table = scoring.score_table(lays, batch_size=64)
    # batched by object count, the float32 sums run in another order: equal to rounding
    pd.testing.assert_frame_equal(table, before, rtol=1e-5)
    assert table["id"].tolist() == [lay.id for lay in lays]  # rows in the file's order
    # either path batches alike, so both give the same values to the bit
    pd.testing.assert_frame_equal(scoring.score_columns(read_columns(synthetic_file), batch_size=64), table,
                                  check_exact=True)  # fmt: skip
    scoring.write_scores(table, tmp_path / "scores.csv")
    assert (tmp_path / "scores.csv").read_bytes() == _pandas_bytes(table, tmp_path)


def test_scores_csv_bytes_equal_pandas_on_thousands_of_rows(tmp_path):
    rng = np.random.default_rng(0)
    n = 4000
    values = rng.normal(size=(n, 8)) * 10.0 ** rng.integers(-12, 12, size=(n, 8))
    values[rng.random((n, 8)) < 0.1] = np.nan
    values[:8, 0] = [np.inf, -np.inf, -0.0, 0.0, 5e-324, 1e308, 123456.5, 0.1 + 0.2]
    ids = [f"room-{i}" for i in range(n)]
    ids[:5] = ['a,b', 'quote"d', "new\nline", "", "ünï 寝室"]
    df = pd.DataFrame({"id": ids, "source": ["ground-truth"] * n, "variation": rng.integers(0, 20, n),
                       **{c: values[:, k] for k, c in enumerate(scoring.COLUMNS[1:9])},
                       "min_inside": rng.random(n), "gave_up": rng.integers(0, 2, n)})  # fmt: skip
    df["collisions"] = rng.integers(0, 5, n)
    scoring.write_scores(df, tmp_path / "scores.csv")
    assert (tmp_path / "scores.csv").read_bytes() == _pandas_bytes(df, tmp_path)
    for odd in (df.assign(gave_up=df["gave_up"].astype(bool)), df.assign(variation=pd.array([None] * n, "Int64")),
                df.assign(id=[None, *ids[1:]]), df.iloc[:0], df[["id"]]):  # fmt: skip
        scoring.write_scores(odd, tmp_path / "odd.csv")
        assert (tmp_path / "odd.csv").read_bytes() == _pandas_bytes(odd, tmp_path)


# ---------------------------------------------------------------------------------------------- in parts


@pytest.fixture
def small_parts(monkeypatch):
    """Parts of 16 KiB (about eight layouts): a small file is cut in many; forked workers inherit it."""
    monkeypatch.setattr(layout_bulk, "PART_BYTES", 16 * 2**10)


def test_a_file_in_parts_scores_alike_for_any_number_of_workers(synthetic_file, small_parts):
    cuts = layout_bulk._cuts(str(synthetic_file))
    data = synthetic_file.read_bytes()
    assert len(cuts) > 8 and cuts[-1] == len(data)
    assert all(data[c - 1 : c] == b"\n" for c in cuts[1:])  # every part is whole lines
    one, gave_one = scoring.score_file(synthetic_file, batch_size=64, workers=1)
    for workers in (2, 3):
        many, gave_many = scoring.score_file(synthetic_file, batch_size=64, workers=workers)
        pd.testing.assert_frame_equal(many, one, check_exact=True)  # the parts do not follow the workers
        assert gave_many == gave_one
    # each part is batched on its own: the values are score_columns' of the whole file to rounding
    whole = scoring.score_columns(read_columns(synthetic_file), batch_size=64)
    assert one["id"].tolist() == whole["id"].tolist()
    pd.testing.assert_frame_equal(one, whole, rtol=1e-5)
    results, ids = layout_bulk.map_parts(synthetic_file, len, 2)
    assert sum(results) == 200 and ids == whole["id"].tolist() and len(results) == len(cuts) - 1


@pytest.mark.parametrize("workers", [1, 2])
def test_scores_csv_formatted_part_by_part_is_the_whole_tables_bytes(tmp_path, synthetic_file, small_parts, workers):
    out = tmp_path / "scores.csv"
    table, _ = scoring.score_file(synthetic_file, batch_size=64, workers=workers, out=out)
    assert len(layout_bulk._cuts(str(synthetic_file))) > 8  # many parts, each formatted where it was scored
    scoring.write_scores(table, tmp_path / "whole.csv")
    assert out.read_bytes() == (tmp_path / "whole.csv").read_bytes() == _pandas_bytes(table, tmp_path)
    assert out.read_text().count("\n") == 201
    # a part whose rows were not formatted (None) sends the whole table through the table's writer
    scoring.write_scores(table, tmp_path / "mixed.csv", rows=[scoring.csv_rows(table.iloc[:10]), None])
    assert (tmp_path / "mixed.csv").read_bytes() == out.read_bytes()


def test_a_file_smaller_than_a_part_is_scored_whole(synthetic_file):
    table, gave = scoring.score_file(synthetic_file, batch_size=64, workers=2)
    pd.testing.assert_frame_equal(table, scoring.score_columns(read_columns(synthetic_file), batch_size=64),
                                  check_exact=True)  # fmt: skip
    assert gave == [False] * 200


@pytest.mark.parametrize("fault", ["bad field", "duplicate id", "broken line"])
def test_a_fault_in_a_later_part_is_the_per_record_error(tmp_path, synthetic_file, small_parts, fault):
    lines = synthetic_file.read_text().splitlines()
    k = 150  # in a part the second worker reads
    rec = json.loads(lines[k])
    if fault == "bad field":
        rec["objects"][1]["w"] = -1.0
        lines[k] = json.dumps(rec)
    elif fault == "duplicate id":
        rec["id"] = json.loads(lines[3])["id"]
        lines[k] = json.dumps(rec)
    else:
        lines[k] = lines[k][: len(lines[k]) // 2]
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as per_record:
        read_layouts_per_record(path)
    assert f"{k + 1}" in str(per_record.value)  # its line (a duplicate: "layouts 4 and 151")
    for workers in (1, 2):
        with pytest.raises(InputError) as got:
            scoring.score_file(path, batch_size=64, workers=workers)
        assert str(got.value) == str(per_record.value)


_PARENT = os.getpid()


def _count_or_die(cols):
    if os.getpid() != _PARENT:  # a forked worker: killed mid-task, as by the out-of-memory killer
        os._exit(9)
    return len(cols)


def test_a_worker_that_dies_leaves_its_share_to_this_process(synthetic_file, small_parts, capsys):
    results, ids = layout_bulk.map_parts(synthetic_file, _count_or_die, 2)
    assert sum(results) == 200 and ids == [lay.id for lay in read_layouts(synthetic_file)]
    assert "a worker process died" in capsys.readouterr().err


def test_fields_reads_columns_and_none_as_nan():
    from types import SimpleNamespace

    from evalkit.layout_bulk import _fields

    objs = [SimpleNamespace(a=1.0, b=2.0), SimpleNamespace(a=3.0, b=None)]
    assert np.array_equal(_fields(objs[:1], ["a", "b"]), [[1.0, 2.0]])
    got = _fields(objs, ["a", "b"])
    assert got.shape == (2, 2) and got[1, 0] == 3.0 and np.isnan(got[1, 1]) and list(got[0]) == [1.0, 2.0]
    assert np.array_equal(_fields(objs, ["a"]), [[1.0], [3.0]])
