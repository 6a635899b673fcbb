"""The ATISS adapter: a user's ATISS checkout, config, weights and dataset statistics behind the
evalkit ``Sampler`` interface.

ATISS is imported only when this sampler is built (its library modules, never its scripts). The
floor plan becomes ATISS's 64×64 room mask; the real doors and windows condition the model through
``complete_scene`` when its class list has door/window classes, and only through the mask
otherwise; outputs are converted back to evalkit layouts (de-normalised, re-centred, half-extents
to sizes, ATISS's angle to our theta, class names to our categories).

Conventions (shared/FORMATS.md §2): ATISS's floor is (x, z) with y up; evalkit's (x, y) is ATISS's
(x, z). An ATISS object's local +z maps to ``(sin a, cos a)`` on the floor and evalkit's facing
direction is ``(-sin θ, cos θ)``, so ``θ = -a``. Translations are relative to the floor plan's
centre, which ATISS takes as the middle of the floor plan's bounding box.
"""

from __future__ import annotations

import importlib
import json
import math
import sys
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from evalkit import geometry
from evalkit.datasets.categories import ATISS_CLASSES
from evalkit.errors import EvalkitError
from evalkit.layout import CATEGORY_ID, Condition, FloorPlan, Layout, Object
from evalkit.run import layout_id
from evalkit.samplers import SamplerContext, variation_seed

# ATISS class name -> evalkit category: the table the 3D-FRONT reader uses too, so ground truth and
# ATISS count categories alike. Names not listed (and "start"/"end") are not furniture and are
# dropped with a count in meta.
CLASS_MAP = ATISS_CLASSES
# our category -> the ATISS class that stands for it when we hand ATISS doors and windows
_TO_ATISS = {"door": "door", "window": "window"}

MASK_EXTENT = 3.1  # metres either side of the floor-plan centre
MASK_RENDER = 256
MASK_SIZE = 64
DEFAULT_HEIGHT = {"door": 2.1, "window": 1.2}
START_ROWS = 1  # ATISS puts its start token first in every output
BOX_KEYS = ("class_labels", "translations", "sizes", "angles")


@dataclass(frozen=True)
class Bounds:
    """Normalisation bounds from ``dataset_stats.txt``."""

    translations: tuple[float, ...]  # xmin, ymin, zmin, xmax, ymax, zmax
    sizes: tuple[float, ...]
    angles: tuple[float, float]
    class_labels: tuple[str, ...]

    @classmethod
    def read(cls, path: str | Path) -> Bounds:
        path = Path(path)
        try:
            stats = json.loads(path.read_text())
        except FileNotFoundError:
            raise EvalkitError(f"ATISS dataset statistics not found: {path}") from None
        except ValueError as exc:
            raise EvalkitError(f"{path}: not valid JSON ({exc})") from None
        try:
            b = cls(tuple(map(float, stats["bounds_translations"])), tuple(map(float, stats["bounds_sizes"])),
                    tuple(map(float, stats["bounds_angles"])), tuple(stats["class_labels"]))  # fmt: skip
        except KeyError as exc:
            raise EvalkitError(f"{path}: missing {exc.args[0]!r} (expected ATISS's dataset_stats.txt)") from None
        if len(b.translations) != 6 or len(b.sizes) != 6 or len(b.angles) != 2:
            raise EvalkitError(f"{path}: bounds must have 6, 6 and 2 values")
        return b


def _norm(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return 2 * (v - lo) / (hi - lo) - 1


def _denorm(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return (v + 1) / 2 * (hi - lo) + lo


def floor_centre(plan: FloorPlan) -> tuple[float, float]:
    xmin, ymin, xmax, ymax = plan.bounds
    return (xmin + xmax) / 2, (ymin + ymax) / 2


def room_mask(plan: FloorPlan) -> torch.Tensor:
    """ATISS's room mask ``(1, 1, 64, 64)`` in [0, 1]: the floor in white, rendered on a 6.2 m square
    around the floor-plan centre at 256², column from x and row from z (our y), then resized."""
    cx, cy = floor_centre(plan)
    v = np.asarray(plan.vertices) - (cx, cy)
    g = (np.arange(MASK_RENDER) + 0.5) / MASK_RENDER * 2 * MASK_EXTENT - MASK_EXTENT
    gx, gz = np.meshgrid(g, g)  # gx varies along columns, gz along rows
    pts = torch.from_numpy(np.stack([gx.ravel(), gz.ravel()], -1))[None]
    inside = geometry.points_in_polygon(pts, torch.from_numpy(v)[None])[0].reshape(gx.shape)
    big = (inside.to(torch.float32) * 255.0)[None, None]
    small = torch.nn.functional.interpolate(big, size=(MASK_SIZE, MASK_SIZE), mode="bilinear",
                                            align_corners=False, antialias=True)  # fmt: skip
    return (small / 255.0).clamp(0, 1)


class BoxCodec:
    """Our objects <-> ATISS's normalised box tensors, for one class list and its bounds."""

    def __init__(self, bounds: Bounds):
        self.bounds = bounds
        self.classes = list(bounds.class_labels)
        self.n_classes = len(self.classes)
        t, s = np.asarray(bounds.translations), np.asarray(bounds.sizes)
        self.t_lo, self.t_hi = t[:3], t[3:]
        self.s_lo, self.s_hi = s[:3], s[3:]
        self.a_lo, self.a_hi = bounds.angles
        self.index = {c: i for i, c in enumerate(self.classes)}

    @property
    def conditions_on_openings(self) -> bool:
        return "door" in self.index and "window" in self.index

    def encode(self, objects: Sequence[Object], plan: FloorPlan) -> dict[str, torch.Tensor]:
        """Boxes ``(1, L, ·)`` for ``objects`` (each category must have an ATISS class)."""
        cx, cy = floor_centre(plan)
        L = len(objects)
        labels = torch.zeros(1, L, self.n_classes)
        trans = np.zeros((L, 3))
        sizes = np.zeros((L, 3))
        angles = np.zeros((L, 1))
        for i, o in enumerate(objects):
            name = _TO_ATISS.get(o.category) or next((k for k, v in CLASS_MAP.items() if v == o.category
                                                      and k in self.index), None)  # fmt: skip
            if name is None or name not in self.index:
                raise EvalkitError(f"ATISS's class list has no class for {o.category!r}")
            labels[0, i, self.index[name]] = 1
            h = o.h if o.h is not None else DEFAULT_HEIGHT.get(o.category, 1.0)
            trans[i] = (o.x - cx, h / 2, o.y - cy)
            sizes[i] = (o.w / 2, h / 2, o.d / 2)
            angles[i, 0] = -o.theta
        return {"class_labels": labels,
                "translations": torch.tensor(_norm(trans, self.t_lo, self.t_hi), dtype=torch.float32)[None],
                "sizes": torch.tensor(_norm(sizes, self.s_lo, self.s_hi), dtype=torch.float32)[None],
                "angles": torch.tensor(_norm(angles, self.a_lo, self.a_hi), dtype=torch.float32)[None]}  # fmt: skip

    def names(self, boxes: Mapping[str, torch.Tensor]) -> list[str]:
        """The class name of every box (arg-max of the one-hot labels)."""
        return [self.classes[i] for i in boxes["class_labels"][0].argmax(-1).tolist()]

    def is_end(self, boxes: Mapping[str, torch.Tensor], row: int) -> bool:
        """Whether ``row`` is ATISS's end token (its last class, which ATISS tests for)."""
        return bool(boxes["class_labels"][0, row, self.n_classes - 1] == 1)

    def new_rows(self, boxes: Mapping[str, torch.Tensor], given: int) -> range:
        """The rows ATISS added to ``given`` boxes: ``generate_boxes`` and ``complete_scene`` both
        return the start row, then the given boxes, then what they decoded; a trailing end token is
        not an object, and an output that stopped at ``max_boxes`` has none and loses nothing."""
        length = boxes["class_labels"].shape[1]
        if length < START_ROWS + given:
            raise EvalkitError(f"ATISS returned {length} rows for {given} given boxes and its start row")
        stop = length - 1 if length > START_ROWS + given and self.is_end(boxes, length - 1) else length
        return range(START_ROWS + given, stop)

    def decode(self, boxes: Mapping[str, torch.Tensor], plan: FloorPlan,
               rows: Sequence[int] | None = None) -> tuple[list[Object], list[str]]:  # fmt: skip
        """Objects from the ``rows`` of ATISS boxes (default: every row, as :meth:`encode` makes them).
        Returns the objects and the ATISS class names that have no evalkit category."""
        cx, cy = floor_centre(plan)
        names = self.names(boxes)
        trans = _denorm(boxes["translations"][0].detach().cpu().double().numpy(), self.t_lo, self.t_hi)
        sizes = _denorm(boxes["sizes"][0].detach().cpu().double().numpy(), self.s_lo, self.s_hi)
        angles = _denorm(boxes["angles"][0].detach().cpu().double().numpy(), self.a_lo, self.a_hi)
        objs, unknown = [], []
        for i in range(len(names)) if rows is None else rows:
            cat = CLASS_MAP.get(names[i])
            if cat is None or cat not in CATEGORY_ID:
                unknown.append(names[i])
                continue
            theta = math.remainder(-float(angles[i, 0]), 2 * math.pi)
            objs.append(Object(cat, float(trans[i, 0] + cx), float(trans[i, 2] + cy), float(2 * sizes[i, 0]),
                               float(2 * sizes[i, 2]), theta, float(2 * sizes[i, 1])))  # fmt: skip
        return objs, unknown


def _import_atiss(checkout: Path | None):
    # The checkout stays on sys.path: ATISS imports some of its modules lazily, while generating.
    if checkout is not None and str(checkout) not in sys.path:
        sys.path.insert(0, str(checkout))
    try:
        return importlib.import_module("scene_synthesis.networks")
    except ImportError as exc:
        where = f" from {checkout}" if checkout else ""
        raise EvalkitError(f"ATISS cannot be imported{where} ({exc}); set `atiss = \"/path/to/ATISS\"` "
                           "(the checkout holding scene_synthesis/) in this source's config, "
                           "or install ATISS into this environment") from None


class AtissSampler:
    """ATISS behind evalkit's sampler interface (options: ``atiss``, ``config``, ``weights``,
    ``stats``, ``max_boxes``, ``max_attempts``, ``device``)."""

    name = "atiss"

    def __init__(self, config: str, weights: str, stats: str, atiss: str | None = None, max_boxes: int = 32,
                 max_attempts: int = 10, device: str = "cpu"):  # fmt: skip
        paths = {"config": Path(config), "weights": Path(weights), "stats": Path(stats)}
        for key, p in paths.items():
            if not p.exists():
                raise EvalkitError(f"ATISS {key} file not found: {p} (set `{key} = \"...\"` in this source's config)")
        checkout = Path(atiss) if atiss else None
        if checkout is not None and not (checkout / "scene_synthesis").is_dir():
            raise EvalkitError(f"{checkout} is not an ATISS checkout (it has no scene_synthesis/ folder)")
        try:
            import yaml
        except ImportError:
            raise EvalkitError("reading ATISS's config needs PyYAML: pip install pyyaml") from None
        self.bounds = Bounds.read(paths["stats"])
        self.codec = BoxCodec(self.bounds)
        with open(paths["config"]) as fh:
            self.atiss_config = yaml.safe_load(fh)
        networks = _import_atiss(checkout)
        n = self.codec.n_classes
        self.network, _, _ = networks.build_network(n + 7, n, self.atiss_config, weight_file=str(paths["weights"]),
                                                    device=device)  # fmt: skip
        self.network.eval()
        self.device, self.max_boxes, self.max_attempts = device, int(max_boxes), int(max_attempts)

    @classmethod
    def from_config(cls, options: Mapping[str, Any], context: SamplerContext) -> AtissSampler:
        return cls(**options)

    def _one(self, cond: Condition, v: int, seed: int) -> Layout:
        s = variation_seed(seed, cond.id, v)
        torch.manual_seed(s)
        mask = room_mask(cond.floor_plan).to(self.device)
        with_openings = self.codec.conditions_on_openings
        given = list(cond.fixed) if with_openings else []
        # the boxes ATISS continues from: the given doors and windows, then what it has kept so far
        prefix = self.codec.encode(given, cond.floor_plan)
        kept: list[int] = []  # rows of `prefix` that are ATISS's objects
        budget = self.max_boxes  # objects ATISS may still add to this layout
        resampled = 0
        with torch.no_grad():
            for _attempt in range(self.max_attempts):
                if budget <= 0:
                    break
                n_given = prefix["class_labels"].shape[1]
                if n_given:
                    boxes = {k: t.to(self.device) for k, t in prefix.items()}
                    out = self.network.complete_scene(boxes, mask, max_boxes=budget, device=self.device)
                else:
                    out = self.network.generate_boxes(mask, max_boxes=budget, device=self.device)
                new = list(self.codec.new_rows(out, n_given))[:budget]
                names = self.codec.names(out)
                # a door or window the model adds is dropped and sampling goes on from before it
                cut = next((k for k, i in enumerate(new) if CLASS_MAP.get(names[i]) in ("door", "window")), None)
                keep = new if cut is None else new[:cut]
                rows = list(range(START_ROWS, START_ROWS + n_given)) + keep
                prefix = {k: out[k][:, rows].detach().cpu() for k in BOX_KEYS}
                kept += range(n_given, n_given + len(keep))
                budget -= len(keep)
                if cut is None:
                    break
                resampled += 1
        objs, unknown = self.codec.decode(prefix, cond.floor_plan, kept)
        meta = {"source": self.name, "floor_plan_id": cond.id, "variation": v, "seed": seed, "variation_seed": s,
                "conditioning": "doors_windows+mask" if with_openings else "mask", "resampled_openings": resampled,
                "dropped_classes": dict(sorted(Counter(unknown).items()))}  # fmt: skip
        return Layout(layout_id(cond.id, self.name, v), cond.room_type, cond.floor_plan,
                      tuple(cond.fixed) + tuple(objs), meta)  # fmt: skip

    def sample(self, conditions: Sequence[Condition], n: int, *, seed: int) -> list[list[Layout]]:
        # ATISS decodes one scene per call: n variations are n batch-1 calls.
        return [[self._one(c, v, seed) for v in range(n)] for c in conditions]
