"""Batched decoding of layouts with a key/value cache and the intersection check after each object.

Many layouts decode side by side in fixed slots. Each slot has its own length, so a rejected object
is rolled back in its own slot (its length drops by six; its stale cache entries are masked and
later overwritten) while the other slots carry on; no prefix is ever recomputed, because the
category distribution at the start of each object is kept and the new category is drawn from it.

Slots advance in phase: at global step s a slot feeds position p only when ``p % 6 == s % 6``; a
slot that rolled back waits a step. So every slot finishes its objects at the same steps, and the
intersection check runs as one batched call every sixth step instead of at every step.
A finished slot takes the next layout from the queue (continuous batching).

Two things make re-sampling cheap without changing what it gives. With arg-max attributes an
object is a function of its category and the tokens before it, so a category that already failed
at a place fails again: it is counted without being decoded. And when spare slots exist (at the
end, when the queue is empty), a failing slot's next candidates — the categories its stream would
draw after each further failure — decode side by side in copies of the slot, and the first one in
draw order that passes wins, with the stream's counter set as if they had been tried in turn.

Each layout draws from its own counter-based random stream, keyed by (seed, condition, variation):
what a layout becomes does not depend on the other layouts of the batch, the batch size or the
number of workers (up to float rounding in the model's matrix products, which would flip a sample
only at an exact tie; for the shipped models the logits are bit-identical across batch sizes and
thread counts). tests/generator/test_decode.py checks all of this token for token against a naive
decoder that recomputes the whole sequence for every token.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from evalkit import collisions, geometry
from evalkit.ergonomics import pairwise_overlap
from evalkit.generator import tokens as tk
from evalkit.generator.model import KVCache, LayoutTransformer
from evalkit.layout import CATEGORY_ID, NUM_CATEGORIES, LayoutBatch

_FURNITURE = torch.zeros(tk.VOCAB_SIZE, dtype=torch.bool)
_FURNITURE[3:NUM_CATEGORIES] = True  # categories other than room, door, window
_MAX_FURNITURE = tk.MAX_ROWS - 1
FREE, FORK = -1, -2  # slot.job values besides a job index: unused, or a speculative retry of another slot


@dataclass(frozen=True)
class DecodeOptions:
    """How tokens are chosen and objects checked.

    ``top_p``: nucleus mass for categories and for room, door and window attributes;
    ``attributes``: ``argmax`` or ``nucleus`` for the other objects' attributes;
    ``intersection_check``: the rule of :mod:`evalkit.collisions` (and ``min_inside`` inside the
    room) after each object; ``max_attempts``: failures of one object before the layout restarts;
    ``max_restarts``: restarts before a layout keeps the objects accepted so far and stops.
    """

    top_p: float = 0.9
    attributes: str = "argmax"
    intersection_check: bool = True
    max_attempts: int = 20
    max_restarts: int = 5
    threshold: float = collisions.THRESHOLD
    min_inside: float = collisions.MIN_INSIDE
    slots: int = 256


@dataclass
class Job:
    """One layout to decode.

    ``prefix``: the forced tokens (the room row and the condition's door and window rows, or just
    the room category for an unconditional layout); ``vertices``: the floor plan in world
    coordinates (None: taken from the generated room row); ``centre``: world position of the token
    frame's origin; ``mask``: the floor-plan encoder's input; ``key``: the random stream.
    """

    prefix: torch.Tensor
    key: int
    vertices: torch.Tensor | None = None
    centre: tuple[float, float] = (0.0, 0.0)
    mask: torch.Tensor | None = None
    fixed_openings: bool = True
    fixed_boxes: torch.Tensor | None = None  # (K, 5) float32 world: fixed furniture, checked against
    fixed_cats: torch.Tensor | None = None  # (K,)


@dataclass
class JobResult:
    tokens: torch.Tensor  # up to and including the stop token
    attempts: int  # times the layout was started (1 + restarts)
    rejected: int  # objects rejected by the check
    gave_up: bool  # restarts ran out; the layout keeps what it had
    seconds: float
    steps: int = 0


@dataclass
class DecodeStats:
    steps: int = 0
    checks: int = 0
    rejected: int = 0
    seconds: float = 0.0
    check_seconds: float = 0.0
    known_repeats: int = 0  # rejections of a category that had already failed at that place (not decoded)
    forks: int = 0  # speculative retries decoded in spare slots
    compactions: list[int] = field(default_factory=list)
    busy: list[int] = field(default_factory=list)  # slots in use at each step

    @property
    def tail_steps(self) -> int:
        """Steps at which fewer than a quarter of the first step's slots were in use."""
        return sum(1 for b in self.busy if self.busy and b * 4 < self.busy[0])


# ----------------------------------------------------------------------------------------------
# Counter-based random numbers: uniform(key, counter), vectorised (SplitMix64 finaliser)

_M1, _M2, _GOLD = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB), np.uint64(0x9E3779B97F4A7C15)


def uniform(keys: np.ndarray, counters: np.ndarray) -> np.ndarray:
    """Uniform floats in [0, 1) from uint64 ``keys`` and ``counters`` (same shape)."""
    with np.errstate(over="ignore"):
        z = keys.astype(np.uint64) + (counters.astype(np.uint64) + np.uint64(1)) * _GOLD
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def nucleus(logits: torch.Tensor, allowed: torch.Tensor, top_p: float, u: torch.Tensor) -> torch.Tensor:
    """Nucleus sampling by inverse CDF with given uniforms.

    The nucleus is taken on the full distribution (the smallest set of most likely tokens holding
    ``top_p`` of the mass); tokens not ``allowed`` are then dropped from it, which is what
    re-sampling a forbidden token until an allowed one comes amounts to. Where the nucleus holds
    no allowed token, the most likely allowed token is taken.
    logits, allowed : (R, V) — u : (R,) float64 in [0, 1) — returns (R,) long
    """
    probs = torch.softmax(logits.double(), dim=-1)
    sp, order = probs.sort(dim=-1, descending=True, stable=True)
    keep = ((sp.cumsum(-1) - sp) < top_p) & allowed.gather(-1, order)
    empty = ~keep.any(-1)
    if empty.any():
        best = torch.where(allowed, probs, torch.full_like(probs, -1.0)).argmax(-1)
        keep[empty] = order[empty] == best[empty].unsqueeze(-1)
    w = torch.where(keep, sp, torch.zeros_like(sp))
    c = w.cumsum(-1)
    target = u.to(c.dtype) * c[:, -1]
    idx = (c <= target.unsqueeze(-1)).sum(-1).clamp(max=logits.shape[-1] - 1)
    return order.gather(-1, idx.unsqueeze(-1)).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# The intersection check of one new object against a slot's accepted furniture


def new_object_fails(new_box: torch.Tensor, new_cat: torch.Tensor, boxes: torch.Tensor, cats: torch.Tensor,
                     count: torch.Tensor, vertices: torch.Tensor, threshold: float = collisions.THRESHOLD,
                     min_inside: float = collisions.MIN_INSIDE) -> torch.Tensor:  # fmt: skip
    """Whether a new furniture object breaks the intersection rule with the accepted furniture or
    lies less than ``min_inside`` inside the floor plan — the pairs and the inside measure of
    :func:`evalkit.collisions.check`, computed the same way, for the new object only.

    new_box (R, 5) float32 world — new_cat (R,) — boxes (R, K, 5), cats (R, K), count (R,)
    vertices (R, V, 2) — returns (R,) bool
    """
    R, K = cats.shape
    exist = torch.arange(K).unsqueeze(0) < count.unsqueeze(1)
    cand = exist & ~collisions.EXEMPT[cats, new_cat.unsqueeze(1)]
    # the accepted objects come first in the layout, so they are "a" and the new one "b"
    inter = pairwise_overlap(boxes, new_box.unsqueeze(1).expand(R, K, 5), cand)
    area_k, area_new = geometry.box_area(boxes), geometry.box_area(new_box).unsqueeze(1)
    smaller = torch.minimum(area_k, area_new).clamp_min(1e-12)
    ratio = torch.where(cand, inter / smaller, torch.zeros_like(inter))
    collide = (cand & (ratio > threshold)).any(1)
    ones = torch.ones(R, 1, dtype=torch.bool)
    single = LayoutBatch(new_cat.view(R, 1), new_box.view(R, 1, 5), torch.full((R, 1), float("nan")), ones,
                         vertices, torch.ones(vertices.shape[:2], dtype=torch.bool))  # fmt: skip
    inside = collisions.inside_fraction(single)[:, 0]
    return collide | (inside < min_inside)


# ----------------------------------------------------------------------------------------------


class _Slots:
    """Per-slot decoding state (all tensors indexed by slot)."""

    def __init__(self, n: int, model: LayoutTransformer, v_max: int):
        C, V = model.cfg.n_embd, tk.VOCAB_SIZE
        self.n = n
        self.job = torch.full((n,), -1, dtype=torch.long)
        self.seq = torch.full((n, tk.SEQ_LEN + 1), tk.STOP, dtype=torch.long)
        self.prefix = torch.full((n, tk.SEQ_LEN + 1), tk.STOP, dtype=torch.long)
        self.prefix_len = torch.zeros(n, dtype=torch.long)
        self.length = torch.zeros(n, dtype=torch.long)
        self.cat_logits = torch.zeros(n, V)
        self.prefix_logits = torch.zeros(n, V)
        self.fails = torch.zeros(n, dtype=torch.long)
        self.restarts = torch.zeros(n, dtype=torch.long)
        self.rejected = torch.zeros(n, dtype=torch.long)
        self.fixed = torch.ones(n, dtype=torch.bool)
        self.boxes = torch.zeros(n, _MAX_FURNITURE, 5)
        self.cats = torch.zeros(n, _MAX_FURNITURE, dtype=torch.long)
        self.count = torch.zeros(n, dtype=torch.long)
        self.n_fixed_furniture = torch.zeros(n, dtype=torch.long)
        self.failed = torch.zeros(n, V, dtype=torch.bool)  # categories that failed at the current object
        self.failed_first = torch.zeros(n, V, dtype=torch.bool)  # ... as the first object after the prefix
        self.vertices = torch.zeros(n, v_max, 2)
        self.centre = torch.zeros(n, 2, dtype=torch.float64)
        self.room = torch.zeros(n, 5, C) if model.cfg.floor_plan else None
        self.keys = np.zeros(n, dtype=np.uint64)
        self.draws = np.zeros(n, dtype=np.uint64)
        self.started = np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)

    def keep(self, idx: torch.Tensor) -> None:
        for name, val in vars(self).items():
            if isinstance(val, torch.Tensor):
                setattr(self, name, val[idx].contiguous())
            elif isinstance(val, np.ndarray):
                setattr(self, name, val[idx.numpy()].copy())
        self.n = len(idx)


@functools.cache
def _allowed_tables() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Tokens allowed at value positions, at free category positions, and at category positions
    when the condition fixes the doors and windows (built once; never modified)."""
    V = tk.VOCAB_SIZE
    values = torch.zeros(V, dtype=torch.bool)
    values[: tk.VALUE_BINS] = True
    cat_free = torch.zeros(V, dtype=torch.bool)
    cat_free[1:NUM_CATEGORIES] = True
    cat_free[tk.STOP] = True
    cat_fixed = cat_free.clone()
    cat_fixed[[CATEGORY_ID["door"], CATEGORY_ID["window"]]] = False
    return values, cat_free, cat_fixed


@torch.no_grad()
def decode(model: LayoutTransformer, bounds: tk.Bounds, jobs: list[Job], options: DecodeOptions = DecodeOptions(),
           stats: DecodeStats | None = None) -> list[JobResult]:  # fmt: skip
    """Decode every job; results in the order of ``jobs``."""
    stats = stats if stats is not None else DecodeStats()
    t_start = time.perf_counter()
    model.eval()
    results: list[JobResult | None] = [None] * len(jobs)
    if not jobs:
        return []
    v_max = max([len(j.vertices) for j in jobs if j.vertices is not None] + [4])
    # spare slots beyond the jobs let the last, hardest layouts try their objects side by side
    spare = _SPARE if options.intersection_check and options.attributes == "argmax" else 0
    S = max(1, min(options.slots, len(jobs) + spare))
    slots = _Slots(S, model, v_max)
    cache = KVCache(model.cfg, S, device=None)
    values_ok, cat_free, cat_fixed = _allowed_tables()
    lo, span = bounds.ranges()
    queue = 0  # next job to assign
    step = 0
    chains: dict[int, _Chain] = {}  # parent slot -> its speculative retries
    furniture_argmax = options.attributes == "argmax"
    while True:
        phase = step % tk.ROW
        # --- assign waiting jobs to free slots
        free = (slots.job == FREE).nonzero().squeeze(-1)
        if len(free) and queue < len(jobs):
            take = free[: len(jobs) - queue]
            new_jobs = list(range(queue, queue + len(take)))
            queue += len(take)
            _assign(slots, take, [jobs[i] for i in new_jobs], new_jobs, model)
        active = slots.job != FREE
        n_active = int(active.sum())
        if not n_active:
            break
        # the tail: stop computing for most finished slots, but keep some spare for speculative retries
        target = max(2 * n_active, _SPARE)
        if queue >= len(jobs) and target < slots.n and n_active * 2 <= slots.n:
            spare = (~active).nonzero().squeeze(-1)[: target - n_active]
            keep = torch.cat([active.nonzero().squeeze(-1), spare]).sort().values
            slots.keep(keep)
            cache.keep(keep)
            chains = _renumber(chains, keep)
            stats.compactions.append(len(keep))
            active = slots.job != FREE
        # --- one model step for every slot; slots out of phase feed too, but their output is unused
        pos = (slots.length - 1).clamp_min(0)
        tokens = slots.seq.gather(1, pos.unsqueeze(1)).squeeze(1)
        tokens = torch.where(active, tokens, torch.zeros_like(tokens))
        logits = model.step(tokens, pos, cache, slots.room).float()  # (S, V)
        step += 1
        stats.steps += 1
        stats.busy.append(n_active)
        adv = active & (pos % tk.ROW == phase) & (slots.length > 0)
        if not adv.any():
            continue
        a = adv.nonzero().squeeze(-1)
        q = slots.length[a]  # the position each advancing slot fills now
        lg = logits[a]
        forced = q < slots.prefix_len[a]
        is_cat = (q % tk.ROW == 0) & ~forced
        row_cat = slots.seq[a, (q // tk.ROW) * tk.ROW]
        furn_attr = ~forced & ~is_cat & _FURNITURE[row_cat]
        use_argmax = furn_attr if furniture_argmax else torch.zeros_like(furn_attr)
        need_draw = ~forced & ~use_argmax
        allowed = torch.where(is_cat.unsqueeze(1), torch.where(slots.fixed[a].unsqueeze(1), cat_fixed, cat_free),
                              values_ok)  # fmt: skip
        tok = torch.where(forced, slots.prefix[a, q.clamp(max=tk.SEQ_LEN)], torch.zeros_like(q))
        if use_argmax.any():
            am = lg[:, : tk.VALUE_BINS].argmax(-1)
            tok = torch.where(use_argmax, am, tok)
        if need_draw.any():
            d = need_draw.nonzero().squeeze(-1)
            u = _draw(slots, a[d])
            tok[d] = nucleus(lg[d], allowed[d], options.top_p, u)
        tok = torch.where(is_cat & (q >= tk.SEQ_LEN - 1), torch.full_like(tok, tk.STOP), tok)
        # keep the category distribution of each object's start, to redraw from after a roll-back
        slots.cat_logits[a[is_cat]] = lg[is_cat]
        at_prefix = q == slots.prefix_len[a]
        slots.prefix_logits[a[at_prefix]] = lg[at_prefix]
        slots.seq[a, q] = tok
        slots.length[a] = q + 1
        slots.steps[a.numpy()] += 1
        # an unconditional layout's floor plan is its generated room row
        room_done = (q == tk.ROW - 1) & (slots.prefix_len[a] < tk.ROW)
        if room_done.any():
            _room_from_row(slots, a[room_done], lo, span)
        # --- the intersection check, for slots that just completed a furniture object
        done_obj = furn_attr & (q % tk.ROW == tk.ROW - 1)
        if done_obj.any():
            _accept_or_reject(slots, cache, a[done_obj], options, lo, span, stats, chains, queue >= len(jobs))
        # --- finished layouts
        fin = (slots.job >= 0) & (slots.length > 0)  # forks never finish: they win or are dropped
        last = slots.seq.gather(1, (slots.length - 1).clamp_min(0).unsqueeze(1)).squeeze(1)
        fin &= last == tk.STOP
        for s in fin.nonzero().squeeze(-1).tolist():
            j = int(slots.job[s])
            results[j] = JobResult(slots.seq[s, : slots.length[s]].clone(), int(slots.restarts[s]) + 1,
                                   int(slots.rejected[s]), bool(slots.restarts[s] > options.max_restarts),
                                   time.perf_counter() - slots.started[s], int(slots.steps[s]))  # fmt: skip
            slots.job[s] = FREE
    stats.seconds += time.perf_counter() - t_start
    return results  # type: ignore[return-value]


def _draw(slots: _Slots, idx: torch.Tensor) -> torch.Tensor:
    i = idx.numpy()
    u = uniform(slots.keys[i], slots.draws[i])
    slots.draws[i] += np.uint64(1)
    return torch.from_numpy(u)


def _assign(slots: _Slots, where: torch.Tensor, jobs: list[Job], ids: list[int], model: LayoutTransformer) -> None:
    now = time.perf_counter()
    for s, job, jid in zip(where.tolist(), jobs, ids, strict=True):
        n = len(job.prefix)
        slots.job[s] = jid
        slots.prefix[s] = tk.STOP
        slots.prefix[s, :n] = job.prefix
        slots.prefix_len[s] = n
        slots.seq[s] = tk.STOP
        slots.seq[s, 0] = job.prefix[0]
        slots.length[s] = 1
        for t in (slots.fails, slots.restarts, slots.rejected, slots.count):
            t[s] = 0
        slots.failed[s] = False
        slots.failed_first[s] = False
        if job.fixed_boxes is not None and len(job.fixed_boxes):
            k = len(job.fixed_boxes)
            slots.boxes[s, :k] = job.fixed_boxes
            slots.cats[s, :k] = job.fixed_cats
            slots.count[s] = k
        slots.n_fixed_furniture[s] = slots.count[s]
        slots.fixed[s] = job.fixed_openings
        slots.centre[s] = torch.tensor(job.centre, dtype=torch.float64)
        if job.vertices is not None:
            v = job.vertices.to(torch.float32)
            slots.vertices[s] = torch.cat([v, v[-1:].expand(slots.vertices.shape[1] - len(v), 2)])
        slots.keys[s] = np.uint64(job.key)
        slots.draws[s] = 0
        slots.started[s] = now
        slots.steps[s] = 0
    if slots.room is not None:
        masks = torch.stack([j.mask for j in jobs])
        slots.room[where] = model.encode_room(masks.to(next(model.parameters()).dtype))


def _room_from_row(slots: _Slots, idx: torch.Tensor, lo: torch.Tensor, span: torch.Tensor) -> None:
    vals = lo + slots.seq[idx, 1 : tk.ROW].double() / (tk.VALUE_BINS - 1) * span  # theta, x, y, w, d
    x, y, w, d = vals[:, 1], vals[:, 2], vals[:, 3].clamp_min(1e-3), vals[:, 4].clamp_min(1e-3)
    corner = lambda sx, sy: torch.stack([x + sx * w / 2, y + sy * d / 2], -1)  # noqa: E731
    rect = torch.stack([corner(-1, -1), corner(1, -1), corner(1, 1), corner(-1, 1)], 1)  # counter-clockwise
    V = slots.vertices.shape[1]
    rect = torch.cat([rect, rect[:, -1:].expand(-1, V - 4, 2)], 1) if V > 4 else rect
    slots.vertices[idx] = rect.to(torch.float32)


@dataclass
class _Chain:
    """Speculative retries of one slot's object: the candidates its random stream would give next,
    in draw order, each ``(kind, fork slot or -1, category, draw counter after it)`` with kind
    ``cand`` (decoded in a fork), ``known`` (a category that already failed here) or ``stop``."""

    pos: int
    items: list[tuple[str, int, int, int]]


_SPARE = 64  # slots kept in the tail for speculative retries


def _renumber(chains: dict[int, _Chain], keep: torch.Tensor) -> dict[int, _Chain]:
    """The chains after keeping only the slots ``keep`` (sorted; it holds every busy slot)."""
    new = {old: i for i, old in enumerate(keep.tolist())}
    return {new[s_]: _Chain(ch.pos, [(kind, new[f] if f >= 0 else -1, c, after) for kind, f, c, after in ch.items])
            for s_, ch in chains.items()}  # fmt: skip


def _accept_or_reject(slots: _Slots, cache: KVCache, idx: torch.Tensor, options: DecodeOptions,
                      lo: torch.Tensor, span: torch.Tensor, stats: DecodeStats, chains: dict[int, _Chain],
                      may_fork: bool) -> None:  # fmt: skip
    start = slots.length[idx] - tk.ROW
    fails = _check(slots, idx, options, lo, span, stats)
    cat = slots.seq[idx, start]
    fork = slots.job[idx] == FORK
    passed = {int(i): not bool(f) for i, f in zip(idx[fork].tolist(), fails[fork].tolist(), strict=True)}
    # parents with speculative retries: the first candidate in draw order that passed wins
    retry: list[tuple[int, int]] = []
    chained = torch.zeros(len(idx), dtype=torch.bool)
    for n, (s_, failed_, st_, c_) in enumerate(
        zip(idx.tolist(), fails.tolist(), start.tolist(), cat.tolist(), strict=True)
    ):
        chain = chains.pop(s_, None)
        if chain is None:
            continue
        chained[n] = True
        forks = [f for _, f, _, _ in chain.items if f >= 0]
        stats.forks += len(forks)
        if not failed_:
            slots.job[forks] = FREE
            continue
        failures, winner, end = 1, None, chain.items[-1][3]
        slots.failed[s_, c_] = True
        for kind, f, c, after in chain.items:
            if kind == "cand" and passed[f]:
                winner = ("fork", f, after)
                break
            if kind == "stop":
                winner = ("stop", -1, after)
                break
            failures += 1
            slots.failed[s_, c] = True
        slots.job[[g for g in forks if winner is None or g != winner[1]]] = FREE
        if winner is None:  # every candidate failed: the slot goes on as after the last of them
            slots.rejected[s_] += failures - 1
            slots.fails[s_] += failures - 1
            stats.rejected += failures - 1
            slots.draws[s_] = np.uint64(end)
            retry.extend(_after_failure(slots, torch.tensor([s_]), torch.tensor([st_]), options, stats))
            continue
        stats.rejected += failures
        kind, f, after = winner
        if kind == "stop":  # the stream's next choice was to end the layout here
            slots.rejected[s_] += failures
            slots.seq[s_, st_] = tk.STOP
            slots.length[s_] = st_ + 1
            slots.draws[s_] = np.uint64(after)
            continue
        slots.rejected[f] = slots.rejected[s_] + failures  # the fork takes the layout over
        _keep_first_place_failures(slots, torch.tensor([f]), torch.tensor([st_]), slots.failed[s_ : s_ + 1])
        slots.draws[f] = np.uint64(after)
        slots.job[f] = slots.job[s_]
        slots.job[s_] = FREE
    normal = fails & ~fork & ~chained
    bad = idx[normal]
    if len(bad):
        slots.failed[bad, cat[normal]] = True
        retry.extend(_after_failure(slots, bad, start[normal], options, stats))
    if may_fork and options.attributes == "argmax" and retry:
        _speculate(slots, cache, retry, options, chains)


def _check(slots: _Slots, idx: torch.Tensor, options: DecodeOptions, lo: torch.Tensor, span: torch.Tensor,
           stats: DecodeStats) -> torch.Tensor:  # fmt: skip
    """Check the objects that end the slots ``idx`` and accept those that pass; (R,) bool failed."""
    start = slots.length[idx] - tk.ROW
    rows = slots.seq[idx.unsqueeze(1), start.unsqueeze(1) + torch.arange(tk.ROW)]  # (R, 6)
    vals = lo + rows[:, 1:].double() / (tk.VALUE_BINS - 1) * span  # theta, x, y, w, d (float64)
    world = torch.stack([vals[:, 1] + slots.centre[idx, 0], vals[:, 2] + slots.centre[idx, 1],
                         vals[:, 3], vals[:, 4], vals[:, 0]], -1)  # fmt: skip
    box = world.to(torch.float32)  # what a layout file read back gives the collision check
    cat = rows[:, 0]
    if options.intersection_check:
        t0 = time.perf_counter()
        fails = new_object_fails(box, cat, slots.boxes[idx], slots.cats[idx], slots.count[idx],
                                 slots.vertices[idx], options.threshold, options.min_inside)  # fmt: skip
        stats.check_seconds += time.perf_counter() - t0
        stats.checks += len(idx)
    else:
        fails = torch.zeros(len(idx), dtype=torch.bool)
    _accept(slots, idx[~fails], box[~fails], cat[~fails])  # forks too: a winning fork keeps its object
    return fails


def _accept(slots: _Slots, ok: torch.Tensor, box: torch.Tensor, cat: torch.Tensor) -> None:
    if not len(ok):
        return
    c = slots.count[ok].clamp(max=_MAX_FURNITURE - 1)
    slots.boxes[ok, c] = box
    slots.cats[ok, c] = cat
    slots.count[ok] += 1
    slots.fails[ok] = 0
    slots.failed[ok] = False


def _speculate(slots: _Slots, cache: KVCache, retry: list[tuple[int, int]], options: DecodeOptions,
               chains: dict[int, _Chain]) -> None:  # fmt: skip
    """Give slots that are retrying an object forks for the candidates their streams would draw
    next if the current one fails (drawn now, from the same counters, in the same order)."""
    free = (slots.job == FREE).nonzero().squeeze(-1).tolist()
    retry = [(s_, p) for s_, p in retry if slots.fixed[s_] and int(slots.job[s_]) >= 0]
    if not free or not retry:
        return
    _, _, cat_fixed = _allowed_tables()
    per = max(1, len(free) // len(retry))
    for n, (s_, pos) in enumerate(retry):
        budget = min(per, len(free)) if n < len(retry) - 1 else len(free)
        assumed = int(slots.fails[s_]) + 1  # if the current candidate fails
        if budget <= 0 or assumed > options.max_attempts:
            continue
        k = options.max_attempts + 1 - assumed  # draws before the failures would force a restart
        counters = np.uint64(int(slots.draws[s_])) + np.arange(k, dtype=np.uint64)
        u = torch.from_numpy(uniform(np.full(k, slots.keys[s_], dtype=np.uint64), counters))
        cand = nucleus(slots.cat_logits[s_].expand(k, -1), cat_fixed.expand(k, -1), options.top_p, u).tolist()
        seen = set(slots.failed[s_].nonzero().squeeze(-1).tolist()) | {int(slots.seq[s_, pos])}
        items: list[tuple[str, int, int, int]] = []
        for j, c in enumerate(cand):
            after = int(counters[j]) + 1
            if c == tk.STOP:
                items.append(("stop", -1, c, after))
                break
            if c in seen:
                items.append(("known", -1, c, after))
            else:
                if budget == 0:
                    break
                f = free.pop(0)
                budget -= 1
                _copy_slot(slots, cache, s_, f)
                slots.seq[f, pos] = c
                slots.length[f] = pos + 1
                slots.job[f] = FORK
                slots.draws[f] = np.uint64(after)
                items.append(("cand", f, c, after))
                seen.add(c)
            assumed += 1
            if assumed > options.max_attempts:
                break
        while items and items[-1][0] == "known":  # nothing decoded after them: leave them to the slot
            items.pop()
        if any(kind != "known" for kind, *_ in items):
            chains[s_] = _Chain(pos, items)
        if not free:
            break


def _copy_slot(slots: _Slots, cache: KVCache, src: int, dst: int) -> None:
    for val in vars(slots).values():
        if isinstance(val, (torch.Tensor, np.ndarray)) and val.ndim and len(val) == slots.n:
            val[dst] = val[src]
    cache.k[:, dst] = cache.k[:, src]
    cache.v[:, dst] = cache.v[:, src]


def _after_failure(slots: _Slots, bad: torch.Tensor, start: torch.Tensor, options: DecodeOptions,
                   stats: DecodeStats) -> list[tuple[int, int]]:  # fmt: skip
    """Roll back failed objects (or restart their layouts) and draw their next category.

    With arg-max attributes, an object is a function of its category and the tokens before it, so
    drawing a category that already failed at this place repeats a known failure: it is counted
    as one without decoding it again (what decoding it would give, at no cost). The place right
    after the prefix looks the same in every attempt, so failures there stay known across restarts.
    """
    known_repeat = options.attributes == "argmax"
    retry: list[tuple[int, int]] = []  # slots now decoding a fresh candidate object: (slot, position)
    while len(bad):
        stats.rejected += len(bad)
        slots.rejected[bad] += 1
        slots.fails[bad] += 1
        _keep_first_place_failures(slots, bad, start, slots.failed[bad])
        restart = slots.fails[bad] > options.max_attempts
        pos = start
        if restart.any():  # too many failures: restart after the prefix, or give up and keep what it has
            r = bad[restart]
            slots.restarts[r] += 1
            slots.fails[r] = 0
            slots.failed[r] = slots.failed_first[r]
            slots.count[r] = slots.n_fixed_furniture[r]
            done = restart & (slots.restarts[bad] > options.max_restarts)
            slots.seq[bad[done], start[done]] = tk.STOP
            slots.length[bad[done]] = start[done] + 1
            pos = torch.where(restart, slots.prefix_len[bad], start)
            live = ~done
            bad, pos, restart = bad[live], pos[live], restart[live]
            if not len(bad):
                return retry
        logits = torch.where(restart.unsqueeze(1), slots.prefix_logits[bad], slots.cat_logits[bad])
        tok = _redraw(slots, bad, pos, logits, options)
        fresh = (pos % tk.ROW == 0) & (tok != tk.STOP)
        repeat = fresh & slots.failed[bad, tok] if known_repeat else torch.zeros_like(fresh)
        retry.extend(zip(bad[fresh & ~repeat].tolist(), pos[fresh & ~repeat].tolist(), strict=True))
        stats.known_repeats += int(repeat.sum())
        bad, start = bad[repeat], pos[repeat]
    return retry


def _keep_first_place_failures(slots: _Slots, idx: torch.Tensor, start: torch.Tensor, failed: torch.Tensor) -> None:
    """The place right after the prefix looks the same in every attempt: categories ``failed``
    there (R, V) stay known to the slots ``idx`` across restarts."""
    first = start == slots.prefix_len[idx]
    slots.failed_first[idx[first]] |= failed[first]


def _redraw(slots: _Slots, idx: torch.Tensor, pos: torch.Tensor, logits: torch.Tensor,
            options: DecodeOptions) -> torch.Tensor:  # fmt: skip
    """Fill position ``pos`` again from the kept ``logits`` (a category, or for an unconditional
    restart the room row's first attribute) and cut the slot back to just after it."""
    values_ok, cat_free, cat_fixed = _allowed_tables()
    is_cat = pos % tk.ROW == 0
    allowed = torch.where(is_cat.unsqueeze(1), torch.where(slots.fixed[idx].unsqueeze(1), cat_fixed, cat_free),
                          values_ok)  # fmt: skip
    tok = nucleus(logits, allowed, options.top_p, _draw(slots, idx))
    tok = torch.where(is_cat & (pos >= tk.SEQ_LEN - 1), torch.full_like(tok, tk.STOP), tok)
    slots.cat_logits[idx[is_cat]] = logits[is_cat]  # after a restart: the first object's distribution
    slots.seq[idx, pos] = tok
    slots.length[idx] = pos + 1
    return tok
