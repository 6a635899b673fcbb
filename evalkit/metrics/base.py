"""The metric plug-in interface: a :class:`Metric` names itself, declares its options and how the
report shows it, and computes its rows of ``metrics.csv`` from a shared :class:`Context` (which
draws each image, computes each feature and resamples the ground truth once, whichever metrics ask).

Metrics are found as samplers are (:mod:`evalkit.registry`): the built-in ones by name, third-party
ones through the entry-point group ``evalkit.metrics`` or named ``package.module:Class``.
:func:`check_metric` names what a class lacks.

A minimal metric (README, "Add a metric")::

    from evalkit.metrics.base import Metric

    class ObjectCount(Metric):
        name = "object_count"
        label = "objects per layout"
        better = "higher"
        figure = "plausibility"

        def compute(self, ctx):
            return [ctx.mean_row(self.name, s, [len(x.furniture) for x in ctx.layouts[s]])
                    for s in ctx.sources]
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from evalkit.config import Key
from evalkit.registry import Registry

if TYPE_CHECKING:  # pragma: no cover
    from evalkit.metrics.context import Context

ENTRY_POINT_GROUP = "evalkit.metrics"
BETTER = ("lower", "higher", "target")
FIGURES = ("distribution", "sca", "plausibility")
COLUMNS = ("source", "metric", "value", "ci_low", "ci_high", "n", "protocol", "method", "interval")
"""The columns of ``metrics.csv``: one row per source, metric and protocol. ``protocol`` is
``evalkit`` (the value with evalkit's interval) or ``atiss`` (ATISS's protocol: the mean of its
runs ± one standard deviation); ``method`` says how the number was computed where there is more
than one way (the FID mode, the scene classifier); ``interval`` what ``ci_low``..``ci_high`` is."""

Z80 = 1.2815515655446004


class Metric:
    """One metric of ``evalkit metrics``. Subclasses set the class attributes and ``compute``.

    - ``name``: the row name in ``metrics.csv`` (lower-case, ``[a-z0-9_]``);
    - ``label``: how the report names it; ``better``: ``"lower"``, ``"higher"`` or ``"target"``
      (best at ``target``, e.g. SCA at 0.5); ``figure``: the report's chart it joins
      (``distribution``, ``sca``, ``plausibility``) or None for a table row only;
      ``scale``/``scale_label``: how the report shows it (KID ×10³), the CSV keeps the raw value;
      ``reference``: a line the chart draws (0 for FID excess, 0.5 for SCA);
    - ``describe``: one sentence the report's text gives about it;
    - ``options``: its keys of the ``[metrics]`` section (:class:`evalkit.config.Key`), read into
      ``ctx.options`` beside the shared ones; a key name may be taken by one metric only;
    - ``default``: computed unless ``[metrics] metrics`` names others.

    ``prepare(ctx)`` runs for every chosen metric before any ``compute`` (to start slow work in the
    background), ``images(ctx)`` names the images to embed, ``compute(ctx)`` returns its rows
    (:func:`row`, or ``ctx.mean_row``/``ctx.share_row``), ``close()`` always runs.
    """

    name: ClassVar[str] = ""
    label: ClassVar[str] = ""
    better: ClassVar[str] = "lower"
    target: ClassVar[float | None] = None
    figure: ClassVar[str | None] = None
    scale: ClassVar[float] = 1.0
    scale_label: ClassVar[str] = ""
    reference: ClassVar[float | None] = None
    describe: ClassVar[str] = ""
    options: ClassVar[Mapping[str, Key]] = {}
    default: ClassVar[bool] = True

    @classmethod
    def check_options(cls, values: Mapping[str, Any]) -> tuple[str, str] | None:
        """``(key, message)`` when the checked ``[metrics]`` values do not go together for this
        metric (optional; each key's own type and bounds are checked by its ``Key``)."""
        return None

    def prepare(self, ctx: Context) -> None:
        """Start work that can run beside the other metrics (optional)."""

    def images(self, ctx: Context) -> list[tuple[str, Sequence, float | None]]:
        """``(source, layouts, window)`` of the images whose Inception features ``compute`` will ask
        for (optional): the stage embeds them all at once, first, and says how long it will take."""
        return []

    def compute(self, ctx: Context) -> list[dict]:
        raise NotImplementedError

    def close(self) -> None:
        """Release what ``prepare`` started (optional)."""


BUILTIN = {
    "fid": "evalkit.metrics.builtin.fid:FID",
    "fid_excess": "evalkit.metrics.builtin.fid_excess:FIDExcess",
    "fid_inf": "evalkit.metrics.builtin.fid_inf:FIDInfinity",
    "kid": "evalkit.metrics.builtin.kid:KID",
    "sca": "evalkit.metrics.builtin.sca:SCA",
    "ckl": "evalkit.metrics.builtin.ckl:CategoryKL",
    "navigability": "evalkit.metrics.builtin.navigability:Navigability",
    "access_reachable": "evalkit.metrics.builtin.access_reachable:AccessReachable",
    "valid_navigable": "evalkit.metrics.builtin.valid_navigable:ValidNavigable",
    "reachable": "evalkit.metrics.builtin.reachable:Reachable",
    "opening_clearance": "evalkit.metrics.builtin.opening_clearance:OpeningClearance",
    "out_of_bounds": "evalkit.metrics.builtin.out_of_bounds:OutOfBounds",
}
"""The built-in metrics, in the order ``metrics.csv`` gives them (plug-ins follow, by name)."""

REGISTRY = Registry("metric", ENTRY_POINT_GROUP, BUILTIN)


def names() -> list[str]:
    """Every known metric: the built-in ones in their order, then the others by name."""
    return list(BUILTIN) + [n for n in REGISTRY.names() if n not in BUILTIN]


def resolve(name: str) -> type[Metric]:
    cls = REGISTRY.resolve(name)
    problems = check_metric(cls)
    if problems:
        from evalkit.errors import EvalkitError

        raise EvalkitError(f"metric {name!r} ({cls.__module__}.{cls.__qualname__}): {'; '.join(problems)}")
    return cls


def register(name: str, target: str | type, *, replace: bool = False) -> None:
    """Register a metric class (or a lazy ``"module:Class"``) under ``name`` at run time."""
    REGISTRY.register(name, target, replace=replace)


def defaults() -> tuple[str, ...]:
    """The metrics a run computes unless ``[metrics] metrics`` says otherwise."""
    return tuple(n for n in BUILTIN if resolve(n).default)


def check_metric(cls: Any) -> list[str]:
    """What ``cls`` lacks to be a metric (empty when nothing)."""
    if not (isinstance(cls, type) and issubclass(cls, Metric)):
        return ["is not a subclass of evalkit.metrics.base.Metric"]
    out = []
    if not cls.name or not cls.name.replace("_", "").isalnum() or cls.name != cls.name.lower():
        out.append(f"name must be lower-case letters, digits and _, got {cls.name!r}")
    if not cls.label:
        out.append("has no label")
    if cls.better not in BETTER:
        out.append(f"better must be one of {', '.join(BETTER)}, got {cls.better!r}")
    if cls.figure is not None and cls.figure not in FIGURES:
        out.append(f"figure must be one of {', '.join(FIGURES)} or None, got {cls.figure!r}")
    if cls.compute is Metric.compute:
        out.append("does not implement compute(ctx)")
    for key, spec in dict(cls.options).items():
        if not isinstance(spec, Key):
            out.append(f"option {key!r} is not an evalkit.config.Key")
    return out


# ---------------------------------------------------------------------------------------------- rows


def row(source: str, metric: str, value: float, low: float, high: float, n: int, *, protocol: str = "evalkit",
        method: str = "", interval: str = "") -> dict:  # fmt: skip
    """One row of ``metrics.csv``."""
    return {"source": source, "metric": metric, "value": float(value), "ci_low": float(low), "ci_high": float(high),
            "n": int(n), "protocol": protocol, "method": method, "interval": interval}  # fmt: skip


def mean_interval(values: Sequence[float] | np.ndarray) -> tuple[float, float, float, int]:
    """The mean of the finite values with its 80 % normal interval, and their count."""
    v = np.asarray(values, dtype=float)
    v = v[~np.isnan(v)]
    n = len(v)
    if n == 0:
        return math.nan, math.nan, math.nan, 0
    m = float(v.mean())
    half = Z80 * float(v.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan
    return m, m - half, m + half, n


def wilson_interval(successes: float, n: int, z: float = Z80) -> tuple[float, float, float]:
    """A share with its Wilson score interval (80 % by default): right at 0 % and 100 %, where the
    normal interval collapses to a point."""
    if n <= 0:
        return math.nan, math.nan, math.nan
    p = successes / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return p, max(0.0, centre - half), min(1.0, centre + half)


def metric_rng(seed: int, name: str) -> np.random.Generator:
    """A generator for the metric ``name`` from the run's seed: a metric's numbers do not depend on
    which other metrics ran, or in what order."""
    return np.random.default_rng(int(hashlib.sha256(f"{seed}/{name}".encode()).hexdigest()[:12], 16))


def percentile_row(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean and 10th–90th percentiles of ``values`` (NaN for none)."""
    if not len(values):
        return math.nan, math.nan, math.nan
    lo, hi = np.quantile(values, [0.1, 0.9])
    return float(np.mean(values)), float(lo), float(hi)
