"""The ``[metrics]`` section of a run config: every key, its type, default and meaning, in one
place (:data:`KEYS`), read by :func:`read_options` into :class:`MetricsOptions`."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from evalkit.config import Key
from evalkit.metrics import DEFAULT_METRICS, METRICS

KEYS: dict[str, Key] = {
    "metrics": Key(list, list(DEFAULT_METRICS), help=f"which metrics to compute, any of {', '.join(METRICS)} "
                                                         "(default: all but fid_inf)"),
    "layouts": Key(int, None, minimum=1, help="layouts per source (a seeded subset; default all; ATISS uses 1,000)"),
    "image_layouts": Key(int, None, minimum=4, help="layouts per source for FID and KID (of `layouts`; default all)"),
    "sca_layouts": Key(int, None, minimum=4, help="layouts per source for scene classification (of `layouts`)"),
    "image_size": Key(int, 256, minimum=32, help="side of the top-down images in pixels"),
    "seed": Key(int, None, help="seed of subsets, bootstrap, folds and training (default: [run] seed)"),
    "inception": Key(str, None, help="path to the TorchScript Inception network (default: the evalkit[metrics] copy)"),
    "bootstrap": Key(int, 200, minimum=10, help="bootstrap replicates for the FID, category-KL intervals"),
    "kid_subsets": Key(int, 100, minimum=2, help="KID subsets"),
    "kid_subset_size": Key(int, 1000, minimum=2, help="KID subset size (at most half the smaller set is used)"),
    "sca_folds": Key(int, 5, minimum=2, help="scene-classification folds, split by floor plan"),
    "sca_image_size": Key(int, 64, minimum=16, help="side of the images the scene classifier sees"),
    "sca_epochs": Key(int, 8, minimum=1, help="training epochs of the scene classifier per fold"),
    "person_radius": Key(float, 0.2, minimum=0.0, help="metres a person keeps from walls and furniture (navigability)"),
    "cell": Key(float, 0.1, minimum=0.005, help="raster cell of the plausibility metrics, metres"),
    "window_depth": Key(float, 0.5, minimum=0.0, help="metres of floor in front of a window that should stay clear"),
}


@dataclass(frozen=True)
class MetricsOptions:
    metrics: tuple[str, ...] = DEFAULT_METRICS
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


assert list(KEYS) == [f.name for f in fields(MetricsOptions)]


def read_options(section, *, run_seed: int = 0) -> MetricsOptions:
    """Read and check a config section (an :class:`evalkit.config.Section`); errors name file,
    line and key. Paths are taken relative to the config file's folder."""
    values: dict[str, Any] = {}
    section.check_keys(KEYS)
    for name, key in KEYS.items():
        if name == "inception":
            p = section.path_value("inception", must_exist=True)
            values["inception"] = str(p) if p else None
            continue
        values[name] = section.take(name, key)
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

    register_section("metrics", dict.fromkeys(KEYS, None), _check)


_register()
