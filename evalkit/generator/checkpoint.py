"""Checkpoints: evalkit's own format, and import of the reference implementation's.

Native (``.pt``, ``evalkit.layoutenhancer/1``): one ``torch.save`` of plain data (weights, model
config, quantisation bounds, category list, room conditioning, training metadata), read back with
``weights_only=True``. Reference (shared/FORMATS.md §1): a Hugging Face ``save_pretrained``
directory (``config.json`` + ``pytorch_model.bin``, GPT-2 key names, ``Conv1D`` weights stored
``[in, out]``) with the weights in ``model.safetensors`` (what ``save_pretrained`` writes since
transformers 4.35) or ``pytorch_model.bin`` (before), the ``*_minvalues.pkl`` / ``*_maxvalues.pkl``
pickles, and for floor-plan models ``room_encoder.pt``. :func:`load` reads either, so users point
evalkit at what they have.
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


def load(path: str | Path, device: torch.device | str | None = None, *, min_values: str | Path | None = None,
         max_values: str | Path | None = None, room_mode: str | None = None) -> Checkpoint:  # fmt: skip
    """A native ``.pt`` checkpoint, a reference-implementation directory, or a demo model by name
    (``demo-full``, ``demo-baseline``, ``demo-weight-only``, ``demo-loss-only``).

    ``min_values``/``max_values`` (the reference's pickles) and ``room_mode`` (one of
    :data:`REFERENCE_ROOM_MODES`) are for reference checkpoints, which do not record them; a
    native checkpoint holds its bounds and records its room mode, and a different one is an error.
    """
    p = resolve(path)
    if room_mode is not None and room_mode not in REFERENCE_ROOM_MODES:
        raise EvalkitError(f"room_mode must be one of {', '.join(REFERENCE_ROOM_MODES)}, got {room_mode!r}")
    if p.is_dir():
        ckpt = import_reference(p, min_values, max_values, room_mode=room_mode or "replace_all_after")
    else:
        if min_values is not None or max_values is not None:
            raise EvalkitError(f"{p}: min/max values apply to reference-implementation checkpoints; "
                               "a native checkpoint holds its own quantisation bounds")  # fmt: skip
        ckpt = _load_native(p)
        cfg = ckpt.config
        if room_mode is not None and cfg.floor_plan and REFERENCE_ROOM_MODES[room_mode] != cfg.room_mode:
            recorded = next(k for k, v in REFERENCE_ROOM_MODES.items() if v == cfg.room_mode)
            raise EvalkitError(f"{p}: room_mode: the checkpoint was trained with {recorded}, not {room_mode}")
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
# The reference's room modes for floor-plan models (its checkpoints do not record which one trained
# them) -> ours: the encoding replaces, or is added to, the summed embeddings of positions 1-5.
REFERENCE_ROOM_MODES = {"replace_all_after": "replace", "add_all_after": "add"}
# What save_pretrained writes, in the order transformers itself prefers them.
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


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


def _safetensors_file(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(path, device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise EvalkitError(f"{path}: not a readable safetensors file ({_first_line(exc)})") from None


def _reference_weights(directory: Path) -> tuple[Path, dict[str, torch.Tensor]]:
    """The weights of a ``save_pretrained`` directory; ``model.safetensors`` first, as transformers reads them."""
    for name in WEIGHT_FILES:
        path = directory / name
        if path.exists():
            return path, (_safetensors_file(path) if name.endswith(".safetensors") else _torch_file(path))
    shards = sorted(directory.glob("*.index.json"))
    if shards:
        raise EvalkitError(f"{shards[0]}: sharded weights are not supported; save with a larger max_shard_size")
    raise EvalkitError(f"{directory}: no {' or '.join(WEIGHT_FILES)} (the weights save_pretrained writes)")


def value_range_places(directory: Path) -> list[tuple[str, list[Path]]]:
    """Where the min/max pickles of a reference checkpoint may be, in the order they are tried:
    beside it, in its parent, and where the reference keeps them — ``data/input/<set>_data/`` of
    the checkout whose ``models/model_<name>/model_tmp<k>/`` holds the checkpoint. Each place is
    a label and the folders it stands for."""
    d = directory.resolve()
    places = [(str(d), [d]), (str(d.parent), [d.parent])]
    if len(d.parents) >= 3:
        base = d.parents[2] / "data" / "input"
        places.append((str(base / "<set>_data"), sorted(base.glob("*_data"))))
    return places


def find_value_ranges(directory: Path) -> tuple[Path, Path]:
    """The ``<set>_minvalues<suffix>.pkl`` / ``<set>_maxvalues<suffix>.pkl`` pair of a reference checkpoint.

    The first place of :func:`value_range_places` that holds a pair decides; more than one pair
    there is ambiguous (the checkpoint does not record its data set) and an error.
    """
    places = value_range_places(directory)
    for _, folders in places:
        pairs = []
        for folder in folders:
            for lo in sorted(folder.glob("*_minvalues*.pkl")):
                hi = lo.with_name(lo.name.replace("_minvalues", "_maxvalues", 1))
                if hi.exists():
                    pairs.append((lo, hi))
        if len(pairs) == 1:
            return pairs[0]
        if pairs:
            names = ", ".join(str(lo) for lo, _ in pairs)
            raise EvalkitError(f"{directory}: {len(pairs)} min/max pickle pairs ({names}); choose one with "
                               f"{_GIVE_VALUES}")  # fmt: skip
    where = ", ".join(label for label, _ in places)
    raise EvalkitError(f"{directory}: no *_minvalues.pkl / *_maxvalues.pkl pair (the quantisation bounds) in "
                       f"{where}; give {_GIVE_VALUES}")  # fmt: skip


_GIVE_VALUES = "--min-values PATH --max-values PATH (sampler options min_values, max_values)"


def import_reference(directory: str | Path, min_values: str | Path | None = None,
                     max_values: str | Path | None = None, room_encoder: str | Path | None = None,
                     room_mode: str = "replace_all_after") -> Checkpoint:  # fmt: skip
    """Build a model from a reference-implementation checkpoint directory.

    The min/max pickles are found by :func:`find_value_ranges` unless given; ``room_encoder.pt`` in
    the directory makes it a floor-plan model, whose encoding enters the sequence as ``room_mode``
    says (the reference's ``replace_all_after`` or ``add_all_after``: its checkpoints do not say).
    """
    if room_mode not in REFERENCE_ROOM_MODES:
        raise EvalkitError(f"room_mode must be one of {', '.join(REFERENCE_ROOM_MODES)}, got {room_mode!r}")
    if (min_values is None) != (max_values is None):
        raise EvalkitError(f"give both min and max values or neither ({_GIVE_VALUES})")
    d = Path(directory)
    conf = _read_json(d / "config.json")
    cpath = d / "config.json"
    for key, want in (("vocab_size", tk.VOCAB_SIZE),):
        if conf.get(key) != want:
            raise EvalkitError(f"{cpath}: {key}: expected {want}, got {conf.get(key)!r}")
    act = conf.get("activation_function", "gelu_new")
    if act != "gelu_new":
        raise EvalkitError(f"{cpath}: activation_function: only GPT-2's gelu_new is supported, got {act!r}")
    for key, want in (("scale_attn_weights", True), ("scale_attn_by_inverse_layer_idx", False),
                      ("reorder_and_upcast_attn", False)):  # fmt: skip
        if conf.get(key, want) != want:
            raise EvalkitError(f"{cpath}: {key}: only GPT-2's default ({want}) is supported, got {conf[key]!r}")
    try:
        n_embd, n_layer, n_head = int(conf["n_embd"]), int(conf["n_layer"]), int(conf["n_head"])
        n_pos = int(conf.get("n_positions", conf.get("n_ctx")))
    except (KeyError, TypeError, ValueError) as exc:
        raise EvalkitError(f"{cpath}: missing or bad size field ({exc})") from None
    if n_pos != tk.SEQ_LEN:
        raise EvalkitError(f"{cpath}: n_positions: expected {tk.SEQ_LEN} (21 rows of 6 + stop), got {n_pos}")
    wpath, raw = _reference_weights(d)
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
    if head is None and conf.get("tie_word_embeddings", True) is False:
        raise EvalkitError(f"{wpath}: missing weight 'lm_head.weight' (config.json: tie_word_embeddings is false)")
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
                      room_encoder="alexnet" if enc_state else "none", room_mode=REFERENCE_ROOM_MODES[room_mode],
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
    if min_values is None:
        min_values, max_values = find_value_ranges(d)
    bounds = tk.Bounds.from_reference_files(min_values, max_values)
    meta = {"imported_from": str(d), "weights": wpath.name, "min_values": str(min_values),
            "max_values": str(max_values), "room_mode": room_mode if enc_state else None,
            "reference_config": {k: conf.get(k) for k in ("n_embd", "n_layer", "n_head")}}  # fmt: skip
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
                           f"only the *_all_after room modes (5 x {n_embd}) are supported")  # fmt: skip
    return out
