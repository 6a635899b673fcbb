"""Checkpoints: the native format round trip, and import of the reference implementation's
checkpoints. The reference-format files are built here by hand in the shape FORMATS.md §1
describes (Hugging Face GPT-2 key names, Conv1D weights stored [in, out], the attention-mask
buffers real files carry, a tied lm_head, the min/max pickles, the AlexNet room encoder's state
dict); the imported model's logits are compared with an independent forward pass written below
from GPT-2's equations directly on the raw state dict."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from evalkit.errors import EvalkitError
from evalkit.generator import checkpoint as ck
from evalkit.generator import tokens as tk
from evalkit.generator.model import LayoutTransformer, floor_plan_masks, preset

N_EMBD, N_LAYER, N_HEAD = 32, 2, 4


def _gpt2_state(gen: torch.Generator) -> dict[str, torch.Tensor]:
    C, T = N_EMBD, tk.SEQ_LEN
    r = lambda *s: torch.randn(*s, generator=gen) * 0.2  # noqa: E731
    sd = {
        "transformer.wte.weight": r(257, C),
        "transformer.wpe.weight": r(T, C),
        "transformer.wie.weight": r(T, C),
        "transformer.ln_f.weight": 1 + r(C),
        "transformer.ln_f.bias": r(C),
    }
    for i in range(N_LAYER):
        p = f"transformer.h.{i}."
        sd.update(
            {
                p + "ln_1.weight": 1 + r(C),
                p + "ln_1.bias": r(C),
                p + "ln_2.weight": 1 + r(C),
                p + "ln_2.bias": r(C),
                p + "attn.c_attn.weight": r(C, 3 * C),
                p + "attn.c_attn.bias": r(3 * C),  # Conv1D: [in, out]
                p + "attn.c_proj.weight": r(C, C),
                p + "attn.c_proj.bias": r(C),
                p + "mlp.c_fc.weight": r(C, 4 * C),
                p + "mlp.c_fc.bias": r(4 * C),
                p + "mlp.c_proj.weight": r(4 * C, C),
                p + "mlp.c_proj.bias": r(C),
                # the causal-mask buffers older transformers versions save with the weights
                p + "attn.bias": torch.tril(torch.ones(T, T, dtype=torch.uint8)).view(1, 1, T, T),
                p + "attn.masked_bias": torch.tensor(-1e4),
            }
        )
    sd["lm_head.weight"] = sd["transformer.wte.weight"].clone()  # tied, saved twice
    return sd


def _encoder_state(gen: torch.Generator) -> dict[str, torch.Tensor]:
    r = lambda *s: torch.randn(*s, generator=gen)  # noqa: E731
    convs = {0: (64, 3, 11), 3: (192, 64, 5), 6: (384, 192, 3), 8: (256, 384, 3), 10: (256, 256, 3)}
    sd = {}
    for i, (o, c, k) in convs.items():
        sd[f"extractor._feature_extractor.features.{i}.weight"] = r(o, c, k, k) * math.sqrt(2 / (c * k * k))
        sd[f"extractor._feature_extractor.features.{i}.bias"] = r(o) * 0.01
    sd["extractor._feature_extractor.classifier.1.weight"] = r(8, 8)  # AlexNet's unused head (shrunk here)
    sd["extractor._fc.weight"], sd["extractor._fc.bias"] = r(64, 9216) * 0.01, r(64) * 0.1
    sd["fc_room.weight"], sd["fc_room.bias"] = r(5 * N_EMBD, 64) * 0.1, r(5 * N_EMBD) * 0.1
    return sd


def _write_reference(tmp_path, with_encoder: bool = False, weights: str = "bin", pickles: str = "parent"):
    """``weights``: ``bin`` (torch.save, every key) or ``safetensors`` (as save_pretrained writes it:
    no tied lm_head, no mask buffers); ``pickles``: ``parent``, ``beside``, ``reference``
    (``<root>/data/input/<set>_data/`` for a checkpoint in ``<root>/models/model_x/model_tmp9/``) or ``none``."""
    gen = torch.Generator().manual_seed(0)
    d = tmp_path / "model_tmp9" if pickles != "reference" else tmp_path / "models" / "model_bed_full" / "model_tmp9"
    d.mkdir(parents=True)
    sd = _gpt2_state(gen)
    config = {
        "activation_function": "gelu_new",
        "architectures": ["GPT2LMHeadModelCustom"],
        "attn_pdrop": 0.1,
        "bos_token_id": 50256,
        "embd_pdrop": 0.1,
        "eos_token_id": 50256,
        "initializer_range": 0.02,
        "layer_norm_epsilon": 1e-05,
        "model_type": "gpt2",
        "n_ctx": 127,
        "n_embd": N_EMBD,
        "n_head": N_HEAD,
        "n_inner": None,
        "n_layer": N_LAYER,
        "n_positions": 127,
        "resid_pdrop": 0.1,
        "scale_attn_weights": True,
        "summary_activation": None,
        "summary_first_dropout": 0.1,
        "summary_proj_to_labels": True,
        "summary_type": "cls_index",
        "summary_use_proj": True,
        "transformers_version": "4.9.2",
        "use_cache": True,
        "vocab_size": 257,
    }
    (d / "config.json").write_text(json.dumps(config, indent=2))
    if weights == "bin":
        torch.save(sd, d / "pytorch_model.bin")
    else:
        keep = {k: v.contiguous() for k, v in sd.items()
                if k != "lm_head.weight" and not k.endswith((".attn.bias", ".attn.masked_bias"))}  # fmt: skip
        save_file(keep, d / "model.safetensors", metadata={"format": "pt"})
    lo = torch.tensor([0.0, -3.1, -2.9, 0.1, 0.05, tk.THETA_MIN])
    hi = torch.tensor([30.0, 3.1, 2.9, 6.2, 5.8, math.pi])
    where = {"parent": tmp_path, "beside": d, "reference": tmp_path / "data" / "input" / "3dfront_bedrooms_data"}
    if pickles in where:
        where[pickles].mkdir(parents=True, exist_ok=True)
        for name, row in (("min", lo), ("max", hi)):
            with open(where[pickles] / f"3dfront_bedrooms_{name}values.pkl", "wb") as fh:
                pickle.dump({i: torch.cat([torch.tensor([float(i)]), row[1:]]) for i in range(31)}, fh)
    enc = None
    if with_encoder:
        enc = _encoder_state(gen)
        torch.save(enc, d / "room_encoder.pt")
    return d, sd, enc


# ----------------------------------------------------------------------------------------------
# An independent forward pass: GPT-2's equations on the raw Hugging Face state dict.


def _gelu_new(x):
    return 0.5 * x * (1 + torch.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def _ln(x, sd, p):
    return F.layer_norm(x, x.shape[-1:], sd[p + ".weight"], sd[p + ".bias"], 1e-5)


def reference_logits(sd, ids, room=None, mode="replace_all_after"):
    B, T = ids.shape
    pos = torch.arange(T).expand(B, T)
    idx = torch.where(ids == 256, torch.full_like(ids, 126), pos % 6)
    h = sd["transformer.wte.weight"][ids] + sd["transformer.wpe.weight"][pos] + sd["transformer.wie.weight"][idx]
    if room is not None:  # the summed embeddings of positions 1-5 are replaced by, or have added, the room encoding
        h = h.clone()
        h[:, 1:6] = room if mode == "replace_all_after" else h[:, 1:6] + room
    hd = N_EMBD // N_HEAD
    causal = torch.tril(torch.ones(T, T, dtype=torch.bool))
    for i in range(N_LAYER):
        p = f"transformer.h.{i}."
        a = _ln(h, sd, p + "ln_1")
        qkv = a @ sd[p + "attn.c_attn.weight"] + sd[p + "attn.c_attn.bias"]  # Conv1D: x W + b
        q, k, v = (t.view(B, T, N_HEAD, hd).transpose(1, 2) for t in qkv.split(N_EMBD, dim=2))
        w = (q @ k.transpose(-1, -2)) / math.sqrt(hd)
        w = torch.where(causal, w, torch.finfo(w.dtype).min).softmax(-1)
        y = (w @ v).transpose(1, 2).reshape(B, T, N_EMBD)
        h = h + y @ sd[p + "attn.c_proj.weight"] + sd[p + "attn.c_proj.bias"]
        m = _ln(h, sd, p + "ln_2")
        m = _gelu_new(m @ sd[p + "mlp.c_fc.weight"] + sd[p + "mlp.c_fc.bias"])
        h = h + m @ sd[p + "mlp.c_proj.weight"] + sd[p + "mlp.c_proj.bias"]
    return _ln(h, sd, "transformer.ln_f") @ sd["lm_head.weight"].T


def reference_room(enc, x):
    def f(i):
        p = f"extractor._feature_extractor.features.{i}."
        return enc[p + "weight"], enc[p + "bias"]

    x = F.max_pool2d(F.relu(F.conv2d(x, *f(0), stride=4, padding=2)), 3, 2)
    x = F.max_pool2d(F.relu(F.conv2d(x, *f(3), padding=2)), 3, 2)
    x = F.relu(F.conv2d(x, *f(6), padding=1))
    x = F.relu(F.conv2d(x, *f(8), padding=1))
    x = F.max_pool2d(F.relu(F.conv2d(x, *f(10), padding=1)), 3, 2)
    x = F.adaptive_avg_pool2d(x, (6, 6)).flatten(1)
    x = F.linear(x, enc["extractor._fc.weight"], enc["extractor._fc.bias"])
    return F.linear(x, enc["fc_room.weight"], enc["fc_room.bias"]).view(-1, 5, N_EMBD)


def _ids(B=3, T=61):
    g = torch.Generator().manual_seed(5)
    ids = torch.randint(0, 256, (B, T), generator=g)
    ids[:, ::6] = torch.randint(3, 31, ids[:, ::6].shape, generator=g)
    ids[:, 0] = 0
    ids[0, 43:] = 256  # a stopped, padded sequence
    return ids


def test_reference_checkpoint_import_gives_identical_logits(tmp_path):
    d, sd, _ = _write_reference(tmp_path)
    ckpt = ck.load(d)
    assert ckpt.room_conditioning == "tokens" and ckpt.model.cfg.tie_embeddings
    assert (ckpt.model.cfg.n_layer, ckpt.model.cfg.n_head, ckpt.model.cfg.n_embd) == (N_LAYER, N_HEAD, N_EMBD)
    ids = _ids()
    with torch.no_grad():
        ours, ref = ckpt.model(ids), reference_logits(sd, ids)
    assert torch.allclose(ours, ref, atol=1e-5)
    assert ckpt.bounds.lo == pytest.approx((-3.1, -2.9, 0.1, 0.05)) and ckpt.bounds.hi[2] == pytest.approx(6.2)


@pytest.mark.parametrize("mode", [None, "replace_all_after", "add_all_after"])
def test_reference_floor_plan_checkpoint_imports_its_room_encoder(tmp_path, mode):
    d, sd, enc = _write_reference(tmp_path, with_encoder=True)
    ckpt = ck.load(d, room_mode=mode)
    mode = mode or "replace_all_after"  # the reference's default
    assert ckpt.room_conditioning == "floor_plan" and ckpt.model.cfg.room_mode == mode.split("_")[0]
    assert ckpt.training["room_mode"] == mode
    square = torch.tensor([[-2.0, -1.5], [2.0, -1.5], [2.0, 1.5], [-2.0, 1.5]], dtype=torch.float64)
    ell = torch.tensor(
        [[-2.0, -2.0], [2.0, -2.0], [2.0, 0.0], [0.0, 0.0], [0.0, 2.0], [-2.0, 2.0]], dtype=torch.float64
    )
    masks = floor_plan_masks([square, ell, square], 256)
    ids = _ids()
    with torch.no_grad():
        ours = ckpt.model(ids, room_masks=masks)
        room = reference_room(enc, masks)
        ref = reference_logits(sd, ids, room, mode)
        other = reference_logits(sd, ids, room, "add_all_after" if mode == "replace_all_after" else "replace_all_after")
    assert torch.allclose(ours, ref, atol=1e-4)
    assert (ours - other).abs().max() > 0.1  # the two modes give different models: the check can fail


def test_model_safetensors_and_pytorch_model_bin_give_identical_logits(tmp_path):
    d_bin, sd, _ = _write_reference(tmp_path / "a", weights="bin")
    d_st, _, _ = _write_reference(tmp_path / "b", weights="safetensors")
    a, b = ck.load(d_bin), ck.load(d_st)
    assert (a.training["weights"], b.training["weights"]) == ("pytorch_model.bin", "model.safetensors")
    assert b.model.cfg.tie_embeddings  # save_pretrained leaves the tied lm_head out
    ids = _ids()
    with torch.no_grad():
        la, lb = a.model(ids), b.model(ids)
        assert torch.equal(la, lb) and torch.allclose(lb, reference_logits(sd, ids), atol=1e-5)
        # float64, against the independent forward pass in float64
        sd64 = {k: v.double() if v.is_floating_point() else v for k, v in sd.items()}
        assert (b.model.double()(ids) - reference_logits(sd64, ids)).abs().max() < 1e-11


@pytest.mark.parametrize("pickles", ["parent", "beside", "reference"])
def test_value_ranges_are_found_beside_the_checkpoint_or_where_the_reference_keeps_them(tmp_path, pickles):
    d, _, _ = _write_reference(tmp_path, weights="safetensors", pickles=pickles)
    ckpt = ck.load(d)
    found = Path(ckpt.training["min_values"])
    assert found.name == "3dfront_bedrooms_minvalues.pkl" and Path(ckpt.training["max_values"]).name == (
        "3dfront_bedrooms_maxvalues.pkl")  # fmt: skip
    expected = {"parent": tmp_path, "beside": d, "reference": tmp_path / "data" / "input" / "3dfront_bedrooms_data"}
    assert found.parent == expected[pickles].resolve()
    assert ckpt.bounds.lo == pytest.approx((-3.1, -2.9, 0.1, 0.05)) and ckpt.bounds.hi == pytest.approx(
        (3.1, 2.9, 6.2, 5.8))  # fmt: skip


def test_value_ranges_given_explicitly_win_and_missing_or_ambiguous_ones_are_one_line_errors(tmp_path):
    d, _, _ = _write_reference(tmp_path, weights="safetensors", pickles="none")
    with pytest.raises(EvalkitError, match="no \\*_minvalues.pkl / \\*_maxvalues.pkl pair") as err:
        ck.load(d)
    msg = str(err.value)
    assert "\n" not in msg and "--min-values PATH --max-values PATH" in msg and "data/input/<set>_data" in msg
    other = tmp_path / "elsewhere"
    other.mkdir()
    for name, row in (("min", [0, -1.0, -1.0, 0.1, 0.1, 0]), ("max", [0, 1.0, 1.0, 2.0, 2.0, 3])):
        with open(other / f"x_{name}values.pkl", "wb") as fh:
            pickle.dump({0: torch.tensor(row)}, fh)
    ckpt = ck.load(d, min_values=other / "x_minvalues.pkl", max_values=other / "x_maxvalues.pkl")
    assert ckpt.bounds.lo == pytest.approx((-1.0, -1.0, 0.1, 0.1))
    with pytest.raises(EvalkitError, match="give both min and max values"):
        ck.load(d, min_values=other / "x_minvalues.pkl")
    # two data sets in the reference's place: the checkpoint does not say which
    root = tmp_path / "checkout"
    d2, _, _ = _write_reference(root, weights="safetensors", pickles="reference")
    sets = root / "data" / "input"
    (sets / "3dfront_livingrooms_data").mkdir()
    for kind in ("min", "max"):
        (sets / "3dfront_livingrooms_data" / f"3dfront_livingrooms_{kind}values.pkl").write_bytes(
            (sets / "3dfront_bedrooms_data" / f"3dfront_bedrooms_{kind}values.pkl").read_bytes())  # fmt: skip
    with pytest.raises(EvalkitError, match="2 min/max pickle pairs .*choose one with --min-values") as err:
        ck.load(d2)
    assert "\n" not in str(err.value)


def test_room_mode_and_value_ranges_are_checked_against_a_native_checkpoint(tmp_path):
    torch.manual_seed(0)
    m = LayoutTransformer(preset("tiny", room_encoder="small", mask_size=32, room_mode="add")).eval()
    path = ck.save(tmp_path / "m.pt", m, tk.Bounds((-3.0, -3.0, 0.1, 0.1), (3.0, 3.0, 6.0, 6.0)))
    assert ck.load(path, room_mode="add_all_after").config.room_mode == "add"
    with pytest.raises(EvalkitError, match="trained with add_all_after, not replace_all_after"):
        ck.load(path, room_mode="replace_all_after")
    with pytest.raises(EvalkitError, match="holds its own quantisation bounds"):
        ck.load(path, min_values="a.pkl", max_values="b.pkl")
    with pytest.raises(EvalkitError, match="room_mode must be one of replace_all_after, add_all_after"):
        ck.load(path, room_mode="replace_angle_after")


def test_an_untied_lm_head_is_kept(tmp_path):
    d, sd, _ = _write_reference(tmp_path)
    sd["lm_head.weight"] = sd["lm_head.weight"] + 0.1
    torch.save(sd, d / "pytorch_model.bin")
    ckpt = ck.load(d)
    assert not ckpt.model.cfg.tie_embeddings
    ids = _ids()
    with torch.no_grad():
        assert torch.allclose(ckpt.model(ids), reference_logits(sd, ids), atol=1e-5)


@pytest.mark.parametrize(
    "breakage,message",
    [
        ("vocab", "vocab_size: expected 257"),
        ("missing", "missing weight 'transformer.h.1.mlp.c_fc.weight'"),
        ("shape", "weights do not fit config.json"),
        ("no_pickle", "no \\*_minvalues.pkl"),
        ("no_config", "config.json: no such file"),
        ("no_weights", "no model.safetensors or pytorch_model.bin"),
        ("bad_safetensors", "model.safetensors: not a readable safetensors file"),
        ("sharded", "sharded weights are not supported"),
        ("scaled_attn", "scale_attn_by_inverse_layer_idx: only GPT-2's default"),
    ],
)
def test_broken_reference_checkpoints_are_one_line_errors(tmp_path, breakage, message):
    d, sd, _ = _write_reference(tmp_path)
    if breakage == "vocab":
        conf = json.loads((d / "config.json").read_text())
        conf["vocab_size"] = 50257
        (d / "config.json").write_text(json.dumps(conf))
    elif breakage in ("missing", "shape"):
        if breakage == "missing":
            del sd["transformer.h.1.mlp.c_fc.weight"]
        else:
            sd["transformer.wpe.weight"] = sd["transformer.wpe.weight"][:100]
        torch.save(sd, d / "pytorch_model.bin")
    elif breakage == "no_pickle":
        for p in tmp_path.glob("*.pkl"):
            p.unlink()
    elif breakage in ("no_weights", "bad_safetensors", "sharded"):
        (d / "pytorch_model.bin").unlink()
        if breakage == "bad_safetensors":
            (d / "model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not a header}")
        elif breakage == "sharded":
            (d / "model.safetensors.index.json").write_text('{"weight_map": {}}')
    elif breakage == "scaled_attn":
        conf = json.loads((d / "config.json").read_text())
        conf["scale_attn_by_inverse_layer_idx"] = True
        (d / "config.json").write_text(json.dumps(conf))
    else:
        (d / "config.json").unlink()
    with pytest.raises(EvalkitError, match=message) as err:
        ck.load(d)
    assert "\n" not in str(err.value)


def test_native_checkpoints_round_trip(tmp_path):
    torch.manual_seed(0)
    m = LayoutTransformer(preset("tiny", room_encoder="small", mask_size=32)).eval()
    bounds = tk.Bounds((-3.0, -3.0, 0.1, 0.1), (3.0, 3.0, 6.0, 6.0))
    path = ck.save(tmp_path / "m.pt", m, bounds, {"variant": "full", "val_ce": 1.5})
    back = ck.load(path)
    assert back.bounds == bounds and back.variant == "full" and back.room_conditioning == "floor_plan"
    ids = _ids()
    masks = floor_plan_masks([torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])] * 3, 32)
    with torch.no_grad():
        assert torch.equal(back.model(ids, room_masks=masks), m(ids, room_masks=masks))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(EvalkitError, match="junk.pt: not a readable evalkit checkpoint"):
        ck.load(tmp_path / "junk.pt")
    with pytest.raises(EvalkitError, match="unknown demo model"):
        ck.load("demo-nonsense")
