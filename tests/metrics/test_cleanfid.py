"""evalkit's FID modes against clean-fid 0.1.35's own code, on evalkit's top-down PNG files.

clean-fid (``pip install --no-deps clean-fid==0.1.35``, what ``./run.sh test`` installs) reads
the PNG files itself (its ``ResizeDataset``: PIL, ``convert('RGB')``), resizes them with its own
resizer, and computes KID with its own ``compute_kid`` / ``kernel_distance`` and FID with its own
``fid_from_feats`` / ``frechet_distance``. Two things are adapted, both about how it is run here:

- the network file: clean-fid loads NVIDIA's ``inception-2015-12-05.pt``, which cannot be
  downloaded here. :class:`SameNetwork` replaces its ``InceptionV3W`` (``cleanfid.features``) by one
  that loads ``default_1.pt`` (the same 2015 TensorFlow Inception): ``layers`` is that file's
  ``net.layers``, and ``base`` does what the forward of NVIDIA's file does with
  ``return_features=True`` (an ``affine_grid`` / ``grid_sample`` bilinear resize to 299², which
  reproduces TensorFlow 1's, then ``(x - 128) / 128`` and ``layers``). clean-fid's own ``forward``
  is kept: mode ``"clean"`` calls ``layers`` after ``(x - 128) / 128``, mode
  ``"legacy_tensorflow"`` calls ``base``;
- torchvision: clean-fid imports it at module import, and torchvision's wheels on PyPI do not
  import beside torch 2.13.0. Where it does not import, a stand-in is put into ``sys.modules``:
  ``transforms.ToTensor`` as torchvision documents it (an ``(H, W, C)`` ndarray to a ``(C, H, W)``
  tensor, uint8 scaled by 1/255, float kept as it is) and empty placeholders for the base classes
  of clean-fid's PyTorch Inception (``models.inception.InceptionA``/``C``/``E``), which these two
  modes never use.

FID: with fewer images than the 2048 feature dimensions both covariances are singular, and
clean-fid's ``frechet_distance`` takes ``scipy.linalg.sqrtm`` of their 2048² product, a minute or
two on two cores. The tests compare clean-fid's ``frechet_distance`` with :func:`distribution.fid`
on the same features at 256 dimensions (singular as well, but quick) and at 16 (well-posed), and
evalkit's FID of evalkit's features with evalkit's FID of clean-fid's features at all 2048; setting
``EVALKIT_FULL_CLEANFID=1`` also runs clean-fid's ``compute_fid`` end to end on the two folders.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import sys
import types
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from evalkit import datasets
from evalkit.metrics import distribution, inception, topdown

ROOMS = 16  # images a folder
VERSION = "0.1.35"
# clean-fid 0.1.35 passes sqrtm a `disp` argument that SciPy deprecates
pytestmark = pytest.mark.filterwarnings("ignore:The `disp` argument is deprecated:DeprecationWarning")


def _torchvision_stand_in() -> dict[str, types.ModuleType]:
    """The modules clean-fid imports from torchvision, as far as these modes use them."""

    class ToTensor:
        def __call__(self, pic):
            a = np.asarray(pic)
            a = a[:, :, None] if a.ndim == 2 else a
            t = torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))
            return t.float().div(255) if t.dtype == torch.uint8 else t

    class Unused(torch.nn.Module):
        def __init__(self, *args, **kwargs):
            raise NotImplementedError("torchvision stand-in: clean-fid's PyTorch Inception is not available")

    tv = types.ModuleType("torchvision")
    tv.__version__ = "0.0"
    tv.transforms = types.ModuleType("torchvision.transforms")
    tv.transforms.ToTensor = ToTensor
    tv.models = types.ModuleType("torchvision.models")
    tv.models.inception = types.ModuleType("torchvision.models.inception")
    for name in ("InceptionA", "InceptionC", "InceptionE"):
        setattr(tv.models.inception, name, type(name, (Unused,), {}))
    tv.models.inception_v3 = Unused
    return {m.__name__: m for m in (tv, tv.transforms, tv.models, tv.models.inception)}


class NvidiaForward(torch.nn.Module):
    """What the forward of NVIDIA's inception-2015-12-05.pt computes with ``return_features=True``,
    around the same ``layers``: a bilinear ``grid_sample`` to 299² (border padding, no corner
    alignment) whose grid is shifted so that output pixel ``i`` samples input coordinate
    ``i · W / 299``, then ``(x - 128) / 128`` and the layers."""

    def __init__(self, layers):
        super().__init__()
        self.layers = layers

    def forward(self, img: torch.Tensor, return_features: bool = False) -> torch.Tensor:
        assert return_features, "only the features of the stand-in network exist"
        b, c, h, w = img.shape
        x = img.to(torch.float32)
        theta = torch.eye(2, 3, device=x.device)
        theta[0, 2] += theta[0, 0] / w - theta[0, 0] / 299
        theta[1, 2] += theta[1, 1] / h - theta[1, 1] / 299
        theta = theta.to(x.dtype).unsqueeze(0).repeat([b, 1, 1])
        grid = F.affine_grid(theta, [b, c, 299, 299], align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
        x = (x - 128) / 128
        return self.layers.forward(x).reshape(-1, 2048).to(torch.float32)


@pytest.fixture(scope="module")
def cleanfid():
    """clean-fid's modules, importing it with the stand-in torchvision where the real one does not import."""
    if importlib.util.find_spec("cleanfid") is None:
        pytest.skip("clean-fid is not installed (pip install --no-deps clean-fid==0.1.35)")
    if importlib.metadata.version("clean-fid") != VERSION:
        pytest.skip(f"clean-fid {importlib.metadata.version('clean-fid')} is installed; these tests pin {VERSION}")
    net_path = inception.default_path()
    if net_path is None:
        pytest.skip("evalkit[metrics] is not installed")
    with pytest.MonkeyPatch.context() as mp:
        try:
            import torchvision  # noqa: F401
        except Exception:  # absent, or a wheel built against another torch
            for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
                mp.delitem(sys.modules, name)
            for name, module in _torchvision_stand_in().items():
                mp.setitem(sys.modules, name, module)
        before = set(sys.modules)
        import cleanfid.features
        import cleanfid.fid
        import cleanfid.inception_torchscript

        class SameNetwork(cleanfid.inception_torchscript.InceptionV3W):
            """clean-fid's wrapper with its forward, around default_1.pt instead of NVIDIA's file."""

            def __init__(self, path, download=True, resize_inside=False):
                torch.nn.Module.__init__(self)
                with warnings.catch_warnings():  # TorchScript's deprecation notice
                    warnings.simplefilter("ignore", DeprecationWarning)
                    net = torch.jit.load(str(net_path), map_location="cpu")
                self.layers = net.eval().net.layers
                self.base = NvidiaForward(self.layers)
                self.resize_inside = resize_inside

        mp.setattr(cleanfid.features, "InceptionV3W", SameNetwork)
        yield cleanfid
        for name in set(sys.modules) - before:  # clean-fid holds the stand-in: it goes with it
            if name.startswith("cleanfid"):
                del sys.modules[name]


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """``{room type: (folder, rgb)}``: synthetic bedrooms and living rooms as evalkit's PNG files
    and as the RGB images evalkit's stage gives the network."""
    root = tmp_path_factory.mktemp("cleanfid")
    out = {}
    for kind in ("bedroom", "livingroom"):
        index = topdown.draw_indices(datasets.load({"kind": "synthetic", "room_type": kind, "rooms": ROOMS}, "val"))
        (root / kind).mkdir()
        for i, img in enumerate(index):
            topdown.save_png(img, root / kind / f"{i:04d}.png")
        out[kind] = (str(root / kind), topdown.colorize(index))
    return out


def _cleanfid_run(cleanfid, folders, mode: str, monkeypatch):
    """clean-fid's KID of the two folders by its ``compute_kid``, and the features it computed on the way."""
    seen = []
    model_fn = cleanfid.features.build_feature_extractor(mode, torch.device("cpu"), use_dataparallel=False)

    def spy(x):
        f = model_fn(x)
        seen.append(f.detach().cpu().numpy())
        return f

    monkeypatch.setattr(cleanfid.fid, "build_feature_extractor", lambda *a, **k: spy)
    np.random.seed(0)  # kernel_distance draws its subsets from numpy's global generator
    kid = cleanfid.fid.compute_kid(folders["bedroom"][0], folders["livingroom"][0], mode=mode, num_workers=0,
                                   batch_size=16, device=torch.device("cpu"), verbose=False,
                                   use_dataparallel=False)  # fmt: skip
    feats = np.concatenate(seen)
    return kid, feats[:ROOMS], feats[ROOMS:]


@pytest.mark.slow
@pytest.mark.parametrize("mode", inception.FID_MODES)
def test_features_fid_and_kid_equal_cleanfids(cleanfid, folders, mode, monkeypatch):
    for folder, rgb in folders.values():  # clean-fid decodes the palette PNG to evalkit's RGB
        assert np.array_equal(np.asarray(Image.open(os.path.join(folder, "0000.png")).convert("RGB")), rgb[0])
    kid, c1, c2 = _cleanfid_run(cleanfid, folders, mode, monkeypatch)
    net = inception.Inception(mode=mode, dev=torch.device("cpu"))
    e1, e2 = net.features(folders["bedroom"][1]), net.features(folders["livingroom"][1])
    assert net.cache_key == f"{inception.SHA1[:12]}-{mode}"

    assert np.abs(c1).max() > 0.5 and np.abs(e1 - c1).max() < 1e-4 and np.abs(e2 - c2).max() < 1e-4

    # KID: clean-fid's subsets of min(n1, n2) images without replacement are the whole sets here,
    # so its value is the unbiased MMD² of the two sets
    assert kid > 0 and abs(distribution.mmd2_unbiased(e1.astype(np.float64), e2.astype(np.float64)) / kid - 1) < 1e-3

    # FID: the convention, clean-fid's frechet_distance against evalkit's on the same features
    # (singular covariances at 256 dimensions, well-posed ones at 16) ...
    for dims in (256, 16):
        theirs = cleanfid.fid.fid_from_feats(c1[:, :dims], c2[:, :dims])
        assert theirs > 0 and abs(distribution.fid(c1[:, :dims], c2[:, :dims]) / theirs - 1) < 1e-3
    # ... and the features: evalkit's FID of its own features and of clean-fid's, at all 2048
    ours, on_theirs = distribution.fid(e1, e2), distribution.fid(c1, c2)
    assert ours > 1 and abs(ours / on_theirs - 1) < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("mode", inception.FID_MODES)
def test_fid_equals_cleanfids_compute_fid(cleanfid, folders, mode):
    # clean-fid's own FID takes a 2048² sqrtm, about 45 s on two cores: the default mode always, the
    # other with EVALKIT_FULL_CLEANFID=1 (its features and FID convention are checked above)
    if mode != inception.DEFAULT_FID_MODE and not os.environ.get("EVALKIT_FULL_CLEANFID"):
        pytest.skip("clean-fid's FID takes a 2048² sqrtm, about 45 s on two cores: set EVALKIT_FULL_CLEANFID=1")
    theirs = cleanfid.fid.compute_fid(folders["bedroom"][0], folders["livingroom"][0], mode=mode, num_workers=0,
                                      batch_size=16, device=torch.device("cpu"), verbose=False,
                                      use_dataparallel=False)  # fmt: skip
    net = inception.Inception(mode=mode, dev=torch.device("cpu"))
    ours = distribution.fid(net.features(folders["bedroom"][1]), net.features(folders["livingroom"][1]))
    assert abs(ours / theirs - 1) < 1e-3
