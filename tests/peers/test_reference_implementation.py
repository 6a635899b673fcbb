"""evalkit's import of reference-implementation checkpoints against the authors' own code.

``tests/fixtures/reference/`` was made by ``tests/peers/reference_checkpoint.py`` with the authors'
``GPT2LMHeadModelCustom`` (kleimerTU/HumanCentricLayouts, ``src/modeling_gpt2_custom.py``) at a small
size: ``models/model_tiny/model_tmp0/`` by ``save_pretrained`` under transformers 5.27.1
(``model.safetensors``), ``models/model_tiny_bin/model_tmp0/`` the same weights loaded and saved
again as ``pytorch_model.bin`` under 4.47.1, the min/max pickles where its preprocessing writes them
(``data/input/tiny_data/``), and ``reference_logits.pt`` the authors' forward pass (4.47.1: the last
release it runs under unchanged) on fixed ids: plain, and with a room encoding under
``replace_all_after`` and ``add_all_after``; float32, and float64 for the first 48 positions.
See ``tests/fixtures/reference/README.md`` for the commands.

The last two tests rerun the whole chain at the published model's size when the authors' code and a
Python with transformers are at hand (``EVALKIT_REFERENCE_CHECKOUT``, ``EVALKIT_REFERENCE_PYTHON``,
optionally ``EVALKIT_REFERENCE_SAVE_PYTHON`` for a newer transformers to save with, and
``EVALKIT_REFERENCE_VISION_PYTHON``, one with torchvision, for the authors' ``RoomEncoder``).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from evalkit.cli import main
from evalkit.datasets import synthetic
from evalkit.errors import EvalkitError
from evalkit.generator import checkpoint as ck
from evalkit.generator.model import LayoutTransformer, floor_plan_masks
from evalkit.layout import read_layouts, write_layouts

FIXTURE = Path(__file__).parents[1] / "fixtures" / "reference"
SAFETENSORS = FIXTURE / "models" / "model_tiny" / "model_tmp0"
BIN = FIXTURE / "models" / "model_tiny_bin" / "model_tmp0"
SCRIPT = Path(__file__).with_name("reference_checkpoint.py")


@pytest.fixture(scope="module")
def ref():
    return torch.load(FIXTURE / "reference_logits.pt", weights_only=True)


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


@pytest.mark.parametrize("path,weights", [(SAFETENSORS, "model.safetensors"), (BIN, "pytorch_model.bin")])
def test_a_save_pretrained_checkpoint_imports_with_the_authors_logits(ref, path, weights):
    ckpt = ck.load(path)
    assert ckpt.training["weights"] == weights and ckpt.config.tie_embeddings
    assert Path(ckpt.training["min_values"]) == (FIXTURE / "data/input/tiny_data/tiny_minvalues.pkl").resolve()
    ids = ref["ids"]
    with torch.no_grad():
        assert _max_diff(ckpt.model(ids), ref["logits"]["tokens"]) < 1e-5
        n = ref["logits64"]["tokens"].shape[1]
        assert _max_diff(ckpt.model.double()(ids)[:, :n], ref["logits64"]["tokens"]) < 1e-12


def test_both_weight_files_give_identical_logits(ref):
    a, b = ck.load(SAFETENSORS), ck.load(BIN)
    with torch.no_grad():
        assert torch.equal(a.model(ref["ids"]), b.model(ref["ids"]))


def _with_room_encoder(src: Path, dst: Path) -> Path:
    """The fixture checkpoint plus a ``room_encoder.pt`` in the reference's key names (random: the
    encodings are given directly below, so only its presence and shape matter)."""
    shutil.copytree(src, dst)
    cfg = dataclasses.replace(ck.load(src).config, room_encoder="alexnet")
    enc = LayoutTransformer(cfg).room_encoder.state_dict()
    names = {"features.": "extractor._feature_extractor.features.", "fc.": "extractor._fc.", "fc_room.": "fc_room."}
    out = {next(v + k[len(p) :] for p, v in names.items() if k.startswith(p)): t for k, t in enc.items()}
    torch.save(out, dst / "room_encoder.pt")
    return dst


@pytest.mark.parametrize("mode", ["replace_all_after", "add_all_after"])
def test_both_room_modes_match_the_authors_forward_pass(ref, tmp_path, mode):
    d = _with_room_encoder(SAFETENSORS, tmp_path / "models" / "model_tiny" / "model_tmp0")
    ckpt = ck.load(d, min_values=FIXTURE / "data/input/tiny_data/tiny_minvalues.pkl",
                   max_values=FIXTURE / "data/input/tiny_data/tiny_maxvalues.pkl", room_mode=mode)  # fmt: skip
    assert ckpt.room_conditioning == "floor_plan"
    want = ref["logits"][mode]
    with torch.no_grad():
        ours = ckpt.model(ref["ids"], room=ref["room"])[:, : want.shape[1]]
    assert _max_diff(ours, want) < 1e-5
    other = "add_all_after" if mode == "replace_all_after" else "replace_all_after"
    assert _max_diff(want, ref["logits"][other]) > 0.1  # the modes differ: a wrong one would fail


def test_evalkit_sample_samples_from_the_authors_checkpoint(tmp_path, capsys):
    val = tmp_path / "val.jsonl"
    rooms = synthetic.generate("bedroom", 2, split="val", seed=3)
    write_layouts(val, rooms)
    args = ["sample", "--checkpoint", str(SAFETENSORS), "--conditions", str(val), "--n", "2", "--seed", "1",
            "--max-attempts", "2"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    lays = [lay for p in sorted((tmp_path / "a").glob("*.jsonl")) for lay in read_layouts(p)]
    assert len(lays) == 4
    for lay in lays:
        cond = next(r.condition() for r in rooms if r.condition().id == lay.meta["floor_plan_id"])
        assert set(cond.fixed) <= set(lay.objects) and lay.floor_plan == cond.floor_plan
        assert lay.meta["min_values"].endswith("tiny_minvalues.pkl")
    # the checkpoint alone, its pickles named on the command line
    alone = tmp_path / "ckpt"
    shutil.copytree(SAFETENSORS, alone)
    with pytest.raises(EvalkitError, match="no \\*_minvalues.pkl"):
        ck.load(alone)
    pk = FIXTURE / "data" / "input" / "tiny_data"
    assert main([*args, "--checkpoint", str(alone), "--out", str(tmp_path / "b"), "--min-values",
                 str(pk / "tiny_minvalues.pkl"), "--max-values", str(pk / "tiny_maxvalues.pkl")]) == 0  # fmt: skip
    again = [lay for p in sorted((tmp_path / "b").glob("*.jsonl")) for lay in read_layouts(p)]
    assert [x.objects for x in again] == [x.objects for x in lays]
    capsys.readouterr()
    assert main([*args, "--checkpoint", str(alone), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--min-values PATH --max-values PATH" in err and "\n" not in err and not (tmp_path / "c").exists()


# ---------------------------------------------------------------------------------------------- live

CHECKOUT = os.environ.get("EVALKIT_REFERENCE_CHECKOUT")
PYTHON = os.environ.get("EVALKIT_REFERENCE_PYTHON")
SAVE_PYTHON = os.environ.get("EVALKIT_REFERENCE_SAVE_PYTHON") or PYTHON
VISION_PYTHON = os.environ.get("EVALKIT_REFERENCE_VISION_PYTHON")  # one whose torchvision imports too


def _run(python: str, *args: str) -> None:
    done = subprocess.run([python, str(SCRIPT), *args, "--reference", CHECKOUT], capture_output=True, text=True)
    if done.returncode:
        raise AssertionError(f"{' '.join(args[:1])} failed:\n{done.stderr[-3000:]}")
    print(done.stdout.strip(), file=sys.stderr)


@pytest.mark.slow
@pytest.mark.skipif(not (CHECKOUT and PYTHON), reason="the authors' code is not here: set EVALKIT_REFERENCE_CHECKOUT "
                    "(a checkout of kleimerTU/HumanCentricLayouts) and EVALKIT_REFERENCE_PYTHON (a Python with torch "
                    "and transformers <= 4.47, which runs its forward pass)")  # fmt: skip
def test_the_published_size_saved_by_the_authors_code_imports_and_samples(tmp_path):
    """At the paper's size (12 layers x 256, 8 heads), pickles beside the checkpoint, as saved by the
    authors' save_pretrained (under EVALKIT_REFERENCE_SAVE_PYTHON's transformers when given)."""
    root = tmp_path / "checkout"
    _run(SAVE_PYTHON, "save", "--out", str(root), "--name", "bed_full", "--set", "3dfront_bedrooms",
         "--n-layer", "12", "--n-embd", "256", "--n-head", "8", "--scale", "0.05", "--pickles", "beside")  # fmt: skip
    d = root / "models" / "model_bed_full" / "model_tmp0"
    _run(PYTHON, "logits", "--checkpoint", str(d), "--out", str(tmp_path / "logits.pt"))
    _run(PYTHON, "convert", "--checkpoint", str(d), "--out", str(tmp_path / "bin" / "model_tmp0"), "--format", "bin")
    for name in ("3dfront_bedrooms_minvalues.pkl", "3dfront_bedrooms_maxvalues.pkl"):
        shutil.copy(d / name, tmp_path / "bin" / "model_tmp0" / name)
    ref = torch.load(tmp_path / "logits.pt", weights_only=True)
    results = {}
    for path in (d, tmp_path / "bin" / "model_tmp0"):
        ckpt = ck.load(path)
        assert (ckpt.config.n_layer, ckpt.config.n_embd, ckpt.config.n_head) == (12, 256, 8)
        with torch.no_grad():
            results[ckpt.training["weights"]] = ckpt.model(ref["ids"])
            diff = _max_diff(results[ckpt.training["weights"]], ref["logits"]["tokens"])
            diff64 = _max_diff(ckpt.model.double()(ref["ids"]), ref["logits64"]["tokens"])
        print(f"{ckpt.training['weights']}: max |dlogit| {diff:.2e} (float32), {diff64:.2e} (float64), "
              f"authors' forward under transformers {ref['transformers']}", file=sys.stderr)  # fmt: skip
        assert diff < 1e-5 and diff64 < 1e-10
    assert torch.equal(results["model.safetensors"], results["pytorch_model.bin"])
    val = tmp_path / "val.jsonl"
    write_layouts(val, synthetic.generate("bedroom", 2, split="val", seed=3))
    assert main(["sample", "--checkpoint", str(d), "--conditions", str(val), "--n", "2", "--seed", "0",
                 "--max-attempts", "2", "--out", str(tmp_path / "out")]) == 0  # fmt: skip
    assert sum(len(read_layouts(p)) for p in (tmp_path / "out").glob("*.jsonl")) == 4


@pytest.mark.slow
@pytest.mark.skipif(not (CHECKOUT and PYTHON and VISION_PYTHON), reason="the authors' RoomEncoder needs torchvision: "
                    "set EVALKIT_REFERENCE_CHECKOUT, EVALKIT_REFERENCE_PYTHON and EVALKIT_REFERENCE_VISION_PYTHON "
                    "(a Python with torch, torchvision and transformers <= 4.47)")  # fmt: skip
def test_the_authors_room_encoder_imports_with_its_encodings_and_logits(tmp_path):
    root = tmp_path / "checkout"
    _run(SAVE_PYTHON, "save", "--out", str(root), "--name", "bed_plan", "--n-layer", "12", "--n-embd", "256",
         "--n-head", "8", "--scale", "0.05")  # fmt: skip
    d = root / "models" / "model_bed_plan" / "model_tmp0"
    _run(VISION_PYTHON, "room", "--checkpoint", str(d), "--out", str(tmp_path / "room.pt"))
    ref = torch.load(tmp_path / "room.pt", weights_only=True)
    square = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], dtype=torch.float64)
    assert torch.equal(floor_plan_masks([square, square], 256)[:, 1:], ref["inputs"][:, 1:])  # its posmap
    for mode in ("replace_all_after", "add_all_after"):
        ckpt = ck.load(d, room_mode=mode)
        with torch.no_grad():
            enc = _max_diff(ckpt.model.encode_room(ref["inputs"]), ref["room"])
            diff = _max_diff(ckpt.model(ref["ids"], room_masks=ref["inputs"]), ref["logits"][mode])
        print(f"{mode}: room encoding max |d| {enc:.2e}, max |dlogit| {diff:.2e}", file=sys.stderr)
        assert enc < 1e-5 and diff < 1e-5
    val = tmp_path / "val.jsonl"
    write_layouts(val, synthetic.generate("bedroom", 1, split="val", seed=3))
    assert main(["sample", "--checkpoint", str(d), "--conditions", str(val), "--n", "1", "--room-mode",
                 "add_all_after", "--max-attempts", "2", "--out", str(tmp_path / "out")]) == 0  # fmt: skip
    (lay,) = [lay for p in (tmp_path / "out").glob("*.jsonl") for lay in read_layouts(p)]
    assert lay.meta["room_mode"] == "add_all_after"
