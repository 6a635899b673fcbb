"""What the metrics of one ``evalkit metrics`` run share (:class:`Context`): the options, each
source's layouts, the top-down images (drawn once, written under ``metrics/topdown/``), the
Inception features (computed once, cached by image hash under ``metrics/features/``), the ground
truth resampled from the training split (drawn once) and the plausibility values of every layout
(computed once). A metric asks; the context does each piece of work the first time only.

The ground truth repeats its one layout per variation; it counts once per floor plan here.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from evalkit.errors import EvalkitError
from evalkit.layout import Layout
from evalkit.metrics import base, topdown
from evalkit.run import GROUND_TRUTH, RunFolder, safe_name

RESAMPLED = f"{GROUND_TRUTH}-resampled"  # images of training-split layouts, under metrics/topdown/
HALVINGS = 20  # random halvings of the ground truth's floor plans, where it is compared with itself


def floor_plan(lay: Layout) -> str:
    return str(lay.meta.get("floor_plan_id", lay.id.rsplit("/", 2)[0]))


def variation(lay: Layout) -> int:
    v = lay.meta.get("variation")
    return int(v) if v is not None else int(lay.id.rsplit("/", 1)[-1])


def spread_subset(layouts: Sequence[Layout], n: int | None, seed: int) -> list[Layout]:
    """``n`` layouts spread evenly over the floor plans: each floor plan's variations in a seeded
    order that depends on the floor plan only (so every source keeps the same sets), dealt one
    floor plan after another. All of them, in their order, when ``n`` is None or large enough."""
    if n is None or n >= len(layouts):
        return list(layouts)
    by_fp: dict[str, list[Layout]] = {}
    for lay in layouts:
        by_fp.setdefault(floor_plan(lay), []).append(lay)
    ranked = []
    for fp, lays in by_fp.items():
        key = int(hashlib.sha256(f"{seed}/{fp}".encode()).hexdigest()[:8], 16)
        variations = sorted({variation(x) for x in lays})
        order = np.random.default_rng(key).permutation(len(variations))
        rank = {variations[j]: r for r, j in enumerate(order)}
        ranked.extend((rank[variation(x)], fp, variation(x), x) for x in lays)
    ranked.sort(key=lambda t: t[:3])
    return sorted((t[3] for t in ranked[:n]), key=lambda x: (floor_plan(x), variation(x)))


def unique_ground_truth(layouts: Sequence[Layout]) -> list[Layout]:
    """The ground truth's one layout per floor plan (its file repeats it per variation)."""
    seen: dict[str, Layout] = {}
    for lay in layouts:
        seen.setdefault(floor_plan(lay), lay)
    return list(seen.values())


def halves(groups: Sequence[str], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Indices of a random half of the floor plans named in ``groups``, and of the other half."""
    names = sorted(set(groups))
    pick = set(np.asarray(names)[rng.permutation(len(names))[: len(names) // 2]].tolist())
    mask = np.array([g in pick for g in groups])
    return np.flatnonzero(mask), np.flatnonzero(~mask)


class Context:
    """The shared work of one metrics run (see the module's docstring).

    ``layouts[source]``: the source's layouts the metrics see (``[metrics] layouts``, a subset
    spread over the floor plans; the ground truth once per floor plan); ``sources``: in the run's
    order, the ground truth among them."""

    def __init__(self, run: RunFolder, options, sources: list[str], layouts: dict[str, list[Layout]], *,
                 inception: str | Path | None = None, progress: bool = True):  # fmt: skip
        self.run, self.options, self.sources, self.layouts = run, options, sources, layouts
        self.progress = progress
        self.inception_path = inception or options.inception
        self.folder = run.root / "metrics"
        self.written = 0  # new top-down images
        self.embedded = 0  # new Inception features
        self._images: dict[tuple, tuple[np.ndarray, list[str]]] = {}
        self._net = None
        self._cache = None
        self._train: Any = ...  # the training split, read on first use
        self._plausibility: pd.DataFrame | None = None
        self._memo: dict[str, Any] = {}
        self.times: dict[str, float] = {}

    # --------------------------------------------------------------------------------- small things

    def say(self, message: str) -> None:
        if self.progress:
            print(f"  {message}", flush=True)

    def rng(self, name: str) -> np.random.Generator:
        """A generator of its own for ``name`` (a metric's name), from the run's seed."""
        return base.metric_rng(self.options.seed, name)

    @staticmethod
    def groups(layouts: Sequence[Layout]) -> list[str]:
        """The floor plan of each layout."""
        return [floor_plan(x) for x in layouts]

    row = staticmethod(base.row)

    def mean_row(self, metric: str, source: str, values, **kw) -> dict:
        """A row of the mean of ``values`` (NaN ones left out) with its 80 % normal interval."""
        m, lo, hi, n = base.mean_interval(np.asarray(values, dtype=float))
        return base.row(source, metric, m, lo, hi, n, interval=kw.pop("interval", "80% normal over layouts"),
                        **kw)  # fmt: skip

    def share_row(self, metric: str, source: str, successes: float, n: int, **kw) -> dict:
        p, lo, hi = base.wilson_interval(successes, n)
        return base.row(source, metric, p, lo, hi, n, interval=kw.pop("interval", "80% Wilson"), **kw)

    def generated(self) -> list[str]:
        """Every source but the ground truth."""
        return [s for s in self.sources if s != GROUND_TRUTH]

    def image_layouts(self, source: str) -> list[Layout]:
        """The layouts FID and KID see: ``[metrics] image_layouts`` of the source's, spread over the
        floor plans (the ground truth's all)."""
        lays = self.layouts[source]
        return lays if source == GROUND_TRUTH else spread_subset(lays, self.options.image_layouts, self.options.seed)

    def memo(self, key: str, compute):
        """``compute()``'s value, computed once per run of the stage for ``key``."""
        if key not in self._memo:
            self._memo[key] = compute()
        return self._memo[key]

    def timing(self, part: str, seconds: float) -> None:
        """Record the time a part took, for the stage's closing line."""
        self.times[part] = self.times.get(part, 0.0) + seconds

    def room_type(self) -> str | None:
        """The room type of the run's data set, as its manifest records it."""
        if not self.run.manifest_path.exists():
            return None
        data = json.loads(self.run.manifest_path.read_text(encoding="utf-8")).get("data")
        return data.get("room_type") if isinstance(data, dict) else None

    def window(self) -> float:
        """The half side, in metres, of ATISS's fixed image window: ``[metrics] window``, else
        ATISS's for the run's room type."""
        if self.options.window is not None:
            return float(self.options.window)
        from evalkit.metrics import protocol

        return protocol.window_for(self.room_type())

    def atiss_real(self) -> list[Layout]:
        """The real rooms of ATISS's protocol: the ground truth, the run's evaluated split, once per
        floor plan."""
        return self.layouts[GROUND_TRUTH]

    # --------------------------------------------------------------------------------- images

    def image_path(self, folder: str, lay: Layout) -> Path:
        return self.folder / folder / f"{safe_name(lay.id)}.png"

    def draw(self, source: str, layouts: Sequence[Layout], *, window: float | None = None,
             folder: str | None = None) -> tuple[np.ndarray, list[str]]:  # fmt: skip
        """Palette-index images ``(n, S, S)`` of ``layouts`` and their hashes, drawn once; each is
        written to ``metrics/<folder>/<source>/`` when missing or older than its layouts file.
        ``window``: the half side in metres of a fixed window about the room's centre (ATISS's
        images), None for a frame fitted to each floor plan."""
        from evalkit.metrics.inception import image_hash

        key = (source, window, tuple(x.id for x in layouts))
        if key in self._images:
            return self._images[key]
        size = self.options.image_size
        index = topdown.draw_indices(layouts, size, window=window)
        sub = folder or ("topdown" if window is None else f"topdown-window-{window:g}")
        for lay, img in zip(layouts, index, strict=True):
            path = self.image_path(f"{sub}/{source}", lay)
            src = self.run.layouts_path(source, floor_plan(lay))
            if not path.exists() or (src.exists() and path.stat().st_mtime_ns < src.stat().st_mtime_ns):
                topdown.save_png(img, path)
                self.written += 1
        out = index, [image_hash(img, topdown.PALETTE) for img in index]
        self._images[key] = out
        return out

    # --------------------------------------------------------------------------------- features

    @property
    def net(self):
        if self._net is None:
            from evalkit.metrics.inception import FeatureCache, Inception

            o = self.options
            self._net = Inception(self.inception_path, mode=o.fid_mode, backend=o.inception_backend)
            self._cache = FeatureCache(self.folder / "features" / self._net.cache_key)
        return self._net

    @property
    def method(self) -> str:
        """How the features are computed, as ``metrics.csv``'s ``method`` column says it."""
        return f"clean-fid {self.options.fid_mode}"

    def embed(self, sets: Sequence[tuple[str, Sequence[Layout], float | None]]) -> None:
        """Compute the Inception features of every image of ``sets`` (``(source, layouts, window)``)
        not cached yet, saying first how many there are and, after the first batch, how long they
        will take."""
        net = self.net
        todo: dict[str, np.ndarray] = {}
        total = 0
        for source, lays, window in sets:
            index, hashes = self.draw(source, lays, window=window)
            total += len(hashes)
            for h, i in zip(hashes, index, strict=True):
                if h not in self._cache.table and h not in todo:
                    todo[h] = i
        if not todo:
            self.say(f"inception: all {total} images' features cached ({self.options.fid_mode})")
            return
        if self.progress:
            print(f"  inception ({self.options.fid_mode}, {net.backend} on {net.device}): {len(todo)} images to embed "
                  f"({total - len(todo)} of {total} cached)", flush=True)  # fmt: skip
        hashes = list(todo)
        step, t0 = 32, time.perf_counter()
        for i in range(0, len(hashes), step):
            part = hashes[i : i + step]
            self._cache.add(part, net.features(topdown.colorize(np.stack([todo[h] for h in part]))))
            self.embedded += len(part)
            if i == 0 and len(hashes) > step and self.progress:
                rate = len(part) / max(time.perf_counter() - t0, 1e-9)
                print(f"  inception: {rate:.1f} images/s, about {_duration((len(hashes) - step) / rate)} "
                      "for the rest", flush=True)  # fmt: skip
        if self.progress:
            dt = time.perf_counter() - t0
            print(f"  inception: {len(hashes)} images in {dt:.1f} s ({len(hashes) / max(dt, 1e-9):.1f}/s)", flush=True)

    def features(self, source: str, layouts: Sequence[Layout], *, window: float | None = None) -> np.ndarray:
        """Inception features ``(n, 2048)`` of the layouts' images (computed where not cached)."""
        hashes = self.draw(source, layouts, window=window)[1]
        self.net  # noqa: B018  (loads the network and its feature cache on first use)
        if self._cache.missing(hashes):
            self.embed([(source, layouts, window)])
        return self._cache.get(hashes)

    # --------------------------------------------------------------------------------- real rooms

    def resampled(self) -> list[Layout] | None:
        """As many layouts of the run's data set's training split as the ground truth has (a seeded
        subset; fewer when it has fewer), another sample of the same distribution; None when the
        run's data set has no training split or the run evaluates that split."""
        return self.training(len(self.layouts[GROUND_TRUTH]))

    def training(self, n: int) -> list[Layout] | None:
        """``n`` training-split layouts: a seeded subset (a smaller request a subset of a larger
        one), in the split's order; the split is read once."""
        if self._train is ...:
            self._train = training_split(self.run)
        if self._train is None or n <= 0:
            return None if self._train is None else []
        order = np.random.default_rng(self.options.seed).permutation(len(self._train))[:n]
        return [self._train[i] for i in sorted(order)]

    # --------------------------------------------------------------------------------- plausibility

    def plausibility(self) -> pd.DataFrame:
        """The plausibility values of every layout of every source (one row each:
        ``id, source, floor_plan_id, variation`` and :data:`evalkit.metrics.plausibility.COLUMNS`),
        computed once and written to ``metrics/geometry.csv``."""
        if self._plausibility is None:
            from evalkit.io import atomic_write
            from evalkit.metrics import plausibility

            o = self.options
            cfg = plausibility.PlausibilityConfig(o.person_radius, o.cell, o.window_depth)
            frames = []
            for s in self.sources:
                vals = plausibility.evaluate(self.layouts[s], cfg)
                frames.append(pd.DataFrame({"id": [x.id for x in self.layouts[s]], "source": s,
                                            "floor_plan_id": self.groups(self.layouts[s]),
                                            "variation": [variation(x) for x in self.layouts[s]], **vals}))  # fmt: skip
                self.say(f"plausibility {s}: {len(self.layouts[s])} layouts")
            self._plausibility = pd.concat(frames, ignore_index=True)
            with atomic_write(self.folder / "geometry.csv") as fh:
                self._plausibility.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")
        return self._plausibility

    def plausibility_of(self, source: str) -> pd.DataFrame:
        table = self.plausibility()
        return table[table["source"] == source]


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def training_split(run: RunFolder) -> list[Layout] | None:
    """The run's data set's training split: more real rooms, from the same distribution as the
    ground truth; None when the run's data set (as its manifest records it) has none, or the run
    evaluates the training split."""
    from evalkit import datasets

    data = None
    if run.manifest_path.exists():  # the checked [data] section the generate stage ran with
        data = json.loads(run.manifest_path.read_text(encoding="utf-8")).get("data")
    if not isinstance(data, dict) or data.get("split", "val") == "train":
        return None
    data = {k: v for k, v in data.items() if k not in ("hash", "floor_plans")}
    try:
        train = datasets.load(data, "train")
    except (EvalkitError, OSError, KeyError, ValueError) as exc:
        print(f"evalkit: note: no training split to draw more real rooms from ({exc})", file=sys.stderr)
        return None
    return train or None
