"""Training LayoutEnhancer: teacher-forced cross-entropy plus the ergonomic loss, in four variants.

Per sample, ``CE`` is the mean token cross-entropy, ``L_E`` the ergonomic term of
:mod:`evalkit.generator.ergoloss` (summed over the sample's replaced tokens, as the reference's
training step does; histories report it per token) and ``E`` the ground truth's ``ergo_raw``; the variants are
baseline ``mean(CE)``, weight-only ``mean(CE (1 - E))``, loss-only ``mean(CE) + mean(L_E)`` and full
``mean(CE (1 - E)) + mean(L_E E)``. AdamW, linear warm-up then linear decay, gradient clipping; the
checkpoint of the best validation cross-entropy is kept, and a state file after every epoch lets a
killed run resume where it stopped. ``evalkit train CONFIG`` drives it from a TOML file.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from evalkit import ergonomics
from evalkit.errors import EvalkitError
from evalkit.generator import checkpoint as ck
from evalkit.generator import ergoloss
from evalkit.generator import tokens as tk
from evalkit.generator.model import PRESETS, LayoutTransformer, ModelConfig, floor_plan_masks, preset
from evalkit.io import atomic_write
from evalkit.layout import Layout, LayoutBatch

VARIANTS = ("baseline", "weight-only", "loss-only", "full")
REDUCTIONS = ("sum", "mean")  # of L_E over a sample's replaced tokens, in the loss
HISTORY_COLUMNS = ("epoch", "train_ce", "train_ergo", "val_ce", "val_ergo", "lr", "seconds")


# ----------------------------------------------------------------------------------------------
# Configuration


DEFAULT_DATA = {"kind": "synthetic", "room_type": "bedroom", "train_rooms": 2000, "val_rooms": 200, "seed": 0}


@dataclass
class TrainConfig:
    """A checked ``evalkit train`` configuration (see :func:`read_config` for the file)."""

    out: Path
    variant: str = "full"
    data: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_DATA))
    model: dict[str, Any] = field(default_factory=lambda: {"preset": "demo"})
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-4
    warmup_epochs: float = 2.0
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    sigma: float = 1.0
    seed: int = 0
    order: str = "random"  # furniture row order: "random" (shuffled each time, as the reference) or "largest-first"
    threads: int = 0  # 0: torch's default
    eval_train_ergo: bool = False  # also measure L_E on training batches of variants that do not use it
    # L_E of a sample in the loss: "sum" over its replaced tokens, as the reference's training step
    # takes it; "mean" over them, how evalkit trained before (about 1/55 of the pull)
    ergo_reduction: str = "sum"

    def model_config(self) -> ModelConfig:
        opts = dict(self.model)
        return preset(opts.pop("preset", "demo"), **opts)

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "variant": self.variant, "data": self.data, "model": self.model,
                "epochs": self.epochs, "batch_size": self.batch_size, "lr": self.lr,
                "warmup_epochs": self.warmup_epochs, "weight_decay": self.weight_decay,
                "grad_clip": self.grad_clip, "sigma": self.sigma, "seed": self.seed, "order": self.order,
                "eval_train_ergo": self.eval_train_ergo, "ergo_reduction": self.ergo_reduction}  # fmt: skip

    def fingerprint(self) -> str:
        d = self.to_json()
        d.pop("out")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


_TRAIN_KEYS: dict[str, tuple[type, ...]] = {
    "variant": (str,), "epochs": (int,), "batch_size": (int,), "lr": (float, int), "warmup_epochs": (float, int),
    "weight_decay": (float, int), "grad_clip": (float, int), "sigma": (float, int), "seed": (int,),
    "threads": (int,), "out": (str,), "eval_train_ergo": (bool,), "order": (str,), "ergo_reduction": (str,),
}  # fmt: skip
_DATA_KEYS = {"kind": (str,), "room_type": (str,), "train_rooms": (int,), "val_rooms": (int,), "seed": (int,),
              "train": (str,), "val": (str,)}  # fmt: skip
_MODEL_KEYS = {"preset": (str,), "n_layer": (int,), "n_head": (int,), "n_embd": (int,), "dropout": (float, int),
               "attn_dropout": (float, int), "room_encoder": (str,), "room_mode": (str,), "room_features": (int,),
               "mask_size": (int,), "tie_embeddings": (bool,)}  # fmt: skip


def _check_section(path: Path, name: str, section: Any, keys: dict[str, tuple[type, ...]]) -> dict[str, Any]:
    if not isinstance(section, dict):
        raise EvalkitError(f"{path}: [{name}] must be a table")
    for key, value in section.items():
        if key not in keys:
            raise EvalkitError(f"{path}: [{name}] {key}: unknown key; known: {', '.join(keys)}")
        types = keys[key]
        if isinstance(value, bool) and bool not in types or not isinstance(value, types):
            want = " or ".join(t.__name__ for t in types)
            raise EvalkitError(f"{path}: [{name}] {key}: must be {want}, got {json.dumps(value)}")
    return dict(section)


def read_config(path: str | Path) -> TrainConfig:
    """Read and check a training configuration; every problem is one line naming file and key.

    ```toml
    [data]              # kind = "synthetic" (room_type, train_rooms, val_rooms, seed) or "jsonl" (train, val)
    [model]             # preset = "paper" | "small" | "demo" | "tiny", plus any size/room-encoder override
    [train]             # variant, epochs, batch_size, lr, warmup_epochs, weight_decay, grad_clip, sigma,
                        # seed, order (random | largest-first), ergo_reduction (sum | mean), threads,
                        # out (relative to the config's folder)
    ```
    """
    from evalkit.run import load_toml

    path = Path(path)
    raw = load_toml(path)
    for key in raw:
        if key not in ("data", "model", "train"):
            raise EvalkitError(f"{path}: [{key}]: unknown section; known: data, model, train")
    train = _check_section(path, "train", raw.get("train", {}), _TRAIN_KEYS)
    data = _check_section(path, "data", raw.get("data", {}), _DATA_KEYS)
    model = _check_section(path, "model", raw.get("model", {}), _MODEL_KEYS)
    if "out" not in train:
        raise EvalkitError(f"{path}: [train] out: missing (the folder for the checkpoint and history)")
    out = Path(train.pop("out"))
    if not out.is_absolute():
        out = path.parent / out
    if data.get("kind", "synthetic") == "synthetic":
        data = {**DEFAULT_DATA, **data}
    cfg = TrainConfig(out=out, data=data, model=model or {"preset": "demo"}, **train)
    _validate(cfg, path)
    return cfg


def _validate(cfg: TrainConfig, path: Path | str) -> None:
    def bad(section: str, key: str, msg: str) -> EvalkitError:
        return EvalkitError(f"{path}: [{section}] {key}: {msg}")

    if cfg.variant not in VARIANTS:
        raise bad("train", "variant", f"must be one of {', '.join(VARIANTS)}, got {cfg.variant!r}")
    if cfg.order not in ORDERS:
        raise bad("train", "order", f"must be one of {', '.join(ORDERS)}, got {cfg.order!r}")
    if cfg.ergo_reduction not in REDUCTIONS:
        raise bad("train", "ergo_reduction", f"must be one of {', '.join(REDUCTIONS)}, got {cfg.ergo_reduction!r}")
    for key in ("epochs", "batch_size"):
        if getattr(cfg, key) < 1:
            raise bad("train", key, f"must be at least 1, got {getattr(cfg, key)}")
    for key in ("lr", "sigma"):
        if not getattr(cfg, key) > 0:
            raise bad("train", key, f"must be positive, got {getattr(cfg, key)}")
    for key in ("warmup_epochs", "weight_decay", "grad_clip", "threads"):
        if getattr(cfg, key) < 0:
            raise bad("train", key, f"must not be negative, got {getattr(cfg, key)}")
    kind = cfg.data.get("kind", "synthetic")
    if kind == "synthetic":
        from evalkit.datasets.synthetic import ROOM_TYPES

        if cfg.data.get("room_type", "bedroom") not in ROOM_TYPES:
            raise bad("data", "room_type", f"must be one of {', '.join(ROOM_TYPES)}")
        for key in ("train_rooms", "val_rooms"):
            if cfg.data.get(key, 1) < 1:
                raise bad("data", key, "must be at least 1")
        if cfg.data.get("seed", 0) < 0:
            raise bad("data", "seed", "must not be negative")
    elif kind == "jsonl":
        for key in ("train", "val"):
            if key not in cfg.data:
                raise bad("data", key, "missing (a layouts .jsonl file)")
            p = Path(cfg.data[key])
            if not p.is_absolute():
                cfg.data[key] = str(Path(path).parent / p)
            if not Path(cfg.data[key]).is_file():
                raise bad("data", key, f"no such file: {cfg.data[key]}")
    else:
        raise bad("data", "kind", f"must be synthetic or jsonl, got {kind!r}")
    name = cfg.model.get("preset", "demo")
    if name not in PRESETS:
        raise bad("model", "preset", f"must be one of {', '.join(PRESETS)}, got {name!r}")
    try:
        cfg.model_config()
    except EvalkitError as exc:  # "model: <problem>" from ModelConfig
        raise EvalkitError(f"{path}: [model] {str(exc).removeprefix('model: ')}") from None


# ----------------------------------------------------------------------------------------------
# Data: layouts -> augmented, padded token batches with their ground truth for the ergonomic term


@dataclass
class Batch:
    tokens: torch.Tensor  # (B, T) long, STOP-padded
    n_rows: torch.Tensor  # (B,) rows including the room row
    weights: torch.Tensor  # (B,) the ground truth's ergo_raw
    gt: LayoutBatch  # objects = rows 1.., the dequantised tokens, room-centred frame
    masks: torch.Tensor | None  # (B, 3, S, S) for floor-plan models


ORDERS = ("random", "largest-first")


def largest_first(rows: tk.Rows) -> tk.Rows:
    """The furniture rows sorted by footprint area, largest first (ties: category id, then stored
    order); the room, door and window rows stay in front. Rotations and mirrors keep the order."""
    f = rows.n_fixed
    area = rows.values[f:, 3] * rows.values[f:, 4]
    order = np.lexsort((np.arange(len(area)), rows.category[f:], -area))
    return tk.augment(rows, 0, order)


class LayoutData:
    """Layouts prepared once (rows in the room-centred frame, ergonomic weights).

    ``order``: how training batches order the furniture rows — ``random`` draws a new order for
    every batch; ``largest-first`` keeps the rows sorted by footprint, for batches and evaluation.
    """

    def __init__(self, layouts: Sequence[Layout], bounds: tk.Bounds, model_cfg: ModelConfig, order: str = "random"):
        kept = [lay for lay in layouts if len(lay.objects) < tk.MAX_ROWS]
        self.skipped = len(layouts) - len(kept)
        if not kept:
            raise EvalkitError("no layout fits a sequence (at most 20 objects each)")
        if order not in ORDERS:
            raise ValueError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
        self.order = order
        self.rows = [tk.layout_rows(lay) for lay in kept]
        if order == "largest-first":
            self.rows = [largest_first(r) for r in self.rows]
        self.ids = [lay.id for lay in kept]
        self.weights = np.array([r["ergo_raw"] for r in ergonomics.score_layouts(kept)], dtype=np.float32)
        self.bounds = bounds
        self.model_cfg = model_cfg

    def __len__(self) -> int:
        return len(self.rows)

    def batch(self, idx: Sequence[int], rng: np.random.Generator | None = None) -> Batch:
        """Rows ``idx``; with ``rng`` each gets a random symmetry (and, for ``random``, furniture order)."""
        seqs, n_rows, verts = [], [], []
        for i in idx:
            rows = self.rows[i]
            if rng is not None:
                n_furn = len(rows.category) - rows.n_fixed
                sym = int(rng.integers(8))  # drawn before the permutation: runs stay reproducible
                rows = tk.augment(rows, sym, rng.permutation(n_furn) if self.order == "random" else None)
            seqs.append(tk.encode_rows(rows.category, rows.values, self.bounds))
            n_rows.append(len(rows.category))
            verts.append(torch.from_numpy(rows.vertices))
        B, T = len(seqs), max(len(s) for s in seqs)
        tokens = torch.full((B, T), tk.STOP, dtype=torch.long)
        for b, s in enumerate(seqs):
            tokens[b, : len(s)] = s
        nr = torch.tensor(n_rows)
        masks = floor_plan_masks(verts, self.model_cfg.mask_size) if self.model_cfg.floor_plan else None
        return Batch(
            tokens,
            nr,
            torch.from_numpy(self.weights[list(idx)]),
            ground_truth_batch(tokens, nr, verts, self.bounds),
            masks,
        )


def ground_truth_batch(tokens: torch.Tensor, n_rows: torch.Tensor, vertices: Sequence[torch.Tensor],
                       bounds: tk.Bounds) -> LayoutBatch:  # fmt: skip
    """The objects of token sequences as a :class:`LayoutBatch` (object i = row i + 1)."""
    B = tokens.shape[0]
    N = max(int(n_rows.max()) - 1, 1)
    body = tokens[:, tk.ROW : tk.ROW * (N + 1)]
    body = torch.cat([body, torch.full((B, tk.ROW * (N + 1) - tk.ROW - body.shape[1]), tk.STOP)], 1).view(B, N, tk.ROW)
    mask = torch.arange(N).unsqueeze(0) < (n_rows - 1).unsqueeze(1)
    q = torch.where(mask.unsqueeze(-1), body[..., 1:], torch.zeros_like(body[..., 1:]))
    vals = tk.dequantize(q, bounds)  # theta, x, y, w, d
    boxes = vals[..., [1, 2, 3, 4, 0]].to(torch.float32)
    cat = torch.where(mask, body[..., 0], torch.zeros_like(body[..., 0]))
    V = max(len(v) for v in vertices)
    vt = torch.stack([torch.cat([v, v[-1:].expand(V - len(v), 2)]) for v in vertices]).to(torch.float32)
    vm = torch.stack([torch.arange(V) < len(v) for v in vertices])
    return LayoutBatch(cat, boxes, torch.full((B, N), math.nan), mask, vt, vm)


def load_data(cfg: TrainConfig) -> tuple[list[Layout], list[Layout]]:
    d = cfg.data
    if d.get("kind", "synthetic") == "synthetic":
        from evalkit.datasets import synthetic

        rt, seed = d.get("room_type", "bedroom"), int(d.get("seed", 0))
        return (synthetic.generate(rt, int(d.get("train_rooms", 2000)), split="train", seed=seed),
                synthetic.generate(rt, int(d.get("val_rooms", 200)), split="val", seed=seed))  # fmt: skip
    from evalkit.layout import read_layouts

    return read_layouts(d["train"]), read_layouts(d["val"])


# ----------------------------------------------------------------------------------------------
# Losses


def sample_ce(logits: torch.Tensor, tokens: torch.Tensor, n_rows: torch.Tensor) -> torch.Tensor:
    """Per-sample mean cross-entropy of the targets 1 .. stop (padding after the stop left out)."""
    B, T = tokens.shape
    ce = F.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]), tokens[:, 1:].reshape(-1),
                         reduction="none").view(B, T - 1)  # fmt: skip
    length = tk.ROW * n_rows  # index of the stop token = number of targets
    valid = torch.arange(1, T, device=tokens.device).unsqueeze(0) <= length.unsqueeze(1)
    return (ce * valid).sum(1) / valid.sum(1)


def combine(variant: str, ce: torch.Tensor, le: torch.Tensor | None, weights: torch.Tensor) -> torch.Tensor:
    """The variant's loss from per-sample CE, L_E and E (shared/FORMATS.md §1)."""
    if variant == "baseline":
        return ce.mean()
    if variant == "weight-only":
        return (ce * (1 - weights)).mean()
    if le is None:
        raise ValueError(f"variant {variant} needs the ergonomic term")
    if variant == "loss-only":
        return ce.mean() + le.mean()
    if variant == "full":
        return (ce * (1 - weights)).mean() + (le * weights).mean()
    raise ValueError(f"unknown variant {variant!r}")


def uses_ergo(variant: str) -> bool:
    return variant in ("loss-only", "full")


def batch_loss(model: LayoutTransformer, batch: Batch, variant: str, bounds: tk.Bounds, sigma: float = 1.0,
               with_ergo: bool | None = None, reduction: str = "sum",
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:  # fmt: skip
    """Loss, per-sample CE and per-sample L_E per replaced token (None when not computed) of one batch.

    The loss takes L_E summed over a sample's replaced tokens, as the reference does (``reduction
    = "mean"``: averaged, as evalkit did before); the returned L_E is always the per-token mean, the
    scale training histories and plots report.
    """
    logits = model(batch.tokens, room_masks=batch.masks)
    ce = sample_ce(logits, batch.tokens, batch.n_rows)
    need = uses_ergo(variant) if with_ergo is None else with_ergo or uses_ergo(variant)
    if not need:
        return combine(variant, ce, None, batch.weights), ce, None
    le_sum = ergoloss.ergonomic_term(logits, batch.tokens, batch.n_rows, batch.gt, bounds, sigma)
    le_mean = le_sum / ergoloss.replaced_counts(batch.n_rows).clamp_min(1).to(le_sum.dtype)
    return combine(variant, ce, le_sum if reduction == "sum" else le_mean, batch.weights), ce, le_mean


# ----------------------------------------------------------------------------------------------
# The loop


def _lr_lambda(warmup: int, total: int):
    def f(step: int) -> float:  # linear warm-up, then linear decay to 0 (as the reference's scheduler)
        if step < warmup:
            return (step + 1) / warmup
        return max(0.0, (total - step) / max(1, total - warmup))

    return f


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def evaluate(
    model: LayoutTransformer, data: LayoutData, batch_size: int, variant: str, sigma: float
) -> tuple[float, float]:
    """Mean per-sample CE and L_E over a data set (canonical order, no augmentation)."""
    model.eval()
    ces, les = [], []
    with torch.no_grad():
        for s in range(0, len(data), batch_size):
            b = data.batch(range(s, min(s + batch_size, len(data))))
            _, ce, le = batch_loss(model, b, variant, data.bounds, sigma, with_ergo=True)
            ces.append(ce)
            les.append(le)
    model.train()
    return float(torch.cat(ces).mean()), float(torch.cat(les).mean())


def train(cfg: TrainConfig, *, progress: bool = True, stop_after: int | None = None) -> Path:
    """Train (or resume) the run in ``cfg.out``; returns the best checkpoint's path.

    ``stop_after``: leave after that many epochs of this call, as a killed run would (tests).
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state_path, best_path = out / "state.pt", out / "best.pt"
    state = None
    if state_path.exists():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        if state.get("fingerprint") != cfg.fingerprint():
            raise EvalkitError(f"{out} holds a training run of another configuration; choose another [train] out")
        if state["epoch"] >= cfg.epochs:
            _log(f"{out}: already trained ({state['epoch']} epochs); best checkpoint {best_path}")
            return best_path
    t_data = time.perf_counter()
    train_layouts, val_layouts = load_data(cfg)
    mcfg = cfg.model_config()
    bounds = tk.Bounds.from_json(state["bounds"]) if state else tk.Bounds.from_layouts(train_layouts)
    train_data = LayoutData(train_layouts, bounds, mcfg, cfg.order)
    val_data = LayoutData(val_layouts, bounds, mcfg, cfg.order)
    skipped = train_data.skipped + val_data.skipped
    note = f" ({skipped} with more than 20 objects left out)" if skipped else ""
    _log(f"data: {len(train_data)} train / {len(val_data)} val layouts{note}, "
         f"prepared in {time.perf_counter() - t_data:.1f} s")  # fmt: skip
    torch.manual_seed(cfg.seed)
    model = LayoutTransformer(mcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, eps=1e-8, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_data) / cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, _lr_lambda(max(1, round(cfg.warmup_epochs * steps_per_epoch)), total)
    )
    history: list[dict[str, float]] = []
    best = {"val_ce": math.inf, "epoch": 0}
    start = 0
    if state:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        sched.load_state_dict(state["sched"])
        history, best, start = list(state["history"]), dict(state["best"]), int(state["epoch"])
        _log(f"resuming {out} after epoch {start}")
    _log(
        f"model: {mcfg.n_layer} layers x {mcfg.n_embd} wide, {model.num_parameters():,} parameters, "
        f"room {'floor plan (' + mcfg.room_encoder + ')' if mcfg.floor_plan else 'tokens'}; variant {cfg.variant}"
    )
    model.train()
    end = cfg.epochs if stop_after is None else min(cfg.epochs, start + stop_after)
    for epoch in range(start, end):
        t0 = time.perf_counter()
        # each epoch's randomness comes from (seed, epoch), so a resumed run continues identically
        rng = np.random.default_rng([cfg.seed, epoch])
        torch.manual_seed(cfg.seed * 1_000_003 + epoch)
        order = rng.permutation(len(train_data))
        ce_sum = le_sum = 0.0
        n_le = 0
        for s in range(0, len(order), cfg.batch_size):
            batch = train_data.batch(order[s : s + cfg.batch_size], rng)
            loss, ce, le = batch_loss(model, batch, cfg.variant, bounds, cfg.sigma, with_ergo=cfg.eval_train_ergo,
                                      reduction=cfg.ergo_reduction)  # fmt: skip
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            ce_sum += float(ce.detach().sum())
            if le is not None:
                le_sum += float(le.detach().sum())
                n_le += len(le)
        val_ce, val_le = evaluate(model, val_data, cfg.batch_size, cfg.variant, cfg.sigma)
        row = {"epoch": epoch + 1, "train_ce": ce_sum / len(order), "train_ergo": le_sum / n_le if n_le else math.nan,
               "val_ce": val_ce, "val_ergo": val_le, "lr": sched.get_last_lr()[0],
               "seconds": time.perf_counter() - t0}  # fmt: skip
        history.append(row)
        if val_ce < best["val_ce"]:
            best = {"val_ce": val_ce, "val_ergo": val_le, "epoch": epoch + 1}
            meta = {"variant": cfg.variant, "epoch": epoch + 1, "epochs": cfg.epochs, "val_ce": val_ce,
                    "val_ergo": val_le, "n_train": len(train_data), "n_val": len(val_data), "config": cfg.to_json(),
                    "train_seconds": sum(h["seconds"] for h in history), "torch": str(torch.__version__)}  # fmt: skip
            ck.save(best_path, model, bounds, meta)
        _write_history(out, history, cfg.variant)
        _save_state(state_path, cfg, epoch + 1, model, opt, sched, history, best, bounds)
        if progress:
            tr_le = "" if math.isnan(row["train_ergo"]) else f", train L_E {row['train_ergo']:.4f}"
            _log(f"epoch {epoch + 1}/{cfg.epochs}: train CE {row['train_ce']:.4f}{tr_le}, "
                 f"val CE {val_ce:.4f}, val L_E {val_le:.4f} ({row['seconds']:.1f} s)")  # fmt: skip
    _log(
        f"best: epoch {best['epoch']} (val CE {best['val_ce']:.4f}); wrote {best_path}, {out / 'history.csv'}, "
        f"{out / 'training.png'}"
    )
    return best_path


def _save_state(path: Path, cfg: TrainConfig, epoch: int, model, opt, sched, history, best, bounds) -> None:
    buf = io.BytesIO()
    torch.save({"fingerprint": cfg.fingerprint(), "epoch": epoch, "model": model.state_dict(),
                "optim": opt.state_dict(), "sched": sched.state_dict(), "history": history, "best": best,
                "bounds": bounds.to_json()}, buf)  # fmt: skip
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())


def _write_history(out: Path, history: list[dict[str, float]], variant: str) -> None:
    with atomic_write(out / "history.csv") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(HISTORY_COLUMNS)
        for h in history:
            w.writerow([h["epoch"]] + [f"{h[c]:.6g}" for c in HISTORY_COLUMNS[1:]])
    plot_history(history, out / "training.png", f"LayoutEnhancer ({variant})")


def plot_history(history: Sequence[dict[str, float]], path: Path, title: str = "") -> Path:
    """The paper's training figure: cross-entropy and ergonomic loss per epoch, train and validation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    for ax, key, label in ((axes[0], "ce", "cross-entropy"), (axes[1], "ergo", "ergonomic loss $L_E$")):
        tr = [h[f"train_{key}"] for h in history]
        if not all(math.isnan(v) for v in tr):
            ax.plot(ep, tr, label="train", color="tab:blue")
        ax.plot(ep, [h[f"val_{key}"] for h in history], label="validation", color="tab:orange")
        ax.set_xlabel("epoch")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())
    return path


def read_history(path: str | Path) -> list[dict[str, float]]:
    """A ``history.csv`` written by :func:`train`."""
    with open(path, encoding="utf-8") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def draw_histories(axes, histories: dict[str, Sequence[dict[str, float]]]) -> None:
    """The paper's training figure on two axes: cross-entropy (left) and ergonomic loss per token
    (right) per epoch, validation solid and training dashed, one colour per run. A run that did not
    measure L_E on its training batches (variants that do not train with it) shows validation only."""
    colours = {name: f"C{i % 10}" for i, name in enumerate(histories)}
    for ax, key, label in ((axes[0], "ce", "cross-entropy"), (axes[1], "ergo", "ergonomic loss $L_E$ per token")):
        for name, hist in histories.items():
            ep = [h["epoch"] for h in hist]
            ax.plot(ep, [h[f"val_{key}"] for h in hist], color=colours[name], label=name)
            tr = [h[f"train_{key}"] for h in hist]
            if not all(math.isnan(v) for v in tr):
                ax.plot(ep, tr, color=colours[name], ls="--", lw=1)
        ax.set_xlabel("epoch")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    handles, labels = axes[1].get_legend_handles_labels()
    handles += [axes[1].plot([], [], color="grey")[0], axes[1].plot([], [], color="grey", ls="--", lw=1)[0]]
    labels += ["validation", "train"]
    axes[1].legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)


def plot_histories(histories: dict[str, Sequence[dict[str, float]]], path: str | Path) -> Path:
    """Cross-entropy and ergonomic loss per epoch, train and validation, of several runs (e.g. the
    four variants) side by side, as in the paper's training figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), constrained_layout=True)
    draw_histories(axes, histories)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())
    return Path(path)
