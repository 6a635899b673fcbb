"""ATISS's evaluation protocol (Paschalidou et al. 2021, github.com/nv-tlabs/ATISS): the facts, and
its numeric part on precomputed features.

What ATISS's code does (the files of its repository):

Top-down images (``scripts/preprocess_data.py``, ``scripts/utils.py``: ``scene_from_args``,
``render``, ``floor_plan_from_scene``, ``get_textured_objects_in_scene``):

- The real rooms are rendered once, at preprocessing, to ``rendered_scene_256.png`` per room
  (``rendered_scene_256_no_lamps.png`` with ``--without_lamps``): 256 x 256 (``--window_size``),
  an orthographic projection ``left=-room_side, right=room_side, bottom=room_side,
  top=-room_side`` (``near=0.1, far=6``), the camera at ``(0, 4, 0)`` looking at the origin, up
  ``(0, 0, -1)``, the light at the camera, a black background (``--background 0,0,0,1``).
- ``--room_side`` is a half side in metres, 3.1 by default; the README has it set to 6.2 for living
  rooms and dining rooms and names no other value (libraries keep 3.1). evalkit's
  :data:`evalkit.metrics.topdown.ATISS_WINDOWS`.
- Drawn: every object of the room as its textured 3D-FUTURE mesh (lamps too, unless
  ``--without_lamps``) and the floor as a textured mesh (a texture picked at random from the floor
  textures folder, repeated every 30 cm). No walls, doors or windows.
- Centring: the floor mesh and the objects are shifted by ``-scene.centroid``, which is
  ``floor_plan_centroid`` = the centre of the floor mesh's axis-aligned bounding box, ``(min +
  max) / 2`` of its vertices (``scene_synthesis/datasets/threed_front_scene.py``), not the area
  centroid. Anything beyond the window is outside the image.
- ``render_threedfront_scene.py`` is a viewer (``--with_orthographic_projection``: ±3.1 m,
  512 x 512, white background, floor only with ``--with_floor_layout``); ``generate_scenes.py``
  renders generated rooms with a perspective camera by default. The repository has no script that
  renders generated rooms for FID; the ``rendered_scene_256.png`` settings above are the real
  side's.

FID (``scripts/compute_fid_scores.py``):

- Real images: the renders of the **test** split's rooms (``CSVSplitsBuilder.get_splits(["test"])``
  on the room type's ``config/*_threed_front_splits.csv``), copied to one folder; ``N`` = their
  number.
- Ten repeats: each shuffles the generated images' list and draws ``N`` of them with
  ``np.random.choice(list, N)``, i.e. **with replacement** (a duplicate is copied under a second
  name), and computes ``cleanfid.fid.compute_fid(real_dir, fake_dir, device=cpu)``: clean-fid's
  defaults, mode ``"clean"``, Inception-v3 pool features. The script prints each FID, their mean
  and ``np.std`` (ddof 0). Nothing is seeded.
- ATISS computes no KID. Here KID is computed per repeat on the same draw with clean-fid's
  ``kernel_distance`` (what ``compute_kid`` calls), see :func:`clean_kid`.

Category KL (``scripts/evaluate_kl_divergence_object_category.py``): 1000 generated rooms, each
conditioned on a floor plan drawn at random with replacement from the evaluated split (``--splits
training`` by default, which is the config's ``training.splits``, train + val; ``validation`` is
test); the frequency of each class over all objects of all rooms, ``KL(gt || synth)`` as
``sum p (log(p + 1e-6) - log(q + 1e-6))`` with no renormalisation (evalkit's
:func:`evalkit.metrics.categories.kl_divergence` adds 1e-6 to both and renormalises: the two differ
by terms of order 1e-6 per category).

Scene classification (``scripts/synthetic_vs_real_classifier.py``):

- Real training images: the renders of the train + val rooms; real test images: the test rooms'
  (in the order of their room folders). Generated images: the folder's ``.png`` files sorted by
  name, the first ``n // 2`` for training, the next ``n // 2`` for testing. Each side keeps the
  first ``min(real, generated)`` of both, real labelled 1, generated 0
  (:func:`evalkit.metrics.classifier.atiss_split`).
- Input: the PNG as float in [0, 1], its first three channels, 256 x 256 as rendered; no resize,
  no augmentation and no normalisation (not ImageNet's mean and spread).
- Network: ``torchvision.models.alexnet(pretrained=True)``; ``features`` -> ``avgpool`` (6 x 6) ->
  ``Linear(9216, 1)`` -> sigmoid (the ImageNet classifier is unused); binary cross-entropy; Adam at
  lr 1e-4 on all parameters, all fine-tuned; batch size 256 (``--batch_size``), training shuffled,
  test in order; 10 epochs (``--epochs``).
- Accuracy: ``|y - p| < 0.5`` per image, averaged per batch, and the batches averaged (a short last
  batch weighs as a full one).
- Ten repeats, but the network and the optimiser are made once, before the loop: repeat ``r``
  trains 10 more epochs of the same network and records the test accuracy of its 10th epoch, so
  the ten values are one network after 10, 20, ..., 100 epochs. It prints their mean and
  ``np.std`` (ddof 0). :func:`evalkit.metrics.classifier.atiss_sca` does this.

Here: :func:`atiss_repeats` (FID and KID per repeat on precomputed Inception features) and
:func:`window_for` (ATISS's top-down window of a room type).
"""

from __future__ import annotations

import numpy as np

from evalkit.errors import EvalkitError
from evalkit.metrics.distribution import fid, mmd2_unbiased
from evalkit.metrics.topdown import ATISS_WINDOWS

RUNS = 10
KID_SUBSETS = 100  # clean-fid's kernel_distance defaults
KID_MAX_SUBSET = 1000


def window_for(room_type: str, window: float | None = None) -> float:
    """The half side (metres) of the top-down window for ``room_type``: ``window`` where it is
    given (the ``[metrics] window`` option), else ATISS's (:data:`ATISS_WINDOWS`)."""
    if window is not None:
        if not (np.isfinite(window) and window > 0):
            raise EvalkitError(f"[metrics] window: a half side in metres > 0, got {window!r}")
        return float(window)
    if room_type not in ATISS_WINDOWS:
        known = ", ".join(f"{k} {v} m" for k, v in ATISS_WINDOWS.items())
        raise EvalkitError(f"ATISS gives no top-down window for room type {room_type!r} (it gives {known}): "
                           f"set [metrics] window = <half side in metres>")  # fmt: skip
    return ATISS_WINDOWS[room_type]


def clean_kid(real: np.ndarray, synth: np.ndarray, *, rng: np.random.Generator, subsets: int = KID_SUBSETS,
              max_subset_size: int = KID_MAX_SUBSET) -> float:  # fmt: skip
    """KID as clean-fid's ``kernel_distance(real, synth)`` (clean-fid 0.1.35, ``cleanfid/fid.py``).

    It takes ``m = min(len(real), len(synth), max_subset_size)`` and averages, over ``subsets``
    subsets of ``m`` drawn without replacement from each side, ``(Σ_{i≠j} k(x_i,x_j) + Σ_{i≠j}
    k(y_i,y_j)) / (m (m - 1)) - 2 Σ k(x_i,y_j) / m²`` with ``k(a, b) = (a·b / d + 1)³``: per subset
    the unbiased MMD² of :func:`evalkit.metrics.distribution.mmd2_unbiased`, the same number. It
    differs from :func:`evalkit.metrics.distribution.kid` in the subset size (evalkit's is at most
    half the smaller set, so its subsets differ) and in returning the mean only. Where ``m`` is the
    size of both sets every subset is a whole set reordered and MMD² does not depend on the order,
    so it is computed once. Sums here are in float64 (clean-fid's in its features' float32); the
    draws are ``rng``'s, the generated side's first, as clean-fid's."""
    real = np.asarray(real, dtype=np.float64)
    synth = np.asarray(synth, dtype=np.float64)
    m = min(len(real), len(synth), max_subset_size)
    if m < 2:
        raise ValueError(f"KID needs at least two images on each side, got {len(real)} and {len(synth)}")
    if m == len(real) == len(synth):
        return mmd2_unbiased(synth, real)
    total = 0.0
    for _ in range(subsets):
        x = synth[rng.choice(len(synth), m, replace=False)]
        y = real[rng.choice(len(real), m, replace=False)]
        total += mmd2_unbiased(x, y)
    return total / subsets


def atiss_repeats(real_feats: np.ndarray, synth_feats: np.ndarray, *, runs: int = RUNS,
                  rng: np.random.Generator) -> dict:  # fmt: skip
    """FID and KID over ATISS's repeats: each run draws ``len(real_feats)`` of ``synth_feats`` with
    replacement (as ``compute_fid_scores.py``) and computes FID (:func:`evalkit.metrics.distribution.fid`)
    and KID (:func:`clean_kid`) of that draw against all of ``real_feats``.

    Returns ``fid`` and ``kid`` (a list each, one value per run), ``fid_mean``, ``fid_std``,
    ``kid_mean``, ``kid_std`` (``np.std`` with ddof 0, as ATISS prints it), ``runs``, ``n_real``,
    ``n_synth`` (the features drawn from) and ``kid_subset`` (clean-fid's subset size, ``min(n_real,
    1000)``).

    ATISS computes FID with clean-fid's ``frechet_distance`` (``scipy.linalg.sqrtm`` of the product
    of the covariances); with fewer images than the 2048 feature dimensions that product is
    singular and ``sqrtm`` is ill-posed, where :func:`evalkit.metrics.distribution.fid` uses the
    exact nuclear-norm identity: the same quantity, without ``sqrtm``."""
    real = np.asarray(real_feats, dtype=np.float64)
    synth = np.asarray(synth_feats, dtype=np.float64)
    if len(real) < 2 or len(synth) < 1:
        raise ValueError(f"ATISS's repeats need at least two real and one generated image, got {len(real)} "
                         f"and {len(synth)}")  # fmt: skip
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    fids, kids = [], []
    for _ in range(runs):
        draw = synth[rng.choice(len(synth), size=len(real), replace=True)]
        fids.append(fid(real, draw))
        kids.append(clean_kid(real, draw, rng=rng))
    return {"fid": fids, "kid": kids, "fid_mean": float(np.mean(fids)), "fid_std": float(np.std(fids)),
            "kid_mean": float(np.mean(kids)), "kid_std": float(np.std(kids)), "runs": runs,
            "n_real": len(real), "n_synth": len(synth), "kid_subset": min(len(real), KID_MAX_SUBSET)}  # fmt: skip
