"""FID and KID against direct computations on random features."""

from __future__ import annotations

import numpy as np
import pytest

from evalkit.metrics import distribution


def direct_fid(x: np.ndarray, y: np.ndarray) -> float:
    """FID by eigendecompositions alone: tr (S1 S2)^½ = tr (S1^½ S2 S1^½)^½."""
    m1, m2 = x.mean(0), y.mean(0)
    s1, s2 = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
    w, v = np.linalg.eigh(s1)
    r1 = (v * np.sqrt(np.clip(w, 0, None))) @ v.T
    inner = np.linalg.eigvalsh(r1 @ s2 @ r1)
    return float(((m1 - m2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * np.sqrt(np.clip(inner, 0, None)).sum())


@pytest.fixture
def feats():
    rng = np.random.default_rng(0)
    mix = rng.normal(size=(16, 16))
    return rng.normal(size=(300, 16)) @ mix, rng.normal(size=(250, 16)) @ mix * 1.3 + 0.5


def test_fid_of_a_set_with_itself_is_zero(feats):
    x, _ = feats
    assert distribution.fid(x, x) == pytest.approx(0.0, abs=1e-6)
    assert distribution.fid(x[:10], x[:10]) == pytest.approx(0.0, abs=1e-6)  # fewer images than dimensions


def test_fid_grows_with_a_shift_as_its_formula_says(feats):
    x, _ = feats
    values = [distribution.fid(x, x + delta) for delta in (0.0, 0.1, 0.5, 1.0)]
    assert values == sorted(values)
    # equal covariances: FID is the squared distance of the means, delta² per dimension
    assert values[-1] == pytest.approx(16 * 1.0**2, rel=1e-6)


def test_fid_matches_a_direct_numpy_computation(feats):
    x, y = feats
    assert distribution.fid(x, y) == pytest.approx(direct_fid(x, y), rel=1e-6)  # n > d: scipy sqrtm
    s = distribution.fid_from_stats(*distribution.feature_stats(x), *distribution.feature_stats(y))
    assert s == pytest.approx(direct_fid(x, y), rel=1e-6)


def test_the_low_rank_identity_matches_with_fewer_images_than_dimensions():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(12, 40)), rng.normal(size=(9, 40)) + 0.3
    assert distribution.fid(x, y) == pytest.approx(direct_fid(x, y), rel=1e-6)


def test_kid_is_the_unbiased_mmd_and_near_zero_for_one_distribution():
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(6, 5)), rng.normal(size=(7, 5)) + 1.0
    k = lambda a, b: (a @ b / 5 + 1) ** 3  # noqa: E731
    xx = np.mean([k(x[i], x[j]) for i in range(6) for j in range(6) if i != j])
    yy = np.mean([k(y[i], y[j]) for i in range(7) for j in range(7) if i != j])
    xy = np.mean([k(a, b) for a in x for b in y])
    assert distribution.mmd2_unbiased(x, y) == pytest.approx(xx + yy - 2 * xy, rel=1e-9)
    a, b = rng.normal(size=(400, 8)), rng.normal(size=(400, 8))
    mean, sd, size = distribution.kid(a, b, subsets=50, subset_size=100, rng=np.random.default_rng(0))
    assert size == 100 and abs(mean) < 2 * sd
    far, _, _ = distribution.kid(a, b + 1.0, subsets=50, subset_size=100, rng=np.random.default_rng(0))
    assert far > 10 * sd


def test_the_fid_interval_brackets_the_value_for_a_shifted_set():
    rng = np.random.default_rng(3)
    groups = [f"fp{i}" for i in range(40)]
    x, y = rng.normal(size=(40, 8)), rng.normal(size=(40, 8)) + 1.0
    value, low, high = distribution.fid_interval(x, y, groups, groups, replicates=200, rng=np.random.default_rng(0))
    assert low < value < high and value == pytest.approx(distribution.fid(x, y))
    assert low > 4  # the shift alone is 8


def test_fid_infinity_removes_the_small_n_bias_that_plain_fid_has():
    rng = np.random.default_rng(5)
    d, n = 32, 60
    x, y = rng.normal(size=(n, d)), rng.normal(size=(n, d))  # one distribution: the true FID is 0
    plain = distribution.fid(x, y)
    inf, lo, hi = distribution.fid_infinity_interval(x, y, [f"a{i}" for i in range(n)], [f"b{i}" for i in range(n)],
                                                     replicates=20, rng=rng)  # fmt: skip
    assert plain > 8  # its bias at this n (about 10 here)
    assert lo <= 0 <= hi and abs(inf) < plain / 4
    # a shift of 1 in every dimension: the true FID is d, which FID∞ finds and plain FID overshoots
    z = rng.normal(size=(n, d)) + 1.0
    shifted = distribution.fid_infinity(x, z, rng=rng)
    assert abs(shifted - d) < abs(distribution.fid(x, z) - d) and abs(shifted - d) < 0.35 * d


def test_fid_interval_without_shared_floor_plans_draws_each_side_alone(feats):
    x, y = feats
    value, lo, hi = distribution.fid_interval(x[:40], y[:40], [f"a{i}" for i in range(40)],
                                              [f"b{i}" for i in range(40)], replicates=30,
                                              rng=np.random.default_rng(0))  # fmt: skip
    assert lo < value < hi


def test_fid_excess_holds_zero_as_often_as_its_interval_says_where_plain_fid_is_far_from_it():
    # two samples of one distribution, far fewer than the dimensions (as in a demo): plain FID sits
    # well above 0, its excess over the permutation null is 0 within its 80 % range about 80 % of the time
    rng = np.random.default_rng(11)
    d, held, plain = 64, 0, []
    trials = 60
    for _ in range(trials):
        x, y = rng.normal(size=(16, d)), rng.normal(size=(24, d))
        value, lo, hi = distribution.fid_excess(x, y, permutations=100, rng=rng)
        assert lo <= value <= hi
        held += lo <= 0 <= hi
        plain.append(distribution.fid(x, y))
    assert 0.65 <= held / trials <= 0.93
    assert min(plain) > 20  # the bias of plain FID at these sizes


def test_fid_excess_finds_a_shift_and_grows_with_it():
    rng = np.random.default_rng(12)
    x, y = rng.normal(size=(24, 32)), rng.normal(size=(24, 32))
    values = []
    for shift in (0.5, 1.0, 2.0):
        value, lo, hi = distribution.fid_excess(x, y + shift, permutations=100, rng=np.random.default_rng(0))
        assert lo > 0
        values.append(value)
    assert values[0] < values[1] < values[2]
    null = distribution.fid_null(x, y, permutations=50, rng=np.random.default_rng(0))
    assert null.shape == (50,) and (null > 0).all()
