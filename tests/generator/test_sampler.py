"""The layoutenhancer sampler: the Sampler contract (fixed objects bit-identical, ids and meta,
same seed same layouts whatever the batch), the intersection check on re-check, unconditional
sampling, registration, and ``evalkit sample`` with resume and one-line errors."""

from __future__ import annotations

import json
import math

import pytest
import torch

from evalkit import collisions, samplers
from evalkit.cli import main
from evalkit.datasets import synthetic
from evalkit.errors import EvalkitError
from evalkit.generator import checkpoint as ck
from evalkit.generator import tokens as tk
from evalkit.generator.model import LayoutTransformer, preset
from evalkit.generator.sampler import LayoutEnhancerSampler
from evalkit.layout import Condition, FloorPlan, Object, read_layouts, to_batch, write_layouts
from evalkit.run import layout_id


def _checkpoint(path, floor_plan: bool):
    """A random tiny model with a stop logit of about +2 (see test_decode), saved as a checkpoint."""
    torch.manual_seed(4)
    extra = {"room_encoder": "small", "mask_size": 32, "room_mode": "add"} if floor_plan else {}
    m = LayoutTransformer(preset("tiny", dropout=0.0, tie_embeddings=False, **extra)).eval()
    with torch.no_grad():
        m.ln_f.bias.fill_(0.3)
        m.lm_head.weight[tk.STOP] = 2.0 / (0.3 * m.cfg.n_embd)
    bounds = tk.Bounds.from_layouts(synthetic.generate("bedroom", 50, split="train", seed=0))
    return ck.save(path, m, bounds, {"variant": "full"})


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    return {"tokens": _checkpoint(d / "tokens.pt", False), "floor_plan": _checkpoint(d / "plan.pt", True)}


@pytest.fixture(scope="module")
def conditions():
    return [lay.condition() for lay in synthetic.generate("bedroom", 6, split="val", seed=0)]


@pytest.mark.parametrize("kind", ["tokens", "floor_plan"])
def test_layouts_keep_their_condition_and_pass_the_intersection_rule(ckpts, conditions, kind):
    s = LayoutEnhancerSampler(str(ckpts[kind]), max_attempts=4, max_restarts=2, batch_size=16)
    out = s.sample(conditions, 3, seed=7)
    assert s.name == "layoutenhancer-full" and [len(x) for x in out] == [3] * len(conditions)
    for cond, lays in zip(conditions, out, strict=True):
        for v, lay in enumerate(lays):
            assert lay.id == layout_id(cond.id, s.name, v) and lay.floor_plan == cond.floor_plan
            n = len(cond.fixed)
            assert lay.objects[:n] == cond.fixed  # the very same floats: copied, not decoded
            assert all(a.x == b.x and a.theta == b.theta for a, b in zip(lay.objects[:n], cond.fixed, strict=True))
            assert not any(o.is_opening for o in lay.objects[n:])
            assert {k: lay.meta[k] for k in ("source", "floor_plan_id", "variation", "seed", "intersection_check")} == {
                "source": s.name,
                "floor_plan_id": cond.id,
                "variation": v,
                "seed": 7,
                "intersection_check": True,
            }
            assert lay.meta["attempts"] >= 1 and "time_s" not in lay.meta  # wall-clock time goes to logs
    flat = [lay for lays in out for lay in lays]
    rep = collisions.check(to_batch(flat))
    assert int(rep.colliding().sum()) == 0 and float(rep.min_inside.min()) >= collisions.MIN_INSIDE
    assert s.last_stats.rejected > 0  # the random model needed the check
    assert [len(t) for t in s.last_seconds] == [3] * len(conditions) and min(map(min, s.last_seconds)) > 0
    json.loads(flat[0].dumps())  # meta is plain JSON


def test_the_same_seed_gives_the_same_layouts_whatever_the_batch(ckpts, conditions):
    a = LayoutEnhancerSampler(str(ckpts["tokens"]), max_attempts=3, max_restarts=1, batch_size=32)
    b = LayoutEnhancerSampler(str(ckpts["tokens"]), max_attempts=3, max_restarts=1, batch_size=5)
    full = a.sample(conditions, 4, seed=11)
    part = b.sample(conditions[3:5], 4, seed=11)  # other conditions, other batch size
    assert [x.objects for lays in part for x in lays] == [x.objects for lays in full[3:5] for x in lays]
    other = a.sample(conditions[3:5], 4, seed=12)
    assert [x.objects for lays in other for x in lays] != [x.objects for lays in full[3:5] for x in lays]


@pytest.mark.parametrize("kind", ["tokens", "floor_plan"])
def test_a_condition_reaches_the_model_as_room_doors_windows_whatever_its_stored_order(ckpts, kind):
    """The reference's models only saw every door before every window: a condition that stores a
    window first is fed (and answered) exactly as the same condition stored doors first."""
    plan = FloorPlan.rectangle(4.0, 3.5, cx=0.5, cy=-0.2)
    w1, d1 = Object("window", 2.5, 0.0, 1.2, 0.1, math.pi / 2), Object("door", 0.0, -1.95, 0.9, 0.1, 0.0)
    w2, d2 = Object("window", -1.5, 0.4, 0.8, 0.1, -math.pi / 2), Object("door", 1.2, 1.55, 0.8, 0.1, math.pi)
    stored = Condition("room-a", "bedroom", plan, (w1, d1, w2, d2))
    sorted_ = Condition("room-a", "bedroom", plan, (d1, d2, w1, w2))
    s = LayoutEnhancerSampler(str(ckpts[kind]), max_attempts=2, max_restarts=1, batch_size=8)
    prefix = s._job(stored, 0).prefix
    assert prefix.view(-1, tk.ROW)[:, 0].tolist() == [0, 1, 1, 2, 2]
    assert torch.equal(prefix, s._job(sorted_, 0).prefix)
    want = tk.encode_rows(torch.tensor([0, 1, 1, 2, 2]), torch.tensor(
        [[0.0, 0.0, 0.0, 4.0, 3.5]] + [[o.theta, o.x - 0.5, o.y + 0.2, o.w, o.d] for o in (d1, d2, w1, w2)],
        dtype=torch.float64), s.ckpt.bounds)[:-1]  # fmt: skip
    assert torch.equal(prefix, want)
    a, b = s.sample([stored], 2, seed=2)[0], s.sample([sorted_], 2, seed=2)[0]
    assert [x.objects for x in a] == [x.objects for x in b]
    assert all(set(x.objects[:4]) == {w1, d1, w2, d2} for x in a)  # every fixed object, unchanged


def test_evalkit_sample_twice_with_one_seed_gives_identical_bytes(ckpts, tmp_path):
    val = tmp_path / "val.jsonl"
    write_layouts(val, synthetic.generate("bedroom", 2, split="val", seed=0))
    for kind in ("tokens", "floor_plan"):
        outs = [tmp_path / f"{kind}-{i}" for i in range(2)]
        for out in outs:
            assert main(["sample", "--checkpoint", str(ckpts[kind]), "--conditions", str(val), "--n", "3",
                         "--seed", "9", "--out", str(out), "--max-attempts", "2"]) == 0  # fmt: skip
        files = sorted(p.name for p in outs[0].glob("*.jsonl"))
        assert len(files) == 2 and files == sorted(p.name for p in outs[1].glob("*.jsonl"))
        for name in files:
            assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes()
        log = [json.loads(line) for line in (outs[0] / "logs" / "sample.jsonl").read_text().splitlines()]
        per_file = [r for r in log if "floor_plan_id" in r]
        assert sorted(r["floor_plan_id"] for r in per_file) == [f.removesuffix(".jsonl") for f in files]
        assert all(len(r["time_s"]) == 3 for r in per_file) and log[-1]["layouts"] == 6


def test_without_the_check_nothing_is_rejected(ckpts, conditions):
    s = LayoutEnhancerSampler(str(ckpts["tokens"]), intersection_check=False, batch_size=16)
    out = s.sample(conditions[:3], 4, seed=1)
    assert s.last_stats.rejected == 0 and s.last_stats.checks == 0
    assert all(lay.meta["intersection_check"] is False and lay.meta["attempts"] == 1 for lays in out for lay in lays)


def test_unconditional_layouts_generate_the_room_and_its_openings(ckpts):
    s = LayoutEnhancerSampler(str(ckpts["tokens"]), max_attempts=3, max_restarts=1)
    lays = s.sample_unconditional(5, seed=3)
    assert len(lays) == 5 and all(lay.floor_plan.is_rectangle for lay in lays)
    rep = collisions.check(to_batch(lays))
    assert int(rep.colliding().sum()) == 0
    with pytest.raises(EvalkitError, match="reads floor plans"):
        LayoutEnhancerSampler(str(ckpts["floor_plan"])).sample_unconditional(2, seed=0)


def test_the_sampler_registers_and_builds_from_options(ckpts, conditions):
    samplers.register("layoutenhancer", "evalkit.generator.sampler:LayoutEnhancerSampler", replace=True)
    s = samplers.build("layoutenhancer", {"checkpoint": str(ckpts["tokens"]), "top_p": 0.8, "max_attempts": 2})
    assert isinstance(s, samplers.Sampler) and s.options.top_p == 0.8
    assert len(s.sample(conditions[:1], 2, seed=0)[0]) == 2
    with pytest.raises(EvalkitError, match="no option 'temperature'"):
        samplers.build("layoutenhancer", {"checkpoint": str(ckpts["tokens"]), "temperature": 1.0})
    with pytest.raises(EvalkitError, match="top_p must be in"):
        LayoutEnhancerSampler(str(ckpts["tokens"]), top_p=1.5)


def test_evalkit_sample_writes_one_file_per_floor_plan_and_resumes(ckpts, tmp_path, capsys):
    val = tmp_path / "val.jsonl"
    write_layouts(val, synthetic.generate("bedroom", 3, split="val", seed=0))
    out = tmp_path / "out"
    args = [
        "sample",
        "--checkpoint",
        str(ckpts["tokens"]),
        "--conditions",
        str(val),
        "--n",
        "2",
        "--seed",
        "5",
        "--out",
        str(out),
        "--max-attempts",
        "3",
    ]
    assert main(args) == 0
    files = sorted(p.name for p in out.glob("*.jsonl"))
    assert files == ["bedroom-val-0000.jsonl", "bedroom-val-0001.jsonl", "bedroom-val-0002.jsonl"]
    first = (out / files[1]).read_bytes()
    assert [lay.meta["variation"] for lay in read_layouts(out / files[1])] == [0, 1]
    assert "layouts/s" in capsys.readouterr().out
    (out / files[1]).unlink()  # as if killed before this file was written
    mtime = (out / files[0]).stat().st_mtime_ns
    assert main(args) == 0
    assert (out / files[0]).stat().st_mtime_ns == mtime  # kept
    assert [lay.objects for lay in read_layouts(out / files[1])] == [lay.objects for lay in _read(first, tmp_path)]
    assert "2 floor plans already had their layouts" in capsys.readouterr().out
    assert {lay.meta["resample"] for lay in read_layouts(out / files[0])} == {"object"}
    assert main([*args, "--resample", "category"]) == 0  # replaced by another rule: sampled again
    assert "already had" not in capsys.readouterr().out
    assert {lay.meta["resample"] for lay in read_layouts(out / files[0])} == {"category"}
    assert main([*args, "--no-intersection-check"]) == 0  # made otherwise: sampled again
    assert all(lay.meta["intersection_check"] is False for lay in read_layouts(out / files[0]))
    assert (
        main(
            [
                "sample",
                "--checkpoint",
                str(ckpts["tokens"]),
                "--n",
                "3",
                "--out",
                str(tmp_path / "u"),
                "--no-intersection-check",
            ]
        )
        == 0
    )
    assert len(read_layouts(tmp_path / "u" / "unconditional.jsonl")) == 3


def _read(data: bytes, tmp_path):
    p = tmp_path / "copy.jsonl"
    p.write_bytes(data)
    return read_layouts(p)


@pytest.mark.parametrize(
    "case,message",
    [
        ("bad_jsonl", "val.jsonl:1: malformed JSON"),
        ("no_checkpoint", "missing.pt: no such checkpoint"),
        ("top_p", "--top-p must be in (0, 1]"),
    ],
)
def test_evalkit_sample_errors_are_one_line(ckpts, tmp_path, capsys, case, message):
    val = tmp_path / "val.jsonl"
    write_layouts(val, synthetic.generate("bedroom", 1, split="val", seed=0))
    ck_arg = str(ckpts["tokens"])
    extra = []
    if case == "bad_jsonl":
        val.write_text("{not json\n")
    elif case == "no_checkpoint":
        ck_arg = str(tmp_path / "missing.pt")
    else:
        extra = ["--top-p", "0"]
    code = main(["sample", "--checkpoint", ck_arg, "--conditions", str(val), "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and "\n" not in err
    assert not (tmp_path / "o").exists()
