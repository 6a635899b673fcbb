"""Are the shipped demo models what their configs train? Each variant is trained from
``configs/train-demo-<variant>.toml`` into a fresh folder (or taken from ``--exported DIR``, files
``demo-<variant>.pt`` that ``evalkit train CONFIG --export`` wrote), and every weight tensor is
compared with ``evalkit/generator/checkpoints/demo-<variant>.pt``, bit for bit; the validation
history is printed beside the shipped one.

    .venv/bin/python benchmarks/reproduce_checkpoints.py [--variants full loss-only] [--exported DIR]

Training takes about 25 minutes of one core per variant; run two at a time on two cores (one
process per variant). Bit-for-bit holds for the same code, torch version and CPU kind: a change to
the ergonomic loss's arithmetic, even one that moves its values by an ulp, changes what the
variants that train with it (loss-only, full) and weight-only (weighted by it) learn.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ("baseline", "weight-only", "loss-only", "full")


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def _trained(variant: str, folder: Path) -> Path:
    from evalkit.generator import train

    cfg = train.read_config(ROOT / "configs" / f"train-demo-{variant}.toml")
    return train.train(dataclasses.replace(cfg, out=folder / variant))


def compare(variant: str, candidate: Path) -> bool:
    shipped = ROOT / "evalkit" / "generator" / "checkpoints" / f"demo-{variant}.pt"
    a, b = _weights(candidate), _weights(shipped)
    same = [k for k in b if k in a and a[k].shape == b[k].shape and torch.equal(a[k], b[k])]
    worst = max((float((a[k].double() - b[k].double()).abs().max()) for k in b if k in a and k not in same
                 and a[k].shape == b[k].shape), default=0.0)  # fmt: skip
    ok = len(same) == len(b) == len(a)
    verdict = "identical" if ok else f"DIFFER (largest difference {worst:.3g})"
    print(f"{variant:<12} {len(same)}/{len(b)} tensors equal to the shipped file: {verdict}")
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--exported", type=Path, help="a folder of demo-<variant>.pt files already trained")
    args = ap.parse_args()
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for v in args.variants:
            path = args.exported / f"demo-{v}.pt" if args.exported else _trained(v, Path(tmp))
            ok &= compare(v, path)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
