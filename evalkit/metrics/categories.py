"""Category KL as ATISS reports it: the KL divergence of a source's furniture-category
frequencies from the ground truth's, ``KL(gt || source)``, with 1e-6 added to every frequency.
The one definition in evalkit: the report's category table uses it too."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from evalkit.layout import CATEGORIES, CATEGORY_ID, Layout

FURNITURE = CATEGORIES[3:]  # every category but room, door and window
EPS = 1e-6


def count_matrix(layouts: Sequence[Layout]) -> np.ndarray:
    """``(len(layouts), len(FURNITURE))`` counts of each furniture category per layout."""
    out = np.zeros((len(layouts), len(FURNITURE)), dtype=np.int64)
    for b, lay in enumerate(layouts):
        for o in lay.objects:
            if not o.is_opening:
                out[b, CATEGORY_ID[o.category] - 3] += 1
    return out


def frequencies(counts: np.ndarray) -> np.ndarray:
    """Counts per category (summed over any leading axis) -> frequencies (all zero for none)."""
    total = np.asarray(counts, dtype=float).reshape(-1, len(FURNITURE)).sum(0)
    return total / total.sum() if total.sum() else total


def kl_divergence(p: np.ndarray, q: np.ndarray, eps: float = EPS) -> float:
    """``KL(p || q)`` of two frequency vectors, each smoothed by ``eps`` and renormalised."""
    p = np.asarray(p, dtype=float) + eps
    q = np.asarray(q, dtype=float) + eps
    p, q = p / p.sum(), q / q.sum()
    return float(np.sum(p * np.log(p / q)))
