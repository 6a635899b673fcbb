"""The same seed gives the same layouts as the decoder gave before prefix sharing: the hashes of a
small run's layout files are pinned (taken with the decoder that decoded every token of every
variation), for the checked and unchecked sampler, arg-max and nucleus attributes, floor-plan and
token-conditioned models, few and many slots.

The model is built here from a fixed seed (not a shipped demo checkpoint, which is retrained now
and then): a random tiny model whose stop, bed and wardrobe logits are raised, so variations
repeat one another's category paths, objects collide, are re-drawn and layouts restart."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch

from evalkit.datasets import synthetic
from evalkit.generator import checkpoint as ck
from evalkit.generator import tokens as tk
from evalkit.generator.model import LayoutTransformer, preset
from evalkit.generator.sampler import LayoutEnhancerSampler, sample_to_folder
from evalkit.layout import CATEGORY_ID


def _checkpoint(path, floor_plan: bool):
    torch.manual_seed(11)
    extra = {"room_encoder": "small", "mask_size": 32, "room_mode": "add"} if floor_plan else {}
    m = LayoutTransformer(preset("tiny", dropout=0.0, tie_embeddings=False, **extra)).eval()
    with torch.no_grad():
        m.ln_f.bias.fill_(0.3)
        for token, logit in ((tk.STOP, 1.0), (CATEGORY_ID["bed"], 2.5), (CATEGORY_ID["wardrobe_cabinet"], 2.0),
                             (CATEGORY_ID["side_table"], 2.0)):  # fmt: skip
            m.lm_head.weight[token] = logit / (0.3 * m.cfg.n_embd)
    bounds = tk.Bounds.from_layouts(synthetic.generate("bedroom", 50, split="train", seed=0))
    return ck.save(path, m, bounds, {"variant": "full"})


def _digest(folder) -> str:
    """sha256 over the folder's layout files, each line re-serialised without its timing and
    checkpoint path (the only fields that differ from run to run)."""
    h = hashlib.sha256()
    for f in sorted(folder.glob("*.jsonl")):
        h.update(f.name.encode())
        for line in f.read_text().splitlines():
            rec = json.loads(line)
            rec["meta"].pop("time_s")
            rec["meta"].pop("checkpoint")
            h.update(json.dumps(rec, sort_keys=True).encode())
    return h.hexdigest()


PINNED = {
    ("tokens", True, "argmax", 8): "754ecf00acaf923fd436afeaf49a0fc5ab942276204ba178b2d8a027e38190d9",
    ("tokens", True, "argmax", 64): "e36a26bf81d9c27413a746e58439312c162c97be244828f6b25edc5f59704b39",
    ("tokens", False, "argmax", 16): "33a5f3de49ae3528a0fed2396de8ccc7fcb947fda53396d0347270f69ec198e8",
    ("tokens", True, "nucleus", 16): "ab403467713295ce710a318f5b5710922c54c875e17291831dc6266bb5562417",
    ("floor_plan", True, "argmax", 64): "8e6173f7f0dcd13675ffec171fa4f309e935366bce6a7b770ba5e45fac8efe04",
}


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("pinned")
    return {"tokens": _checkpoint(d / "tokens.pt", False), "floor_plan": _checkpoint(d / "plan.pt", True)}


@pytest.mark.parametrize("kind,check,attributes,slots", list(PINNED))
def test_the_same_seed_gives_the_pinned_layout_files(ckpts, tmp_path, kind, check, attributes, slots):
    conditions = [lay.condition() for lay in synthetic.generate("bedroom", 5, split="val", seed=3)]
    s = LayoutEnhancerSampler(str(ckpts[kind]), intersection_check=check, attributes=attributes, max_attempts=4,
                              max_restarts=2, batch_size=slots)  # fmt: skip
    sample_to_folder(s, conditions, 8, seed=21, out=tmp_path)
    assert _digest(tmp_path) == PINNED[(kind, check, attributes, slots)]
