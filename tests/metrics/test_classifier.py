"""Scene classification accuracy: a split by floor plan, separable and inseparable sets, determinism;
the AlexNet backbone (its weights file checked key by key) and ATISS's protocol."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evalkit.errors import EvalkitError
from evalkit.metrics import classifier as sca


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


@pytest.mark.slow  # spawned processes each import torch: 30 s and more on a busy machine
def test_classifiers_trained_two_at_a_time_give_what_one_after_another_gives(monkeypatch, tmp_path):
    # the metrics stage trains the sources' classifiers in two spawned processes on the CPU
    import json

    from evalkit.metrics.builtin.sca import train_classifiers
    from evalkit.metrics.options import MetricsOptions

    rng = np.random.default_rng(2)
    groups = [f"fp{i // 2}" for i in range(20)]
    real = images(20, 0, rng)
    todo = [(f"s{k}", f"key{k}", tmp_path / f"s{k}.json", 20, (images(20, 30 * k, rng), groups, real, groups))
            for k in range(3)]  # fmt: skip
    opts = MetricsOptions(sca_epochs=2, sca_image_size=16)
    together = {t[0]: t[4].folds for t in train_classifiers(todo, opts)}
    # each result was saved as its process finished it, before anyone asked for it
    saved = {f"s{k}": json.loads((tmp_path / f"s{k}.json").read_text()) for k in range(3)}
    assert {s: r["folds"] for s, r in saved.items()} == together
    assert [saved[f"s{k}"]["key"] for k in range(3)] == ["key0", "key1", "key2"]
    monkeypatch.setattr("os.cpu_count", lambda: 1)  # one core: one after another, here
    alone = {t[0]: t[4].folds for t in train_classifiers(todo, opts)}
    assert together == alone and list(together) == ["s0", "s1", "s2"]


# ---- the AlexNet backbone and ATISS's protocol ----


@pytest.fixture(scope="module")
def alexnet_file(tmp_path_factory):
    """A randomly initialised state dict in torchvision's AlexNet layout. The ImageNet head's
    tensors are broadcast views of one number (a file of 10 MB, not 240): the head is only checked
    for its keys and shapes, never used."""
    torch.manual_seed(0)
    features = sca._alexnet_features().state_dict()
    state = {k: features[k[len("features."):]] if k.startswith("features.") else torch.zeros(1).expand(*shape)
             for k, shape in sca.alexnet_layout().items()}  # fmt: skip
    path = tmp_path_factory.mktemp("alexnet") / sca.ALEXNET_FILE
    torch.save(state, path)
    return path, state


def test_the_alexnet_layout_is_torchvisions():
    layout = sca.alexnet_layout()
    convs = [f"features.{i}.{p}" for i in (0, 3, 6, 8, 10) for p in ("weight", "bias")]
    head = [f"classifier.{i}.{p}" for i in (1, 4, 6) for p in ("weight", "bias")]
    assert list(layout) == convs + head
    assert layout["features.0.weight"] == (64, 3, 11, 11) and layout["classifier.1.weight"] == (4096, 9216)
    assert layout["classifier.6.weight"] == (1000, 4096)
    # ATISS's 256 x 256 images: a 7 x 7 map pooled to 6 x 6, 9216 values into one unit
    model = sca.AlexNetClassifier()
    x = torch.rand(2, 3, 256, 256)
    assert model.features(x).shape == (2, 256, 7, 7) and model.fc.in_features == 9216
    assert model(x).shape == (2,)


def test_the_weights_file_loads_into_the_classifier(alexnet_file, tmp_path):
    path, state = alexnet_file
    features = sca.load_alexnet(path)
    assert sorted(features) == sorted(k[len("features."):] for k in state if k.startswith("features."))
    model = sca.build(sca.BACKBONES["alexnet"], features)
    assert torch.equal(model.features[0].weight, state["features.0.weight"])
    assert torch.equal(model.features[10].bias, state["features.10.bias"])
    # torchvision's file predates the zip format: the old format loads too
    torch.save(state, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    legacy = sca.load_alexnet(tmp_path / "legacy.pth")
    assert all(torch.equal(legacy[k], features[k]) for k in features)


def test_a_missing_or_wrong_weights_file_is_named_with_its_first_bad_key(alexnet_file, tmp_path):
    path, state = alexnet_file
    with pytest.raises(EvalkitError, match=f"{tmp_path / 'none.pth'}: no such file"):
        sca.load_alexnet(tmp_path / "none.pth")
    cases = {
        "prefixed.pth": ({f"module.{k}": v for k, v in state.items()}, "key 'module.features.0.weight' is not one"),
        "short.pth": ({k: v for k, v in state.items() if k != "classifier.6.bias"},
                      "key 'classifier.6.bias' is missing"),
        "shape.pth": ({**state, "features.3.weight": torch.zeros(192, 64, 3, 3)},
                      r"key 'features.3.weight' has shape \(192, 64, 3, 3\), AlexNet's is \(192, 64, 5, 5\)"),
    }  # fmt: skip
    for name, (bad, message) in cases.items():
        torch.save(bad, tmp_path / name)
        with pytest.raises(EvalkitError, match=f"{tmp_path / name}: not torchvision's AlexNet state dict.*{message}"):
            sca.load_alexnet(tmp_path / name)
    (tmp_path / "text.pth").write_text("not weights")
    with pytest.raises(EvalkitError, match="text.pth: not a PyTorch state dict"):
        sca.load_alexnet(tmp_path / "text.pth")
    rng = np.random.default_rng(0)
    imgs, groups = images(8, 0, rng), [f"fp{i}" for i in range(8)]
    with pytest.raises(EvalkitError, match="needs ImageNet weights"):
        sca.scene_classification_accuracy(imgs, groups, imgs, groups, backbone="alexnet")
    with pytest.raises(EvalkitError, match="unknown scene classifier 'vgg'"):
        sca.scene_classification_accuracy(imgs, groups, imgs, groups, backbone="vgg")


def test_the_alexnet_backbone_fine_tunes_on_folds_and_is_deterministic(alexnet_file):
    path, _ = alexnet_file
    rng = np.random.default_rng(3)
    groups = [f"fp{i // 2}" for i in range(12)]
    a, b = images(12, 60, rng), images(12, 0, rng)
    kw = dict(folds=2, epochs=1, image_size=64, seed=1, backbone="alexnet", weights=path)
    r1 = sca.scene_classification_accuracy(a, groups, b, groups, **kw)
    r2 = sca.scene_classification_accuracy(a, groups, b, groups, **kw)
    assert len(r1.folds) == 2 and all(0.0 <= v <= 1.0 for v in r1.folds) and r1.n == 12
    assert r1.folds == r2.folds


def test_atiss_halves_the_generated_images_and_pairs_each_side():
    gen = np.arange(11)[:, None]  # 11 images: 5 train, 5 test, the last left out
    (rt, gt), (rs, gs) = sca.atiss_split(gen, (np.arange(100, 103)[:, None], np.arange(200, 210)[:, None]))
    assert gt.ravel().tolist() == [0, 1, 2] and rt.ravel().tolist() == [100, 101, 102]
    assert gs.ravel().tolist() == [5, 6, 7, 8, 9] and rs.ravel().tolist() == [200, 201, 202, 203, 204]
    (rt, gt), (rs, gs) = sca.atiss_split(gen, np.arange(300, 308)[:, None])  # one real array: halved too
    assert rt.ravel().tolist() == [300, 301, 302, 303] and rs.ravel().tolist() == [304, 305, 306, 307]
    assert gt.ravel().tolist() == [0, 1, 2, 3] and gs.ravel().tolist() == [5, 6, 7, 8]


def test_atiss_accuracy_is_the_mean_of_its_test_batches():
    # 300 test images in batches of 256: the 44 of the short last batch are all wrong
    y = torch.cat([torch.ones(150), torch.zeros(150)])
    logits = torch.where(y > 0.5, 1.0, -1.0)
    logits[256:] = -logits[256:]
    assert sca.batch_mean_accuracy(logits, y, 256) == pytest.approx(0.5)  # per image it would be 256 / 300
    assert sca.batch_mean_accuracy(torch.zeros(4), torch.tensor([1.0, 1.0, 0.0, 0.0]), 256) == 0.0  # p = 0.5


def test_atiss_runs_train_one_network_on_and_on():
    rng = np.random.default_rng(4)
    gen, real = images(24, 128, rng), images(24, 0, rng)
    kw = dict(backbone="cnn", image_size=16, seed=2)
    accs = sca.atiss_sca(gen, real, runs=3, epochs=2, **kw)
    assert len(accs) == 3 and accs == sca.atiss_sca(gen, real, runs=3, epochs=2, **kw)
    assert accs[-1] > 0.9  # separable sets, after 6 epochs
    # hard sets: run 2 of 2 epochs each is the network after 4 epochs, not a new one's 2 epochs
    gen = images(24, 6, rng)
    on = sca.atiss_sca(gen, real, runs=2, epochs=2, **kw)
    assert on[1] == sca.atiss_sca(gen, real, runs=1, epochs=4, **kw)[0]
    fresh = sca.atiss_sca(gen, real, runs=2, epochs=2, independent=True, **kw)
    assert fresh[0] == on[0] and len(fresh) == 2
    with pytest.raises(EvalkitError, match="1 generated and 24 real images give 0 training"):
        sca.atiss_sca(gen[:1], real, runs=1, backbone="cnn")


def test_atiss_runs_with_the_alexnet_backbone(alexnet_file):
    path, _ = alexnet_file
    rng = np.random.default_rng(5)
    gen, real = images(8, 60, rng), images(8, 0, rng)
    accs = sca.atiss_sca(gen, real, runs=2, weights=path, epochs=1, image_size=64, seed=0)
    assert len(accs) == 2 and all(0.0 <= a <= 1.0 for a in accs)
