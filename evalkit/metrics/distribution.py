"""FID and KID between two sets of image features, with intervals.

- FID (Heusel et al. 2017): ``|mu1 - mu2|² + tr(S1 + S2 - 2 (S1 S2)^½)`` with the matrix square
  root from :func:`scipy.linalg.sqrtm` (:func:`fid_from_stats`). With fewer images than feature
  dimensions, as in a small run, both covariances are of low rank and ``sqrtm`` is ill-posed; there
  :func:`fid` uses the exact identity ``tr (S1 S2)^½ = ‖A Bᵀ‖_* / √((n1-1)(n2-1))`` (A, B the
  centred features; the nuclear norm is the sum of singular values), which is the same number
  (tests check both against each other) at the cost of an ``n1 × n2`` SVD.
- KID (Bińkowski et al. 2018): the unbiased MMD² with the kernel ``(x·y / d + 1)³``, averaged
  over random subsets, with its standard deviation over them.

- FID∞ (Chong & Forsyth 2020, "Effectively Unbiased FID and Inception Score and where to find
  them"): FID is biased upward by about ``k / n``; FID at several subset sizes, fitted by a line in
  ``1/n`` and read at ``1/n = 0``, removes that leading term (:func:`fid_infinity`). Both sides
  are subsampled here by the same fraction (the ground truth is small too), and the abscissa is
  ``1/n1 + 1/n2``. Its interval comes from half-samples (:func:`fid_infinity_interval`).

- FID excess (:func:`fid_excess`): FID minus the FID that two samples of one distribution give
  at the same sizes, estimated by splitting the pooled images at random into sides of the two
  sizes (a permutation null). Its interval ``[fid - q_hi, fid - q_lo]`` from the null's central
  quantiles holds 0 with the interval's probability when both sides come from one distribution,
  at any n: a calibrated "as alike as two samples of the same rooms", where FID∞'s line in 1/n
  is not yet straight (n far below FID's 2,048 dimensions). Where the sides differ, the pooled
  null is a mixture's, wider than either side's, so the excess errs towards 0 and more so for a
  source whose own images spread more: it says whether two sets differ at this n, not which of
  several differs most (FID and KID rank).

FID is biased upward at small n; KID, FID excess and FID∞ are not (FID∞ to first order, and only
once n is large). Every value goes out with its n.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg


def feature_stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (d,) and covariance (d, d) of features ``x : (n, d)``."""
    x = np.asarray(x, dtype=np.float64)
    return x.mean(0), np.cov(x, rowvar=False)


def fid_from_stats(mu1: np.ndarray, s1: np.ndarray, mu2: np.ndarray, s2: np.ndarray) -> float:
    """The usual formula; ``sqrtm`` of ``S1 S2``, retried with a small ridge when it is not finite."""
    diff = mu1 - mu2
    covmean = scipy.linalg.sqrtm(s1 @ s2)
    if not np.isfinite(covmean).all():
        ridge = np.eye(s1.shape[0]) * 1e-6
        covmean = scipy.linalg.sqrtm((s1 + ridge) @ (s2 + ridge))
    covmean = np.real(covmean)
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))


def fid(x: np.ndarray, y: np.ndarray) -> float:
    """FID between features ``x : (n1, d)`` and ``y : (n2, d)`` (n1, n2 >= 2)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(x) < 2 or len(y) < 2:
        raise ValueError(f"FID needs at least two images on each side, got {len(x)} and {len(y)}")
    d = x.shape[1]
    if min(len(x), len(y)) > d:
        return fid_from_stats(*feature_stats(x), *feature_stats(y))
    a, b = x - x.mean(0), y - y.mean(0)
    diff = x.mean(0) - y.mean(0)
    c1, c2 = len(x) - 1, len(y) - 1
    nuclear = np.linalg.svd(a @ b.T, compute_uv=False).sum()
    value = diff @ diff + (a * a).sum() / c1 + (b * b).sum() / c2 - 2 * nuclear / np.sqrt(c1 * c2)
    return float(max(value, 0.0))


def _groups(labels: Sequence) -> tuple[list, dict]:
    index: dict = {}
    for i, g in enumerate(labels):
        index.setdefault(g, []).append(i)
    return list(index), index


def fid_interval(x: np.ndarray, y: np.ndarray, x_groups: Sequence, y_groups: Sequence, *, replicates: int,
                 rng: np.random.Generator, level: float = 0.8) -> tuple[float, float, float]:  # fmt: skip
    """``(fid, low, high)``: FID and a bootstrap interval over groups (floor plans), centred on it.

    Each replicate draws floor plans with replacement and takes every image of the drawn floor
    plans on both sides (a paired draw: both sides see the same floor plans; where the sides share
    no floor plans, each side's own are drawn). Repeated images push
    bootstrap FIDs up, so their own centre is not used: the interval is the spread of their central
    ``level`` share about their mean, laid around the value, ``[fid - (m - q_lo), fid + (q_hi - m)]``,
    clipped at 0. It says how much FID moves with the floor plans drawn, not how biased it is.
    """
    value = fid(x, y)
    gx, ix = _groups(x_groups)
    gy, iy = _groups(y_groups)
    shared = [g for g in gx if g in iy]
    reps = []
    for _ in range(replicates):
        if len(shared) >= 2:
            pick = rng.integers(len(shared), size=len(shared))
            sx = np.concatenate([ix[shared[p]] for p in pick])
            sy = np.concatenate([iy[shared[p]] for p in pick])
        else:  # no floor plans in common (the ground truth against another split): each side alone
            sx = np.concatenate([ix[gx[p]] for p in rng.integers(len(gx), size=len(gx))])
            sy = np.concatenate([iy[gy[p]] for p in rng.integers(len(gy), size=len(gy))])
        if len(set(sx.tolist())) < 2 or len(set(sy.tolist())) < 2:
            continue
        reps.append(fid(x[sx], y[sy]))
    if not reps:
        return value, float("nan"), float("nan")
    q_lo, q_hi = np.quantile(reps, [(1 - level) / 2, (1 + level) / 2])
    m = float(np.mean(reps))
    return value, float(max(value - (m - q_lo), 0.0)), float(value + (q_hi - m))


def fid_infinity(x: np.ndarray, y: np.ndarray, *, rng: np.random.Generator, points: int = 10,
                 smallest: float = 0.3) -> float:  # fmt: skip
    """FID extrapolated to infinitely many images on both sides.

    ``points`` subsets take the fractions of each set spaced evenly in ``1/fraction`` from 1 down to
    ``smallest`` (at least two images a side), drawn without replacement; the FIDs are fitted by
    least squares as ``a + b (1/n1 + 1/n2)`` and ``a`` is returned. It is not clipped at 0: an
    estimate of a distance of 0 is as often below 0 as above."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if min(len(x), len(y)) < 4:
        raise ValueError(f"FID-infinity needs at least four images a side, got {len(x)} and {len(y)}")
    low = max(smallest, 2 / min(len(x), len(y)))
    t, v = [], []
    for f in 1 / np.linspace(1, 1 / low, points):
        m1, m2 = max(2, round(f * len(x))), max(2, round(f * len(y)))
        a = x[rng.choice(len(x), m1, replace=False)]
        b = y[rng.choice(len(y), m2, replace=False)]
        t.append(1 / m1 + 1 / m2)
        v.append(fid(a, b))
    slope, intercept = np.polyfit(t, v, 1)
    return float(intercept)


def fid_infinity_interval(x: np.ndarray, y: np.ndarray, x_groups: Sequence, y_groups: Sequence, *,
                          replicates: int, rng: np.random.Generator, points: int = 10,
                          level: float = 0.8) -> tuple[float, float, float]:  # fmt: skip
    """``(fid_inf, low, high)``: FID∞ and a normal interval from half-samples over floor plans.

    Each replicate keeps a random half of the floor plans of both sides together (the same half on
    both sides where they share floor plans; about half of each where they do not), without
    replacement, and computes FID∞ on it. A half drawn without replacement from ``n`` has the
    variance of the full estimate (the finite-population factor ``1/(n/2) - 1/n = 1/n``: the
    delete-half jackknife), so the spread of the replicates is the
    estimate's standard error; the interval is ``value ± z · sd``."""
    from scipy import stats

    value = fid_infinity(x, y, rng=rng, points=points)
    names = sorted(set(x_groups) | set(y_groups), key=str)
    gx, gy = np.asarray(x_groups, dtype=object), np.asarray(y_groups, dtype=object)
    reps = []
    for _ in range(replicates):
        half = set(np.asarray(names, dtype=object)[rng.permutation(len(names))[: len(names) // 2]].tolist())
        sx = np.flatnonzero([g in half for g in gx])
        sy = np.flatnonzero([g in half for g in gy])
        if min(len(sx), len(sy)) >= 4:
            reps.append(fid_infinity(x[sx], y[sy], rng=rng, points=points))
    if len(reps) < 2:
        return value, float("nan"), float("nan")
    half_width = float(stats.norm.ppf((1 + level) / 2) * np.std(reps, ddof=1))
    return value, value - half_width, value + half_width


def fid_null(x: np.ndarray, y: np.ndarray, *, permutations: int, rng: np.random.Generator) -> np.ndarray:
    """FIDs of ``permutations`` random splits of the pooled ``x`` and ``y`` into sides of their
    sizes: what FID gives at these sizes when both sides come from one distribution."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    pooled, n1 = np.concatenate([x, y]), len(x)
    out = np.empty(permutations)
    for i in range(permutations):
        order = rng.permutation(len(pooled))
        out[i] = fid(pooled[order[:n1]], pooled[order[n1:]])
    return out


def fid_excess(x: np.ndarray, y: np.ndarray, *, permutations: int, rng: np.random.Generator,
               level: float = 0.8) -> tuple[float, float, float]:  # fmt: skip
    """``(excess, low, high)``: FID minus the mean of its permutation null (:func:`fid_null`), and
    the interval ``[fid - q_hi, fid - q_lo]`` from the null's central ``level`` quantiles."""
    if min(len(x), len(y)) < 2:
        raise ValueError(f"FID excess needs at least two images on each side, got {len(x)} and {len(y)}")
    value = fid(x, y)
    null = fid_null(x, y, permutations=permutations, rng=rng)
    q_lo, q_hi = np.quantile(null, [(1 - level) / 2, (1 + level) / 2])
    return value - float(null.mean()), value - float(q_hi), value - float(q_lo)


def mmd2_unbiased(x: np.ndarray, y: np.ndarray) -> float:
    """Unbiased MMD² of two sets with the cubic polynomial kernel ``(x·y / d + 1)³``."""
    d = x.shape[1]
    m, n = len(x), len(y)
    kxx = (x @ x.T / d + 1) ** 3
    kyy = (y @ y.T / d + 1) ** 3
    kxy = (x @ y.T / d + 1) ** 3
    return float((kxx.sum() - np.trace(kxx)) / (m * (m - 1)) + (kyy.sum() - np.trace(kyy)) / (n * (n - 1))
                 - 2 * kxy.mean())  # fmt: skip


def kid(x: np.ndarray, y: np.ndarray, *, subsets: int = 100, subset_size: int = 1000,
        rng: np.random.Generator) -> tuple[float, float, int]:  # fmt: skip
    """``(mean, std, size)`` of the unbiased MMD² over ``subsets`` random subsets of ``size``
    images from each side; the size is at most half the smaller set, so subsets differ."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    size = int(min(subset_size, len(x) // 2, len(y) // 2))
    if size < 2:
        raise ValueError(f"KID needs at least four images on each side, got {len(x)} and {len(y)}")
    vals = [mmd2_unbiased(x[rng.choice(len(x), size, replace=False)], y[rng.choice(len(y), size, replace=False)])
            for _ in range(subsets)]  # fmt: skip
    return float(np.mean(vals)), float(np.std(vals, ddof=1)), size
