"""One interface for every layout generator, and the registry that builds them from configuration.

A sampler gets a batch of conditions (floor plan + the real doors and windows) and returns, in the
same order, ``n`` layouts per condition; every layout keeps the condition's fixed objects
unchanged, and the same seed gives the same layouts. Samplers are registered by name as lazy
``"module:Class"`` strings, so heavy dependencies load only when that sampler is built; third-party
packages add theirs through the entry-point group ``evalkit.samplers``. A configuration section
``{"sampler": name, **options}`` becomes ``cls(**options)``.
"""

from __future__ import annotations

import difflib
import hashlib
import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Protocol, runtime_checkable

from evalkit.errors import EvalkitError
from evalkit.layout import Condition, Layout

ENTRY_POINT_GROUP = "evalkit.samplers"


@runtime_checkable
class Sampler(Protocol):
    """What every generator provides."""

    name: str

    def sample(self, conditions: Sequence[Condition], n: int, *, seed: int) -> list[list[Layout]]:
        """``n`` layouts for each condition, in the order of ``conditions``."""
        ...


_BUILTIN: dict[str, str] = {
    "ground-truth": "evalkit.samplers:GroundTruthSampler",
    "layoutenhancer": "evalkit.generator.sampler:LayoutEnhancerSampler",
    "random": "baselines.reference:RandomSampler",
    "retrieval": "baselines.reference:RetrievalSampler",
    "atiss": "baselines.atiss:AtissSampler",
}
_REGISTRY: dict[str, str | type] = {}


def register(name: str, target: str | type, *, replace: bool = False) -> None:
    """Register a sampler class (or a lazy ``"module:Class"`` string) under ``name``."""
    if name in _known() and not replace:
        raise EvalkitError(f"sampler {name!r} is registered already")
    _REGISTRY[name] = target


def _known() -> dict[str, str | type]:
    known: dict[str, str | type] = dict(_BUILTIN)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        known.setdefault(ep.name, ep.value)
    known.update(_REGISTRY)
    return known


def names() -> list[str]:
    return sorted(_known())


def resolve(name: str) -> type:
    """The sampler class registered as ``name``; an unknown name lists the known ones."""
    known = _known()
    if name not in known and ":" not in name:
        close = difflib.get_close_matches(name, list(known), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise EvalkitError(f"unknown sampler {name!r}{hint}; known samplers: {', '.join(sorted(known))}")
    target = known.get(name, name)  # "package.module:Class" names a sampler class directly
    if isinstance(target, str):
        module, _, attr = target.partition(":")
        try:
            obj = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise EvalkitError(f"sampler {name!r} ({target}) cannot be loaded: {exc}") from None
        return obj
    return target


def build(name: str, options: Mapping[str, Any] | None = None, *, where: str = "",
          context: SamplerContext | None = None) -> Sampler:  # fmt: skip
    """Build sampler ``name`` from a configuration section; bad options name ``where``.

    A class may define ``from_config(options, context)`` to take what the run provides (its data
    set, its folder); otherwise the options are its constructor's keyword arguments.
    """
    cls = resolve(name)
    options = dict(options or {})
    factory = getattr(cls, "from_config", None)
    sig = inspect.signature(cls)
    accepts_any = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    allowed = [p for p in sig.parameters if p not in ("self",)]
    unknown = [k for k in options if k not in sig.parameters] if not (accepts_any or factory) else []
    prefix = f"{where}: " if where else ""
    if unknown:
        close = difflib.get_close_matches(unknown[0], allowed, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise EvalkitError(f"{prefix}sampler {name!r} has no option {unknown[0]!r}{hint}; "
                           f"its options: {', '.join(allowed) or '(none)'}")  # fmt: skip
    try:
        sampler = factory(options, context or SamplerContext()) if factory else cls(**options)
    except TypeError as exc:
        raise EvalkitError(f"{prefix}sampler {name!r}: {exc}") from None
    except EvalkitError as exc:
        raise EvalkitError(f"{prefix}{exc}") from None
    if not getattr(sampler, "name", None):
        sampler.name = name
    return sampler


def variation_seed(seed: int, condition_id: str, variation: int) -> int:
    """A 63-bit seed for one (condition, variation): the same whatever the batch or worker count."""
    digest = hashlib.sha256(f"{seed}\x1f{condition_id}\x1f{variation}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


@dataclass
class SamplerContext:
    """What a run offers samplers built from its configuration: its data (loaded on first use)."""

    data: Mapping[str, Any] = field(default_factory=dict)
    loader: Callable[[Mapping[str, Any], str], list[Layout]] | None = None
    _cache: dict[str, list[Layout]] = field(default_factory=dict, repr=False)

    def layouts(self, split: str | None = None) -> list[Layout]:
        """The run's layouts of ``split`` (default: the evaluated split)."""
        split = split or str(self.data.get("split", "val"))
        if split not in self._cache:
            if self.loader is None:
                raise EvalkitError("this sampler needs the run's data set, and none was given")
            self._cache[split] = self.loader(self.data, split)
        return self._cache[split]


class GroundTruthSampler:
    """The data set's own layout for each condition, as every variation (sets compare against it)."""

    name = "ground-truth"

    def __init__(self, layouts: Sequence[Layout] = ()):
        self._by_id = {str(lay.meta.get("floor_plan_id", lay.id)): lay for lay in layouts}

    @classmethod
    def from_config(cls, options: Mapping[str, Any], context: SamplerContext) -> GroundTruthSampler:
        if options:
            raise EvalkitError(f"sampler 'ground-truth' takes no options, got {', '.join(options)}")
        return cls(context.layouts())

    def sample(self, conditions: Sequence[Condition], n: int, *, seed: int) -> list[list[Layout]]:
        from evalkit.run import layout_id

        out = []
        for cond in conditions:
            if cond.id not in self._by_id:
                raise EvalkitError(f"ground truth has no layout for floor plan {cond.id!r}")
            lay = self._by_id[cond.id]
            out.append([lay.with_objects(lay.objects, id=layout_id(cond.id, self.name, v),
                                         meta={**lay.meta, "source": self.name, "floor_plan_id": cond.id,
                                               "variation": v, "dataset_id": lay.id})
                        for v in range(n)])  # fmt: skip
        return out
