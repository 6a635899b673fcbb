"""Checkpoints: evalkit's own format, and import of the reference implementation's.

Native (``.pt``, ``evalkit.layoutenhancer/1``): one ``torch.save`` of plain data (weights, model
config, quantisation bounds, category list, room conditioning, training metadata), read back with
``weights_only=True``. Reference (shared/FORMATS.md §1): a Hugging Face ``save_pretrained``
directory (``config.json`` + ``pytorch_model.bin``, GPT-2 key names, ``Conv1D`` weights stored
``[in, out]``), the ``*_minvalues.pkl`` / ``*_maxvalues.pkl`` pickles, and for floor-plan models
``room_encoder.pt``. :func:`load` reads either, so users point evalkit at what they have.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from evalkit.errors import EvalkitError
from evalkit.generator import tokens as tk
from evalkit.generator.model import LayoutTransformer, ModelConfig
from evalkit.io import atomic_write
from evalkit.layout import CATEGORIES

FORMAT = "evalkit.layoutenhancer/1"
DEMO_DIR = Path(__file__).parent / "checkpoints"
DEMO_VARIANTS = ("baseline", "weight-only", "loss-only", "full")


@dataclass
class Checkpoint:
    """A model ready to sample, with everything needed to read and write its tokens."""

    model: LayoutTransformer
    bounds: tk.Bounds
    training: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    @property
    def config(self) -> ModelConfig:
        return self.model.cfg

    @property
    def room_conditioning(self) -> str:
        """``tokens`` (the room is its bounding-box row) or ``floor_plan`` (the CNN reads a mask)."""
        return "floor_plan" if self.config.floor_plan else "tokens"

    @property
    def variant(self) -> str | None:
        return self.training.get("variant")


def save(
    path: str | Path, model: LayoutTransformer, bounds: tk.Bounds, training: Mapping[str, Any] | None = None
) -> Path:
    """Write a native checkpoint atomically."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if model.cfg.tie_embeddings:
        state.pop("lm_head.weight", None)  # the same tensor as wte.weight
    data = {"format": FORMAT, "model_config": model.cfg.to_json(), "state_dict": state,
            "bounds": bounds.to_json(), "categories": list(CATEGORIES),
            "room_conditioning": "floor_plan" if model.cfg.floor_plan else "tokens",
            "training": dict(training or {})}  # fmt: skip
    buf = io.BytesIO()
    torch.save(data, buf)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())
    return Path(path)


def load(path: str | Path, device: torch.device | str | None = None) -> Checkpoint:
    """A native ``.pt`` checkpoint, a reference-implementation directory, or a demo model by name
    (``demo-full``, ``demo-baseline``, ``demo-weight-only``, ``demo-loss-only``)."""
    p = resolve(path)
    ckpt = import_reference(p) if p.is_dir() else _load_native(p)
    ckpt.model.to(device).eval()
    return ckpt


def resolve(path: str | Path) -> Path:
    text = str(path)
    if text.startswith("demo-") and not Path(text).exists():
        variant = text[len("demo-") :]
        if variant not in DEMO_VARIANTS:
            raise EvalkitError(f"unknown demo model {text!r}; known: {', '.join('demo-' + v for v in DEMO_VARIANTS)}")
        return DEMO_DIR / f"demo-{variant}.pt"
    p = Path(path)
    if not p.exists():
        raise EvalkitError(f"{p}: no such checkpoint (a .pt file or a reference-implementation directory)")
    return p


def history_path(path: str | Path) -> Path | None:
    """The per-epoch history ``evalkit train`` wrote for a checkpoint, if it is still beside it:
    ``<name>-history.csv`` (the demo models, exported files) or the run folder's ``history.csv``."""
    p = resolve(path)
    for cand in (p.with_name(f"{p.stem}-history.csv"), p.parent / "history.csv"):
        if p.is_file() and cand.is_file():
            return cand
    return None


def _load_native(path: Path) -> Checkpoint:
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a file that is not a checkpoint
        raise EvalkitError(f"{path}: not a readable evalkit checkpoint ({_first_line(exc)})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise EvalkitError(f"{path}: format: expected {FORMAT!r}, got {got!r}")
    if list(data.get("categories", [])) != list(CATEGORIES):
        raise EvalkitError(f"{path}: categories: the checkpoint's category list differs from evalkit's 31 categories")
    cfg = ModelConfig.from_json(data["model_config"])
    model = LayoutTransformer(cfg)
    state = dict(data["state_dict"])
    if cfg.tie_embeddings:
        state["lm_head.weight"] = state["wte.weight"]
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise EvalkitError(f"{path}: state_dict: missing {missing[:3]} / unexpected {unexpected[:3]}")
    return Checkpoint(model, tk.Bounds.from_json(data["bounds"]), dict(data.get("training", {})), str(path))


def _first_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:160] if text else ''}"


# ----------------------------------------------------------------------------------------------
# The reference implementation's checkpoints

# HF GPT-2 keys per block -> ours; Conv1D weights are [in, out] and get transposed.
_BLOCK_KEYS = {"ln_1.weight": False, "ln_1.bias": False, "attn.c_attn.weight": True, "attn.c_attn.bias": False,
               "attn.c_proj.weight": True, "attn.c_proj.bias": False, "ln_2.weight": False, "ln_2.bias": False,
               "mlp.c_fc.weight": True, "mlp.c_fc.bias": False, "mlp.c_proj.weight": True,
               "mlp.c_proj.bias": False}  # fmt: skip
# torchvision AlexNet feature indices of the convolutions -> ours (the same Sequential layout).
_ENCODER_CONVS = (0, 3, 6, 8, 10)


def _read_json(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise EvalkitError(f"{path}: no such file (a save_pretrained directory holds config.json)") from None
    except ValueError as exc:
        raise EvalkitError(f"{path}: malformed JSON: {exc}") from None
    if not isinstance(data, dict):
        raise EvalkitError(f"{path}: expected a JSON object")
    return data


def _torch_file(path: Path) -> dict[str, torch.Tensor]:
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise EvalkitError(f"{path}: no such file") from None
    except Exception as exc:
        raise EvalkitError(f"{path}: not a readable state dict ({_first_line(exc)})") from None
    if not isinstance(data, Mapping):
        raise EvalkitError(f"{path}: expected a state dict (name -> tensor)")
    return dict(data)


def _pickles(directory: Path) -> tuple[Path, Path]:
    found = []
    for kind in ("min", "max"):
        here = sorted(directory.glob(f"*_{kind}values*.pkl")) + sorted(directory.parent.glob(f"*_{kind}values*.pkl"))
        if not here:
            raise EvalkitError(f"{directory}: no *_{kind}values.pkl beside the checkpoint (the quantisation bounds)")
        found.append(here[0])
    return found[0], found[1]


def import_reference(directory: str | Path, min_values: str | Path | None = None,
                     max_values: str | Path | None = None,
                     room_encoder: str | Path | None = None) -> Checkpoint:  # fmt: skip
    """Build a model from a reference-implementation checkpoint directory.

    The min/max pickles are looked up in the directory (or its parent) unless given;
    ``room_encoder.pt`` in the directory makes it a floor-plan model.
    """
    d = Path(directory)
    conf = _read_json(d / "config.json")
    cpath = d / "config.json"
    for key, want in (("vocab_size", tk.VOCAB_SIZE),):
        if conf.get(key) != want:
            raise EvalkitError(f"{cpath}: {key}: expected {want}, got {conf.get(key)!r}")
    act = conf.get("activation_function", "gelu_new")
    if act != "gelu_new":
        raise EvalkitError(f"{cpath}: activation_function: only GPT-2's gelu_new is supported, got {act!r}")
    try:
        n_embd, n_layer, n_head = int(conf["n_embd"]), int(conf["n_layer"]), int(conf["n_head"])
        n_pos = int(conf.get("n_positions", conf.get("n_ctx")))
    except (KeyError, TypeError, ValueError) as exc:
        raise EvalkitError(f"{cpath}: missing or bad size field ({exc})") from None
    if n_pos != tk.SEQ_LEN:
        raise EvalkitError(f"{cpath}: n_positions: expected {tk.SEQ_LEN} (21 rows of 6 + stop), got {n_pos}")
    wpath = d / "pytorch_model.bin"
    raw = _torch_file(wpath)
    # GPT2LMHeadModel prefixes "transformer."; a bare GPT2Model does not.
    pre = "transformer." if any(k.startswith("transformer.") for k in raw) else ""

    def take(key: str) -> torch.Tensor:
        if pre + key not in raw:
            raise EvalkitError(f"{wpath}: missing weight {pre + key!r}")
        return raw[pre + key]

    state: dict[str, torch.Tensor] = {}
    for name in ("wte.weight", "wpe.weight", "wie.weight", "ln_f.weight", "ln_f.bias"):
        state[name] = take(name)
    for i in range(n_layer):
        for key, conv in _BLOCK_KEYS.items():
            w = take(f"h.{i}.{key}")
            state[f"h.{i}.{key}"] = w.t().contiguous() if conv else w
    head = raw.get("lm_head.weight")
    tied = head is None or torch.equal(head, state["wte.weight"])
    if not tied:
        state["lm_head.weight"] = head
    used = {pre + k for k in state} | {"lm_head.weight"}
    ignorable = re.compile(r"(^|\.)attn\.(bias|masked_bias)$")  # HF's causal-mask buffers
    extra = [k for k in raw if k not in used and not ignorable.search(k)]
    if extra:
        raise EvalkitError(f"{wpath}: unexpected weight {extra[0]!r} (not a GPT-2 with an index embedding?)")
    enc_path = Path(room_encoder) if room_encoder else d / "room_encoder.pt"
    enc_state: dict[str, torch.Tensor] | None = None
    if enc_path.exists():
        enc_state = _encoder_state(_torch_file(enc_path), enc_path, n_embd)
    elif room_encoder:
        raise EvalkitError(f"{enc_path}: no such file")
    features = int(enc_state["room_encoder.fc.weight"].shape[0]) if enc_state else 64
    cfg = ModelConfig(n_layer=n_layer, n_head=n_head, n_embd=n_embd, n_positions=n_pos,
                      dropout=float(conf.get("resid_pdrop", 0.1)), attn_dropout=float(conf.get("attn_pdrop", 0.1)),
                      layer_norm_epsilon=float(conf.get("layer_norm_epsilon", 1e-5)), tie_embeddings=tied,
                      room_encoder="alexnet" if enc_state else "none", room_mode="replace",
                      room_features=features)  # fmt: skip
    model = LayoutTransformer(cfg)
    if tied:
        state["lm_head.weight"] = state["wte.weight"]
    if enc_state:
        state.update(enc_state)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise EvalkitError(f"{wpath}: weights do not fit config.json: {str(exc).splitlines()[0]}") from None
    if min_values is None or max_values is None:
        found = _pickles(d)
        min_values, max_values = min_values or found[0], max_values or found[1]
    bounds = tk.Bounds.from_reference_files(min_values, max_values)
    meta = {"imported_from": str(d), "reference_config": {k: conf.get(k) for k in ("n_embd", "n_layer", "n_head")}}
    return Checkpoint(model, bounds, meta, str(d))


def _encoder_state(raw: dict[str, torch.Tensor], path: Path, n_embd: int) -> dict[str, torch.Tensor]:
    """The reference's ``RoomEncoder`` state dict (``extractor._feature_extractor.features.*``,
    ``extractor._fc.*``, ``fc_room.*``; AlexNet's unused classifier is ignored) in our names."""
    out = {}
    for i in _ENCODER_CONVS:
        for part in ("weight", "bias"):
            key = f"extractor._feature_extractor.features.{i}.{part}"
            if key not in raw:
                raise EvalkitError(f"{path}: missing weight {key!r}")
            out[f"room_encoder.features.{i}.{part}"] = raw[key]
    for src, dst in (("extractor._fc", "room_encoder.fc"), ("fc_room", "room_encoder.fc_room")):
        for part in ("weight", "bias"):
            if f"{src}.{part}" not in raw:
                raise EvalkitError(f"{path}: missing weight {src + '.' + part!r}")
            out[f"{dst}.{part}"] = raw[f"{src}.{part}"]
    if out["room_encoder.fc_room.weight"].shape[0] != 5 * n_embd:
        raise EvalkitError(f"{path}: fc_room produces {out['room_encoder.fc_room.weight'].shape[0]} values; "
                           f"only the replace-all mode (5 x {n_embd}) is supported")  # fmt: skip
    return out
