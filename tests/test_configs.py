"""Every run configuration that ships in configs/ and benchmarks/ reads and checks cleanly (but the 3D-FRONT one,
whose paths name a user's copy of the data set and are checked to exist)."""

from __future__ import annotations

from pathlib import Path

import pytest

import evalkit.cli  # noqa: F401  (registers every stage's config section)
from evalkit.config import load_config

ROOT = Path(__file__).parent.parent
CONFIGS = sorted(p for p in [*(ROOT / "configs").glob("*.toml"), *(ROOT / "benchmarks").glob("*.toml")]
                 if not p.name.startswith("train-") and p.name != "paper-3dfront.toml")  # fmt: skip


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_config_loads(path, tmp_path):
    cfg = load_config(path, folder=tmp_path / "run")
    assert cfg.sources, path.name


def test_the_configs_are_found():
    assert {"demo.toml", "metrics_sanity.toml"} <= {p.name for p in CONFIGS}
