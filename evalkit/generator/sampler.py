"""The ``layoutenhancer`` sampler: our generator behind evalkit's Sampler interface.

Room-conditioned: the condition's floor plan and its doors and windows are fixed (they go into the
sequence as given rows, and into every returned layout as the very same objects), the furniture is
generated. Unconditional: the room, its openings and its furniture are all generated. Decoding is
:mod:`evalkit.generator.decode` (batched, key/value cache, intersection check with per-slot
roll-back); each (condition, variation) has its own random stream derived from the seed.

With the check on, an object that breaks the intersection rule (or lies less than 80 % inside the
room) is rolled back and replaced: its category is drawn again from the same nucleus and, with
``resample = "object"`` (the default), the replacement's attributes are drawn from the model's
distribution rather than taken at arg-max, which would put the same category back in the same place
(``"category"`` keeps them arg-max, as the reference implementation does); after ``max_attempts``
failures of one object the layout restarts (shared/FORMATS.md §1). A restart does not walk into the
dead end of the attempt before it (``restart = "avoid"``): the last object that attempt had placed
is not drawn again after the same tokens (with arg-max attributes the first objects' places are
functions of their categories, so a plain restart would mostly repeat them). The first object is
never banned: once an attempt ends having placed at most one object (a bed that fits nowhere arg-max
puts it, as across an L-shaped room's notch), the layout's later attempts draw their furniture's
attributes instead, so the bed goes elsewhere. ``"repeat"`` restarts knowing nothing, as evalkit
did before.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from evalkit.errors import EvalkitError
from evalkit.generator import checkpoint as ck
from evalkit.generator import decode as dc
from evalkit.generator import tokens as tk
from evalkit.generator.model import floor_plan_masks
from evalkit.io import append_log
from evalkit.layout import CATEGORIES, Condition, Layout, Object


def _variation_seed(seed: int, condition_id: str, variation: int) -> int:
    from evalkit.samplers import variation_seed

    return variation_seed(seed, condition_id, variation)


class LayoutEnhancerSampler:
    """Layouts from a LayoutEnhancer checkpoint.

    ``checkpoint``: a native ``.pt``, a reference-implementation directory, or a shipped demo model
    (``demo-full``, ``demo-baseline``, ``demo-weight-only``, ``demo-loss-only``). ``top_p``: nucleus
    mass for categories (and room/door/window attributes when generated); ``attributes``:
    ``argmax`` (default) or ``nucleus`` for the furniture's attributes; ``intersection_check``,
    ``max_attempts`` (failures of one object before the layout restarts), ``max_restarts``,
    ``restart`` (``avoid``: a restart does not redraw the dead end of the attempt before it, and
    moves a first object that led nowhere; ``repeat``), ``resample`` (``object``: a rejected object's
    replacement draws its attributes; ``category``: it keeps arg-max attributes, as the reference does);
    ``batch_size``: layouts decoded side by side; ``name``: the source name in layout ids
    (default ``layoutenhancer-<variant>`` from the checkpoint's training metadata).

    For reference-implementation checkpoints, which record neither: ``min_values``/``max_values``,
    the paths of its min/max pickles (default: found beside the checkpoint or in the reference's
    ``data/input/<set>_data/``), and ``room_mode``, how a floor-plan model takes its room encoding
    (``replace_all_after``, the reference's default, or ``add_all_after``).

    Wall-clock times are kept out of the layouts (so one seed gives the same bytes): the last
    :meth:`sample` call's per-layout seconds are in ``last_seconds``.
    """

    def __init__(self, checkpoint: str = "demo-full", top_p: float = 0.9, intersection_check: bool = True,
                 max_attempts: int = 20, attributes: str = "argmax", max_restarts: int = 20, batch_size: int = 256,
                 threads: int | None = None, name: str | None = None, min_values: str | None = None,
                 max_values: str | None = None, room_mode: str | None = None, restart: str = "avoid",
                 resample: str = "object"):  # fmt: skip
        if not 0 < float(top_p) <= 1:
            raise EvalkitError(f"layoutenhancer: top_p must be in (0, 1], got {top_p}")
        if attributes not in ("argmax", "nucleus"):
            raise EvalkitError(f"layoutenhancer: attributes must be argmax or nucleus, got {attributes!r}")
        for key, val in (("max_attempts", max_attempts), ("batch_size", batch_size)):
            if not isinstance(val, int) or isinstance(val, bool) or val < 1:
                raise EvalkitError(f"layoutenhancer: {key} must be a positive integer, got {val!r}")
        if restart not in ("avoid", "repeat"):
            raise EvalkitError(f"layoutenhancer: restart must be avoid or repeat, got {restart!r}")
        if resample not in ("object", "category"):
            raise EvalkitError(f"layoutenhancer: resample must be object or category, got {resample!r}")
        if not isinstance(max_restarts, int) or max_restarts < 0:
            raise EvalkitError(f"layoutenhancer: max_restarts must be a non-negative integer, got {max_restarts!r}")
        if threads:
            torch.set_num_threads(int(threads))
        self.checkpoint_path = str(checkpoint)
        self.ckpt = ck.load(checkpoint, min_values=min_values, max_values=max_values, room_mode=room_mode)
        self.options = dc.DecodeOptions(top_p=float(top_p), attributes=attributes,
                                        intersection_check=bool(intersection_check), max_attempts=max_attempts,
                                        max_restarts=max_restarts, slots=batch_size, restart=restart,
                                        resample=resample)  # fmt: skip
        # what a reference checkpoint does not record, so its layouts say how they were made
        imported = self.ckpt.training
        self.provenance = {k: imported[k] for k in ("min_values", "max_values") if k in imported}
        if imported.get("room_mode"):
            self.provenance["room_mode"] = imported["room_mode"]
        variant = self.ckpt.variant
        self.name = name or (f"layoutenhancer-{variant}" if variant else "layoutenhancer")
        self.last_stats = dc.DecodeStats()
        self.last_seconds: list[list[float]] = []

    # ------------------------------------------------------------------------------------------
    def _job(self, cond: Condition, key: int) -> dc.Job:
        plan = cond.floor_plan
        cx, cy, rw, rd = tk.room_box(plan)
        fixed = tk.prefix_order(cond.fixed)  # doors, then windows, then fixed furniture: as the models saw them
        if len(fixed) + 1 > tk.MAX_ROWS:
            raise EvalkitError(f"condition {cond.id!r}: {len(fixed)} fixed objects; a sequence holds at most "
                               f"{tk.MAX_ROWS - 1} objects")  # fmt: skip
        cats = [0] + [o.category_id for o in fixed]
        vals = [[0.0, 0.0, 0.0, rw, rd]] + [[o.theta, o.x - cx, o.y - cy, o.w, o.d] for o in fixed]
        prefix = tk.encode_rows(torch.tensor(cats), torch.tensor(vals, dtype=torch.float64), self.ckpt.bounds)[:-1]
        verts = torch.tensor(plan.vertices, dtype=torch.float32)  # as to_batch gives them to the check
        mask = None
        if self.ckpt.config.floor_plan:
            centred = torch.tensor(plan.vertices, dtype=torch.float64) - torch.tensor([cx, cy], dtype=torch.float64)
            mask = floor_plan_masks([centred], self.ckpt.config.mask_size)[0]
        furn = [o for o in fixed if not o.is_opening]  # fixed furniture takes part in the check
        boxes = torch.tensor([[o.x, o.y, o.w, o.d, o.theta] for o in furn], dtype=torch.float32).reshape(-1, 5)
        return dc.Job(
            prefix,
            key,
            verts,
            (cx, cy),
            mask,
            fixed_openings=True,
            fixed_boxes=boxes,
            fixed_cats=torch.tensor([o.category_id for o in furn], dtype=torch.long),
        )

    def sample(self, conditions: Sequence[Condition], n: int, *, seed: int) -> list[list[Layout]]:
        """``n`` layouts per condition, each with the condition's fixed objects unchanged."""
        if n < 0:
            raise EvalkitError(f"n must not be negative, got {n}")
        jobs, meta = [], []
        for i, cond in enumerate(conditions):
            job = self._job(cond, 0) if n else None  # the variations differ only in their random stream
            for v in range(n):
                jobs.append(dataclasses.replace(job, key=_variation_seed(seed, cond.id, v)))
                meta.append((i, v))
        self.last_stats = dc.DecodeStats()
        results = dc.decode(self.ckpt.model, self.ckpt.bounds, jobs, self.options, self.last_stats)
        out: list[list[Layout]] = [[] for _ in conditions]
        self.last_seconds = [[] for _ in conditions]
        for (i, v), res in zip(meta, results, strict=True):
            out[i].append(self._layout(conditions[i], v, seed, res))
            self.last_seconds[i].append(float(res.seconds))
        return out

    def _layout(self, cond: Condition, v: int, seed: int, res: dc.JobResult) -> Layout:
        from evalkit.run import layout_id

        cx, cy, _, _ = tk.room_box(cond.floor_plan)
        cat, q = tk.split_rows(res.tokens)
        n_fixed = 1 + len(cond.fixed)
        vals = tk.dequantize(q[n_fixed:], self.ckpt.bounds).tolist()
        fixed = tk.prefix_order(cond.fixed)
        made = [Object(CATEGORIES[c], v_[1] + cx, v_[2] + cy, v_[3], v_[4], v_[0])
                for c, v_ in zip(cat[n_fixed:].tolist(), vals, strict=True)]  # fmt: skip
        return Layout(layout_id(cond.id, self.name, v), cond.room_type, cond.floor_plan, tuple(fixed) + tuple(made),
                      self._meta(cond.id, v, seed, res))  # fmt: skip

    def _meta(self, fp_id: str, v: int, seed: int, res: dc.JobResult) -> dict:
        return {"source": self.name, "floor_plan_id": fp_id, "variation": v, "seed": seed,
                "attempts": res.attempts, "rejected": res.rejected, "gave_up": res.gave_up,
                "intersection_check": self.options.intersection_check, **self._rule(),
                "checkpoint": self.checkpoint_path, **self.provenance}  # fmt: skip

    def _rule(self) -> dict:
        """How a rejected object was replaced, where the check rejected any (a file made by the
        other rule is made again)."""
        return {"resample": self.options.resample} if self.options.intersection_check else {}

    def sample_unconditional(self, n: int, *, seed: int, room_type: str = "bedroom") -> list[Layout]:
        """``n`` layouts with the room, doors, windows and furniture all generated."""
        if self.ckpt.config.floor_plan:
            raise EvalkitError(f"{self.checkpoint_path}: this model reads floor plans; it samples only with conditions")
        jobs = [dc.Job(torch.tensor([0]), _variation_seed(seed, "unconditional", v), None, (0.0, 0.0), None,
                       fixed_openings=False) for v in range(n)]  # fmt: skip
        self.last_stats = dc.DecodeStats()
        results = dc.decode(self.ckpt.model, self.ckpt.bounds, jobs, self.options, self.last_stats)
        self.last_seconds = [[float(res.seconds) for res in results]]
        out = []
        for v, res in enumerate(results):
            from evalkit.run import layout_id

            fp_id = f"unconditional-{v:04d}"
            lay = tk.decode_layout(res.tokens, self.ckpt.bounds, id=layout_id(fp_id, self.name, v), room_type=room_type,
                                   meta=self._meta(fp_id, v, seed, res))  # fmt: skip
            out.append(lay)
        return out


def sample_to_folder(sampler: LayoutEnhancerSampler, conditions: Sequence[Condition] | None, n: int, seed: int,
                     out: str | Path, chunk_layouts: int = 2048) -> str:  # fmt: skip
    """Write ``<out>/<floor plan id>.jsonl`` per condition (``unconditional.jsonl`` without conditions).

    Files are written atomically as their chunk finishes; a condition whose file already holds its
    ``n`` layouts is skipped, so a killed run resumes (and, the seed being the same, gives the same
    files). Timings go to ``<out>/logs/sample.jsonl``, not into the layouts, so the same seed gives
    the same bytes. Returns a one-paragraph summary.
    """
    from evalkit.layout import read_layouts, write_layouts
    from evalkit.run import file_names, within

    out = Path(out)
    log = out / "logs" / "sample.jsonl"
    t0 = time.perf_counter()

    def logged(name: str, fp_id: str, lays: list[Layout], seconds: list[float]) -> None:
        write_layouts(within(out, name), lays)
        append_log(log, {"stage": "sample", "source": sampler.name, "floor_plan_id": fp_id, "seed": seed,
                         "layouts": len(lays), "time_s": [round(t, 4) for t in seconds]})  # fmt: skip

    def finish(made: list[Layout], skipped: int) -> str:
        seconds = time.perf_counter() - t0
        append_log(log, {"stage": "sample", "source": sampler.name, "layouts": len(made), "skipped": skipped,
                         "seconds": round(seconds, 3)})  # fmt: skip
        return _summary(sampler, made, seconds, out, skipped)

    if conditions is None:
        layouts = sampler.sample_unconditional(n, seed=seed)
        logged("unconditional.jsonl", "unconditional", layouts, sampler.last_seconds[0])
        return finish(layouts, 0)
    names = file_names([c.id for c in conditions])  # two ids sharing one file are refused, naming both
    todo, skipped = [], 0
    want = {"source": sampler.name, "seed": seed, "intersection_check": sampler.options.intersection_check,
            "checkpoint": sampler.checkpoint_path, **sampler.provenance}  # fmt: skip
    want.update(sampler._rule())
    for cond in conditions:
        path = within(out, f"{names[cond.id]}.jsonl")
        if path.exists():
            try:
                old = read_layouts(path)
            except EvalkitError:
                old = []  # unreadable: sample it again
            # a file made the same way is kept; one made otherwise (other seed, check, model) is redone
            if len(old) == n and all({k: lay.meta.get(k) for k in want} == want for lay in old):
                skipped += 1
                continue
        todo.append(cond)
    per_chunk = max(1, chunk_layouts // max(n, 1))
    made: list[Layout] = []
    for s in range(0, len(todo), per_chunk):
        chunk = todo[s : s + per_chunk]
        results = sampler.sample(chunk, n, seed=seed)
        for cond, lays, secs in zip(chunk, results, sampler.last_seconds, strict=True):
            logged(f"{names[cond.id]}.jsonl", cond.id, lays, secs)
            made.extend(lays)
    return finish(made, skipped)


def _summary(sampler: LayoutEnhancerSampler, layouts: list[Layout], seconds: float, out: Path, skipped: int) -> str:
    from evalkit import collisions
    from evalkit.layout import to_batch

    lines = [f"{sampler.name}: {len(layouts)} layouts in {seconds:.1f} s "
             f"({len(layouts) / seconds if seconds > 0 else math.inf:.1f} layouts/s), written to {out}"]  # fmt: skip
    if skipped:
        lines.append(f"{skipped} floor plans already had their layouts (kept)")
    if layouts:
        rep = collisions.check(to_batch(layouts))
        bad = int(rep.colliding().sum())
        outside = int((rep.min_inside < collisions.MIN_INSIDE).sum())
        rej = sum(int(lay.meta.get("rejected", 0)) for lay in layouts)
        gave = sum(bool(lay.meta.get("gave_up")) for lay in layouts)
        lines.append(f"intersection check {'on' if sampler.options.intersection_check else 'off'}: "
                     f"{rej} objects re-sampled, {gave} layouts gave up; re-checked: {bad} with an intersection, "
                     f"{outside} with an object < {collisions.MIN_INSIDE:.0%} inside")  # fmt: skip
    return "\n".join(lines)
