"""Scene classification accuracy: a split by floor plan, separable and inseparable sets, determinism."""

from __future__ import annotations

import numpy as np
import torch

from evalkit.metrics import sca


def images(n: int, level: int, rng: np.random.Generator) -> np.ndarray:
    base = rng.integers(0, 256, size=(n, 16, 16, 3))
    return np.clip(base // 2 + level, 0, 255).astype(np.uint8)


def test_folds_keep_each_floor_plan_on_one_side():
    groups = [f"fp{i % 7}" for i in range(28)]
    fold = sca.fold_of(groups, 5, seed=3)
    assert set(fold) == set(groups) and set(fold.values()) == set(range(5))
    assert sca.fold_of(groups, 5, seed=3) == fold


def test_separable_sets_score_high_and_one_distribution_near_half():
    rng = np.random.default_rng(0)
    groups = [f"fp{i // 4}" for i in range(40)]
    real = images(40, 0, rng)
    easy = sca.scene_classification_accuracy(images(40, 128, rng), groups, real, groups, folds=5, epochs=6,
                                             image_size=16, seed=0)  # fmt: skip
    assert easy.accuracy > 0.9 and len(easy.folds) == 5 and easy.n == 40
    same = sca.scene_classification_accuracy(images(40, 0, rng), groups, real, groups, folds=5, epochs=6,
                                             image_size=16, seed=0)  # fmt: skip
    assert 0.25 < same.accuracy < 0.75
    assert same.low <= same.accuracy <= same.high


def test_the_same_seed_gives_the_same_accuracy():
    rng = np.random.default_rng(1)
    groups = [f"fp{i // 2}" for i in range(20)]
    a, b = images(20, 40, rng), images(20, 0, rng)
    r1 = sca.scene_classification_accuracy(a, groups, b, groups, folds=5, epochs=2, image_size=16, seed=4)
    r2 = sca.scene_classification_accuracy(a, groups, b, groups, folds=5, epochs=2, image_size=16, seed=4)
    assert r1.folds == r2.folds


def test_the_gpu_is_chosen_where_present_and_the_data_goes_to_the_chosen_device(monkeypatch):
    from evalkit.metrics import inception

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert sca.device().type == "cuda" and inception.device().type == "cuda"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert sca.device().type == "cpu" and inception.device().type == "cpu"
    seen = []
    monkeypatch.setattr(sca, "device", lambda: torch.device("cpu"))
    real_folds = sca._folds
    monkeypatch.setattr(sca, "_folds", lambda x, y, *a: seen.append((x.device, y.device)) or real_folds(x, y, *a))
    rng = np.random.default_rng(2)
    groups = [f"fp{i // 2}" for i in range(20)]
    sca.scene_classification_accuracy(images(20, 40, rng), groups, images(20, 0, rng), groups, folds=5, epochs=1,
                                      image_size=16, seed=0)  # fmt: skip
    assert seen == [(torch.device("cpu"), torch.device("cpu"))]


def test_classifiers_trained_two_at_a_time_give_what_one_after_another_gives(monkeypatch, tmp_path):
    # the metrics stage trains the sources' classifiers in two spawned processes on the CPU
    import json

    from evalkit.metrics import stage
    from evalkit.metrics.options import MetricsOptions

    rng = np.random.default_rng(2)
    groups = [f"fp{i // 2}" for i in range(20)]
    real = images(20, 0, rng)
    todo = [(f"s{k}", f"key{k}", tmp_path / f"s{k}.json", 20, (images(20, 30 * k, rng), groups, real, groups))
            for k in range(3)]  # fmt: skip
    opts = MetricsOptions(sca_epochs=2, sca_image_size=16)
    together = {t[0]: t[4].folds for t in stage._train_classifiers(todo, opts)}
    # each result was saved as its process finished it, before anyone asked for it
    saved = {f"s{k}": json.loads((tmp_path / f"s{k}.json").read_text()) for k in range(3)}
    assert {s: r["folds"] for s, r in saved.items()} == together
    assert [saved[f"s{k}"]["key"] for k in range(3)] == ["key0", "key1", "key2"]
    monkeypatch.setattr("os.cpu_count", lambda: 1)  # one core: one after another, here
    alone = {t[0]: t[4].folds for t in stage._train_classifiers(todo, opts)}
    assert together == alone and list(together) == ["s0", "s1", "s2"]
