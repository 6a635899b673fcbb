"""Batched decoding of layouts with a key/value cache and the intersection check after each object.

Many layouts decode side by side in fixed slots. Each slot has its own length, so a rejected object
is rolled back in its own slot (its length drops by six; its stale cache entries are masked and
later overwritten) while the other slots carry on; no prefix is ever recomputed, because the
category distribution at the start of each object is kept and the new category is drawn from it.

Slots advance in phase: at global step s a slot feeds position p only when ``p % 6 == s % 6``; a
slot that rolled back waits a step. So every slot finishes its objects at the same steps, and the
intersection check runs as one batched call every sixth step instead of at every step.
A finished slot takes the next layout from the queue (continuous batching). The queue deals the
floor plans round-robin (the first variation of each, then the second...), and once a layout
restarts, the waiting variations of its floor plan move to the front: restarts run one after
another, so a floor plan that needs them is better started early than last, and variations of one
floor plan running side by side share their prefix (below). The order changes no layout.

Two things make re-sampling cheap without changing what it gives. With arg-max attributes an
object is a function of its category and the tokens before it, so a category that already failed
at a place fails again: it is counted without being decoded. And when spare slots exist (at the
end, when the queue is empty), a failing slot's next candidates — the categories its stream would
draw after each further failure — decode side by side in copies of the slot, and the first one in
draw order that passes wins, with the stream's counter set as if they had been tried in turn.
Likewise a layout that restarted decodes its next attempt in a spare slot while the current one
runs: the first attempt in order that does not restart is the layout, as if they had run in turn.
With ``resample = "object"`` (the default) only the first object tried at a place is arg-max; the
objects that replace it draw their attributes, so they are not functions of their category: the
memo holds for that first candidate only, and a fork draws its candidate's attributes from the
counters the slot would draw them at in turn (one draw for a category, five for its attributes).

Variations of one floor plan share their work. Slots of one group (jobs that differ only in their
random stream) that hold the very same tokens are fed once per step, the others taking a copy of
the new cache entry and the logits; only the slots in phase are fed. And what a group has decoded
is kept while the group runs — its prefix (room, doors, windows) and, with arg-max attributes,
every accepted object at its place — so a slot that comes later to a known place copies the
states instead of decoding them (:class:`_Shared`). Both give the states the slot would compute.

Each layout draws from its own counter-based random streams, keyed by (seed, condition, variation)
and, after a restart, by the attempt (so attempts can be decoded side by side):
what a layout becomes does not depend on the other layouts of the batch, the batch size or the
number of workers (up to float rounding in the model's matrix products, which would flip a sample
only at an exact tie; for the shipped models the logits are bit-identical across batch sizes and
thread counts; the floor-plan encoder, whose convolutions round differently in different batches,
encodes each floor plan on its own). tests/generator/test_decode.py checks all of this token for token against a naive
decoder that recomputes the whole sequence for every token.
"""

from __future__ import annotations

import functools
import hashlib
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
    ``max_restarts``: restarts before a layout keeps the objects accepted so far and stops;
    ``restart``: what a restart knows of the attempts before it — ``avoid``: each attempt that
    ended leaves its dead end behind (the last object it had accepted, at its place), and the
    layout's later attempts do not draw that category after the same tokens again — except where
    that would be the first object: an attempt that placed at most one object (no first object
    fits where arg-max puts it, a bed across an L-shaped room's notch; or nothing fits beside it)
    bans nothing, and the layout's later attempts draw their first object's attributes from the
    model's distribution (nucleus, ``top_p``) instead, so a bedroom keeps its bed, elsewhere (the
    objects after it keep arg-max attributes); ``repeat``:
    nothing (with arg-max attributes a restart then often walks into the same dead end: the first
    objects' places are functions of their categories);
    ``resample``: what a rejected object is replaced by — ``object``: a new object, its category
    drawn from the same distribution and, since arg-max attributes would put the same category in
    the same place again, its attributes drawn from the model's distribution (nucleus, ``top_p``);
    the first object tried at each place keeps arg-max attributes; ``category``: a new category
    only, the attributes staying arg-max (a category that failed at a place fails there again, so
    each failure there takes a category away from the layout);
    ``share_prefixes``: compute what variations of one floor plan share once (no layout changes;
    off only to measure what it saves).
    """

    top_p: float = 0.9
    attributes: str = "argmax"
    intersection_check: bool = True
    max_attempts: int = 20
    max_restarts: int = 20
    restart: str = "avoid"
    resample: str = "object"
    threshold: float = collisions.THRESHOLD
    min_inside: float = collisions.MIN_INSIDE
    slots: int = 256
    share_prefixes: bool = True  # copy the key/value states of prefixes and objects variations share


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
    """Work done by one :func:`decode` call (``rejected`` counts the rejections of every attempt
    decoded, cancelled ones too; a layout's own count is its :class:`JobResult`'s)."""

    steps: int = 0
    checks: int = 0
    rejected: int = 0
    seconds: float = 0.0
    check_seconds: float = 0.0
    known_repeats: int = 0  # rejections of a category that had already failed at that place (not decoded)
    forks: int = 0  # speculative retries decoded in spare slots
    ahead: int = 0  # attempts started in spare slots before the attempt before them had restarted
    cancelled: int = 0  # ... and slots dropped because an earlier attempt made the layout
    fed: int = 0  # tokens run through the model (a token shared by several slots counts once)
    shared_prefixes: int = 0  # slots that started from a copy of their floor plan's decoded prefix
    shared_rows: int = 0  # objects copied from another variation or attempt instead of decoded
    dead_ends: int = 0  # objects a restarted attempt left as dead ends for the attempts after it
    replacements: int = 0  # objects that replaced a rejected one and drew their attributes (resample = "object")
    first_drawn: int = 0  # attempts that drew their first object's attributes (one before backed up to it)
    promoted: int = 0  # waiting layouts moved to the front of the queue (a variation of theirs restarted)
    compactions: list[int] = field(default_factory=list)
    busy: list[int] = field(default_factory=list)  # slots in use at each step
    # per job: the steps at which its layout's slot fed a token, the tokens it needed one after another
    layout_steps: list[int] = field(default_factory=list)

    @property
    def tail_steps(self) -> int:
        """Steps at which fewer than a quarter of the first step's slots were in use."""
        return sum(1 for b in self.busy if self.busy and b * 4 < self.busy[0])


# ----------------------------------------------------------------------------------------------
# Counter-based random numbers: uniform(key, counter), vectorised (SplitMix64 finaliser)

_M1, _M2, _GOLD = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB), np.uint64(0x9E3779B97F4A7C15)


def _mix(z: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def uniform(keys: np.ndarray, counters: np.ndarray) -> np.ndarray:
    """Uniform floats in [0, 1) from uint64 ``keys`` and ``counters`` (same shape)."""
    with np.errstate(over="ignore"):
        z = _mix(keys.astype(np.uint64) + (counters.astype(np.uint64) + np.uint64(1)) * _GOLD)
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def attempt_keys(keys: np.ndarray, attempts: np.ndarray) -> np.ndarray:
    """The random stream of each layout's attempt: the first uses the layout's own key, each
    restart a key of its own (uint64 arrays of the same shape)."""
    keys, attempts = keys.astype(np.uint64), attempts.astype(np.uint64)
    with np.errstate(over="ignore"):
        mixed = _mix(_mix(keys ^ _M2) + attempts * _GOLD)
    return np.where(attempts == 0, keys, mixed)


def nucleus(logits: torch.Tensor, allowed: torch.Tensor, top_p: float, u: torch.Tensor) -> torch.Tensor:
    """Nucleus sampling by inverse CDF with given uniforms.

    The nucleus is taken on the full distribution (the smallest set of most likely tokens holding
    ``top_p`` of the mass); tokens not ``allowed`` are then dropped from it, which is what
    re-sampling a forbidden token until an allowed one comes amounts to. Where the nucleus holds
    no allowed token, the most likely allowed token is taken.
    logits, allowed : (R, V) — u : (R,) or (R, K) float64 in [0, 1) — returns (R,) or (R, K) long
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
    uu = u.to(c.dtype)
    target = (uu if uu.dim() == 2 else uu.unsqueeze(1)) * c[:, -1:]  # (R, K)
    idx = (c.unsqueeze(1) <= target.unsqueeze(-1)).sum(-1).clamp(max=logits.shape[-1] - 1)
    tok = order.gather(-1, idx)
    return tok if uu.dim() == 2 else tok.squeeze(1)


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
        self.attempt = torch.zeros(n, dtype=torch.long)  # 0 for the first attempt, 1 after one restart, ...
        self.gave_up = torch.zeros(n, dtype=torch.bool)
        self.rejected = torch.zeros(n, dtype=torch.long)  # in the slot's attempt
        self.fixed = torch.ones(n, dtype=torch.bool)
        self.boxes = torch.zeros(n, _MAX_FURNITURE, 5)
        self.cats = torch.zeros(n, _MAX_FURNITURE, dtype=torch.long)
        self.count = torch.zeros(n, dtype=torch.long)
        self.n_fixed_furniture = torch.zeros(n, dtype=torch.long)
        self.failed = torch.zeros(n, V, dtype=torch.bool)  # categories known to fail at the current object
        self.dead = torch.zeros(n, V, dtype=torch.bool)  # categories an earlier attempt found a dead end at
        # the attempt draws its first object's attributes (an earlier one backed up to it): that object
        # is no function of its category, so the memo, the shared rows and speculation skip its place
        self.draw_first = torch.zeros(n, dtype=torch.bool)
        # the object being decoded replaces a rejected one and draws its attributes (resample =
        # "object"), and whether the object accepted last did: neither is a function of its category
        self.drawing = torch.zeros(n, dtype=torch.bool)
        self.drawn_last = torch.zeros(n, dtype=torch.bool)
        self.group = torch.zeros(n, dtype=torch.long)  # jobs of one group decode the same sequences alike
        self.vertices = torch.zeros(n, v_max, 2)
        self.centre = torch.zeros(n, 2, dtype=torch.float64)
        self.room = torch.zeros(n, 5, C) if model.cfg.floor_plan else None
        self.job_key = np.zeros(n, dtype=np.uint64)
        self.keys = np.zeros(n, dtype=np.uint64)  # the attempt's stream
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


def _categories_allowed(slots: _Slots, idx: torch.Tensor) -> torch.Tensor:
    """(R, V) the tokens the slots may draw at a category position: doors and windows only where
    the condition does not fix them, and no category the layout found a dead end at there."""
    _, cat_free, cat_fixed = _allowed_tables()
    return torch.where(slots.fixed[idx].unsqueeze(1), cat_fixed, cat_free) & ~slots.dead[idx]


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
    lo, span = bounds.ranges()
    groups = _groups(jobs)
    queue = 0  # jobs assigned so far: pending[queue:] wait, front first
    # one variation of every floor plan first, then the second of each...: restarts run one after
    # another, and the first variations tell which floor plans restart, whose others then go first
    pending = _round_robin(groups)
    step = 0
    furniture_argmax = options.attributes == "argmax"
    book = _Book(results, len(jobs), stats, furniture_argmax and options.intersection_check)
    shared = _Shared(groups, furniture_argmax) if options.share_prefixes else None
    rooms: dict[int, torch.Tensor] = {}  # group -> its floor plan's encoding
    while True:
        phase = step % tk.ROW
        # --- assign waiting jobs to free slots
        free = (slots.job == FREE).nonzero().squeeze(-1)
        injected = _NONE
        if book.newly_hot and queue < len(jobs):
            # a layout of these floor plans restarted: their other variations are likely to restart
            # too, and restarts run one after another, so they start next rather than last
            hot = set(book.newly_hot)
            book.newly_hot.clear()
            rest = pending[queue:]
            first = [j for j in rest if groups[j] in hot]
            pending[queue:] = first + [j for j in rest if groups[j] not in hot]
            stats.promoted += len(first)
        if len(free) and queue < len(jobs):
            take = free[: len(jobs) - queue]
            new_jobs = pending[queue : queue + len(take)]
            queue += len(take)
            _assign(slots, take, [jobs[i] for i in new_jobs], new_jobs, [groups[i] for i in new_jobs], model, rooms)
            if shared is not None:  # a floor plan's prefix decoded already: its cache is copied, not computed
                injected = shared.start(slots, cache, take)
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
            book.chains = _renumber(book.chains, keep)
            if len(injected[0]):
                where = {old: i for i, old in enumerate(keep.tolist())}
                injected = (torch.tensor([where[s_] for s_ in injected[0].tolist()], dtype=torch.long), *injected[1:])
            stats.compactions.append(len(keep))
            active = slots.job != FREE
        # the tail: layouts that restarted decode their next attempt in a spare slot meanwhile
        # (not when restarts avoid their dead ends: an attempt then depends on where the one before ended)
        ahead = queue >= len(jobs) and options.intersection_check and bool(slots.attempt.max() > 0)
        ahead &= options.restart == "repeat"
        if ahead and _start_ahead(slots, cache, book, options, stats):
            active = slots.job != FREE
            n_active = int(active.sum())
        # --- one model step for the slots in phase (a slot whose attempt ended before this step, a
        # next attempt started ahead whose first draw was the stop token, has nothing to fill)
        pos = (slots.length - 1).clamp_min(0)
        tokens = slots.seq.gather(1, pos.unsqueeze(1)).squeeze(1)
        step += 1
        stats.steps += 1
        stats.busy.append(n_active)
        adv = active & (pos % tk.ROW == phase) & (slots.length > 0) & (tokens != tk.STOP)
        adv[injected[0]] = False
        a = adv.nonzero().squeeze(-1)
        q = slots.length[a]  # the position each advancing slot fills now
        lg = _feed(model, slots, cache, a, tokens[a], pos[a], options.share_prefixes, stats)
        slots.steps[a.numpy()] += 1
        if len(injected[0]):
            a, q, lg = torch.cat([a, injected[0]]), torch.cat([q, injected[1]]), torch.cat([lg, injected[2]])
        if shared is not None:
            shared.record(slots, cache, a, q, lg)
        while len(a):
            _advance(slots, cache, a, q, lg, options, lo, span, stats, book, queue >= len(jobs))
            # an object already decoded at this place (in another variation or attempt) is copied
            a, q, lg = shared.follow(slots, cache, a, q, lo, span, book) if shared is not None else _NONE
        # --- finished layouts
        fin = (slots.job >= 0) & (slots.length > 0)  # forks never finish: they win or are dropped
        last = slots.seq.gather(1, (slots.length - 1).clamp_min(0).unsqueeze(1)).squeeze(1)
        fin &= last == tk.STOP
        for s in fin.nonzero().squeeze(-1).tolist():
            j, attempt = int(slots.job[s]), int(slots.attempt[s])
            res = JobResult(slots.seq[s, : slots.length[s]].clone(), attempt + 1, int(slots.rejected[s]),
                            bool(slots.gave_up[s]), time.perf_counter() - slots.started[s],
                            int(slots.steps[s]))  # fmt: skip
            slots.job[s] = FREE
            book.finished(slots, j, attempt, res)
        if shared is not None and phase == 0:
            shared.forget_finished(results)
    if shared is not None:
        stats.shared_rows, stats.shared_prefixes = shared.rows_copied, shared.prefixes_copied
    stats.layout_steps += [r.steps for r in results if r is not None]
    stats.seconds += time.perf_counter() - t_start
    return results  # type: ignore[return-value]


def _feed(model: LayoutTransformer, slots: _Slots, cache: KVCache, a: torch.Tensor, tokens: torch.Tensor,
          pos: torch.Tensor, share: bool, stats: DecodeStats) -> torch.Tensor:  # fmt: skip
    """Feed the slots ``a`` their last token at ``pos``: their cache gets its entry and the
    next-token logits (R, V) come back.

    With ``share``, slots of one group holding the very same tokens up to ``pos`` (variations on
    their common prefix, or on an identical category path with arg-max attributes) are computed
    once: the first of them is fed and the others take a copy of its new cache entry and its
    logits, which is what feeding them would give.
    """
    if not len(a):
        return torch.zeros(0, tk.VOCAB_SIZE)
    lead = _leaders(slots, a, pos) if share else np.arange(len(a))
    leaders = np.unique(lead)
    stats.fed += len(leaders)
    if 2 * len(leaders) > slots.n:
        # reading a subset of the cache costs a copy of it: past half the slots, feeding every slot
        # (those not in phase feed their last token again, which rewrites the same entry) is cheaper
        every = slots.seq.gather(1, (slots.length - 1).clamp_min(0).unsqueeze(1)).squeeze(1)
        every = torch.where(slots.job != FREE, every, torch.zeros_like(every))
        every[a] = tokens
        at = (slots.length - 1).clamp_min(0)
        return model.step(every, at, cache, slots.room).float()[a]
    li = torch.from_numpy(leaders)
    rows = a[li]
    out = model.step(tokens[li], pos[li], cache, None if slots.room is None else slots.room[rows], rows=rows).float()
    follow = torch.from_numpy(np.nonzero(lead != np.arange(len(a)))[0])
    src, p = a[torch.from_numpy(lead)[follow]], pos[follow]
    cache.k[:, a[follow], :, p] = cache.k[:, src, :, p]
    cache.v[:, a[follow], :, p] = cache.v[:, src, :, p]
    return out[torch.from_numpy(np.searchsorted(leaders, lead))]


def _leaders(slots: _Slots, a: torch.Tensor, pos: torch.Tensor) -> np.ndarray:
    """For each slot of ``a``, the index (into ``a``) of the first slot of its group holding the
    same tokens up to the same position: itself when there is none. Tokens are hashed, and a
    match is confirmed token by token."""
    p = pos.numpy().astype(np.int64)
    span = int(p.max()) + 1
    seq = slots.seq[a, :span].numpy().astype(np.uint64)
    valid = np.arange(span)[None, :] <= p[:, None]
    with np.errstate(over="ignore"):
        z = _mix((seq + np.uint64(1)) * _GOLD + np.arange(span, dtype=np.uint64) * _M1)
        h = np.where(valid, z, np.uint64(0)).sum(1, dtype=np.uint64)
        key = _mix(h ^ _mix(slots.group[a].numpy().astype(np.uint64) * _M2 + p.astype(np.uint64)))
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    lead = first[inverse.reshape(-1)]
    g = slots.group[a].numpy()
    same = (((seq == seq[lead]) | ~valid).all(1)) & (p == p[lead]) & (g == g[lead])
    return np.where(same, lead, np.arange(len(a)))


_NONE = (torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long), torch.zeros(0, tk.VOCAB_SIZE))


def _advance(slots: _Slots, cache: KVCache, a: torch.Tensor, q: torch.Tensor, lg: torch.Tensor,
             options: DecodeOptions, lo: torch.Tensor, span: torch.Tensor, stats: DecodeStats, book: _Book,
             may_fork: bool) -> None:  # fmt: skip
    """Fill position ``q`` of the slots ``a`` from their next-token logits ``lg``: a forced prefix
    token, an arg-max attribute or a draw; then the memo of known failures, the room of an
    unconditional layout, and the intersection check of the objects this completes."""
    values_ok = _allowed_tables()[0]
    forced = q < slots.prefix_len[a]
    is_cat = (q % tk.ROW == 0) & ~forced
    row_cat = slots.seq[a, (q // tk.ROW) * tk.ROW]
    furn_attr = ~forced & ~is_cat & _FURNITURE[row_cat]
    first_row = (q // tk.ROW) * tk.ROW == slots.prefix_len[a]
    use_argmax = furn_attr & ~(slots.draw_first[a] & first_row) & ~slots.drawing[a] \
        if options.attributes == "argmax" else torch.zeros_like(furn_attr)  # fmt: skip
    need_draw = ~forced & ~use_argmax
    stats.replacements += int((furn_attr & slots.drawing[a] & (q % tk.ROW == 1)).sum())
    allowed = torch.where(is_cat.unsqueeze(1), _categories_allowed(slots, a), values_ok)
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
    if book.memo:  # a category known to fail here (in this or another attempt or variation) is not decoded
        first = at_prefix & is_cat
        if first.any():
            slots.failed[a[first]] = book.known_at(slots, a[first], q[first])
        hit = is_cat & (tok != tk.STOP) & slots.failed[a, tok.clamp(max=tk.VOCAB_SIZE - 1)] & ~slots.drawing[a]
        if hit.any():
            stats.known_repeats += int(hit.sum())
            _after_failure(slots, a[hit], q[hit], options, stats, book)
    # an unconditional layout's floor plan is its generated room row
    room_done = (q == tk.ROW - 1) & (slots.prefix_len[a] < tk.ROW)
    if room_done.any():
        _room_from_row(slots, a[room_done], lo, span)
    # --- the intersection check, for slots that just completed a furniture object
    done_obj = furn_attr & (q % tk.ROW == tk.ROW - 1)
    if done_obj.any():
        _accept_or_reject(slots, cache, a[done_obj], options, lo, span, stats, book, may_fork)


class _Shared:
    """Key/value states that the variations of one floor plan (a group) share, computed once.

    Every variation starts with the same forced prefix (room, doors, windows): its cache and the
    first category's logits are kept when the first slot of the group has decoded it, and later
    slots of the group start from a copy. With arg-max attributes an object is a function of the
    tokens before it and its category, so an object accepted at a place (its tokens before and
    its category) is kept too — its attribute tokens, the cache of its six positions, the next
    category's logits — and a slot that draws the same category at the same place copies it
    instead of decoding it (a rejected object never gets here; known failures are the memo's).
    The copied states are the ones the slot would compute itself, so no token changes. A group's
    states are dropped once all its layouts are made.
    """

    def __init__(self, groups: list[int], rows: bool):
        self.groups = groups
        self.rows_on = rows  # arg-max attributes: objects are shared too
        self.jobs: dict[int, list[int]] = {}
        for j, g in enumerate(groups):
            self.jobs.setdefault(g, []).append(j)
        self.prefixes: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}  # group -> k, v, logits
        self.rows: dict[tuple[int, bytes], tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self.by_group: dict[int, list[tuple[int, bytes]]] = {}
        self.rows_copied = 0
        self.prefixes_copied = 0

    def start(self, slots: _Slots, cache: KVCache, where: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Newly assigned slots whose group's prefix is known: their cache and sequence are set to
        the end of the prefix; returns them with the position they fill next and its logits."""
        hit = [s_ for s_ in where.tolist() if int(slots.group[s_]) in self.prefixes]
        if not hit:
            return _NONE
        idx = torch.tensor(hit, dtype=torch.long)
        P = slots.prefix_len[idx]
        ks, vs, ls = zip(*(self.prefixes[int(slots.group[s_])] for s_ in hit), strict=True)
        for n, s_ in enumerate(hit):
            p = int(P[n])
            cache.k[:, s_, :, :p] = ks[n]
            cache.v[:, s_, :, :p] = vs[n]
            slots.seq[s_, :p] = slots.prefix[s_, :p]
        slots.length[idx] = P
        self.prefixes_copied += len(hit)
        return idx, P.clone(), torch.stack(ls)

    def record(self, slots: _Slots, cache: KVCache, a: torch.Tensor, q: torch.Tensor, lg: torch.Tensor) -> None:
        """Keep what slots about to fill position ``q`` (their cache holds ``[0, q)``) have just
        decoded: a group's prefix, or an accepted arg-max object ending at ``q - 1``."""
        if not bool((q % tk.ROW == 0).any()):
            return
        P = slots.prefix_len[a]
        at_prefix = (q == P) & (P % tk.ROW == 0)
        for n in at_prefix.nonzero().squeeze(-1).tolist():
            s_, g, p = int(a[n]), int(slots.group[a[n]]), int(q[n])
            if g not in self.prefixes:
                self.prefixes[g] = (cache.k[:, s_, :, :p].clone(), cache.v[:, s_, :, :p].clone(), lg[n].clone())
        if not self.rows_on:
            return
        ended = (q % tk.ROW == 0) & (q - tk.ROW >= P) & (slots.job[a] >= 0) & ~(slots.draw_first[a] & (q - tk.ROW == P))
        ended &= _FURNITURE[slots.seq[a, (q - tk.ROW).clamp_min(0)]] & ~slots.drawn_last[a]
        for n in ended.nonzero().squeeze(-1).tolist():
            s_, g, p = int(a[n]), int(slots.group[a[n]]), int(q[n])
            key = (g, slots.seq[s_, : p - tk.ROW + 1].numpy().tobytes())
            if key in self.rows:
                continue
            self.rows[key] = (slots.seq[s_, p - tk.ROW + 1 : p].clone(), cache.k[:, s_, :, p - tk.ROW : p].clone(),
                              cache.v[:, s_, :, p - tk.ROW : p].clone(), lg[n].clone())  # fmt: skip
            self.by_group.setdefault(g, []).append(key)

    def follow(self, slots: _Slots, cache: KVCache, a: torch.Tensor, q: torch.Tensor, lo: torch.Tensor,
               span: torch.Tensor, book: _Book) -> tuple[torch.Tensor, ...]:  # fmt: skip
        """Slots of ``a`` that have just drawn at ``q`` a category whose object is known at this
        place take the object (accepted, as it was) and stand before the next category; returns
        them with that position and its logits."""
        if not self.rows_on or not self.rows:
            return _NONE
        c = slots.seq[a, q]
        cand = (q % tk.ROW == 0) & (slots.length[a] == q + 1) & (slots.job[a] >= 0) & _FURNITURE[c]
        cand &= ~(slots.draw_first[a] & (q == slots.prefix_len[a]))  # a drawn first object is nobody's
        # nor is a drawn replacement: a category the memo knows to fail is redrawn at the same position
        # within the step, so such a slot comes here drawing (without this test it would take the
        # shared arg-max object: 17 of the demo's 480 demo-full layouts changed when it was left out)
        cand &= ~slots.drawing[a]
        cand &= q + tk.ROW < tk.SEQ_LEN
        hit, found = [], []
        for n in cand.nonzero().squeeze(-1).tolist():
            s_, p = int(a[n]), int(q[n])
            if s_ in book.chains:
                continue
            got = self.rows.get((int(slots.group[s_]), slots.seq[s_, : p + 1].numpy().tobytes()))
            if got is not None:
                hit.append(n)
                found.append(got)
        if not hit:
            return _NONE
        h = torch.tensor(hit, dtype=torch.long)
        idx, start = a[h], q[h]
        for s_, p, (toks, k, v, _) in zip(idx.tolist(), start.tolist(), found, strict=True):
            slots.seq[s_, p + 1 : p + tk.ROW] = toks
            cache.k[:, s_, :, p : p + tk.ROW] = k
            cache.v[:, s_, :, p : p + tk.ROW] = v
        slots.length[idx] = start + tk.ROW
        box, cat = _row_boxes(slots, idx, lo, span)
        _accept(slots, idx, box, cat, book)
        self.rows_copied += len(hit)
        return idx, start + tk.ROW, torch.stack([f[3] for f in found])

    def forget_finished(self, results: list[JobResult | None]) -> None:
        for g in [g for g in self.prefixes.keys() | self.by_group.keys()
                  if all(results[j] is not None for j in self.jobs[g])]:  # fmt: skip
            self.prefixes.pop(g, None)
            for key in self.by_group.pop(g, []):
                del self.rows[key]


def _next_uniforms(slots: _Slots, idx: torch.Tensor, k: int) -> tuple[torch.Tensor, np.ndarray]:
    """The next ``k`` uniforms of the slots' streams, (R, k), without using them up, and their
    counters (R, k)."""
    i = idx.numpy()
    counters = slots.draws[i][:, None] + np.arange(k, dtype=np.uint64)
    return torch.from_numpy(uniform(np.repeat(slots.keys[i][:, None], k, axis=1), counters)), counters


def _draw(slots: _Slots, idx: torch.Tensor) -> torch.Tensor:
    u, _ = _next_uniforms(slots, idx, 1)
    slots.draws[idx.numpy()] += np.uint64(1)
    return u[:, 0]


def _groups(jobs: list[Job]) -> list[int]:
    """Jobs that differ only in their random stream (the variations of one condition) share a
    group: the same tokens give them the same model outputs and the same check."""
    ids: dict[bytes, int] = {}
    out = []
    for job in jobs:
        h = hashlib.blake2b(digest_size=16)
        for part in (job.prefix, job.vertices, job.mask, job.fixed_boxes, job.fixed_cats):
            h.update(b"-" if part is None else part.detach().contiguous().numpy().tobytes() + b"|")
        h.update(repr((job.centre, job.fixed_openings)).encode())
        out.append(ids.setdefault(h.digest(), len(ids)))
    return out


def _round_robin(groups: list[int]) -> list[int]:
    """Job indices: the first job of each group (in order of first appearance), then the second..."""
    members: dict[int, list[int]] = {}
    for j, g in enumerate(groups):
        members.setdefault(g, []).append(j)
    lists = list(members.values())
    return [m[k] for k in range(max(map(len, lists), default=0)) for m in lists if k < len(m)]


def _assign(slots: _Slots, where: torch.Tensor, jobs: list[Job], ids: list[int], groups: list[int],
            model: LayoutTransformer, rooms: dict[int, torch.Tensor]) -> None:  # fmt: skip
    now = time.perf_counter()
    for s, job, jid, group in zip(where.tolist(), jobs, ids, groups, strict=True):
        n = len(job.prefix)
        slots.job[s] = jid
        slots.prefix[s] = tk.STOP
        slots.prefix[s, :n] = job.prefix
        slots.prefix_len[s] = n
        slots.seq[s] = tk.STOP
        slots.seq[s, 0] = job.prefix[0]
        slots.length[s] = 1
        for t in (slots.fails, slots.attempt, slots.rejected, slots.count):
            t[s] = 0
        slots.gave_up[s] = False
        slots.failed[s] = False
        slots.dead[s] = False
        slots.draw_first[s] = False
        slots.drawing[s] = slots.drawn_last[s] = False
        slots.group[s] = group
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
        slots.job_key[s] = slots.keys[s] = np.uint64(job.key)
        slots.draws[s] = 0
        slots.started[s] = now
        slots.steps[s] = 0
    if slots.room is not None:
        # each floor plan encoded on its own, once: a convolution's rounding depends on the batch it
        # runs in, and a layout must not depend on which jobs happened to start beside it
        dtype = next(model.parameters()).dtype
        for job, group in zip(jobs, groups, strict=True):
            if group not in rooms:
                rooms[group] = model.encode_room(job.mask.unsqueeze(0).to(dtype))[0]
        slots.room[where] = torch.stack([rooms[g] for g in groups])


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
    ``cand`` (decoded in a fork), ``known`` (a category that already failed here) or ``stop``; with
    drawn replacements the counter after a candidate is past its attributes' draws too."""

    pos: int
    items: list[tuple[str, int, int, int]]


_SPARE = 64  # slots kept in the tail for speculative retries


class _Book:
    """What became of each layout's attempts, and the speculative retries in flight.

    A layout is its first attempt, in order, that did not restart (it finished, or gave up after
    the last restart); attempts decoded ahead of time wait here until the ones before them have
    restarted, and once a layout is made its other slots are dropped.
    """

    def __init__(self, results: list[JobResult | None], n_jobs: int, stats: DecodeStats, memo: bool):
        self.results = results
        self.memo = memo  # objects are functions of their category and the tokens before them (arg-max)
        self.known: dict[tuple[int, bytes], torch.Tensor] = {}  # (group, tokens before a place) -> failed
        self.stats = stats
        self.restarts: dict[int, dict[int, int]] = {}  # job -> {attempt that restarted: its rejections}
        self.waiting: dict[int, dict[int, JobResult]] = {}  # job -> {finished attempt: its result}
        self.highest = np.zeros(n_jobs, dtype=np.int64)  # the job's latest attempt started
        self.chains: dict[int, _Chain] = {}  # parent slot -> its speculative retries
        # (group, layout key) -> {tokens before a place: categories a restarted attempt found a dead end at}
        self.dead: dict[tuple[int, int], dict[bytes, torch.Tensor]] = {}
        self.draw_first: set[tuple[int, int]] = set()  # (group, layout key): attempts draw the first object
        self.hot: set[int] = set()  # groups a layout of which restarted
        self.newly_hot: list[int] = []  # ... since the queue last moved their waiting jobs forward

    def restarted(self, slots: _Slots, job: int, attempt: int, rejected: int, group: int) -> None:
        self.restarts.setdefault(job, {})[attempt] = rejected
        if group not in self.hot:
            self.hot.add(group)
            self.newly_hot.append(group)
        self._settle(slots, job)

    def finished(self, slots: _Slots, job: int, attempt: int, result: JobResult) -> None:
        self.waiting.setdefault(job, {})[attempt] = result
        self._settle(slots, job)

    def _settle(self, slots: _Slots, job: int) -> None:
        restarts = self.restarts.get(job, {})
        k = 0
        while k in restarts:
            k += 1
        result = self.waiting.get(job, {}).get(k)
        if result is None:
            return
        result.rejected += sum(n for a, n in restarts.items() if a < k)
        self.results[job] = result
        self.restarts.pop(job, None)
        self.waiting.pop(job, None)
        for s_ in (slots.job == job).nonzero().squeeze(-1).tolist():
            self.drop(slots, s_)
            self.stats.cancelled += 1

    def known_at(self, slots: _Slots, idx: torch.Tensor, place: torch.Tensor) -> torch.Tensor:
        """(R, V) the categories known to fail at position ``place`` after the slots' tokens."""
        out = torch.zeros(len(idx), tk.VOCAB_SIZE, dtype=torch.bool)
        if self.memo:
            for n, (s_, p) in enumerate(zip(idx.tolist(), place.tolist(), strict=True)):
                if slots.draw_first[s_] and p == int(slots.prefix_len[s_]):  # a drawn first object
                    continue  # may pass where the arg-max one failed
                got = self.known.get((int(slots.group[s_]), slots.seq[s_, :p].numpy().tobytes()))
                if got is not None:
                    out[n] = got
        return out

    def dead_at(self, slots: _Slots, idx: torch.Tensor, place: torch.Tensor) -> torch.Tensor:
        """(R, V) the categories the slots' layouts found a dead end at, at position ``place``."""
        out = torch.zeros(len(idx), tk.VOCAB_SIZE, dtype=torch.bool)
        if self.dead:
            for n, (s_, p) in enumerate(zip(idx.tolist(), place.tolist(), strict=True)):
                ends = self.dead.get((int(slots.group[s_]), int(slots.job_key[s_])))
                got = ends.get(slots.seq[s_, :p].numpy().tobytes()) if ends else None
                if got is not None:
                    out[n] = got
        return out

    def dead_end(self, slots: _Slots, s_: int, start: int) -> None:
        """Slot ``s_``'s attempt ends at the object that starts at ``start``: the object before it
        (when the attempt placed one) is where it went wrong, and the layout's later attempts do not
        draw its category after the same tokens again. Kept per layout (a layout's group and key)."""
        p = start - tk.ROW
        if p < int(slots.prefix_len[s_]):
            return
        ends = self.dead.setdefault((int(slots.group[s_]), int(slots.job_key[s_])), {})
        mask = ends.setdefault(slots.seq[s_, :p].numpy().tobytes(), torch.zeros(tk.VOCAB_SIZE, dtype=torch.bool))
        mask[int(slots.seq[s_, p])] = True
        self.stats.dead_ends += 1

    def remember(self, slots: _Slots, idx: torch.Tensor, place: torch.Tensor) -> None:
        """Keep the slots' failures at ``place`` for every later visit of the same place."""
        if self.memo:
            for s_, p in zip(idx.tolist(), place.tolist(), strict=True):
                if slots.draw_first[s_] and p == int(slots.prefix_len[s_]):
                    continue
                self.known[(int(slots.group[s_]), slots.seq[s_, :p].numpy().tobytes())] = slots.failed[s_].clone()

    def drop(self, slots: _Slots, s_: int) -> None:
        """Free slot ``s_`` and the forks of its speculative retries."""
        chain = self.chains.pop(s_, None)
        if chain is not None:
            slots.job[[f for _, f, _, _ in chain.items if f >= 0]] = FREE
        slots.job[s_] = FREE


def _new_attempt(slots: _Slots, idx: torch.Tensor, attempt: torch.Tensor, book: _Book) -> None:
    """Reset the slots ``idx`` to the start of the given attempts (right after the prefix)."""
    slots.attempt[idx] = attempt
    slots.drawing[idx] = False
    slots.drawn_last[idx] = False
    slots.draw_first[idx] = torch.tensor([(int(slots.group[s_]), int(slots.job_key[s_])) in book.draw_first
                                          for s_ in idx.tolist()], dtype=torch.bool)  # fmt: skip
    book.stats.first_drawn += int(slots.draw_first[idx].sum())
    slots.keys[idx.numpy()] = attempt_keys(slots.job_key[idx.numpy()], attempt.numpy())
    slots.draws[idx.numpy()] = 0
    slots.rejected[idx] = 0
    slots.fails[idx] = 0
    slots.failed[idx] = book.known_at(slots, idx, slots.prefix_len[idx])
    slots.dead[idx] = book.dead_at(slots, idx, slots.prefix_len[idx])
    slots.count[idx] = slots.n_fixed_furniture[idx]


def _start_ahead(slots: _Slots, cache: KVCache, book: _Book, options: DecodeOptions, stats: DecodeStats) -> bool:
    """Start the next attempt of layouts that restarted, in spare slots (at most half of them; the
    rest stay for speculative retries). Returns whether any started."""
    free = (slots.job == FREE).nonzero().squeeze(-1).tolist()
    free = free[: len(free) // 2]
    if not free:
        return False
    cand = ((slots.job >= 0) & (slots.attempt > 0) & ~slots.gave_up).nonzero().squeeze(-1).tolist()
    src, dst, nxt = [], [], []
    for s_ in cand:
        j, a = int(slots.job[s_]), int(slots.attempt[s_])
        if book.highest[j] != a or a >= options.max_restarts or j in book.waiting:
            continue
        book.highest[j] = a + 1
        src.append(s_)
        dst.append(free.pop())
        nxt.append(a + 1)
        if not free:
            break
    if not dst:
        return False
    d = torch.tensor(dst)
    _copy_slots(slots, cache, torch.tensor(src), d)
    _new_attempt(slots, d, torch.tensor(nxt), book)
    stats.ahead += len(dst)
    _after_failure(slots, d, slots.prefix_len[d], options, stats, book, begin=torch.ones(len(d), dtype=torch.bool))
    return True


def _renumber(chains: dict[int, _Chain], keep: torch.Tensor) -> dict[int, _Chain]:
    """The chains after keeping only the slots ``keep`` (sorted; it holds every busy slot)."""
    new = {old: i for i, old in enumerate(keep.tolist())}
    return {new[s_]: _Chain(ch.pos, [(kind, new[f] if f >= 0 else -1, c, after) for kind, f, c, after in ch.items])
            for s_, ch in chains.items()}  # fmt: skip


def _accept_or_reject(slots: _Slots, cache: KVCache, idx: torch.Tensor, options: DecodeOptions,
                      lo: torch.Tensor, span: torch.Tensor, stats: DecodeStats, book: _Book,
                      may_fork: bool) -> None:  # fmt: skip
    chains = book.chains
    start = slots.length[idx] - tk.ROW
    fails = _check(slots, idx, options, lo, span, stats, book)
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
        failures, winner, end = 1, None, chain.items[-1][3]  # (never at a drawn first object)
        if not slots.drawing[s_]:  # an arg-max candidate: its category fails here whenever drawn
            slots.failed[s_, c_] = True
        for kind, f, c, after in chain.items:
            if kind == "cand" and passed[f]:
                winner = ("fork", f, after)
                break
            if kind == "stop":
                winner = ("stop", -1, after)
                break
            failures += 1
            if options.resample == "category":
                slots.failed[s_, c] = True
        slots.job[[g for g in forks if winner is None or g != winner[1]]] = FREE
        if winner is None:  # every candidate failed: the slot goes on as after the last of them
            slots.rejected[s_] += failures - 1
            slots.fails[s_] += failures - 1
            stats.rejected += failures - 1
            slots.draws[s_] = np.uint64(end)
            retry.extend(_after_failure(slots, torch.tensor([s_]), torch.tensor([st_]), options, stats, book))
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
        book.remember(slots, torch.tensor([s_]), torch.tensor([st_]))
        slots.draws[f] = np.uint64(after)
        slots.job[f] = slots.job[s_]
        slots.job[s_] = FREE
    normal = fails & ~fork & ~chained
    bad = idx[normal]
    if len(bad):
        known = normal & ~(slots.draw_first[idx] & (start == slots.prefix_len[idx]))  # a drawn one says nothing
        known &= ~slots.drawing[idx]
        slots.failed[idx[known], cat[known]] = True
        retry.extend(_after_failure(slots, bad, start[normal], options, stats, book))
    if may_fork and options.attributes == "argmax" and retry:
        _speculate(slots, cache, retry, options, chains)


def _check(slots: _Slots, idx: torch.Tensor, options: DecodeOptions, lo: torch.Tensor, span: torch.Tensor,
           stats: DecodeStats, book: _Book) -> torch.Tensor:  # fmt: skip
    """Check the objects that end the slots ``idx`` and accept those that pass; (R,) bool failed."""
    box, cat = _row_boxes(slots, idx, lo, span)
    if options.intersection_check:
        t0 = time.perf_counter()
        fails = new_object_fails(box, cat, slots.boxes[idx], slots.cats[idx], slots.count[idx],
                                 slots.vertices[idx], options.threshold, options.min_inside)  # fmt: skip
        stats.check_seconds += time.perf_counter() - t0
        stats.checks += len(idx)
    else:
        fails = torch.zeros(len(idx), dtype=torch.bool)
    _accept(slots, idx[~fails], box[~fails], cat[~fails], book)  # forks too: a winning fork keeps its object
    return fails


def _row_boxes(slots: _Slots, idx: torch.Tensor, lo: torch.Tensor, span: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The world boxes (R, 5) float32 and categories (R,) of the objects that end the slots ``idx``."""
    start = slots.length[idx] - tk.ROW
    rows = slots.seq[idx.unsqueeze(1), start.unsqueeze(1) + torch.arange(tk.ROW)]  # (R, 6)
    vals = lo + rows[:, 1:].double() / (tk.VALUE_BINS - 1) * span  # theta, x, y, w, d (float64)
    world = torch.stack([vals[:, 1] + slots.centre[idx, 0], vals[:, 2] + slots.centre[idx, 1],
                         vals[:, 3], vals[:, 4], vals[:, 0]], -1)  # fmt: skip
    return world.to(torch.float32), rows[:, 0]  # float32: what a layout file read back gives the collision check


def _accept(slots: _Slots, ok: torch.Tensor, box: torch.Tensor, cat: torch.Tensor, book: _Book) -> None:
    if not len(ok):
        return
    c = slots.count[ok].clamp(max=_MAX_FURNITURE - 1)
    slots.boxes[ok, c] = box
    slots.cats[ok, c] = cat
    slots.count[ok] += 1
    slots.drawn_last[ok] = slots.drawing[ok]
    slots.drawing[ok] = False
    slots.fails[ok] = 0
    slots.failed[ok] = book.known_at(slots, ok, slots.length[ok])
    slots.dead[ok] = book.dead_at(slots, ok, slots.length[ok])


def _speculate(slots: _Slots, cache: KVCache, retry: list[tuple[int, int]], options: DecodeOptions,
               chains: dict[int, _Chain]) -> None:  # fmt: skip
    """Give slots that are retrying an object forks for the candidates their streams would draw
    next if the current one fails (drawn now, from the same counters, in the same order). With
    drawn replacements (``resample = "object"``) every candidate after the current one draws its
    attributes: one draw for the category and five for the attributes, so candidate j's category
    comes ``6 j`` draws after the first's (and the first's after the current object's attributes,
    when it draws them)."""
    free = (slots.job == FREE).nonzero().squeeze(-1).tolist()
    retry = [(s_, p) for s_, p in retry if slots.fixed[s_] and int(slots.job[s_]) >= 0
             and not (slots.draw_first[s_] and p == int(slots.prefix_len[s_]))]  # a drawn first object draws more
    if not free or not retry:
        return
    _, _, cat_fixed = _allowed_tables()
    replace = options.resample == "object"
    per = max(1, len(free) // len(retry))
    for n, (s_, pos) in enumerate(retry):
        budget = min(per, len(free)) if n < len(retry) - 1 else len(free)
        assumed = int(slots.fails[s_]) + 1  # if the current candidate fails
        if budget <= 0 or assumed > options.max_attempts:
            continue
        k = options.max_attempts + 1 - assumed  # draws before the failures would force a restart
        if replace:
            first = int(slots.draws[s_]) + (tk.ROW - 1 if bool(slots.drawing[s_]) else 0)
            counters = np.uint64(first) + np.arange(k, dtype=np.uint64) * np.uint64(tk.ROW)
            u = torch.from_numpy(uniform(np.full(k, slots.keys[s_], dtype=np.uint64), counters))[None]
        else:
            u, counters = _next_uniforms(slots, torch.tensor([s_]), k)
            counters = counters[0]
        allowed = (cat_fixed & ~slots.dead[s_]).unsqueeze(0)
        cand = nucleus(slots.cat_logits[s_ : s_ + 1], allowed, options.top_p, u)[0].tolist()
        # categories that failed here are known failures only for arg-max objects
        seen = set() if replace else set(slots.failed[s_].nonzero().squeeze(-1).tolist()) | {int(slots.seq[s_, pos])}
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
                _copy_slots(slots, cache, s_, f)
                slots.seq[f, pos] = c
                slots.length[f] = pos + 1
                slots.job[f] = FORK
                slots.draws[f] = np.uint64(after)
                if replace:  # a replacement: it draws its five attributes, and the next candidate follows them
                    slots.drawing[f] = True
                    after += tk.ROW - 1
                else:
                    seen.add(c)
                items.append(("cand", f, c, after))
            assumed += 1
            if assumed > options.max_attempts:
                break
        while items and items[-1][0] == "known":  # nothing decoded after them: leave them to the slot
            items.pop()
        if any(kind != "known" for kind, *_ in items):
            chains[s_] = _Chain(pos, items)
        if not free:
            break


def _copy_slots(slots: _Slots, cache: KVCache, src: int | torch.Tensor, dst: int | torch.Tensor) -> None:
    for val in vars(slots).values():
        if isinstance(val, torch.Tensor) and val.ndim and len(val) == slots.n:
            val[dst] = val[src]
        elif isinstance(val, np.ndarray) and val.ndim and len(val) == slots.n:
            val[dst if isinstance(dst, int) else dst.numpy()] = val[src if isinstance(src, int) else src.numpy()]
    cache.k[:, dst] = cache.k[:, src]
    cache.v[:, dst] = cache.v[:, src]


def _after_failure(slots: _Slots, bad: torch.Tensor, start: torch.Tensor, options: DecodeOptions,
                   stats: DecodeStats, book: _Book,
                   begin: torch.Tensor | None = None) -> list[tuple[int, int]]:  # fmt: skip
    """Roll back failed objects (or end their attempts) and draw their next category; slots that
    ``begin`` an attempt have nothing to roll back and draw their first category.

    With arg-max attributes, an object is a function of its category and the tokens before it, so
    drawing a category that already failed at this place repeats a known failure: it is counted
    as one without decoding it again (what decoding it would give, at no cost). Failures at a place
    are remembered for every later visit of it: in later attempts and in the condition's other
    variations.
    """
    known_repeat = options.attributes == "argmax"
    replace = options.attributes == "argmax" and options.resample == "object"  # failed objects' successors draw
    retry: list[tuple[int, int]] = []  # slots now decoding a fresh candidate object: (slot, position)
    begin = torch.zeros(len(bad), dtype=torch.bool) if begin is None else begin
    live = slots.job[bad] >= 0  # a slot dropped meanwhile (its layout was made) has nothing left to do
    bad, start, begin = bad[live], start[live], begin[live]
    while len(bad):
        c = bad[~begin]
        slots.drawing[c] = replace
        stats.rejected += len(c)
        slots.rejected[c] += 1
        slots.fails[c] += 1
        book.remember(slots, c, start[~begin])
        restart = (slots.fails[bad] > options.max_attempts) & ~begin
        if restart.any():  # too many failures: the attempt ends
            go_on = torch.ones(len(bad), dtype=torch.bool)
            go_on[restart] = _end_attempts(slots, bad[restart], start[restart], options, book)
            bad, start, restart, begin = bad[go_on], start[go_on], restart[go_on], begin[go_on]
            if not len(bad):
                return retry
        begin = begin | restart
        pos = torch.where(begin, slots.prefix_len[bad], start)
        logits = torch.where(begin.unsqueeze(1), slots.prefix_logits[bad], slots.cat_logits[bad])
        tok, repeats, spent = _redraw(slots, bad, pos, logits, options, slots.fails[bad] if known_repeat else None)
        if replace:  # the first candidate was a known failure: the one drawn after it is a replacement
            slots.drawing[bad[repeats > 0]] = True
        slots.rejected[bad] += repeats
        slots.fails[bad] += repeats
        stats.rejected += int(repeats.sum())
        stats.known_repeats += int(repeats.sum()) + int(spent.sum())
        fresh = (pos % tk.ROW == 0) & (tok != tk.STOP) & ~spent
        retry.extend(zip(bad[fresh].tolist(), pos[fresh].tolist(), strict=True))
        bad, start = bad[spent], pos[spent]  # their last draw, a known failure too, is counted above
        begin = torch.zeros(len(bad), dtype=torch.bool)
    return retry


def _end_attempts(slots: _Slots, idx: torch.Tensor, start: torch.Tensor, options: DecodeOptions,
                  book: _Book) -> torch.Tensor:  # fmt: skip
    """The attempts in slots ``idx`` failed an object too often. The last allowed attempt gives up
    and keeps what it has; another restarts in its slot, unless the next attempt runs already or
    the layout is made (the slot is dropped). Returns which slots restarted."""
    out = torch.zeros(len(idx), dtype=torch.bool)
    for n, (s_, p) in enumerate(zip(idx.tolist(), start.tolist(), strict=True)):
        j, a = int(slots.job[s_]), int(slots.attempt[s_])
        if a >= options.max_restarts:
            slots.seq[s_, p] = tk.STOP
            slots.length[s_] = p + 1
            slots.gave_up[s_] = True
            continue
        if options.restart == "avoid":
            if options.attributes == "argmax" and p - tk.ROW <= int(slots.prefix_len[s_]):
                # back at the first object: the layout's later attempts draw its attributes (move it)
                book.draw_first.add((int(slots.group[s_]), int(slots.job_key[s_])))
            else:
                book.dead_end(slots, s_, p)
        book.restarted(slots, j, a, int(slots.rejected[s_]), int(slots.group[s_]))
        if int(slots.job[s_]) == FREE:  # the layout was made by a later attempt that had finished
            continue
        if book.highest[j] > a:  # the next attempt is under way in another slot
            book.drop(slots, s_)
            continue
        book.highest[j] = a + 1
        _new_attempt(slots, torch.tensor([s_]), torch.tensor([a + 1]), book)
        out[n] = True
    return out


def _redraw(slots: _Slots, idx: torch.Tensor, pos: torch.Tensor, logits: torch.Tensor, options: DecodeOptions,
            fails: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """Fill position ``pos`` again from the kept ``logits`` (a category, or for an unconditional
    restart the room row's first attribute) and cut the slot back to just after it.

    With ``fails`` (the object's failures so far; arg-max attributes), categories known to fail
    here are drawn past, all in one go, up to the draw that would end the attempt. Returns the
    token put in place, the known failures drawn before it, and whether the draws were spent (the
    token is then the last known failure, not yet counted).
    """
    values_ok = _allowed_tables()[0]
    is_cat = pos % tk.ROW == 0
    allowed = torch.where(is_cat.unsqueeze(1), _categories_allowed(slots, idx), values_ok)
    R = len(idx)
    k = torch.ones(R, dtype=torch.long)
    drawing = slots.drawing[idx] if options.resample == "object" else torch.zeros(R, dtype=torch.bool)
    if fails is not None:
        k = torch.where(is_cat, options.max_attempts + 1 - fails, k).clamp_min(1)  # draws the attempt has left
        if options.resample == "object":  # only an arg-max candidate can be a known failure: the first
            k = torch.where(drawing, torch.ones_like(k), k.clamp(max=2))
    K = int(k.max())
    u, _ = _next_uniforms(slots, idx, K)
    cand = nucleus(logits, allowed, options.top_p, u)  # (R, K)
    cand = torch.where((is_cat & (pos >= tk.SEQ_LEN - 1)).unsqueeze(1), torch.full_like(cand, tk.STOP), cand)
    if fails is None:
        m, spent = torch.zeros(R, dtype=torch.long), torch.zeros(R, dtype=torch.bool)
    else:
        known = is_cat.unsqueeze(1) & (cand != tk.STOP) & slots.failed[idx].gather(1, cand)
        if options.resample == "object":
            known[:, 1:] = False
            known &= ~drawing.unsqueeze(1)
        take = ~known & (torch.arange(K).unsqueeze(0) < k.unsqueeze(1))
        spent = ~take.any(1)
        m = torch.where(spent, k - 1, take.to(torch.uint8).argmax(1))
    tok = cand.gather(1, m.unsqueeze(1)).squeeze(1)
    slots.draws[idx.numpy()] += (m + 1).numpy().astype(np.uint64)
    slots.cat_logits[idx[is_cat]] = logits[is_cat]  # after a restart: the first object's distribution
    slots.seq[idx, pos] = tok
    slots.length[idx] = pos + 1
    return tok, m, spent
