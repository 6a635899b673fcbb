"""Data sets: the embedded synthetic rooms, layout files, and the 3D-FRONT reader, behind one
loader that a run's ``[data]`` section drives."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from evalkit.layout import Layout


def load(data: Mapping[str, Any], split: str) -> list[Layout]:
    """The layouts of ``split`` described by a run's checked ``[data]`` section."""
    kind = data.get("kind", "synthetic")
    if kind == "synthetic":
        from evalkit.datasets import synthetic

        n = data.get("rooms", 50) if split == data.get("split", "val") else data.get("train_rooms", 500)
        return synthetic.generate(data.get("room_type", "bedroom"), int(n), split=split, seed=int(data.get("seed", 0)))
    if kind == "jsonl":
        from evalkit.errors import EvalkitError
        from evalkit.layout import read_layouts

        path = data["path"] if split == data.get("split", "val") else data.get("train_path")
        if not path:
            raise EvalkitError(f"[data] has no file for the {split!r} split (set train_path)")
        layouts = read_layouts(path)
        limit = data.get("limit")
        return layouts[:limit] if limit and split == data.get("split", "val") else layouts
    if kind == "threedfront":
        from evalkit.datasets import threedfront

        layouts = threedfront.read_dataset(data["front"], data["future"], room_type=data.get("room_type", "bedroom"),
                                           splits_csv=data["splits"], split=split, seed=int(data.get("seed", 0)),
                                           selection=data.get("filter"), invalid_rooms=data.get("invalid_rooms"),
                                           blacklist=data.get("blacklist"))
        limit = data.get("limit")
        return layouts[:limit] if limit and split == data.get("split", "val") else layouts
    raise ValueError(f"unknown data kind {kind!r}")
