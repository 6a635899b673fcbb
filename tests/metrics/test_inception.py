"""Loading the Inception network by path, its checksum line, its input transform and the feature cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evalkit.errors import EvalkitError
from evalkit.metrics import inception


class MeanFeatures(torch.nn.Module):
    """A stand-in with the network's interface: (B, 3, 299, 299) -> (B, 2048)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean((2, 3)).repeat(1, 683)[:, :2048]


@pytest.fixture
def tiny_net(tmp_path):
    path = tmp_path / "tiny.pt"
    torch.jit.script(MeanFeatures()).save(str(path))
    return path


def test_a_different_file_is_named_in_one_line_and_still_used(tiny_net, capsys):
    net = inception.Inception(tiny_net, dev=torch.device("cpu"))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not the reference network's" in err[0] and inception.SHA1 in err[0]
    imgs = np.full((3, 256, 256, 3), 128, dtype=np.uint8)
    f = net.features(imgs)
    assert f.shape == (3, 2048) and np.allclose(f, 0.0)  # (128 - 128) / 128


class ConvNet(torch.nn.Module):
    """Convolutions with batch norm, what the inference passes fold: (B, 3, H, W) -> (B, 2048)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.body = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=4), torch.nn.BatchNorm2d(8), torch.nn.ReLU(),
                                        torch.nn.Conv2d(8, 16, 3, stride=4), torch.nn.BatchNorm2d(16))  # fmt: skip
        for m in self.body:
            if isinstance(m, torch.nn.BatchNorm2d):  # statistics that are not the identity
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x).mean((2, 3)).repeat(1, 128)


def test_channels_last_gives_the_usual_layouts_features(tmp_path):
    path = tmp_path / "conv.pt"
    torch.jit.script(ConvNet().eval()).save(str(path))
    net = inception.Inception(path, dev=torch.device("cpu"))
    imgs = np.random.default_rng(3).integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    fast, plain = net.features(imgs), net.features(imgs, plain=True)
    assert np.abs(plain).max() > 0.1 and np.allclose(fast, plain, rtol=1e-4, atol=1e-5)


def test_missing_or_broken_files_are_one_line_errors(tmp_path):
    with pytest.raises(EvalkitError, match="no such Inception network file"):
        inception.Inception(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a network")
    with pytest.raises(EvalkitError, match="not a TorchScript network"):
        inception.Inception(bad)


def test_tf_bilinear_samples_at_i_times_scale_without_a_half_pixel():
    x = torch.tensor([[[[0.0, 4.0]]]])  # (1, 1, 1, 2)
    out = inception.resize_tf_bilinear(x.expand(1, 1, 2, 2), 4)
    assert out[0, 0, 0].tolist() == [0.0, 2.0, 4.0, 4.0]


def test_the_cache_keeps_features_across_instances(tmp_path):
    cache = inception.FeatureCache(tmp_path)
    f = np.arange(2 * 2048, dtype=np.float32).reshape(2, 2048)
    cache.add(["a", "b"], f)
    again = inception.FeatureCache(tmp_path)
    assert again.missing(["a", "b", "c"]) == ["c"]
    assert np.array_equal(again.get(["b", "a"]), f[::-1])


@pytest.mark.slow
def test_the_shipped_network_is_the_reference_one():
    path = inception.default_path()
    if path is None:
        pytest.skip("evalkit[metrics] is not installed")
    net = inception.Inception(path, dev=torch.device("cpu"))
    assert net.sha1 == inception.SHA1
    imgs = np.random.default_rng(0).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    f = net.features(imgs)
    assert f.shape == (2, 2048) and np.isfinite(f).all() and (f >= 0).all()  # pool3 follows a ReLU
    assert np.allclose(f, net.features(imgs, plain=True), rtol=1e-4, atol=1e-5)  # as in the usual layout
