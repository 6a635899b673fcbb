"""ATISS's repeats of FID and KID on features, clean-fid's KID, and the top-down window per room type."""

from __future__ import annotations

import numpy as np
import pytest

from evalkit.errors import EvalkitError
from evalkit.metrics import distribution, protocol


def feats(n: int, shift: float, rng: np.random.Generator, d: int = 16) -> np.ndarray:
    return rng.normal(size=(n, d)) + shift


def kernel_distance(feats1, feats2, rng, num_subsets=100, max_subset_size=1000):
    """clean-fid 0.1.35's kernel_distance, term for term, with its draws from ``rng``."""
    n = feats1.shape[1]
    m = min(min(feats1.shape[0], feats2.shape[0]), max_subset_size)
    t = 0
    for _ in range(num_subsets):
        x = feats2[rng.choice(feats2.shape[0], m, replace=False)]
        y = feats1[rng.choice(feats1.shape[0], m, replace=False)]
        a = (x @ x.T / n + 1) ** 3 + (y @ y.T / n + 1) ** 3
        b = (x @ y.T / n + 1) ** 3
        t += (a.sum() - np.diag(a).sum()) / (m - 1) - b.sum() * 2 / m
    return float(t / num_subsets / m)


def test_kid_is_clean_fids_kernel_distance():
    rng = np.random.default_rng(0)
    real, synth = feats(40, 0.0, rng), feats(60, 0.3, rng)
    # subsets of 30 of 40 and 60: the same draws give the same number
    ours = protocol.clean_kid(real, synth, rng=np.random.default_rng(5), subsets=20, max_subset_size=30)
    theirs = kernel_distance(real, synth, np.random.default_rng(5), num_subsets=20, max_subset_size=30)
    assert ours == pytest.approx(theirs, rel=1e-10)
    # two sets of one size: every subset is a whole set, computed once
    same = synth[:40]
    assert protocol.clean_kid(real, same, rng=rng) == pytest.approx(kernel_distance(real, same, rng), rel=1e-10)
    # evalkit's KID takes subsets of at most half the smaller set: another number from one definition
    assert protocol.clean_kid(real, same, rng=rng) == pytest.approx(distribution.mmd2_unbiased(same, real))


def test_repeats_draw_with_replacement_and_are_seeded(monkeypatch):
    rng = np.random.default_rng(1)
    real, synth = feats(30, 0.0, rng), feats(50, 0.5, rng)
    a = protocol.atiss_repeats(real, synth, runs=4, rng=np.random.default_rng(7))
    b = protocol.atiss_repeats(real, synth, runs=4, rng=np.random.default_rng(7))
    assert a == b and len(a["fid"]) == len(a["kid"]) == 4
    assert a["fid_std"] > 0 and a["kid_std"] > 0
    assert a["fid_mean"] == pytest.approx(np.mean(a["fid"])) and a["fid_std"] == pytest.approx(np.std(a["fid"]))
    assert (a["runs"], a["n_real"], a["n_synth"], a["kid_subset"]) == (4, 30, 50, 30)
    c = protocol.atiss_repeats(real, synth, runs=4, rng=np.random.default_rng(8))
    assert c["fid"] != a["fid"]
    # each run: len(real) of the generated features, drawn with replacement, against all real ones
    draws = []
    monkeypatch.setattr(protocol, "fid", lambda x, y: draws.append((x, y)) or distribution.fid(x, y))
    protocol.atiss_repeats(real, synth[:30], runs=3, rng=np.random.default_rng(2))
    assert len(draws) == 3 and all(x is draws[0][0] and np.array_equal(x, real) for x, _ in draws)
    draws = [y for _, y in draws]
    assert all(len(d) == 30 for d in draws)
    assert any(len(np.unique(d, axis=0)) < 30 for d in draws)  # repeats within a draw


def test_one_set_against_itself_gives_a_small_fid_and_another_a_large_one():
    rng = np.random.default_rng(3)
    real = feats(200, 0.0, rng)
    same = protocol.atiss_repeats(real, real, runs=3, rng=rng)
    other = protocol.atiss_repeats(real, feats(200, 1.0, rng), runs=3, rng=rng)
    assert same["fid_mean"] < 1.0 < 10.0 < other["fid_mean"]  # 16 dimensions shifted by 1: FID about 16
    assert abs(same["kid_mean"]) < 0.05 < other["kid_mean"]


def test_bad_sizes_are_refused():
    rng = np.random.default_rng(4)
    with pytest.raises(ValueError, match="at least two real"):
        protocol.atiss_repeats(feats(1, 0, rng), feats(5, 0, rng), rng=rng)
    with pytest.raises(ValueError, match="runs must be at least 1"):
        protocol.atiss_repeats(feats(5, 0, rng), feats(5, 0, rng), runs=0, rng=rng)


def test_the_window_of_a_room_type():
    assert protocol.window_for("bedroom") == 3.1 and protocol.window_for("diningroom") == 6.2
    assert protocol.window_for("library") == 3.1
    assert protocol.window_for("kitchen", 4.0) == 4.0  # a stated window for any room type
    with pytest.raises(EvalkitError, match=r"no top-down window for room type 'kitchen'.*\[metrics\] window"):
        protocol.window_for("kitchen")
    with pytest.raises(EvalkitError, match=r"\[metrics\] window: a half side in metres > 0"):
        protocol.window_for("bedroom", -1.0)
