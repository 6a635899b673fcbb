"""The ergonomic term: the windowed expected value, the incremental scoring of replaced layouts
(equal to scoring the full modified layouts, values and gradients), and gradients that reach the
logits."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from conftest import FACE_DOWN, FACE_LEFT, FACE_UP, L_SHAPE, batch64, room

from evalkit import ergonomics
from evalkit.generator import ergoloss
from evalkit.generator import tokens as tk
from evalkit.layout import THETA, D, FloorPlan, Object, W, X, Y


def test_expected_bins_of_a_confident_prediction_is_its_bin():
    logits = torch.full((2, 257), -30.0)
    logits[0, 40] = 10.0
    logits[1, 255] = 10.0
    logits[1, 256] = 20.0  # the stop token is not a value
    assert ergoloss.expected_bins(logits).tolist() == pytest.approx([40.0, 255.0])


def test_expected_bins_uses_a_gaussian_window_around_the_arg_max():
    probs = torch.zeros(257)
    probs[[10, 11, 12, 200]] = torch.tensor([0.2, 0.4, 0.2, 0.2])
    logits = torch.log(probs.clamp_min(1e-30)).unsqueeze(0)
    w = torch.exp(-0.5 * torch.tensor([1.0, 0.0, 1.0]))  # the far bin 200 gets exp(-0.5 * 189^2) ~ 0
    expected = (torch.tensor([10.0, 11.0, 12.0]) * w * torch.tensor([0.2, 0.4, 0.2])).sum() / (
        w * torch.tensor([0.2, 0.4, 0.2])
    ).sum()
    assert float(ergoloss.expected_bins(logits)) == pytest.approx(float(expected))
    assert float(ergoloss.expected_bins(logits, sigma=1e5)) == pytest.approx(
        float(((torch.arange(257) * probs)[:256]).sum()), rel=1e-3
    )


def _layouts():
    a = room(
        Object("door", 3.0, 0.0, 0.9, 0.1, FACE_LEFT),
        Object("window", 0.0, 3.0, 1.2, 0.1, FACE_DOWN),
        Object("bed", 0.0, 1.5, 1.6, 2.0, FACE_DOWN),
        Object("side_table", 1.1, 2.6, 0.5, 0.5, FACE_DOWN),
        Object("indoor_lamp", 1.1, 2.6, 0.3, 0.3, 0.0),
        Object("wardrobe_cabinet", -2.7, 0.0, 1.4, 0.6, -1.5708),
        Object("desk", 2.0, -2.6, 1.2, 0.6, FACE_UP),
        Object("chair", 2.0, -2.0, 0.5, 0.5, FACE_DOWN),
        Object("computer", 2.0, -2.7, 0.4, 0.2, FACE_UP),
        Object("tv_stand", 0.0, -2.8, 1.5, 0.4, FACE_UP),
        Object("television", 0.0, -2.8, 1.0, 0.1, FACE_UP),
        Object("floor_lamp", -2.5, 2.5, 0.4, 0.4, 0.0),
        Object("chandelier", 0.0, 0.0, 0.6, 0.6, 0.0),
    )
    b = room(
        Object("door", 4.0, 1.0, 0.9, 0.1, FACE_LEFT),
        Object("single_bed", 1.0, 1.1, 1.0, 2.0, FACE_LEFT),
        Object("armchair", 1.0, 3.3, 0.8, 0.8, 0.4),
        Object("dresser", 3.2, 0.3, 1.0, 0.5, FACE_UP),
        Object("shelving", 0.2, 3.0, 0.9, 0.4, FACE_LEFT),
        plan=L_SHAPE,
    )
    c = room(Object("ottoman", 0.0, 0.0, 0.5, 0.5, 0.0), plan=FloorPlan.rectangle(3, 2.5))
    return [a, b, c]


def _all_replacements(batch, gen):
    lay, obj, col = [], [], []
    for i, n in enumerate(batch.mask.sum(1).tolist()):
        for j in range(n):
            for c in range(5):
                lay.append(i), obj.append(j), col.append(c)
    lay, obj, col = torch.tensor(lay), torch.tensor(obj), torch.tensor(col)
    base = batch.boxes[lay, obj, col]
    noise = torch.randn(len(lay), generator=gen, dtype=batch.boxes.dtype)
    value = base + 0.3 * noise  # moved, turned, resized (sizes kept positive)
    value = torch.where((col == 2) | (col == 3), value.abs() + 0.05, value)
    return lay, obj, col, value


def test_replaced_scores_equal_scoring_the_full_modified_layouts():
    batch = batch64(*_layouts())
    lay, obj, col, value = _all_replacements(batch, torch.Generator().manual_seed(0))
    value = value.clone().requires_grad_(True)
    fast = ergoloss.replaced_scores(batch, lay, obj, col, value)
    R, N = len(lay), batch.category.shape[1]
    sel = (torch.arange(N).view(1, N, 1) == obj.view(R, 1, 1)) & (torch.arange(5).view(1, 1, 5) == col.view(R, 1, 1))
    boxes = torch.where(sel, value.view(R, 1, 1), batch.boxes[lay])
    full = ergonomics.score(
        replace(
            batch,
            category=batch.category[lay],
            boxes=boxes,
            height=batch.height[lay],
            mask=batch.mask[lay],
            vertices=batch.vertices[lay],
            vertex_mask=batch.vertex_mask[lay],
            ids=[],
            room_types=[],
            metas=[],
        )
    )
    assert torch.allclose(fast.ergo, full.ergo, atol=1e-10) and torch.allclose(fast.ergo_raw, full.ergo_raw, atol=1e-10)
    for a in ergonomics.ACTIVITIES:
        assert torch.equal(fast.possible[a], full.possible[a])
        assert torch.allclose(fast.terms[a], full.terms[a], atol=1e-10)
    (g_fast,) = torch.autograd.grad(fast.ergo.sum(), value)
    (g_full,) = torch.autograd.grad(full.ergo.sum(), value)
    assert torch.allclose(g_fast, g_full, atol=1e-9)
    assert (g_fast != 0).sum() > R // 3  # the replaced values matter
    # replacing a value by itself gives the ground truth's score
    same = ergoloss.replaced_scores(batch, lay, obj, col, batch.boxes[lay, obj, col])
    assert torch.allclose(same.ergo, ergonomics.score(batch).ergo[lay], atol=1e-10)


def test_the_ergonomic_term_is_differentiable_in_the_logits():
    lays = _layouts()[:2]
    bounds = tk.Bounds.from_layouts(lays)
    from evalkit.generator.train import ground_truth_batch

    seqs = [tk.encode_layout(lay, bounds) for lay in lays]
    T = max(len(s) for s in seqs)
    tokens = torch.full((2, T), tk.STOP)
    for i, s in enumerate(seqs):
        tokens[i, : len(s)] = s
    n_rows = torch.tensor([len(s) // 6 for s in seqs])
    gt = ground_truth_batch(tokens, n_rows, [torch.from_numpy(tk.layout_rows(lay).vertices) for lay in lays], bounds)
    # confident, correct logits reproduce the ground truth's score
    perfect = torch.full((2, T, 257), -20.0)
    perfect.scatter_(2, torch.cat([tokens[:, 1:], tokens[:, -1:]], 1).unsqueeze(-1), 20.0)
    le = ergoloss.ergonomic_term(perfect, tokens, n_rows, gt, bounds) / ergoloss.replaced_counts(n_rows)
    assert le.tolist() == pytest.approx(ergonomics.score(gt).ergo.tolist(), abs=1e-5)
    logits = torch.randn(2, T, 257, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    le = ergoloss.ergonomic_term(logits, tokens, n_rows, gt, bounds)
    le.sum().backward()
    g = logits.grad
    assert torch.isfinite(g).all()
    value_slots = torch.arange(T - 1) % 6 != 5  # logits at t predict token t + 1: attribute slots 1..5
    assert g[0, 5 : 6 * int(n_rows[0]) - 1][value_slots[5 : 6 * int(n_rows[0]) - 1]].abs().sum() > 0
    assert g[:, :5].abs().sum() == 0  # the room row is not replaced
    assert g[..., 256].abs().sum() == 0  # the stop token is not a value


def _token_batch(lays):
    from evalkit.generator.train import ground_truth_batch

    bounds = tk.Bounds.from_layouts(lays)
    seqs = [tk.encode_layout(lay, bounds) for lay in lays]
    T = max(len(s) for s in seqs)
    tokens = torch.full((len(lays), T), tk.STOP)
    for i, s in enumerate(seqs):
        tokens[i, : len(s)] = s
    n_rows = torch.tensor([len(s) // 6 for s in seqs])
    verts = [torch.from_numpy(tk.layout_rows(lay).vertices) for lay in lays]
    return tokens, n_rows, ground_truth_batch(tokens, n_rows, verts, bounds), bounds


def _reference_step(logits, tokens, gt, bounds, weights):
    """The ergonomic part of the reference implementation's training step, written out from its
    description with evalkit's scoring in place of the reference's: per sample, every value token of
    every object row is replaced in turn by its windowed expected value (the room row and the
    category column keep their labels; padding rows are dropped); per activity the scores of those
    replaced layouts are **summed**; the sample's loss is the mean over its valid activities; the
    batch's is the mean over samples (weighted by E for full). Each replaced layout is scored in
    full with ``ergonomics.score``, not through ``replaced_scores``."""
    lo, span = bounds.ranges()
    column = {1: THETA, 2: X, 3: Y, 4: W, 5: D}  # token order in a row: category, theta, x, y, w, d
    plain, weighted = 0.0, 0.0
    for i in range(tokens.shape[0]):
        rows = tokens[i, : tokens.shape[1] // 6 * 6].view(-1, 6)
        mods = []
        for r in range(1, rows.shape[0]):
            if (rows[r] == tk.STOP).any():
                continue  # a padding row
            for c in range(1, 6):
                p = torch.softmax(logits[i, 6 * r + c - 1, :256], -1)
                k = int(torch.argmax(logits[i, 6 * r + c - 1, :256]))
                g = p * torch.exp(-0.5 * (torch.arange(256.0) - k) ** 2)
                vbar = (g * torch.arange(256.0)).sum() / g.sum()
                value = lo[c - 1] + vbar * span[c - 1] / 255  # de-quantised with the min/max values
                boxes = gt.boxes[i].clone()
                boxes = boxes.index_put((torch.tensor(r - 1), torch.tensor(column[c])), value.float())
                mods.append(boxes)
        n = len(mods)
        one = replace(gt, category=gt.category[i : i + 1].expand(n, -1), boxes=torch.stack(mods),
                      height=gt.height[i : i + 1].expand(n, -1), mask=gt.mask[i : i + 1].expand(n, -1),
                      vertices=gt.vertices[i : i + 1].expand(n, -1, -1),
                      vertex_mask=gt.vertex_mask[i : i + 1].expand(n, -1))  # fmt: skip
        res = ergonomics.score(one)
        total, valid = 0.0, 0
        for a in ergonomics.ACTIVITIES:
            if bool(res.possible[a][0]):
                total = total + res.terms[a].sum()
                valid += 1
        loss = total / max(valid, 1)
        plain = plain + loss
        weighted = weighted + loss * weights[i]
    return plain / tokens.shape[0], weighted / tokens.shape[0]


def test_the_ergonomic_term_sums_over_tokens_as_the_reference_step_does():
    """Loss-only's ``mean(L_E)`` and full's ``mean(L_E E)`` equal the reference's batch ergonomic
    loss on the same logits, in value and in gradient; the per-token mean is that over the count."""
    from evalkit.generator.train import combine

    lays = _layouts()
    tokens, n_rows, gt, bounds = _token_batch(lays)
    logits = (3 * torch.randn(*tokens.shape, 257, generator=torch.Generator().manual_seed(3))).requires_grad_(True)
    weights = torch.tensor([0.2, 0.7, 0.5])
    ref_plain, ref_weighted = _reference_step(logits, tokens, gt, bounds, weights)
    le = ergoloss.ergonomic_term(logits, tokens, n_rows, gt, bounds)
    zero = torch.zeros(len(lays))
    ours_plain = combine("loss-only", zero, le, weights)
    ours_weighted = combine("full", zero, le, weights)
    assert float(ours_plain.detach()) == pytest.approx(float(ref_plain.detach()), rel=1e-5)
    assert float(ours_weighted.detach()) == pytest.approx(float(ref_weighted.detach()), rel=1e-5)
    (g_ref,) = torch.autograd.grad(ref_plain, logits, retain_graph=True)
    (g_ours,) = torch.autograd.grad(ours_plain, logits, retain_graph=True)
    assert torch.allclose(g_ours, g_ref, rtol=1e-4, atol=1e-7) and g_ref.abs().sum() > 0
    (g_ref,) = torch.autograd.grad(ref_weighted, logits, retain_graph=True)
    (g_ours,) = torch.autograd.grad(ours_weighted, logits)
    assert torch.allclose(g_ours, g_ref, rtol=1e-4, atol=1e-7)
    # the scale: 5 tokens per object row, so the sum is the per-token mean times 5 (rows - 1)
    assert ergoloss.replaced_counts(n_rows).tolist() == [5 * len(lay.objects) for lay in lays]
    assert float(le[0].detach()) > 5 * len(lays[0].objects) * 0.05  # a sum, not a mean of values below 1
