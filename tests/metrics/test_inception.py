"""Loading the Inception network by path, its checksum line, its FID modes (the resize before it), its
input transform and the feature cache. tests/metrics/test_cleanfid.py compares both modes with clean-fid."""

from __future__ import annotations

import importlib
import importlib.util
import sys

import numpy as np
import pytest
import torch
from PIL import Image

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


def test_modes_are_named_in_the_cache_key_and_a_wrong_one_is_a_one_line_error(tiny_net):
    assert inception.FID_MODES == ("clean", "legacy_tensorflow") and inception.DEFAULT_FID_MODE == "clean"
    nets = {m: inception.Inception(tiny_net, mode=m, dev=torch.device("cpu")) for m in inception.FID_MODES}
    assert inception.Inception(tiny_net).mode == "clean"
    assert [n.cache_key for n in nets.values()] == [f"{nets['clean'].sha1[:12]}-{m}" for m in inception.FID_MODES]
    with pytest.raises(EvalkitError, match="FID mode 'tf' is not one of clean, legacy_tensorflow"):
        inception.Inception(tiny_net, mode="tf")
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\) uint8"):
        nets["clean"].features(np.zeros((1, 8, 8), dtype=np.uint8))


def _cleanfid_rule(img: np.ndarray) -> np.ndarray:
    """clean-fid's resize for mode "clean", written out: (H, W, 3) uint8 -> (299, 299, 3) float32."""
    chans = []
    for c in range(3):
        x = Image.fromarray(img[:, :, c].astype(np.float32), mode="F").resize((299, 299), resample=Image.BICUBIC)
        chans.append(np.asarray(x).clip(0, 255).reshape(299, 299, 1))
    return np.concatenate(chans, axis=2).astype(np.float32)


def test_the_clean_resize_is_pils_bicubic_per_channel_clipped_and_not_rounded():
    rng = np.random.default_rng(1)
    imgs = rng.integers(0, 256, (3, 256, 256, 3), dtype=np.uint8)
    imgs[0] = 0
    imgs[0, 100:150, 100:150] = 255  # a hard edge: bicubic overshoots it on both sides
    out = inception.resize_clean(imgs)
    assert out.shape == (3, 3, 299, 299) and out.dtype == np.float32
    for img, got in zip(imgs, out, strict=True):
        assert np.array_equal(got.transpose(1, 2, 0), _cleanfid_rule(img))
    raw = np.asarray(Image.fromarray(imgs[0, :, :, 0].astype(np.float32)).resize((299, 299), Image.BICUBIC))
    assert raw.min() < -1 and raw.max() > 256  # what the clip removes
    assert out.min() == 0 and out.max() == 255 and (out != np.round(out)).mean() > 0.5


def test_each_mode_feeds_its_resize_scaled_to_the_networks_range(tiny_net):
    imgs = np.random.default_rng(2).integers(0, 256, (2, 40, 50, 3), dtype=np.uint8)
    clean = inception.Inception(tiny_net, mode="clean", dev=torch.device("cpu")).prepare(imgs)
    legacy = inception.Inception(tiny_net, mode="legacy_tensorflow", dev=torch.device("cpu")).prepare(imgs)
    assert clean.shape == legacy.shape == (2, 3, 299, 299)
    assert torch.equal(clean, (torch.from_numpy(inception.resize_clean(imgs)) - 128) / 128)
    tf = inception.resize_tf_bilinear(torch.from_numpy(imgs).permute(0, 3, 1, 2).float(), 299)
    assert torch.equal(legacy, (tf - 128) / 128)
    assert (clean - legacy).abs().max() > 0.05  # the two modes are different inputs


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


needs_openvino = pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="openvino is not installed")


def test_a_wrong_backend_is_a_one_line_error(tiny_net):
    with pytest.raises(EvalkitError, match="Inception backend 'onnx' is not one of torchscript, openvino, auto"):
        inception.Inception(tiny_net, backend="onnx")


@needs_openvino
def test_openvino_gives_torchscripts_features_and_converts_once(tmp_path, monkeypatch):
    path = tmp_path / "conv.pt"
    torch.jit.script(ConvNet().eval()).save(str(path))
    imgs = np.random.default_rng(4).integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
    ts = inception.Inception(path, dev=torch.device("cpu"))
    ov = inception.Inception(path, dev=torch.device("cpu"), backend="openvino", cache=tmp_path / "cache")
    assert ts.backend == "torchscript" and ov.backend == "openvino"
    want = ts.features(imgs)
    assert np.abs(want).max() > 0.1 and np.abs(ov.features(imgs, batch_size=2) - want).max() < 1e-4  # any batch
    version = importlib.import_module("openvino").__version__.split("-")[0]
    kept = [p.relative_to(tmp_path / "cache").as_posix() for p in sorted((tmp_path / "cache").rglob("*"))]
    folder = f"inception-{ts.sha1[:12]}-openvino-{version}"
    assert kept == [folder, f"{folder}/model.bin", f"{folder}/model.xml"]

    def no_conversion(*args):
        raise AssertionError("converted again")

    monkeypatch.setattr(inception, "_convert_openvino", no_conversion)
    again = inception.Inception(path, dev=torch.device("cpu"), backend="auto", cache=tmp_path / "cache")
    assert again.backend == "openvino" and np.abs(again.features(imgs) - want).max() < 1e-4


def test_without_openvino_torchscript_runs_with_a_note_unless_auto(tiny_net, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino raises ImportError
    capsys.readouterr()
    net = inception.Inception(tiny_net, dev=torch.device("cpu"), backend="openvino", cache=tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert net.backend == "torchscript" and len(err) == 2  # the checksum line, then the note
    assert "OpenVINO is not installed (pip install openvino)" in err[1]
    auto = inception.Inception(tiny_net, dev=torch.device("cpu"), backend="auto", cache=tmp_path)
    assert auto.backend == "torchscript" and "OpenVINO" not in capsys.readouterr().err
    assert np.allclose(net.features(np.full((1, 8, 8, 3), 128, np.uint8)), 0.0)


@needs_openvino
def test_a_conversion_that_fails_its_check_is_not_kept(tmp_path, monkeypatch, capsys):
    path = tmp_path / "conv.pt"
    torch.jit.script(ConvNet().eval()).save(str(path))
    monkeypatch.setattr(inception, "OPENVINO_TOLERANCE", -1.0)  # no difference passes, not even none
    net = inception.Inception(path, dev=torch.device("cpu"), backend="openvino", cache=tmp_path / "cache")
    err = capsys.readouterr().err.strip().splitlines()
    assert net.backend == "torchscript" and "its features differ from TorchScript's by" in err[-1]
    assert "runs with TorchScript" in err[-1] and not any((tmp_path / "cache").glob("*/model.xml"))


@pytest.mark.slow
@needs_openvino
def test_the_shipped_network_under_openvino_gives_torchscripts_features(tmp_path):
    from evalkit.datasets import synthetic
    from evalkit.metrics import topdown

    path = inception.default_path()
    if path is None:
        pytest.skip("evalkit[metrics] is not installed")
    imgs = topdown.colorize(topdown.draw_indices(synthetic.generate("bedroom", 3, split="val", seed=0)))
    ov = inception.Inception(path, dev=torch.device("cpu"), backend="openvino", cache=tmp_path)
    assert ov.backend == "openvino"
    want = inception.Inception(path, dev=torch.device("cpu")).features(imgs)
    assert np.abs(ov.features(imgs) - want).max() < 1e-4
