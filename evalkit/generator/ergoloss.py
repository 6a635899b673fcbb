"""The ergonomic term of LayoutEnhancer's training loss, for a whole batch in one scoring call.

For every predicted attribute token the expected value under a Gaussian window (sigma = 1 bin)
around the arg-max bin replaces that attribute in the ground-truth layout, and the modified layout
is scored with :mod:`evalkit.ergonomics`. A batch of 64 layouts with ~11 objects makes ~3,500
modified layouts per step, each differing from its ground truth in one object. Scoring them from
scratch repeats the expensive part, the exact overlap areas behind accessibility, for every
unchanged pair; :func:`replaced_scores` computes those areas once per ground-truth layout and
only the modified object's row and column per modified layout, then finishes with the ordinary
scoring code. Its result equals scoring the full modified layouts (tests check this).
"""

from __future__ import annotations

from dataclasses import replace

import torch

from evalkit import ergonomics, geometry
from evalkit.generator import tokens as tk
from evalkit.layout import NUM_CATEGORIES, THETA, D, LayoutBatch, W, X, Y, role_table

# Token slot (1..5 = theta, x, y, w, d) -> column of LayoutBatch.boxes.
SLOT_COLUMN = torch.tensor([-1, THETA, X, Y, W, D])


def expected_bins(logits: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
    """Expected bin under the value distribution windowed around its arg-max.

    logits : (..., vocab) — returns (...,) fractional bin in [0, 255], differentiable in the logits.
    The stop token is left out (a value slot holds a value); the window is
    ``exp(-((i - k) / sigma)^2 / 2)`` around the arg-max bin k, as in the reference implementation.
    """
    values = logits[..., : tk.VALUE_BINS]
    probs = torch.softmax(values, dim=-1)
    bins = torch.arange(tk.VALUE_BINS, dtype=probs.dtype, device=probs.device)
    k = values.detach().argmax(-1, keepdim=True).to(probs.dtype)
    window = torch.exp(-0.5 * ((bins - k) / sigma) ** 2)
    weighted = probs * window
    return (weighted * bins).sum(-1) / weighted.sum(-1).clamp_min(1e-30)


def _gather(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return t.index_select(0, idx)


def replaced_scores(batch: LayoutBatch, layout: torch.Tensor, obj: torch.Tensor, column: torch.Tensor,
                    value: torch.Tensor, cfg: ergonomics.ErgoConfig = ergonomics.DEFAULT,
                    ) -> ergonomics.ErgoResult:  # fmt: skip
    """Scores of R layouts, each ground-truth layout ``layout[r]`` of ``batch`` with
    ``boxes[obj[r], column[r]]`` set to ``value[r]``.

    layout, obj, column : (R,) long — value : (R,) float (may require grad)
    Equal to ``ergonomics.score`` of the modified layouts built in full.
    """
    B, N = batch.category.shape
    R = layout.shape[0]
    dev = batch.boxes.device
    # --- the ground truth's accessibility pieces, once per layout (constants: no gradient needed)
    with torch.no_grad():
        regions, rmask, kind = ergonomics.interaction_regions(batch, cfg)  # (B, N, 2, 5), (B, N, 2), (B, N)
        blocks = ergonomics._blockers(batch)  # (B, N, N)
        pair_mask = rmask.unsqueeze(-1) & blocks.unsqueeze(2)  # (B, N, 2, N)
        overlap = ergonomics.pairwise_overlap(regions.unsqueeze(3), batch.boxes[:, None, None], pair_mask)
        wanted = (rmask & (kind != ergonomics.REGION_OPENING).unsqueeze(-1)).reshape(B, N * 2)
        outside = geometry.box_outside_area(regions.reshape(B, N * 2, 5), batch.vertices, wanted).reshape(B, N, 2)
    # --- the modified layouts
    sel_obj = torch.arange(N, device=dev).unsqueeze(0) == obj.unsqueeze(1)  # (R, N)
    sel = sel_obj.unsqueeze(-1) & (torch.arange(5, device=dev).unsqueeze(0) == column.unsqueeze(1)).unsqueeze(1)
    boxes = torch.where(sel, value.to(batch.boxes.dtype).view(R, 1, 1), _gather(batch.boxes, layout))  # (R, N, 5)
    mod = replace(batch, category=_gather(batch.category, layout), boxes=boxes,
                  height=_gather(batch.height, layout), mask=_gather(batch.mask, layout),
                  vertices=_gather(batch.vertices, layout), vertex_mask=_gather(batch.vertex_mask, layout),
                  ids=[], room_types=[], metas=[])  # fmt: skip
    rows = torch.arange(R, device=dev)
    new_box = boxes[rows, obj]  # (R, 5)
    single = replace(mod, category=mod.category[rows, obj].unsqueeze(1), boxes=new_box.unsqueeze(1),
                     height=mod.height[rows, obj].unsqueeze(1),
                     mask=torch.ones(R, 1, dtype=torch.bool, device=dev))  # fmt: skip
    new_regions = ergonomics.interaction_regions(single, cfg)[0][:, 0]  # (R, 2, 5)
    # accessibility: only the modified object's row (its regions) and column (its footprint) change
    pm = _gather(pair_mask, layout)  # (R, N, 2, N)
    row = ergonomics.pairwise_overlap(new_regions.unsqueeze(2), boxes.unsqueeze(1), pm[rows, obj])  # (R, 2, N)
    col = ergonomics.pairwise_overlap(
        _gather(regions, layout), new_box.view(R, 1, 1, 5), pm[rows, :, :, obj]
    )  # (R, N, 2)
    ov = _gather(overlap, layout)  # (R, N, 2, N)
    ov = torch.where(sel_obj.view(R, 1, 1, N), col.unsqueeze(-1), ov)
    ov = torch.where(sel_obj.view(R, N, 1, 1), row.unsqueeze(1), ov)
    covered = ov.sum(-1)  # (R, N, 2)
    reg = torch.where(sel_obj.view(R, N, 1, 1), new_regions.unsqueeze(1), _gather(regions, layout))
    new_out = geometry.box_outside_area(new_regions, mod.vertices)  # (R, 2)
    out = torch.where(sel_obj.unsqueeze(-1), new_out.unsqueeze(1), _gather(outside, layout))
    kd, rm = _gather(kind, layout), _gather(rmask, layout)
    out = torch.where((kd == ergonomics.REGION_OPENING).unsqueeze(-1), torch.zeros_like(out), out)
    frac = (covered + out) / geometry.box_area(reg).clamp_min(1e-12)
    frac = torch.where(rm, frac.clamp(max=1.0), torch.zeros_like(frac))
    a0, a1 = frac.unbind(-1)
    per_obj = torch.where(kd == ergonomics.REGION_BED, torch.minimum(a0, a1),
                          torch.where(kd == ergonomics.REGION_OPENING, torch.maximum(a0, a1), a0))  # fmt: skip
    terms = {"access": ergonomics.access_term(per_obj, rm[..., 0], cfg)}
    # activities: a modified object outside an activity's roles leaves that term as the ground
    # truth's, so each activity is computed only for the layouts whose modified object it reads
    with torch.no_grad():
        gt_terms = ergonomics.activity_terms(batch, list(ergonomics.ACTIVITY_ROLES), cfg)
    moved = mod.category[rows, obj]
    for name, roles in ergonomics.ACTIVITY_ROLES.items():
        table = torch.zeros(NUM_CATEGORIES, dtype=torch.bool, device=dev)
        for role in roles:
            table |= role_table(role, dev)
        term, raw, poss = (t.index_select(0, layout) for t in gt_terms[name])
        sub = table[moved].nonzero().squeeze(-1)
        if sub.numel():
            part = replace(mod, category=mod.category[sub], boxes=mod.boxes[sub], height=mod.height[sub],
                           mask=mod.mask[sub], vertices=mod.vertices[sub],
                           vertex_mask=mod.vertex_mask[sub])  # fmt: skip
            t_sub, r_sub, _ = ergonomics.activity_terms(part, [name], cfg)[name]
            term = term.index_put((sub,), t_sub.to(term.dtype))
            raw = raw.index_put((sub,), r_sub.to(raw.dtype))
        terms[name] = (term, raw, poss)
    return ergonomics.combine_terms(terms, boxes.dtype)


def replacements(tokens: torch.Tensor, n_rows: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Every attribute token of every object row (the room row excluded) of a padded batch.

    tokens : (B, T) — n_rows : (B,) rows including the room row — returns layout (R,), row (R,)
    (1-based, the room is row 0), slot (R,) in 1..5, and the token position ``6 * row + slot``.
    """
    B = tokens.shape[0]
    max_rows = int(n_rows.max()) if B else 0
    r = torch.arange(1, max(max_rows, 1), device=tokens.device)
    s = torch.arange(1, tk.ROW, device=tokens.device)
    lay, row, slot = torch.meshgrid(torch.arange(B, device=tokens.device), r, s, indexing="ij")
    keep = row < n_rows.view(B, 1, 1)
    lay, row, slot = lay[keep], row[keep], slot[keep]
    return lay, row, slot, tk.ROW * row + slot


def replaced_counts(n_rows: torch.Tensor) -> torch.Tensor:
    """Number of replaced tokens per sample (B,): five attribute tokens per object row."""
    return (tk.ROW - 1) * (n_rows - 1).clamp_min(0)


def ergonomic_term(logits: torch.Tensor, tokens: torch.Tensor, n_rows: torch.Tensor, gt: LayoutBatch,
                   bounds: tk.Bounds, sigma: float = 1.0,
                   cfg: ergonomics.ErgoConfig = ergonomics.DEFAULT) -> torch.Tensor:  # fmt: skip
    """Per-sample ergonomic loss ``L_E`` (B,): the **sum** of ``ergo`` over the sample's modified
    layouts, one per replaced attribute token, as the reference implementation's training step
    takes it (shared/FORMATS.md §1). Divide by :func:`replaced_counts` for the per-token mean that
    training histories report.

    logits : (B, T, vocab) next-token logits (position t predicts token t + 1) — tokens : (B, T)
    gt : the ground truth as a batch whose object i is row i + 1 of the sequence, in the
    sequence's frame (the dequantised tokens, so a perfect prediction reproduces it).
    """
    lay, row, slot, pos = replacements(tokens, n_rows)
    if lay.numel() == 0:
        return logits.new_zeros(tokens.shape[0])
    pred = logits[lay, pos - 1]  # (R, vocab)
    bins = expected_bins(pred, sigma)
    lo, span = bounds.ranges(dtype=bins.dtype)
    lo, span = lo.to(bins.device), span.to(bins.device)
    value = lo[slot - 1] + bins / (tk.VALUE_BINS - 1) * span[slot - 1]
    res = replaced_scores(gt, lay, row - 1, SLOT_COLUMN.to(lay.device)[slot], value, cfg)
    return torch.zeros(tokens.shape[0], dtype=res.ergo.dtype, device=res.ergo.device).index_add(0, lay, res.ergo)
