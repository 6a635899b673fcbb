"""The decoding engine: counter-based random streams, nucleus sampling with forbidden tokens, the
per-object intersection check (the same verdict as evalkit.collisions), and the batched,
cached, phase-locked decoder with per-slot roll-back, checked token for token against a naive
decoder that recomputes the whole sequence at every step."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from evalkit import collisions
from evalkit.datasets import synthetic
from evalkit.generator import decode as dc
from evalkit.generator import tokens as tk
from evalkit.generator.model import LayoutTransformer, floor_plan_masks, preset
from evalkit.layout import CATEGORY_ID, Object, to_batch


def test_uniform_streams_are_deterministic_and_independent():
    keys = np.array([1, 1, 2, 2**63 + 5], dtype=np.uint64)
    u = dc.uniform(keys, np.array([0, 1, 0, 0], dtype=np.uint64))
    assert np.array_equal(u, dc.uniform(keys, np.array([0, 1, 0, 0], dtype=np.uint64)))
    assert len(set(u.tolist())) == 4 and ((u >= 0) & (u < 1)).all()
    many = dc.uniform(np.full(20000, 7, dtype=np.uint64), np.arange(20000, dtype=np.uint64))
    assert abs(many.mean() - 0.5) < 0.01 and abs((many < 0.1).mean() - 0.1) < 0.01


def test_nucleus_sampling_keeps_the_nucleus_and_drops_forbidden_tokens():
    probs = torch.tensor([0.5, 0.3, 0.15, 0.05])
    logits = probs.log().expand(4000, 4)
    u = torch.from_numpy(dc.uniform(np.full(4000, 3, dtype=np.uint64), np.arange(4000, dtype=np.uint64)))
    allowed = torch.ones(4000, 4, dtype=torch.bool)
    tok = dc.nucleus(logits, allowed, 0.9, u)  # nucleus {0, 1, 2}: 0.5 + 0.3 < 0.9 <= 0.95
    freq = torch.bincount(tok, minlength=4).double() / 4000
    assert freq[3] == 0 and freq[:3].tolist() == pytest.approx([0.5 / 0.95, 0.3 / 0.95, 0.15 / 0.95], abs=0.03)
    allowed[:, 0] = False  # a forbidden token is re-drawn: the rest of the nucleus, renormalised
    freq = torch.bincount(dc.nucleus(logits, allowed, 0.9, u), minlength=4).double() / 4000
    assert freq[0] == 0 and freq[3] == 0 and freq[1] == pytest.approx(0.3 / 0.45, abs=0.03)
    only = torch.zeros(1, 4, dtype=torch.bool)
    only[0, 3] = True  # nothing allowed in the nucleus: the likeliest allowed token
    assert int(dc.nucleus(probs.log().unsqueeze(0), only, 0.5, torch.tensor([0.7]))) == 3
    assert dc.nucleus(probs.log().expand(50, 4), torch.ones(50, 4, dtype=torch.bool), 1e-6, u[:50]).eq(0).all()


def test_the_new_object_check_agrees_with_the_collision_rule():
    rng = np.random.default_rng(0)
    layouts = synthetic.generate("bedroom", 60, split="val", seed=2)
    cases = []
    for lay in layouts:  # the last object moved at random, so some collide and some stick out
        *rest, last = lay.objects
        if last.is_opening:
            continue
        moved = Object(
            last.category, last.x + rng.normal(0, 0.8), last.y + rng.normal(0, 0.8), last.w, last.d, last.theta
        )
        cases.append(lay.with_objects((*rest, moved)))
    batch = to_batch(cases)
    rep = collisions.check(batch)
    n = batch.mask.sum(1) - 1
    expected = torch.tensor(
        [
            any(j == int(n[b]) for i, j, _ in rep.offending(b)) or float(rep.inside[b, n[b]]) < 0.8
            for b in range(len(cases))
        ]
    )
    R, K = len(cases), batch.category.shape[1]
    furn = collisions.furniture_mask(batch) & (torch.arange(K) < n.unsqueeze(1))
    boxes = torch.zeros(R, K, 5)
    cats = torch.zeros(R, K, dtype=torch.long)
    count = furn.sum(1)
    for b in range(R):  # the accepted furniture of each case, compacted
        idx = furn[b].nonzero().squeeze(-1)
        boxes[b, : len(idx)], cats[b, : len(idx)] = batch.boxes[b, idx], batch.category[b, idx]
    rows = torch.arange(R)
    got = dc.new_object_fails(batch.boxes[rows, n], batch.category[rows, n], boxes, cats, count, batch.vertices)
    assert got.tolist() == expected.tolist()
    assert 5 < int(expected.sum()) < R - 5


# ----------------------------------------------------------------------------------------------
# The engine against a naive decoder


def _model(floor_plan: bool = False) -> LayoutTransformer:
    """A random tiny model that mostly proposes beds and wardrobes and sometimes stops, so objects
    collide, get re-drawn and layouts end soon. Layer norm outputs have zero mean, so with ln_f's
    bias 0.3 a constant output row a gives the logit 0.3 C a whatever the input."""
    torch.manual_seed(3)
    extra = {"room_encoder": "small", "mask_size": 32, "room_mode": "add"} if floor_plan else {}
    m = LayoutTransformer(preset("tiny", dropout=0.0, tie_embeddings=False, **extra)).eval()
    with torch.no_grad():
        m.ln_f.bias.fill_(0.3)
        for token, logit in ((tk.STOP, 1.5), (CATEGORY_ID["bed"], 3.0), (CATEGORY_ID["wardrobe_cabinet"], 2.5)):
            m.lm_head.weight[token] = logit / (0.3 * m.cfg.n_embd)
    return m


def _jobs(bounds, model, n=4):
    layouts = synthetic.generate("bedroom", n, split="val", seed=5)
    jobs = []
    for i, lay in enumerate(layouts):
        cx, cy, rw, rd = tk.room_box(lay.floor_plan)
        ops = [o for o in lay.objects if o.is_opening]
        rows = [[0.0, 0, 0, rw, rd]] + [[o.theta, o.x - cx, o.y - cy, o.w, o.d] for o in ops]
        cats = torch.tensor([0] + [o.category_id for o in ops])
        prefix = tk.encode_rows(cats, torch.tensor(rows, dtype=torch.float64), bounds)[:-1]
        verts = torch.tensor(lay.floor_plan.vertices, dtype=torch.float32)
        mask = None
        if model.cfg.floor_plan:
            mask = floor_plan_masks(
                [verts.double() - torch.tensor([cx, cy], dtype=torch.float64)], model.cfg.mask_size
            )[0]
        jobs.append(dc.Job(prefix, 1000 + i, verts, (cx, cy), mask))
    return jobs


def naive(model, bounds, job, opt):
    """One layout, the whole sequence recomputed for every token; the engine's rules spelled out."""
    values, cat_free, cat_fixed = dc._allowed_tables()
    lo, span = bounds.ranges()
    room = model.encode_room(job.mask.unsqueeze(0)) if job.mask is not None else None
    seq, P = job.prefix.tolist(), len(job.prefix)
    key, draws, fails, restarts, rejected = job.key, 0, 0, 0, 0
    boxes, cats = [], []
    dead: dict[tuple[int, ...], set[int]] = {}  # tokens before a place -> categories a restart found a dead end at
    sampled = False  # an attempt backed up to the first object: the later ones draw its attributes
    replacing = False  # the object replaces a rejected one: with resample = "object" it draws its attributes

    def cats_allowed(place):
        ok = cat_fixed.clone()
        ok[list(dead.get(tuple(seq[:place]), ()))] = False
        return ok

    def logits_now():
        with torch.no_grad():
            return model(torch.tensor([seq]), room=room)[0, -1].float()

    def draw(lg, allowed):
        nonlocal draws
        u = torch.from_numpy(dc.uniform(np.array([key], dtype=np.uint64), np.array([draws], dtype=np.uint64)))
        draws += 1
        return int(dc.nucleus(lg.unsqueeze(0), allowed.unsqueeze(0), opt.top_p, u))

    while True:
        q = len(seq)
        lg = logits_now()
        if q % 6 == 0:
            cat_logits = lg
            if q == P:
                prefix_logits = lg
            tok = draw(lg, cats_allowed(q))
            tok = tk.STOP if q >= 126 else tok
            seq.append(tok)
            if tok == tk.STOP:
                return seq, rejected, restarts
            continue
        row_cat = seq[6 * (q // 6)]
        furniture = 3 <= row_cat < 31
        drawn = (sampled and 6 * (q // 6) == P) or (replacing and opt.resample == "object")
        tok = int(lg[:256].argmax()) if furniture and not drawn else draw(lg, values)
        seq.append(tok)
        if not (furniture and q % 6 == 5):
            continue
        v = lo + torch.tensor(seq[q - 4 : q + 1]).double() / 255 * span
        box = torch.tensor(
            [[v[1] + job.centre[0], v[2] + job.centre[1], v[3], v[4], v[0]]], dtype=torch.float64
        ).float()
        K = max(len(boxes), 1)
        bx = torch.zeros(1, K, 5)
        ct = torch.zeros(1, K, dtype=torch.long)
        for i, (b_, c_) in enumerate(zip(boxes, cats, strict=True)):
            bx[0, i], ct[0, i] = b_, c_
        bad = bool(dc.new_object_fails(box, torch.tensor([row_cat]), bx, ct, torch.tensor([len(boxes)]),
                                       job.vertices.unsqueeze(0), opt.threshold, opt.min_inside))  # fmt: skip
        if not bad:
            boxes.append(box[0])
            cats.append(row_cat)
            fails = 0
            replacing = False
            continue
        rejected += 1
        fails += 1
        start = q - 5
        if fails > opt.max_attempts:  # the attempt ends: give up after the last one, else start the next
            if restarts == opt.max_restarts:
                return seq[:start] + [tk.STOP], rejected, restarts
            if opt.restart == "avoid" and start - 6 > P:  # the last object it placed led nowhere
                dead.setdefault(tuple(seq[: start - 6]), set()).add(seq[start - 6])
            elif opt.restart == "avoid":  # it placed one object or none: draw the first one's attributes
                sampled = True
            restarts += 1
            fails = 0
            replacing = False
            key = int(dc.attempt_keys(np.array([job.key], dtype=np.uint64), np.array([restarts]))[0])
            draws = 0
            boxes, cats = [], []
            seq = seq[:P]
            cat_logits = prefix_logits
            tok = draw(prefix_logits, cats_allowed(P))
        else:
            seq = seq[:start]
            replacing = True
            tok = draw(cat_logits, cats_allowed(start))
        seq.append(tok)
        if tok == tk.STOP:
            return seq, rejected, restarts


@pytest.mark.parametrize(
    "floor_plan,slots,attempts,restarts,restart,resample",
    [
        (False, 3, 5, 1, "avoid", "category"),
        (True, 2, 5, 1, "avoid", "category"),
        (False, 40, 5, 1, "avoid", "category"),
        (False, 40, 2, 4, "avoid", "category"),
        (True, 20, 1, 6, "avoid", "category"),
        (False, 3, 5, 1, "repeat", "category"),
        (False, 40, 2, 4, "repeat", "category"),
        (False, 3, 5, 1, "avoid", "object"),
        (True, 2, 5, 1, "avoid", "object"),
        (False, 40, 2, 4, "avoid", "object"),
        (True, 20, 1, 6, "avoid", "object"),
        (False, 40, 2, 4, "repeat", "object"),
    ],
)
def test_the_batched_engine_decodes_exactly_what_a_naive_decoder_does(floor_plan, slots, attempts, restarts, restart,
                                                                       resample):  # fmt: skip
    """With fewer slots than layouts, slots are reused; with more, spare slots decode speculative
    retries (and, when restarts do not depend on the attempts before them, the next attempts of
    layouts that restarted); with few attempts, layouts restart and give up — whatever happens,
    every layout is what the one-token-at-a-time rules give."""
    model = _model(floor_plan)
    bounds = tk.Bounds((-3.0, -3.0, 0.1, 0.05), (3.0, 3.0, 6.0, 6.0))
    opt = dc.DecodeOptions(max_attempts=attempts, max_restarts=restarts, slots=slots, restart=restart,
                           resample=resample)  # fmt: skip
    jobs = _jobs(bounds, model, n=4)
    stats = dc.DecodeStats()
    results = dc.decode(model, bounds, jobs, opt, stats)
    assert stats.rejected > 0 and stats.checks > 0  # roll-backs happened
    # with arg-max replacements a category that failed at a place is drawn there again, and known
    assert stats.known_repeats > 0 if resample == "category" else stats.replacements > 0
    # spare slots fork the retries of arg-max attempts (a first object that is drawn never forks)
    assert stats.forks > 0 or stats.first_drawn > 0 if slots > len(jobs) else True
    assert stats.first_drawn > 0 if restart == "avoid" and resample == "category" else True
    assert stats.first_drawn == 0 if restart == "repeat" else True
    if slots > len(jobs) and restarts > 1 and restart == "repeat":  # attempts decoded side by side, some dropped
        assert stats.ahead > 0 and stats.cancelled > 0
    for job, res in zip(jobs, results, strict=True):
        seq, rejected, restarts = naive(model, bounds, job, opt)
        assert res.tokens.tolist() == seq
        assert (res.rejected, res.attempts) == (rejected, restarts + 1)
    assert sum(r.attempts for r in results) > len(results)  # some restarted


def test_layouts_do_not_depend_on_their_batch():
    model = _model()
    bounds = tk.Bounds((-3.0, -3.0, 0.1, 0.05), (3.0, 3.0, 6.0, 6.0))
    jobs = _jobs(bounds, model, n=6)
    opt = dc.DecodeOptions(max_attempts=2, max_restarts=1, slots=6)
    together = dc.decode(model, bounds, jobs, opt)
    alone = dc.decode(model, bounds, [jobs[4]], dc.DecodeOptions(max_attempts=2, max_restarts=1, slots=1))
    reordered = dc.decode(model, bounds, jobs[::-1], dc.DecodeOptions(max_attempts=2, max_restarts=1, slots=4))
    assert alone[0].tokens.tolist() == together[4].tokens.tolist()
    assert [r.tokens.tolist() for r in reordered[::-1]] == [r.tokens.tolist() for r in together]
    assert math.isfinite(sum(r.seconds for r in together))


@pytest.mark.parametrize("resample", ["object", "category"])
def test_variations_of_one_condition_share_what_failed_where_without_changing_a_layout(resample):
    """Failures are remembered per place (the tokens before it) within a group of jobs that differ
    only in their random stream: fewer objects are decoded, every layout stays what it was (with
    drawn replacements too: only a place's first, arg-max candidate is ever a known failure)."""
    model = _model()
    bounds = tk.Bounds((-3.0, -3.0, 0.1, 0.05), (3.0, 3.0, 6.0, 6.0))
    base = _jobs(bounds, model, n=2)
    jobs = [dc.Job(j.prefix, 7000 + 10 * i + v, j.vertices, j.centre, j.mask)
            for i, j in enumerate(base) for v in range(4)]  # fmt: skip
    opt = dc.DecodeOptions(max_attempts=3, max_restarts=3, slots=4, resample=resample)
    together = dc.DecodeStats()
    res = dc.decode(model, bounds, jobs, opt, together)
    alone = dc.DecodeStats()
    for job, r in zip(jobs, res, strict=True):
        one = dc.decode(model, bounds, [job], dataclasses.replace(opt, slots=1), alone)[0]
        seq, rejected, restarts = naive(model, bounds, job, opt)
        assert r.tokens.tolist() == one.tokens.tolist() == seq
        assert (r.rejected, r.attempts) == (one.rejected, one.attempts) == (rejected, restarts + 1)
    assert dc._groups(jobs) == [0] * 4 + [1] * 4
    assert together.rejected == alone.rejected and together.checks < alone.checks


@pytest.mark.parametrize("slots", [4, 64])
def test_restarts_that_avoid_their_dead_ends_decode_what_the_naive_rules_give(slots):
    """A small trained model (tests/fixtures/tiny-bedroom.pt) places its first objects and then
    gets stuck, so its restarts leave dead ends behind (the random test model only ever fails at
    its first object): the engine, slots reused or spare slots forking, gives the naive decoder's
    layouts, counts and attempts."""
    from evalkit.generator.sampler import LayoutEnhancerSampler

    s = LayoutEnhancerSampler(str(Path(__file__).parent.parent / "fixtures" / "tiny-bedroom.pt"))
    conditions = [lay.condition() for lay in synthetic.generate("bedroom", 3, split="val", seed=3)]
    jobs = [dataclasses.replace(s._job(c, 0), key=100 + 7 * i + v) for i, c in enumerate(conditions) for v in range(3)]
    opt = dc.DecodeOptions(max_attempts=2, max_restarts=3, slots=slots)
    stats = dc.DecodeStats()
    results = dc.decode(s.ckpt.model, s.ckpt.bounds, jobs, opt, stats)
    assert stats.dead_ends > 0
    if slots < len(jobs):  # the queue dealt the floor plans round-robin and moved restarting ones forward
        assert dc._round_robin(dc._groups(jobs)) == [0, 3, 6, 1, 4, 7, 2, 5, 8] and stats.promoted > 0
    for job, res in zip(jobs, results, strict=True):
        seq, rejected, restarts = naive(s.ckpt.model, s.ckpt.bounds, job, opt)
        assert res.tokens.tolist() == seq
        assert (res.rejected, res.attempts) == (rejected, restarts + 1)
