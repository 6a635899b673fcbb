"""The ``[metrics]`` section of a run config. The keys every metric shares are declared here
(:data:`SHARED`); each metric declares its own in its ``options`` (:class:`evalkit.metrics.base.Metric`).
:func:`read_options` checks a section against both and gives :class:`MetricsOptions`; each default
is written once, in its :class:`~evalkit.config.Key`."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

from evalkit.config import Key
from evalkit.metrics import base

FID_MODES = ("clean", "legacy_tensorflow")
PROTOCOLS = ("evalkit", "atiss")

SHARED: dict[str, Key] = {
    "metrics": Key(list, None, help="which metrics to compute (default: every built-in one but fid_inf)"),
    "layouts": Key(int, None, minimum=1, help="layouts per source (a seeded subset; default all; ATISS uses 1,000)"),
    "image_layouts": Key(int, 500, minimum=4,
                         help="layouts per source whose top-down images FID and KID embed (of `layouts`, spread over "
                              "the floor plans): the Inception network's cost"),  # fmt: skip
    "image_size": Key(int, 256, minimum=32, help="side of the top-down images in pixels (ATISS: 256)"),
    "seed": Key(int, None, help="seed of subsets, bootstrap, folds and training (default: [run] seed)"),
    "inception": Key(str, None, help="path to the TorchScript Inception network (default: the evalkit[metrics] copy)"),
    "fid_mode": Key(str, "clean", choices=FID_MODES,
                    help="how images reach the Inception network: clean-fid's 'clean' (PIL bicubic, the field's "
                         "default) or 'legacy_tensorflow' (TensorFlow 1's bilinear)"),  # fmt: skip
    "inception_backend": Key(str, "auto", choices=("auto", "openvino", "torchscript"),
                             help="what runs the Inception network on the CPU: 'auto' takes OpenVINO where installed "
                                  "(1.5-1.8x TorchScript here, features within 1e-4, converted once per network), "
                                  "else TorchScript"),  # fmt: skip
    "protocol": Key(str, "evalkit", choices=PROTOCOLS,
                    help="'atiss' adds ATISS's protocol beside evalkit's intervals: fixed-window images, as many "
                         "synthetic images as real ones drawn with replacement, mean and std over runs"),  # fmt: skip
    "atiss_runs": Key(int, 10, minimum=2, help="runs of ATISS's protocol (ATISS: 10)"),
    "window": Key(float, None, above=0.0, unit="m",
                  help="half side of ATISS's fixed image window (default: ATISS's for the room type)"),  # fmt: skip
    "bootstrap": Key(int, 200, minimum=10, help="bootstrap replicates of the FID and category-KL intervals"),
    "person_radius": Key(float, 0.2, minimum=0.0, help="metres a person keeps from walls and furniture (navigability)"),
    "cell": Key(float, 0.1, minimum=0.005, help="raster cell of the plausibility metrics, metres"),
    "window_depth": Key(float, 0.5, minimum=0.0, help="metres of floor in front of a window that should stay clear"),
}


class MetricsOptions(Mapping):
    """The checked ``[metrics]`` values, by attribute or key. ``MetricsOptions(**overrides)`` gives
    every declared default with ``overrides`` on top (for code and tests that make their own)."""

    def __init__(self, values: Mapping[str, Any] | None = None, /, **overrides: Any):
        if values is None:
            values = {k: spec.default for k, spec in all_keys().items()}
            values["metrics"] = base.defaults()
            values["seed"] = 0
        unknown = set(overrides) - set(values)
        if unknown:
            raise TypeError(f"unknown [metrics] option(s): {', '.join(sorted(unknown))}")
        object.__setattr__(self, "_values", {**values, **overrides})

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["_values"][name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("MetricsOptions are read-only")

    def __reduce__(self):  # the scene classifiers' processes get them pickled
        return MetricsOptions, (self._values,)

    def __getitem__(self, key: str) -> Any:
        return self._values[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def to_json(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self._values.items()}


def all_keys(chosen: tuple[str, ...] = ()) -> dict[str, Key]:
    """The shared keys, every built-in metric's and those of the chosen metrics. A key declared twice
    is a programming error, named here."""
    keys = dict(SHARED)
    owners = dict.fromkeys(SHARED, "the shared keys")
    for name in dict.fromkeys((*base.BUILTIN, *chosen)):
        cls = base.resolve(name)
        for key, spec in dict(cls.options).items():
            if key in keys and owners[key] != name:
                raise ValueError(f"[metrics] {key!r} is declared by {owners[key]} and by metric {name!r}")
            keys[key], owners[key] = spec, name
    return keys


def read_options(section, *, run_seed: int = 0) -> MetricsOptions:
    """Read and check a config section (an :class:`evalkit.config.Section`); errors name file,
    line and key. Paths are taken relative to the config file's folder."""
    from evalkit.errors import EvalkitError

    chosen = section.take("metrics", SHARED["metrics"])
    if chosen is not None:
        known = base.names()
        if not chosen or not all(isinstance(m, str) for m in chosen):
            raise section.error("metrics", f"choose one or more of {', '.join(known)}")
        for m in chosen:
            try:
                base.resolve(m)
            except EvalkitError as exc:
                raise section.error("metrics", str(exc)) from None
        chosen = tuple(dict.fromkeys(chosen))
    keys = all_keys(chosen or ())
    section.check_keys(keys)
    values: dict[str, Any] = {}
    for name, key in keys.items():
        if name == "metrics":
            continue
        if key.kind is str and name in ("inception", "sca_weights"):
            p = section.path_value(name, must_exist=True)
            values[name] = str(p) if p else None
            continue
        values[name] = section.take(name, key)
    values["metrics"] = chosen or base.defaults()
    if values["seed"] is None:
        values["seed"] = run_seed
    for name in values["metrics"]:
        problem = base.resolve(name).check_options(values)
        if problem:
            raise section.error(*problem)
    return MetricsOptions(values)


def _check(section) -> None:
    read_options(section)


def _register() -> None:
    """Declare ``[metrics]`` to the run-config checker, so a typo there fails before any stage runs;
    :func:`read_options` checks every key (the metrics' own included, which only it knows)."""
    from evalkit.config import register_section

    register_section("metrics", dict.fromkeys(SHARED, None), _check, open_keys=True)


_register()
