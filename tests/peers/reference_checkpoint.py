"""Make checkpoints with the LayoutEnhancer reference implementation's own code, and record what its
own forward pass says about them, so evalkit's import can be compared with the authors' model.

Run it with a Python that has ``transformers`` and ``torch``, beside a checkout of the reference
implementation (its ``src/modeling_gpt2_custom.py``); evalkit itself is not imported here::

    python tests/peers/reference_checkpoint.py save --reference CHECKOUT --out ROOT [--n-layer 12 ...]
    python tests/peers/reference_checkpoint.py convert --reference CHECKOUT --checkpoint DIR --out DIR2 --format bin
    python tests/peers/reference_checkpoint.py logits --reference CHECKOUT --checkpoint DIR --out FILE.pt
    python tests/peers/reference_checkpoint.py room --reference CHECKOUT --checkpoint DIR --out FILE.pt

``save`` builds the authors' ``GPT2LMHeadModelCustom`` from their ``GPT2Config`` call, gives every
weight random values, writes it with ``save_pretrained`` into the reference's own layout
(``ROOT/models/model_<name>/model_tmp0/``) and writes the min/max pickles as its preprocessing does
(``ROOT/data/input/<set>_data/<set>_minvalues.pkl``: a dict category id -> tensor
``[id, x, y, w, d, theta]``). ``convert`` loads a checkpoint with the authors' ``from_pretrained`` and
saves it again (``--format bin`` gives ``pytorch_model.bin``). ``logits`` loads a checkpoint with
``from_pretrained`` and records the authors' forward pass on fixed token ids — index ids as their
dataset builds them (``t mod 6``, 126 for stop/pad) — plain, and with a room encoding under
``replace_all_after`` and ``add_all_after``; in float32 and float64. ``room`` adds the authors'
``RoomEncoder`` (its AlexNet needs torchvision) as ``room_encoder.pt`` and records its encodings of
two floor-plan masks and the logits they give under both room modes.

The authors' forward pass runs under transformers up to 4.47 (later releases no longer export
``GPT2Block`` through the star import it relies on, and 5.x dropped ``get_head_mask``).
``save_pretrained`` also runs under 5.x: there this script widens ``modeling_gpt2.__all__`` before
importing the authors' file, so that its ``from ... import *`` finds the names it expects; none of
their code is changed.
"""

from __future__ import annotations

import argparse
import math
import pickle
import sys
from pathlib import Path

import torch

SEQ_LEN, STOP, ROW = 127, 256, 6


def reference_model_class(checkout: Path):
    import transformers.models.gpt2.modeling_gpt2 as gpt2

    if "GPT2Block" not in getattr(gpt2, "__all__", ["GPT2Block"]):
        gpt2.__all__ = [n for n in vars(gpt2) if not n.startswith("_")]
        print("note: widened transformers.models.gpt2.modeling_gpt2.__all__ for the reference's star import",
              file=sys.stderr)  # fmt: skip
    sys.path.insert(0, str(checkout))
    from src.modeling_gpt2_custom import GPT2LMHeadModelCustom

    return GPT2LMHeadModelCustom


def fixed_ids() -> torch.Tensor:
    """One full 21-row sequence, and one that stops after 9 rows and is padded (1, 127) each."""
    g = torch.Generator().manual_seed(12)
    ids = torch.randint(0, 256, (2, SEQ_LEN), generator=g)
    cats = torch.randint(3, 31, (2, 21), generator=g)
    cats[:, 0], cats[:, 1], cats[:, 2] = 0, 1, 2  # room, door, window, then furniture
    ids[:, 0 : 21 * ROW : ROW] = cats
    ids[0, 126] = STOP
    ids[1, 9 * ROW :] = STOP
    return ids


def index_ids(ids: torch.Tensor) -> torch.Tensor:
    """As the reference's datasets build them: position mod 6, and max_len - 1 for stop/pad tokens."""
    pos = torch.arange(ids.shape[1]).expand_as(ids)
    return torch.where(ids == STOP, torch.full_like(ids, SEQ_LEN - 1), pos % ROW)


def cmd_save(args: argparse.Namespace) -> None:
    import transformers

    cls = reference_model_class(args.reference)
    torch.manual_seed(args.seed)
    # the reference's own configuration call (src/network.py), at the sizes asked for
    cfg = transformers.GPT2Config(vocab_size=257, n_embd=args.n_embd, n_ctx=SEQ_LEN, n_positions=SEQ_LEN,
                                  n_head=args.n_head, n_layer=args.n_layer)  # fmt: skip
    model = cls(cfg)
    g = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():  # trained-looking weights: far from the initial ones, layer norms included
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * args.scale)
    ckpt = args.out / "models" / f"model_{args.name}" / "model_tmp0"
    model.save_pretrained(ckpt, **({"safe_serialization": False} if args.format == "bin" else {}))
    where = ckpt if args.pickles == "beside" else args.out / "data" / "input" / f"{args.set}_data"
    where.mkdir(parents=True, exist_ok=True)
    # global ranges of [x, y, w, d, theta] as its preprocessing computes them, repeated per category
    lo = torch.tensor([-3.2, -2.9, 0.05, 0.04, -math.pi + 2 * math.pi / 256])
    hi = torch.tensor([3.2, 2.9, 6.4, 5.8, math.pi])
    for kind, row in (("min", lo), ("max", hi)):
        values = {i: torch.cat([torch.as_tensor([i]), row.flatten()]) for i in range(31)}
        with open(where / f"{args.set}_{kind}values.pkl", "wb") as fh:
            pickle.dump(values, fh)
    tied = model.lm_head.weight.data_ptr() == model.transformer.wte.weight.data_ptr()
    print(f"saved {ckpt} with transformers {transformers.__version__} (lm_head tied: {tied}); pickles in {where}")


def cmd_convert(args: argparse.Namespace) -> None:
    import transformers

    model = reference_model_class(args.reference).from_pretrained(args.checkpoint)
    model.save_pretrained(args.out, **({"safe_serialization": False} if args.format == "bin" else {}))
    print(f"saved {args.out} ({args.format}) with transformers {transformers.__version__}")


def cmd_logits(args: argparse.Namespace) -> None:
    import transformers

    model = reference_model_class(args.reference).from_pretrained(args.checkpoint).eval()
    ids = fixed_ids()
    pos = torch.arange(SEQ_LEN).expand_as(ids)
    idx = index_ids(ids)
    g = torch.Generator().manual_seed(13)
    room = torch.randn(ids.shape[0], 5, model.config.n_embd, generator=g) * 0.5
    out: dict = {"ids": ids, "room": room, "transformers": transformers.__version__, "logits": {}, "logits64": {}}
    for key, dtype in (("logits", torch.float32), ("logits64", torch.float64)):
        model.to(dtype)
        with torch.no_grad():
            out[key]["tokens"] = model(ids, position_ids=pos, index_ids=idx).logits
            for mode in ("replace_all_after", "add_all_after"):
                out[key][mode] = model(ids, position_ids=pos, index_ids=idx, room_encodings=room.to(dtype).clone(),
                                       room_mode=mode).logits  # fmt: skip
    if args.keep:  # a small fixture: the first sequence; its first positions only where the logits repeat a check
        n = args.keep
        out["ids"], out["room"] = ids[:1], room[:1]
        out["logits"] = {k: v[:1, : SEQ_LEN if k == "tokens" else n].clone() for k, v in out["logits"].items()}
        out["logits64"] = {"tokens": out["logits64"]["tokens"][:1, :n].clone()}
    torch.save(out, args.out)
    print(f"recorded the reference's logits for {args.checkpoint} with transformers {transformers.__version__}")


def cmd_room(args: argparse.Namespace) -> None:
    import transformers

    cls = reference_model_class(args.reference)
    from src.network import RoomEncoder  # needs torchvision

    model = cls.from_pretrained(args.checkpoint).eval()
    C = model.config.n_embd
    torch.manual_seed(args.seed)
    # as its training builds it for the *_all_* room modes, and saves it beside the checkpoint
    encoder = RoomEncoder(freeze_bn=False, input_channels=3, feature_size=64, res=5 * C).eval()
    torch.save(encoder.state_dict(), args.checkpoint / "room_encoder.pt")
    masks = torch.zeros(2, 1, 256, 256)
    masks[0, :, 60:200, 40:220] = 1  # a rectangle
    masks[1, :, 30:220, 30:130] = 1  # an L
    masks[1, :, 30:120, 130:220] = 1
    posmap = torch.stack([torch.linspace(0.0, 1.0, 256).view(256, 1).expand(-1, 256),
                          torch.linspace(0.0, 1.0, 256).view(1, 256).expand(256, -1)], dim=0)  # fmt: skip
    inputs = torch.cat([masks, posmap.view(2, 256, 256).repeat([masks.size(0), 1, 1, 1])], dim=1)
    ids = fixed_ids()
    pos = torch.arange(SEQ_LEN).expand_as(ids)
    out: dict = {"ids": ids, "inputs": inputs, "transformers": transformers.__version__, "logits": {}}
    with torch.no_grad():
        out["room"] = encoder(inputs).view(-1, 5, C)
        for mode in ("replace_all_after", "add_all_after"):
            out["logits"][mode] = model(ids, position_ids=pos, index_ids=index_ids(ids),
                                        room_encodings=out["room"].clone(), room_mode=mode).logits  # fmt: skip
    torch.save(out, args.out)
    print(f"saved the reference's RoomEncoder beside {args.checkpoint} and recorded its logits")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(required=True)
    s = sub.add_parser("save")
    s.add_argument("--out", type=Path, required=True, help="root: models/ and data/input/ go under it")
    s.add_argument("--name", default="tiny")
    s.add_argument("--set", default="tiny", help="the data set name of the pickles")
    s.add_argument("--n-layer", type=int, default=2)
    s.add_argument("--n-embd", type=int, default=16)
    s.add_argument("--n-head", type=int, default=4)
    s.add_argument("--scale", type=float, default=0.2, help="standard deviation added to every weight")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--format", choices=("safetensors", "bin"), default="safetensors")
    s.add_argument("--pickles", choices=("reference", "beside"), default="reference",
                   help="data/input/<set>_data/ (the reference's place) or beside the checkpoint")  # fmt: skip
    s.set_defaults(func=cmd_save)
    c = sub.add_parser("convert")
    c.add_argument("--checkpoint", type=Path, required=True)
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--format", choices=("safetensors", "bin"), default="bin")
    c.set_defaults(func=cmd_convert)
    lg = sub.add_parser("logits")
    lg.add_argument("--checkpoint", type=Path, required=True)
    lg.add_argument("--out", type=Path, required=True)
    lg.add_argument("--keep", type=int, default=0,
                    help="shrink for a fixture: one sequence; room-mode and float64 logits of this many positions")
    lg.set_defaults(func=cmd_logits)
    r = sub.add_parser("room", help="add the reference's RoomEncoder (random) to a checkpoint; record its logits")
    r.add_argument("--checkpoint", type=Path, required=True)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(func=cmd_room)
    for q in (s, c, lg, r):
        q.add_argument("--reference", type=Path, required=True, help="a checkout of the reference implementation")
    args = p.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
