"""Training: each variant's loss formula, per-sample cross-entropy, a tiny run that lowers the
loss and writes its history, checkpoint and figure, resuming a killed run, and configuration
errors as one line."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch

from evalkit.cli import main
from evalkit.datasets import synthetic
from evalkit.errors import EvalkitError
from evalkit.generator import checkpoint as ck
from evalkit.generator import tokens as tk
from evalkit.generator import train as tr
from evalkit.generator.model import LayoutTransformer, preset


def test_each_variant_computes_its_formula():
    ce, le, e = torch.tensor([1.0, 2.0]), torch.tensor([0.5, 1.5]), torch.tensor([0.2, 0.6])
    assert float(tr.combine("baseline", ce, le, e)) == pytest.approx(1.5)  # mean(CE)
    assert float(tr.combine("weight-only", ce, le, e)) == pytest.approx((0.8 + 0.8) / 2)  # mean(CE (1 - E))
    assert float(tr.combine("loss-only", ce, le, e)) == pytest.approx(1.5 + 1.0)  # mean(CE) + mean(L_E)
    assert float(tr.combine("full", ce, le, e)) == pytest.approx(0.8 + (0.1 + 0.9) / 2)  # + mean(L_E E)
    with pytest.raises(ValueError):
        tr.combine("full", ce, None, e)


def test_batch_losses_follow_the_variant_on_a_real_batch():
    layouts = synthetic.generate("bedroom", 6, split="train", seed=3)
    bounds = tk.Bounds.from_layouts(layouts)
    cfg = preset("tiny", dropout=0.0)
    data = tr.LayoutData(layouts, bounds, cfg)
    batch = data.batch(range(6))
    torch.manual_seed(0)
    model = LayoutTransformer(cfg).eval()
    with torch.no_grad():
        losses = {v: tr.batch_loss(model, batch, v, bounds) for v in tr.VARIANTS}
    ce, le = losses["full"][1], losses["full"][2]
    assert losses["baseline"][2] is None and losses["weight-only"][2] is None
    assert torch.equal(losses["baseline"][1], ce)
    w = batch.weights
    assert float(losses["baseline"][0].detach()) == pytest.approx(float(ce.mean()))
    assert float(losses["weight-only"][0]) == pytest.approx(float((ce * (1 - w)).mean()))
    # the loss sums L_E over a sample's replaced tokens; the returned L_E is per token
    n = 5 * (batch.n_rows - 1)
    assert float(losses["loss-only"][0]) == pytest.approx(float(ce.mean() + (le * n).mean()))
    assert float(losses["full"][0]) == pytest.approx(float((ce * (1 - w)).mean() + (le * n * w).mean()))
    assert (w > 0).all() and (w < 1).all() and (le > 0).all() and (le < 1.5).all()
    # "mean": L_E averaged over the tokens in the loss, as evalkit trained before
    with torch.no_grad():
        old = {v: tr.batch_loss(model, batch, v, bounds, reduction="mean") for v in ("loss-only", "full")}
    assert float(old["loss-only"][0]) == pytest.approx(float(ce.mean() + le.mean()))
    assert float(old["full"][0]) == pytest.approx(float((ce * (1 - w)).mean() + (le * w).mean()))
    assert torch.equal(old["full"][2], le)


def test_largest_first_data_keeps_furniture_sorted_by_footprint_through_every_augmentation():
    layouts = synthetic.generate("bedroom", 8, split="train", seed=4)
    bounds = tk.Bounds.from_layouts(layouts)
    cfg = preset("tiny", dropout=0.0)
    shuffled = tr.LayoutData(layouts, bounds, cfg)
    data = tr.LayoutData(layouts, bounds, cfg, order="largest-first")
    rng = np.random.default_rng(0)
    orders_seen = set()
    for _ in range(3):
        for d in (data, shuffled):
            batch = d.batch(range(8), rng)
            for b, lay in enumerate(layouts):
                n = int(batch.n_rows[b])
                rows = batch.tokens[b, : 6 * n].view(n, 6)
                f = 1 + len([o for o in lay.objects if o.is_opening])
                assert rows[:f, 0].tolist() == [0] + [o.category_id for o in lay.objects if o.is_opening]
                cats = rows[f:, 0].tolist()
                assert sorted(cats) == sorted(o.category_id for o in lay.furniture)
                if d is data:  # footprints fall (every symmetry keeps w and d)
                    key = lambda io: (-io[1].w * io[1].d, io[1].category_id, io[0])  # noqa: E731
                    assert cats == [o.category_id for _, o in sorted(enumerate(lay.furniture), key=key)]
                else:
                    orders_seen.add((b, tuple(cats)))
    assert len(orders_seen) > 8  # the default still shuffles
    with pytest.raises(ValueError):
        tr.LayoutData(layouts, bounds, cfg, order="by-name")


def test_sample_cross_entropy_counts_the_stop_token_but_not_the_padding():
    tokens = torch.full((2, 19), tk.STOP)
    tokens[0, :13] = torch.tensor([0, 127, 128, 128, 10, 20, 3, 1, 2, 3, 4, 5, 256])
    tokens[1, :7] = torch.tensor([0, 127, 128, 128, 10, 20, 256])
    logits = torch.zeros(2, 19, 257)
    logits[1, 6:, tk.STOP] = -50.0  # wrong predictions in the padding must not count
    ce = tr.sample_ce(logits, tokens, torch.tensor([2, 1]))
    assert ce.tolist() == pytest.approx([math.log(257)] * 2)


def _config(tmp_path, **train):
    opts = {
        "variant": "full",
        "epochs": 3,
        "batch_size": 16,
        "lr": 3e-3,
        "warmup_epochs": 0.5,
        "out": "run",
        "threads": 1,
        **train,
    }
    lines = ["[data]", "train_rooms = 48", "val_rooms = 16", "seed = 1", "[model]", 'preset = "tiny"', "[train]"]
    lines += [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}" for k, v in opts.items()]
    path = tmp_path / "train.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _history(run) -> list[dict]:
    with open(run / "history.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_a_tiny_training_run_lowers_the_loss_and_writes_its_files(tmp_path):
    path = _config(tmp_path)
    cfg = tr.read_config(path)
    best = tr.train(cfg, progress=False)
    rows = _history(tmp_path / "run")
    assert ck.history_path(best) == tmp_path / "run" / "history.csv"
    # exporting (the run is trained: nothing to do but copy) puts the history beside the copy
    assert main(["train", str(path), "--export", str(tmp_path / "out" / "mine.pt")]) == 0
    assert (tmp_path / "out" / "mine-history.csv").read_text() == (tmp_path / "run" / "history.csv").read_text()
    assert ck.history_path(tmp_path / "out" / "mine.pt") == tmp_path / "out" / "mine-history.csv"
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    assert float(rows[-1]["train_ce"]) < float(rows[0]["train_ce"])
    assert float(rows[-1]["val_ce"]) < float(rows[0]["val_ce"]) < math.log(257)
    assert all(float(r["val_ergo"]) > 0 for r in rows)
    png = (tmp_path / "run" / "training.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    ckpt = ck.load(best)
    assert ckpt.variant == "full" and ckpt.training["val_ce"] == pytest.approx(
        min(float(r["val_ce"]) for r in rows), rel=1e-5
    )


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_same_model(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    whole = tr.read_config(_config(tmp_path / "a", variant="weight-only", epochs=2))
    tr.train(whole, progress=False)
    parts = tr.read_config(_config(tmp_path / "b", variant="weight-only", epochs=2))
    tr.train(parts, progress=False, stop_after=1)  # "killed" after epoch 1
    assert len(_history(tmp_path / "b" / "run")) == 1
    tr.train(parts, progress=False)
    a, b = ck.load(tmp_path / "a" / "run" / "best.pt"), ck.load(tmp_path / "b" / "run" / "best.pt")
    for (k, va), vb in zip(a.model.state_dict().items(), b.model.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    other = tr.read_config(_config(tmp_path / "b", variant="full", epochs=2))
    with pytest.raises(EvalkitError, match="another configuration"):
        tr.train(other, progress=False)


@pytest.mark.parametrize(
    "extra,message",
    [
        ('[train]\nvariant = "both"', "[train] variant: must be one of baseline, weight-only, loss-only, full"),
        ("[train]\nepochs = 0", "[train] epochs: must be at least 1"),
        ('[train]\nlr = "fast"', "[train] lr: must be float or int"),
        ("[train]\nmomentum = 0.9", "[train] momentum: unknown key"),
        ('[model]\npreset = "huge"', "[model] preset: must be one of"),
        ("[model]\nn_embd = 31", "[model] n_embd (31) must be a multiple of n_head"),
        ('[data]\nkind = "csv"', "[data] kind: must be synthetic or jsonl"),
        ('[data]\nkind = "jsonl"\ntrain = "missing.jsonl"\nval = "v.jsonl"', "[data] train: no such file"),
        ("[optim]\nlr = 1", "[optim]: unknown section"),
        ('[train]\norder = "smallest-first"', "[train] order: must be one of random, largest-first"),
        ('[train]\nergo_reduction = "max"', "[train] ergo_reduction: must be one of sum, mean"),
        ("[train]\nepochs = [", "train.toml"),
    ],
)
def test_bad_configurations_are_one_line_errors_before_any_work(tmp_path, capsys, extra, message):
    sections = {"[data]": {"train_rooms": "8"}, "[model]": {"preset": '"tiny"'}, "[train]": {"out": '"run"'}}
    section, _, body = extra.partition("\n")
    for line in body.splitlines():
        key, _, value = line.partition(" = ")
        sections.setdefault(section, {})[key] = value
    text = "\n".join(f"{s}\n" + "\n".join(f"{k} = {v}" for k, v in kv.items()) for s, kv in sections.items())
    path = tmp_path / "train.toml"
    path.write_text(text + "\n")
    assert main(["train", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and str(path) in err and "\n" not in err
    assert not (tmp_path / "run").exists()
