"""The ``[metrics]`` section of a run config: every key, its type, default and meaning, in one
place (:data:`KEYS`), read by :func:`read_options` into :class:`MetricsOptions`."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from evalkit.metrics import METRICS


@dataclass(frozen=True)
class Key:
    """One config key: its name, accepted type(s), default, bounds and a line of help."""

    name: str
    kind: type | tuple[type, ...]
    default: Any
    help: str
    minimum: float | None = None
    choices: tuple | None = None


KEYS: tuple[Key, ...] = (
    Key("metrics", list, list(METRICS), f"which metrics to compute, any of {', '.join(METRICS)}"),
    Key("layouts", int, None, "layouts per source (a seeded subset; default all; ATISS's protocol uses 1,000)", 1),
    Key("image_layouts", int, None, "layouts per source for FID and KID (a subset of `layouts`; default all)", 4),
    Key("sca_layouts", int, None, "layouts per source for scene classification (a subset of `layouts`)", 4),
    Key("image_size", int, 256, "side of the top-down images in pixels", 32),
    Key("seed", int, None, "seed of subsets, bootstrap, folds and training (default: [run] seed)"),
    Key("inception", str, None, "path to the TorchScript Inception network (default: the evalkit[metrics] copy)"),
    Key("bootstrap", int, 200, "bootstrap replicates for the FID, category-KL intervals", 10),
    Key("kid_subsets", int, 100, "KID subsets", 2),
    Key("kid_subset_size", int, 1000, "KID subset size (at most half the smaller set is used)", 2),
    Key("sca_folds", int, 5, "scene-classification folds, split by floor plan", 2),
    Key("sca_image_size", int, 64, "side of the images the scene classifier sees", 16),
    Key("sca_epochs", int, 8, "training epochs of the scene classifier per fold", 1),
    Key("person_radius", float, 0.2, "metres by which furniture is dilated for navigability", 0.0),
    Key("cell", float, 0.1, "raster cell of the plausibility metrics, metres", 0.005),
    Key("window_depth", float, 0.5, "depth of the floor in front of a window that should stay clear, metres", 0.0),
)


@dataclass(frozen=True)
class MetricsOptions:
    metrics: tuple[str, ...] = METRICS
    layouts: int | None = None
    image_layouts: int | None = None
    sca_layouts: int | None = None
    image_size: int = 256
    seed: int = 0
    inception: str | None = None
    bootstrap: int = 200
    kid_subsets: int = 100
    kid_subset_size: int = 1000
    sca_folds: int = 5
    sca_image_size: int = 64
    sca_epochs: int = 8
    person_radius: float = 0.2
    cell: float = 0.1
    window_depth: float = 0.5

    def to_json(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)}


assert [k.name for k in KEYS] == [f.name for f in fields(MetricsOptions)]


def read_options(section, *, run_seed: int = 0) -> MetricsOptions:
    """Read and check a config section (an :class:`evalkit.config.Section`); errors name file,
    line and key. Paths are taken relative to the config file's folder."""
    values: dict[str, Any] = {}
    for key in KEYS:
        if key.name == "inception":
            p = section.path_value("inception", must_exist=True)
            values["inception"] = str(p) if p else None
            continue
        v = section.get(key.name, key.kind, default=key.default, minimum=key.minimum, choices=key.choices)
        values[key.name] = v
    unknown = sorted(set(section.values) - {k.name for k in KEYS})
    if unknown:
        raise section.error(unknown[0], f"unknown key; known keys: {', '.join(k.name for k in KEYS)}")
    chosen = values["metrics"]
    bad = [m for m in chosen if m not in METRICS]
    if bad or not chosen:
        raise section.error("metrics", f"choose from {', '.join(METRICS)}, got {bad[0] if bad else 'none'!r}")
    values["metrics"] = tuple(dict.fromkeys(chosen))
    if values["seed"] is None:
        values["seed"] = run_seed
    return MetricsOptions(**values)


def _check(section) -> None:
    read_options(section)


def _register() -> None:
    """Declare ``[metrics]`` to the run-config checker, so a typo there fails before any stage runs;
    :func:`read_options` checks every key (each declared here as checked by it)."""
    from evalkit.config import register_section

    register_section("metrics", dict.fromkeys((k.name for k in KEYS), None), _check)


_register()
