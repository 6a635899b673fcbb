"""Scene classification accuracy (SCA): can a classifier tell a source's top-down images from the
ground truth's? A small CNN trained from scratch (no pretrained weights are reachable) per source,
on folds split by floor plan (a floor plan's images are all on the training side or all on the
test side), reporting the mean test accuracy over the folds with an 80 % t interval. 50 % means
the two cannot be told apart. Seeded, and deterministic on the CPU; on the GPU where present.

Each fold's accuracy is balanced (the mean of the accuracy on generated and on real images), so a
fold with more of one class than the other still reads 50 % at chance. Inputs are standardised
per channel by the training side's mean and spread: top-down images are mostly floor and white,
and unstandardised the network stays at its constant start (it predicted one class for every
image, 50 % on every source, in the first version).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

VERSION = 2  # of the classifier and its training: saved results from another version are redone


def device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class SceneClassifier(nn.Module):
    """Three conv blocks with batch norm, a global max pool (a flaw anywhere in the room, an object
    through a wall, counts wherever it is) and a linear read-out: standardised (B, 3, S, S) ->
    (B,) logits (1 = generated)."""

    def __init__(self, width: int = 16):
        super().__init__()
        layers, c = [], 3
        for k in (width, 2 * width, 4 * width):
            layers += [nn.Conv2d(c, k, 3, padding=1), nn.BatchNorm2d(k), nn.ReLU(), nn.MaxPool2d(2)]
            c = k
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(c, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.features(x).amax((2, 3))  # (B, C)
        return self.head(h).squeeze(-1)


@dataclass
class SCAResult:
    accuracy: float  # mean test accuracy over folds
    low: float
    high: float
    folds: list[float]
    n: int  # images of the source (the ground truth adds as many)


def to_input(images: np.ndarray, size: int) -> torch.Tensor:
    """``(B, H, W, 3) uint8`` -> ``(B, 3, size, size)`` float in [0, 1] (area-averaged)."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    return F.interpolate(x, size=(size, size), mode="area") if x.shape[-1] != size else x


def fold_of(groups: Sequence[str], folds: int, seed: int) -> dict[str, int]:
    """Floor plan -> fold, a seeded shuffle dealt round-robin."""
    names = sorted(set(groups))
    order = np.random.default_rng(seed).permutation(len(names))
    return {names[j]: r % folds for r, j in enumerate(order)}


def _train(x: torch.Tensor, y: torch.Tensor, *, epochs: int, seed: int, batch: int = 16) -> SceneClassifier:
    gen = torch.Generator().manual_seed(seed)  # on the CPU: the same order on every device
    torch.manual_seed(seed)
    model = SceneClassifier().to(x.device)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    model.train()
    for _ in range(epochs):
        perm = torch.randperm(len(x), generator=gen).to(x.device)
        for i in range(0, len(x), batch):
            idx = perm[i : i + batch]
            if len(idx) < 2:  # batch norm needs two images: a lone last one sits this epoch out
                continue
            loss = F.binary_cross_entropy_with_logits(model(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return model.eval()


def scene_classification_accuracy(generated: np.ndarray, generated_groups: Sequence[str], real: np.ndarray,
                                  real_groups: Sequence[str], *, folds: int = 5, epochs: int = 8,
                                  image_size: int = 64, seed: int = 0,
                                  dev: torch.device | None = None) -> SCAResult:  # fmt: skip
    """SCA of ``generated`` against ``real`` images ``(n, H, W, 3) uint8``, grouped by floor plan
    (the two sides may share floor plans or not; a floor plan is on one side of every fold)."""
    from scipy import stats

    groups = np.array(list(generated_groups) + list(real_groups))
    fold = fold_of(groups.tolist(), folds, seed)
    f = np.array([fold[g] for g in groups])
    x = to_input(np.concatenate([generated, real]), image_size)
    y = torch.cat([torch.ones(len(generated)), torch.zeros(len(real))])
    dev = dev or device()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same sums in the same order on every machine, and no spin-waits
    try:
        accs = _folds(x.to(dev), y.to(dev), f, folds, epochs, seed)
    finally:
        torch.set_num_threads(threads)
    mean = float(np.mean(accs)) if accs else math.nan
    if len(accs) > 1:
        half = float(stats.t.ppf(0.9, len(accs) - 1) * np.std(accs, ddof=1) / math.sqrt(len(accs)))
    else:
        half = math.nan
    return SCAResult(mean, mean - half, mean + half, accs, len(generated))


def _folds(x: torch.Tensor, y: torch.Tensor, f: np.ndarray, folds: int, epochs: int, seed: int) -> list[float]:
    accs = []
    for k in range(folds):
        test = torch.from_numpy(f == k).to(x.device)
        train = ~test
        # both classes on both sides, or the fold says nothing
        if any(not (side & (y == c)).any() for side in (test, train) for c in (0, 1)):
            continue
        mean = x[train].mean((0, 2, 3), keepdim=True)
        std = x[train].std((0, 2, 3), keepdim=True).clamp_min(1e-3)
        model = _train((x[train] - mean) / std, y[train], epochs=epochs, seed=seed * 1000 + k)
        with torch.no_grad():
            pred = (model((x[test] - mean) / std) > 0).float()
        yt = y[test]
        accs.append(0.5 * float((pred[yt == 1] == 1).float().mean() + (pred[yt == 0] == 0).float().mean()))
    return accs
