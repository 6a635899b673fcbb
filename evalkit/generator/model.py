"""The LayoutEnhancer transformer: a GPT-2 decoder over layout tokens with token, position and
index-in-row embeddings, and an optional floor-plan encoder for non-rectangular rooms.

Read top to bottom: config and presets, attention, MLP, block, the floor-plan encoders, the model.
The layer layout and names follow Hugging Face's GPT-2 (fused ``c_attn``, ``c_proj``, ``c_fc``,
``ln_1/ln_2/ln_f``, tied ``lm_head``) so the authors' checkpoints map onto it one to one
(:mod:`evalkit.generator.checkpoint`); only their ``Conv1D`` weights need a transpose.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from evalkit.errors import EvalkitError
from evalkit.generator import tokens as tk

ROOM_ENCODERS = ("none", "alexnet", "small")
ROOM_MODES = ("replace", "add")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the network's shape; a checkpoint stores it.

    ``room_encoder``: ``none`` (the room is its row of tokens), ``alexnet`` (the reference's
    floor-plan CNN over a 256x256 mask plus two coordinate channels) or ``small`` (a light CNN over
    a smaller mask, for models that must train on a CPU). Its 5 x n_embd output ``replace``\\s (the
    reference's ``replace_all_after``) or is ``add``\\ed to the hidden states of positions 1-5.
    """

    n_layer: int = 12
    n_head: int = 8
    n_embd: int = 256
    vocab_size: int = tk.VOCAB_SIZE
    n_positions: int = tk.SEQ_LEN
    dropout: float = 0.1  # embeddings and residual branches
    attn_dropout: float = 0.1
    layer_norm_epsilon: float = 1e-5
    tie_embeddings: bool = True
    room_encoder: str = "none"
    room_mode: str = "replace"
    room_features: int = 64
    mask_size: int = 256

    def __post_init__(self) -> None:
        if self.n_embd % self.n_head:
            raise EvalkitError(f"model: n_embd ({self.n_embd}) must be a multiple of n_head ({self.n_head})")
        if self.room_encoder not in ROOM_ENCODERS:
            raise EvalkitError(
                f"model: room_encoder must be one of {', '.join(ROOM_ENCODERS)}, got {self.room_encoder!r}"
            )
        if self.room_mode not in ROOM_MODES:
            raise EvalkitError(f"model: room_mode must be one of {', '.join(ROOM_MODES)}, got {self.room_mode!r}")
        if self.room_encoder == "alexnet" and self.mask_size != 256:
            raise EvalkitError("model: the alexnet room encoder reads 256x256 masks (mask_size = 256)")
        if min(self.n_layer, self.n_head, self.n_embd, self.n_positions, self.mask_size) <= 0:
            raise EvalkitError("model: sizes must be positive")

    @property
    def floor_plan(self) -> bool:
        return self.room_encoder != "none"

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


# Size presets. "paper" is the published model; the small ones train on two CPU cores in minutes.
# Attention dropout is off for the small ones: on a CPU it forces the slow unfused attention and
# its random masks cost more than the rest of the block.
PRESETS: dict[str, dict] = {
    "paper": dict(n_layer=12, n_head=8, n_embd=256),
    "small": dict(n_layer=4, n_head=4, n_embd=128, attn_dropout=0.0),
    "demo": dict(n_layer=3, n_head=4, n_embd=96, attn_dropout=0.0),
    "tiny": dict(n_layer=2, n_head=2, n_embd=32, attn_dropout=0.0),
}


def preset(name: str, **overrides) -> ModelConfig:
    if name not in PRESETS:
        raise EvalkitError(f"unknown model preset {name!r}; known: {', '.join(PRESETS)}")
    return ModelConfig(**{**PRESETS[name], **overrides})


def gelu_new(x: torch.Tensor) -> torch.Tensor:
    """GPT-2's tanh approximation of GELU (Hugging Face's ``gelu_new``)."""
    return F.gelu(x, approximate="tanh")


class KVCache:
    """Keys and values of every layer for a fixed set of decoding slots.

    ``k``, ``v``: (n_layer, slots, n_head, T, head_dim). A slot's entries at and beyond its current
    length are stale and masked out, so rolling a slot back is just lowering its length.
    """

    def __init__(self, cfg: ModelConfig, slots: int, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None):  # fmt: skip
        hd = cfg.n_embd // cfg.n_head
        shape = (cfg.n_layer, slots, cfg.n_head, cfg.n_positions, hd)
        self.k = torch.zeros(shape, dtype=dtype, device=device)
        self.v = torch.zeros(shape, dtype=dtype, device=device)

    def keep(self, slots: torch.Tensor) -> None:
        """Keep only ``slots`` (in that order): frees the work of finished slots."""
        self.k = self.k[:, slots].contiguous()
        self.v = self.v[:, slots].contiguous()


class Attention(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_head, self.n_embd = cfg.n_head, cfg.n_embd
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.p_drop = cfg.attn_dropout
        self.resid_drop = nn.Dropout(cfg.dropout)

    def _heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        B, T, C = x.shape
        q, k, v = self.c_attn(x).split(C, dim=2)
        return tuple(t.view(B, T, self.n_head, C // self.n_head).transpose(1, 2) for t in (q, k, v))  # (B, H, T, hd)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        q, k, v = self._heads(x)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.p_drop if self.training else 0.0, is_causal=True)
        return self.resid_drop(self.c_proj(y.transpose(1, 2).reshape(B, T, C)))

    def step(self, x: torch.Tensor, layer: int, cache: KVCache, pos: torch.Tensor, span: int,
             hidden: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """One new token per slot at position ``pos`` (B,): x (B, 1, C) -> (B, 1, C).

        Only the first ``span`` cache positions (the longest slot) are read; ``hidden`` (B, 1, 1, span)
        is True where a key lies beyond the slot's own position. ``rows``: the cache slots fed
        (default: every slot, in order).
        """
        B, _, C = x.shape
        q, k, v = self._heads(x)  # (B, H, 1, hd)
        idx = torch.arange(B, device=x.device) if rows is None else rows
        cache.k[layer, idx, :, pos] = k[:, :, 0]
        cache.v[layer, idx, :, pos] = v[:, :, 0]
        if rows is None:
            keys, values = cache.k[layer, :, :, :span], cache.v[layer, :, :, :span]  # (B, H, span, hd)
        else:
            keys, values = cache.k[layer, rows, :, :span], cache.v[layer, rows, :, :span]
        att = (q @ keys.transpose(-1, -2)) * (1.0 / math.sqrt(C // self.n_head))  # (B, H, 1, span)
        att = att.masked_fill(hidden, float("-inf")).softmax(-1)
        return self.c_proj((att @ values).transpose(1, 2).reshape(B, 1, C))


class MLP(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.c_fc = nn.Linear(cfg.n_embd, 4 * cfg.n_embd)
        self.c_proj = nn.Linear(4 * cfg.n_embd, cfg.n_embd)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.c_proj(gelu_new(self.c_fc(x))))


class Block(nn.Module):
    """Pre-LayerNorm transformer block."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd, eps=cfg.layer_norm_epsilon)
        self.attn = Attention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd, eps=cfg.layer_norm_epsilon)
        self.mlp = MLP(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))

    def step(self, x: torch.Tensor, layer: int, cache: KVCache, pos: torch.Tensor, span: int,
             hidden: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        x = x + self.attn.step(self.ln_1(x), layer, cache, pos, span, hidden, rows)
        return x + self.mlp(self.ln_2(x))


# ----------------------------------------------------------------------------------------------
# Floor-plan encoders: (B, 3, S, S) mask + coordinate channels -> (B, 5, n_embd)


class AlexNetRoomEncoder(nn.Module):
    """The reference's encoder: AlexNet's convolutional features (first layer taking 3 channels),
    6x6 average pooling, ``Linear(9216, 64)`` and ``Linear(64, 5 * n_embd)`` with nothing between."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
        )  # fmt: skip
        self.pool = nn.AdaptiveAvgPool2d((6, 6))
        self.fc = nn.Linear(256 * 6 * 6, cfg.room_features)
        self.fc_room = nn.Linear(cfg.room_features, 5 * cfg.n_embd)
        self.n_embd = cfg.n_embd

    def forward(self, masks: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.features(masks)).flatten(1)
        return self.fc_room(self.fc(x)).view(-1, 5, self.n_embd)


class SmallRoomEncoder(nn.Module):
    """Four strided convolutions and the same two linear layers: cheap enough to train on a CPU."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        chans = (3, 16, 32, 64, 64)
        layers: list[nn.Module] = []
        for a, b in zip(chans[:-1], chans[1:], strict=True):
            layers += [nn.Conv2d(a, b, kernel_size=3, stride=2, padding=1), nn.ReLU(inplace=True)]
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d((4, 4))
        self.fc = nn.Linear(64 * 4 * 4, cfg.room_features)
        self.fc_room = nn.Linear(cfg.room_features, 5 * cfg.n_embd)
        self.n_embd = cfg.n_embd

    def forward(self, masks: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.features(masks)).flatten(1)
        return self.fc_room(self.fc(x)).view(-1, 5, self.n_embd)


# ----------------------------------------------------------------------------------------------


class LayoutTransformer(nn.Module):
    """GPT-2 over layout tokens: ``logits = forward(tokens, room_masks=None)``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.n_embd
        self.wte = nn.Embedding(cfg.vocab_size, C)
        self.wpe = nn.Embedding(cfg.n_positions, C)
        self.wie = nn.Embedding(cfg.n_positions, C)  # index in row; stop/pad use id n_positions - 1
        self.drop = nn.Dropout(cfg.dropout)
        self.h = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(C, eps=cfg.layer_norm_epsilon)
        self.lm_head = nn.Linear(C, cfg.vocab_size, bias=False)
        if cfg.tie_embeddings:
            self.lm_head.weight = self.wte.weight
        self.room_encoder: nn.Module | None = None
        if cfg.room_encoder == "alexnet":
            self.room_encoder = AlexNetRoomEncoder(cfg)
        elif cfg.room_encoder == "small":
            self.room_encoder = SmallRoomEncoder(cfg)
        self.apply(self._init)
        for name, p in self.named_parameters():  # GPT-2's scaled init of the residual projections
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * cfg.n_layer))

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, 0.0, 0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def encode_room(self, masks: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, 5, n_embd)."""
        if self.room_encoder is None:
            raise EvalkitError("this model has no floor-plan encoder")
        return self.room_encoder(masks)

    def _embed(self, tokens: torch.Tensor, pos: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return self.wte(tokens) + self.wpe(pos) + self.wie(idx)

    def forward(self, tokens: torch.Tensor, room_masks: torch.Tensor | None = None,
                room: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """tokens (B, T) long, from position 0 -> logits (B, T, vocab).

        ``room_masks`` (B, 3, S, S) or precomputed ``room`` encodings (B, 5, C) for floor-plan models.
        """
        B, T = tokens.shape
        x = self._embed(tokens, tk.position_ids(tokens), tk.index_ids(tokens))  # (B, T, C)
        if self.room_encoder is not None:
            if room is None:
                if room_masks is None:
                    raise EvalkitError("this model is conditioned on floor plans: give room_masks")
                room = self.encode_room(room_masks)
            n = min(5, T - 1)
            if n > 0:
                enc = room[:, :n].to(x.dtype)
                mixed = enc if self.cfg.room_mode == "replace" else x[:, 1 : 1 + n] + enc
                x = torch.cat([x[:, :1], mixed, x[:, 1 + n :]], dim=1)
        x = self.drop(x)
        for block in self.h:
            x = block(x)
        return self.lm_head(self.ln_f(x))

    @torch.no_grad()
    def step(self, tokens: torch.Tensor, pos: torch.Tensor, cache: KVCache,
             room: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """Decode one token per slot: tokens (B,) at positions pos (B,) -> next-token logits (B, vocab).

        Every slot attends to its own cache up to its own position, so slots at different lengths
        (after roll-backs) decode side by side. ``room`` (B, 5, C) for floor-plan models. ``rows``
        (B,): the cache slots the tokens belong to, when only some slots are fed (default: all).
        """
        idx = torch.where(tokens == tk.STOP, torch.full_like(pos, tk.PAD_INDEX_ID), pos % tk.ROW)
        x = self._embed(tokens, pos, idx).unsqueeze(1)  # (B, 1, C)
        if self.room_encoder is not None and room is not None:
            inside = (pos >= 1) & (pos <= 5)
            if inside.any():
                enc = room[torch.arange(len(pos), device=pos.device), (pos - 1).clamp(0, 4)].unsqueeze(1)
                mixed = enc if self.cfg.room_mode == "replace" else x + enc
                x = torch.where(inside.view(-1, 1, 1), mixed, x)
        span = int(pos.max()) + 1
        hidden = (torch.arange(span, device=pos.device).unsqueeze(0) > pos.unsqueeze(1)).view(len(pos), 1, 1, span)
        for i, block in enumerate(self.h):
            x = block.step(x, i, cache, pos, span, hidden, rows)
        return self.lm_head(self.ln_f(x))[:, 0]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


MASK_EXTENT = 3.1  # metres each side of the room centre: ATISS's 6.2 m square (shared/FORMATS.md §2)


def floor_plan_masks(vertices: list[torch.Tensor], size: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The encoder's input for floor plans given in the room-centred frame.

    vertices : per plan (V, 2), counter-clockwise — returns (B, 3, size, size): the floor (1 inside),
    then the row and column coordinates in [0, 1] (the reference's ``posmap``). Row r, column c is
    the point ``(x, y) = (-3.1 + (c + 0.5) * 6.2 / size, -3.1 + (r + 0.5) * 6.2 / size)``: rows
    follow y and columns x, as in the reference's masks (its augmentation rotates them that way).
    """
    from evalkit.geometry import points_in_polygon

    B = len(vertices)
    V = max([len(v) for v in vertices] + [3])
    verts = torch.stack([torch.cat([v, v[-1:].expand(V - len(v), 2)]) for v in vertices]).to(torch.float64)
    step = 2 * MASK_EXTENT / size
    coords = -MASK_EXTENT + (torch.arange(size, dtype=torch.float64) + 0.5) * step
    yy, xx = torch.meshgrid(coords, coords, indexing="ij")
    pts = torch.stack([xx, yy], dim=-1).reshape(1, -1, 2).expand(B, -1, -1)
    inside = points_in_polygon(pts, verts).reshape(B, 1, size, size).to(dtype)
    lin = torch.linspace(0.0, 1.0, size, dtype=dtype)
    posmap = torch.stack([lin.view(size, 1).expand(size, size), lin.view(1, size).expand(size, size)])
    return torch.cat([inside, posmap.unsqueeze(0).expand(B, -1, -1, -1)], dim=1)
