"""The same seed gives the same layouts as the decoder gave before prefix sharing: the hashes of a
small run's layout files are pinned (taken with the decoder that decoded every token of every
variation, except where noted at PINNED), for the checked and unchecked sampler, arg-max and
nucleus attributes, floor-plan and token-conditioned models, few and many slots.

The models do not depend on the shipped demo checkpoints (which are retrained now and then): a
tiny model trained for a few minutes on synthetic bedrooms, kept as a fixture
(tests/fixtures/tiny-bedroom.pt), and a random tiny floor-plan model built here from a fixed seed
whose stop, bed and wardrobe logits are raised, so variations repeat one another's category paths,
objects collide, are re-drawn and layouts restart."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch

from evalkit.datasets import synthetic
from evalkit.generator import checkpoint as ck
from evalkit.generator import tokens as tk
from evalkit.generator.model import LayoutTransformer, preset
from evalkit.generator.sampler import LayoutEnhancerSampler, sample_to_folder
from evalkit.layout import CATEGORY_ID

FIXTURE = Path(__file__).parent.parent / "fixtures" / "tiny-bedroom.pt"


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
    checkpoint path (the only fields that differ from run to run) and without the replacement rule
    (``meta.resample``, recorded since these files were pinned; the test names the rule)."""
    h = hashlib.sha256()
    for f in sorted(folder.glob("*.jsonl")):
        h.update(f.name.encode())
        for line in f.read_text().splitlines():
            rec = json.loads(line)
            rec["meta"].pop("time_s", None)  # no longer written: timings go to the log
            rec["meta"].pop("checkpoint")
            assert rec["meta"].pop("resample", "category") == "category"
            h.update(json.dumps(rec, sort_keys=True).encode())
    return h.hexdigest()


pytestmark = pytest.mark.slow

PINNED = {
    ("trained", True, "argmax", 8): "bf7bcbce8c8a94d558a0db5222d55d2521906caeb78a2ace06fcaac1774bce29",
    ("trained", True, "argmax", 64): "bf7bcbce8c8a94d558a0db5222d55d2521906caeb78a2ace06fcaac1774bce29",
    ("trained", False, "argmax", 16): "31027bb9ca2e0ed3f10fded555661ee9c6d26ea12e5bbc6a04216117d3e3613d",
    ("trained", True, "nucleus", 16): "998b82f4e184fae8407d730ebd8e240957ac1ba709f09121cad5f5c946e4f617",
    # the decoder before prefix sharing gave another file here (e36a26bf...): with spare slots, a next
    # attempt started ahead whose first draw was the stop token could decode on past it, so four layouts
    # had wrong rejection counts and two a wrong gave_up. The naive decoder of test_decode.py and the same
    # run in 8 slots both give this one.
    ("tokens", True, "argmax", 64): "754ecf00acaf923fd436afeaf49a0fc5ab942276204ba178b2d8a027e38190d9",
    # before, a floor-plan model's layouts depended on the slot count (8 slots 01a34685..., 64 slots
    # 8e6173f7...): the floor-plan encoder ran over whichever jobs started together, and a convolution
    # rounds differently in different batches. Each plan is now encoded on its own, as the naive
    # decoder does, and every slot count gives this file.
    ("floor_plan", True, "argmax", 8): "d73a3c07505aad297a2e794b9d2cccd3dae6e489d36c8cdd80f64bb673a299d1",
    ("floor_plan", True, "argmax", 64): "d73a3c07505aad297a2e794b9d2cccd3dae6e489d36c8cdd80f64bb673a299d1",
}


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("pinned")
    return {"trained": FIXTURE, "tokens": _checkpoint(d / "tokens.pt", False),
            "floor_plan": _checkpoint(d / "plan.pt", True)}


@pytest.mark.parametrize("kind,check,attributes,slots", list(PINNED))
def test_the_same_seed_gives_the_pinned_layout_files(ckpts, tmp_path, kind, check, attributes, slots):
    conditions = [lay.condition() for lay in synthetic.generate("bedroom", 5, split="val", seed=3)]
    # restart="repeat", resample="category": the rules these files were made with (a restart that avoids
    # the dead end before it, and a replacement that draws its attributes, change the layouts they
    # touch, by design; tests/generator/test_decode.py checks them against the naive decoder)
    s = LayoutEnhancerSampler(str(ckpts[kind]), intersection_check=check, attributes=attributes, max_attempts=4,
                              max_restarts=2, batch_size=slots, restart="repeat", resample="category")  # fmt: skip
    sample_to_folder(s, conditions, 8, seed=21, out=tmp_path)
    assert _digest(tmp_path) == PINNED[(kind, check, attributes, slots)]
