"""Scene classification accuracy (SCA): can a classifier tell a source's top-down images from the
ground truth's? By default a small CNN trained from scratch per source (``backbone="cnn"``),
on folds split by floor plan (a floor plan's images are all on the training side or all on the
test side), reporting the mean test accuracy over the folds with an 80 % t interval. 50 % means
the two cannot be told apart. Seeded, and deterministic on the CPU; on the GPU where present.

Each fold's accuracy is balanced (the mean of the accuracy on generated and on real images), so a
fold with more of one class than the other still reads 50 % at chance. The CNN's inputs are
standardised per channel by the training side's mean and spread: top-down images are mostly floor
and white, and unstandardised the network stays at its constant start (it predicted one class for
every image, 50 % on every source, in the first version).

The other network, ``backbone="alexnet"``, is ATISS's classifier, here on the same folds:
torchvision's AlexNet convolutions and 6 x 6 average pool, ImageNet-trained (the weights file is
the user's, torchvision's ``alexnet-owt-7be5be79.pth``; nothing is downloaded), then one linear
unit on the 9216 pooled values, all of it fine-tuned with Adam at lr 1e-4 in batches of 256 for 10
epochs, on 256 x 256 images in [0, 1] with no normalisation (as ATISS feeds it: no ImageNet mean
and spread). :func:`atiss_sca` is ATISS's own protocol (its split of the images and its ten
accuracies; :mod:`evalkit.metrics.protocol` has the facts and their sources).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from evalkit.errors import EvalkitError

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


def _alexnet_features() -> nn.Sequential:
    """torchvision's ``AlexNet.features``, module for module (the indices are the state dict's)."""
    return nn.Sequential(
        nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(inplace=True),  # 0, 1
        nn.MaxPool2d(kernel_size=3, stride=2),  # 2
        nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(inplace=True),  # 3, 4
        nn.MaxPool2d(kernel_size=3, stride=2),  # 5
        nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(inplace=True),  # 6, 7
        nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),  # 8, 9
        nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),  # 10, 11
        nn.MaxPool2d(kernel_size=3, stride=2),  # 12
    )  # fmt: skip


class AlexNet(nn.Module):
    """torchvision's ImageNet AlexNet, its modules laid out as torchvision lays them out, so that
    torchvision's state dict (``features.0.weight`` ... ``classifier.6.bias``) loads into it with
    strict key checking. Only :attr:`features` and :attr:`avgpool` serve the scene classifier; the
    ImageNet head is here for the file's layout (built on the meta device it costs nothing)."""

    def __init__(self, num_classes: int = 1000):
        super().__init__()
        self.features = _alexnet_features()
        self.avgpool = nn.AdaptiveAvgPool2d((6, 6))
        self.classifier = nn.Sequential(
            nn.Dropout(p=0.5), nn.Linear(256 * 6 * 6, 4096), nn.ReLU(inplace=True),  # 0, 1, 2
            nn.Dropout(p=0.5), nn.Linear(4096, 4096), nn.ReLU(inplace=True),  # 3, 4, 5
            nn.Linear(4096, num_classes),  # 6
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(torch.flatten(self.avgpool(self.features(x)), 1))


class AlexNetClassifier(nn.Module):
    """ATISS's real-vs-synthetic classifier: AlexNet's features and 6 x 6 average pool, then one
    linear unit on the 9216 values: (B, 3, S, S) in [0, 1] -> (B,) logits. ATISS ends in a sigmoid
    and binary cross-entropy; the logits with :func:`F.binary_cross_entropy_with_logits` are the
    same loss, computed stably."""

    def __init__(self):
        super().__init__()
        self.features = _alexnet_features()
        self.avgpool = nn.AdaptiveAvgPool2d((6, 6))
        self.fc = nn.Linear(256 * 6 * 6, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.flatten(self.avgpool(self.features(x)), 1)).squeeze(-1)


ALEXNET_FILE = "alexnet-owt-7be5be79.pth"  # torchvision's ImageNet AlexNet weights
NEEDS_WEIGHTS = f"the alexnet scene classifier needs ImageNet weights: the path of torchvision's {ALEXNET_FILE}"


def alexnet_layout() -> dict[str, tuple[int, ...]]:
    """The keys of torchvision's AlexNet state dict, in order, with their shapes."""
    with torch.device("meta"):
        ref = AlexNet()
    return {k: tuple(v.shape) for k, v in ref.state_dict().items()}


def load_alexnet(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The ``features`` part (keys ``0.weight`` ... ``10.bias``) of the torchvision AlexNet state
    dict in ``path``, once the whole dict has been checked against :func:`alexnet_layout`: every
    key of it, no other key, each of its shape. :class:`EvalkitError` names the file and the first
    key that is wrong (the file's keys in order, then the first missing one)."""
    where = f"{os.fspath(path)}: "
    if not os.path.isfile(path):
        raise EvalkitError(f"{where}no such file (the AlexNet ImageNet weights: torchvision's {ALEXNET_FILE})")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch's reasons are many (not a zip or pickle, a class not allowed, ...)
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise EvalkitError(f"{where}not a PyTorch state dict ({reason})") from exc
    if not isinstance(state, Mapping) or not all(torch.is_tensor(v) for v in state.values()):
        raise EvalkitError(f"{where}not a state dict of tensors (torchvision's {ALEXNET_FILE} is one)")
    layout = alexnet_layout()
    bad = f"{where}not torchvision's AlexNet state dict ({ALEXNET_FILE}): key"
    for key, value in state.items():
        if key not in layout:
            raise EvalkitError(f"{bad} {key!r} is not one of AlexNet's (its first is 'features.0.weight')")
        if tuple(value.shape) != layout[key]:
            raise EvalkitError(f"{bad} {key!r} has shape {tuple(value.shape)}, AlexNet's is {layout[key]}")
    missing = [k for k in layout if k not in state]
    if missing:
        raise EvalkitError(f"{bad} {missing[0]!r} is missing")
    return {k[len("features."):]: v.float() for k, v in state.items() if k.startswith("features.")}


@dataclass(frozen=True)
class Backbone:
    """A scene classifier's network and its training."""

    name: str
    image_size: int  # side of the images it sees
    epochs: int
    batch: int
    lr: float  # Adam's
    standardise: bool  # inputs standardised per channel by the training side's mean and spread
    batch_norm: bool  # a batch of one image is skipped


BACKBONES = {
    "cnn": Backbone("cnn", 32, 8, 16, 2e-3, True, True),  # 32²: a quarter of 64²'s cost; the demo's size
    "alexnet": Backbone("alexnet", 256, 10, 256, 1e-4, False, False),  # ATISS's
}


def get_backbone(name: str) -> Backbone:
    """The :data:`BACKBONES` entry ``name``."""
    if name not in BACKBONES:
        raise EvalkitError(f"unknown scene classifier {name!r}; known: {', '.join(BACKBONES)}")
    return BACKBONES[name]


def build(spec: Backbone, features: Mapping[str, torch.Tensor] | None = None) -> nn.Module:
    """A new network of ``spec`` (from the current torch seed); AlexNet's features from
    ``features`` (:func:`load_alexnet`)."""
    if spec.name == "cnn":
        return SceneClassifier()
    if features is None:
        raise EvalkitError(NEEDS_WEIGHTS)
    model = AlexNetClassifier()
    model.features.load_state_dict(features, strict=True)
    return model


def _weights(spec: Backbone, weights: str | os.PathLike | None) -> dict[str, torch.Tensor] | None:
    if spec.name == "cnn":
        return None
    if weights is None:
        raise EvalkitError(NEEDS_WEIGHTS)
    return load_alexnet(weights)


@dataclass
class SCAResult:
    accuracy: float  # mean test accuracy over folds
    low: float
    high: float
    folds: list[float]
    n: int  # images of the source (the ground truth adds as many)


def to_input(images: np.ndarray, size: int) -> torch.Tensor:
    """``(B, H, W, 3) uint8`` -> ``(B, 3, size, size)`` float in [0, 1] (area-averaged)."""
    return _to_float(torch.from_numpy(np.ascontiguousarray(images)), size)


def _to_float(u8: torch.Tensor, size: int) -> torch.Tensor:
    x = u8.permute(0, 3, 1, 2).float() / 255.0
    return F.interpolate(x, size=(size, size), mode="area") if x.shape[-1] != size else x


class _Images:
    """uint8 images ``(N, H, W, 3)`` kept as they are on the device and made network inputs a batch
    at a time (the float input of one 256² image is 0.8 MB), standardised where a mean is set."""

    def __init__(self, images: np.ndarray, size: int, dev: torch.device):
        self.u8 = torch.from_numpy(np.ascontiguousarray(images)).to(dev)
        self.size = size
        self.mean: torch.Tensor | None = None
        self.std: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.u8)

    def __call__(self, idx: torch.Tensor) -> torch.Tensor:
        x = _to_float(self.u8[idx], self.size)
        return x if self.mean is None else (x - self.mean) / self.std

    def moments(self, idx: torch.Tensor, chunk: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-channel mean and spread (n - 1) of the images ``idx``, ``(1, 3, 1, 1)`` each."""
        s = torch.zeros(3, dtype=torch.float64, device=self.u8.device)
        s2 = torch.zeros_like(s)
        for i in range(0, len(idx), chunk):
            x = _to_float(self.u8[idx[i : i + chunk]], self.size).double()
            s += x.sum((0, 2, 3))
            s2 += (x * x).sum((0, 2, 3))
        n = len(idx) * self.size * self.size
        mean = s / n
        std = ((s2 - n * mean * mean) / max(n - 1, 1)).clamp_min(0).sqrt().clamp_min(1e-3)
        return mean.float().view(1, 3, 1, 1), std.float().view(1, 3, 1, 1)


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
                                  real_groups: Sequence[str], *, folds: int = 5, epochs: int | None = None,
                                  image_size: int | None = None, seed: int = 0, dev: torch.device | None = None,
                                  backbone: str = "cnn",
                                  weights: str | os.PathLike | None = None) -> SCAResult:  # fmt: skip
    """SCA of ``generated`` against ``real`` images ``(n, H, W, 3) uint8``, grouped by floor plan
    (the two sides may share floor plans or not; a floor plan is on one side of every fold).

    ``backbone`` is ``"cnn"`` or ``"alexnet"`` (:data:`BACKBONES`; ``weights``: the path of
    torchvision's ImageNet AlexNet state dict, for ``"alexnet"``); ``epochs`` and ``image_size``
    default to the backbone's (8 and 32; 10 and 256)."""
    from scipy import stats

    spec = get_backbone(backbone)
    epochs = spec.epochs if epochs is None else epochs
    image_size = spec.image_size if image_size is None else image_size
    features = _weights(spec, weights)
    groups = np.array(list(generated_groups) + list(real_groups))
    fold = fold_of(groups.tolist(), folds, seed)
    f = np.array([fold[g] for g in groups])
    x = to_input(np.concatenate([generated, real]), image_size) if spec.name == "cnn" else None
    y = torch.cat([torch.ones(len(generated)), torch.zeros(len(real))])
    dev = dev or device()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same sums in the same order on every machine, and no spin-waits
    try:
        if x is not None:
            accs = _folds(x.to(dev), y.to(dev), f, folds, epochs, seed)
        else:
            images = _Images(np.concatenate([generated, real]), image_size, dev)
            accs = _fine_tuned_folds(images, y.to(dev), f, folds, epochs, seed, spec, features)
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


def _fit(model: nn.Module, opt: torch.optim.Optimizer, images: Callable[[torch.Tensor], torch.Tensor],
         idx: torch.Tensor, y: torch.Tensor, gen: torch.Generator, *, epochs: int, spec: Backbone) -> None:  # fmt: skip
    """``epochs`` passes over the images ``idx`` in a fresh shuffled order each (from ``gen``)."""
    model.train()
    for _ in range(epochs):
        order = idx[torch.randperm(len(idx), generator=gen).to(idx.device)]
        for i in range(0, len(order), spec.batch):
            b = order[i : i + spec.batch]
            if spec.batch_norm and len(b) < 2:
                continue
            loss = F.binary_cross_entropy_with_logits(model(images(b)), y[b])
            opt.zero_grad()
            loss.backward()
            opt.step()


@torch.no_grad()
def _logits(model: nn.Module, images: Callable[[torch.Tensor], torch.Tensor], idx: torch.Tensor,
            batch: int) -> torch.Tensor:  # fmt: skip
    model.eval()
    return torch.cat([model(images(idx[i : i + batch])) for i in range(0, len(idx), batch)])


def _fine_tuned_folds(images: _Images, y: torch.Tensor, f: np.ndarray, folds: int, epochs: int, seed: int,
                      spec: Backbone, features: Mapping[str, torch.Tensor] | None) -> list[float]:  # fmt: skip
    """:func:`_folds` for a network trained as ``spec`` says, its images converted a batch at a time."""
    accs = []
    for k in range(folds):
        test = torch.from_numpy(f == k).to(y.device)
        train = ~test
        if any(not (side & (y == c)).any() for side in (test, train) for c in (0, 1)):
            continue
        tr, te = torch.nonzero(train).squeeze(1), torch.nonzero(test).squeeze(1)
        images.mean, images.std = images.moments(tr) if spec.standardise else (None, None)
        gen = torch.Generator().manual_seed(seed * 1000 + k)
        torch.manual_seed(seed * 1000 + k)
        model = build(spec, features).to(y.device)
        opt = torch.optim.Adam(model.parameters(), lr=spec.lr)
        _fit(model, opt, images, tr, y, gen, epochs=epochs, spec=spec)
        pred = (_logits(model, images, te, spec.batch) > 0).float()
        yt = y[te]
        accs.append(0.5 * float((pred[yt == 1] == 1).float().mean() + (pred[yt == 0] == 0).float().mean()))
    return accs


def atiss_split(generated: np.ndarray, real: np.ndarray | tuple[np.ndarray, np.ndarray]):
    """``((real_train, generated_train), (real_test, generated_test))``, as ATISS's
    ``synthetic_vs_real_classifier.py`` forms them. The generated images, in the order of their
    file names, are halved: the first ``n // 2`` train, the next ``n // 2`` test (an odd last one is
    left out). ``real`` is ``(train, test)``, ATISS's renders of the train + val rooms and of the test
    rooms, or one array halved as the generated images are. Each side then keeps the first
    ``min(real, generated)`` images of both, so the two classes are equally many."""
    half = len(generated) // 2
    g_train, g_test = generated[:half], generated[half : 2 * half]
    if isinstance(real, tuple):
        r_train, r_test = real
    else:
        m = len(real) // 2
        r_train, r_test = real[:m], real[m : 2 * m]
    n_train, n_test = min(len(r_train), len(g_train)), min(len(r_test), len(g_test))
    return (r_train[:n_train], g_train[:n_train]), (r_test[:n_test], g_test[:n_test])


def batch_mean_accuracy(logits: torch.Tensor, y: torch.Tensor, batch: int) -> float:
    """ATISS's test accuracy: the mean over the test batches, in order, of each batch's accuracy
    (a short last batch weighs as much as a full one); an image is right when its probability is on
    its label's side of 0.5 (exactly 0.5 is wrong for both labels, as ATISS's ``|y - p| < 0.5``)."""
    correct = torch.where(y > 0.5, logits > 0, logits < 0).float()
    return float(np.mean([float(correct[i : i + batch].mean()) for i in range(0, len(correct), batch)]))


def atiss_sca(generated_images: np.ndarray, real_images: np.ndarray | tuple[np.ndarray, np.ndarray], *,
              runs: int = 10, backbone: str = "alexnet", weights: str | os.PathLike | None = None, seed: int = 0,
              epochs: int | None = None, image_size: int | None = None, independent: bool = False,
              dev: torch.device | None = None) -> list[float]:  # fmt: skip
    """ATISS's scene classification accuracy: one test accuracy per run, images ``(n, H, W, 3)
    uint8`` split by :func:`atiss_split` (real images labelled 1, generated 0, as ATISS labels them).

    As ATISS's script, one network and one Adam optimiser are made once and trained on through the
    runs: run ``r`` reads the test accuracy (:func:`batch_mean_accuracy`, the test images in order,
    real ones first) after ``(r + 1) * epochs`` epochs in all, each epoch in a fresh shuffled order
    in batches of the backbone's size (the last one short). ATISS reports the mean of the runs and
    their ``np.std`` (ddof 0). ``independent=True`` starts each run from a new network and
    optimiser instead (seeded ``seed * 1000 + run``), for runs that are repeats. ``epochs`` and
    ``image_size`` default to the backbone's (:data:`BACKBONES`: 10 and 256 for AlexNet)."""
    spec = get_backbone(backbone)
    epochs = spec.epochs if epochs is None else epochs
    image_size = spec.image_size if image_size is None else image_size
    features = _weights(spec, weights)
    (r_train, g_train), (r_test, g_test) = atiss_split(generated_images, real_images)
    n_real = sum(map(len, real_images)) if isinstance(real_images, tuple) else len(real_images)
    if min(len(r_train), len(r_test)) == 0:
        raise EvalkitError(f"ATISS's scene classification needs images of both classes on both sides: "
                           f"{len(generated_images)} generated and {n_real} real images give {len(r_train)} "
                           f"training and {len(r_test)} test pairs")  # fmt: skip
    dev = dev or device()
    train = _Images(np.concatenate([r_train, g_train]), image_size, dev)
    test = _Images(np.concatenate([r_test, g_test]), image_size, dev)
    y_train = torch.cat([torch.ones(len(r_train)), torch.zeros(len(g_train))]).to(dev)
    y_test = torch.cat([torch.ones(len(r_test)), torch.zeros(len(g_test))]).to(dev)
    idx_train = torch.arange(len(train), device=dev)
    idx_test = torch.arange(len(test), device=dev)
    if spec.standardise:
        train.mean, train.std = test.mean, test.std = train.moments(idx_train)
    gen = torch.Generator().manual_seed(seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as scene_classification_accuracy
    try:
        accs: list[float] = []
        model = opt = None
        for run in range(runs):
            if model is None or independent:
                torch.manual_seed(seed * 1000 + run)
                model = build(spec, features).to(dev)
                opt = torch.optim.Adam(model.parameters(), lr=spec.lr)
            _fit(model, opt, train, idx_train, y_train, gen, epochs=epochs, spec=spec)
            accs.append(batch_mean_accuracy(_logits(model, test, idx_test, spec.batch), y_test, spec.batch))
    finally:
        torch.set_num_threads(threads)
    return accs
